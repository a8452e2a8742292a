"""The GPU check's summary (experiments/gpu_check.sh): what each step did and saw, in one
`summary.json` and `summary.md`, with the CPU box's figures beside the device's.

Reads OUT_DIR/steps.tsv (each step's exit code and seconds), the steps' logs, every training run
under OUT_DIR/train/ (its last metrics line, and from its events.log the env step it used), the
benches' bench.json, and the test step's closing line. The CPU figures come from the same script's
summary of a run on the 2-core CPU box (docs/gpu_check/cpu_reference/summary.json), where one was
made. Written whatever failed: a missing file is a missing figure, never an error.

    python experiments/gpu_summary.py OUT_DIR [--cpu docs/gpu_check/cpu_reference/summary.json]
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CPU_REFERENCE = ROOT / "docs" / "gpu_check" / "cpu_reference" / "summary.json"


def _json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def steps(out: Path) -> list[dict]:
    rows = []
    try:
        lines = (out / "steps.tsv").read_text().splitlines()
    except OSError:
        return rows
    for line in lines:
        parts = line.split("\t")
        if len(parts) == 4:
            name, rc, seconds, limit = parts
            status = "skipped" if rc == "skipped" else ("ok" if rc == "0" else ("timed out" if rc in ("124", "137") else "failed"))
            rows.append({"step": name, "exit": rc, "seconds": int(seconds), "limit_s": int(limit), "status": status})
    return rows


def runs(out: Path) -> dict[str, dict]:
    """Per training run: its last metrics line's figures, whether it finished, the env step it used."""
    found = {}
    for run_dir in sorted((out / "train").glob("*/")):
        info: dict = {"finished": (run_dir / "done.json").exists()}
        try:
            lines = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines() if x.strip()]
        except (OSError, ValueError):
            lines = []
        if lines:
            last = lines[-1]
            # steps/s: the median over the lines after the first (whose call compiled)
            sps = sorted(float(x["sps"]) for x in (lines[1:] or lines) if x.get("sps") is not None)
            info |= {"iteration": last.get("iteration"), "frames": last.get("frames"),
                     "sps": sps[len(sps) // 2] if sps else None, "lines": len(lines)}
        try:
            env_step = [x.split("env step: ", 1)[1] for x in (run_dir / "events.log").read_text().splitlines()
                        if "env step: " in x]
        except OSError:
            env_step = []
        info["env_step"] = env_step[-1] if env_step else None
        found[run_dir.name] = info
    return found


def bench(out: Path, name: str) -> dict:
    res = _json(out / name / "bench.json")
    if not res:
        return {}
    methods = res.get("trainer", {}).get("methods", {})
    fig = {"env ceiling steps/s": res.get("env", {}).get("steps_per_s"),
           "matmul GFLOP/s": res.get("matmul", {}).get("gflop_per_s"),
           "device peak GB": res.get("device_peak_gb"), "peak RSS GB": res.get("peak_rss_gb"),
           "far/rnd": res.get("far_over_rnd"), "platform": res.get("platform"), "machine": res.get("machine"),
           "load average": res.get("load_average")}
    for m, r in methods.items():
        fig[f"{m} steps/s"] = r.get("steps_per_s")
        fig[f"{m} compile s"] = r.get("compile_s")
    return fig


def tests_line(out: Path) -> str | None:
    try:
        text = (out / "tests.log").read_text()
    except OSError:
        return None
    closing = [x.strip("= ") for x in text.splitlines() if re.search(r"\d+ (passed|failed|error)", x)]
    return closing[-1] if closing else None


def last_line(path: Path) -> str | None:
    try:
        lines = path.read_text().strip().splitlines()
    except OSError:
        return None
    return lines[-1] if lines else None


def figures(summary: dict) -> dict[str, float | str | None]:
    """The figures compared with the CPU box, flat."""
    out: dict = {}
    for b in ("bench_small", "bench_paper"):
        for k, v in summary["bench"].get(b, {}).items():
            if k not in ("platform", "machine", "load average"):
                out[f"{b}: {k}"] = v
    for name, r in summary["runs"].items():
        out[f"train {name}: steps/s"] = r.get("sps")
    return out


def summarize(out: Path, cpu_path: Path | None = CPU_REFERENCE) -> dict:
    ran = {r["step"]: r["status"] for r in steps(out)}
    device = last_line(out / "devices.log") if ran.get("devices") == "ok" else None
    summary = {"out_dir": str(out), "device": device, "steps": steps(out), "runs": runs(out),
               "bench": {b: bench(out, b) for b in ("bench_small", "bench_paper")}, "tests": tests_line(out)}
    summary["figures"] = figures(summary)
    cpu = _json(cpu_path) if cpu_path else None
    summary["cpu_reference"] = {"device": cpu.get("device"), "figures": cpu.get("figures", {})} if cpu else None
    return summary


def _fmt(v) -> str:
    if v is None:
        return "–"
    if isinstance(v, float):
        return f"{v:,.3f}" if abs(v) < 10 else f"{v:,.1f}"
    return str(v)


def markdown(s: dict) -> str:
    ok = sum(r["status"] == "ok" for r in s["steps"])
    lines = [f"# GPU check: {ok} of {len(s['steps'])} steps ok", "", f"Device: {s['device'] or '–'}", "",
             "| step | status | exit | seconds | limit s |", "|---|---|---|---|---|"]
    lines += [f"| {r['step']} | {r['status']} | {r['exit']} | {r['seconds']} | {r['limit_s']} |" for r in s["steps"]]
    lines += ["", "Env step of each training run (from its events.log):", ""]
    lines += [f"- {name}: {r.get('env_step') or '–'} ({'finished' if r['finished'] else 'not finished'}, "
              f"{_fmt(r.get('frames'))} frames)" for name, r in s["runs"].items()] or ["- none ran"]
    lines += ["", f"Tests: {s['tests'] or '–'}", ""]
    cpu = s.get("cpu_reference") or {}
    cpu_fig = cpu.get("figures", {})
    lines += [f"CPU reference: {cpu.get('device') or 'none (docs/gpu_check/cpu_reference/summary.json is absent)'}", "",
              "| figure | this machine | CPU box |", "|---|---|---|"]
    for k in sorted(set(s["figures"]) | set(cpu_fig)):
        lines.append(f"| {k} | {_fmt(s['figures'].get(k))} | {_fmt(cpu_fig.get(k))} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out_dir")
    ap.add_argument("--cpu", default=str(CPU_REFERENCE), help="the CPU box's summary.json ('' for none)")
    a = ap.parse_args(argv)
    out = Path(a.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    s = summarize(out, Path(a.cpu) if a.cpu else None)
    (out / "summary.json").write_text(json.dumps(s, indent=2) + "\n")
    (out / "summary.md").write_text(markdown(s))
    print((out / "summary.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
