"""Op-by-op profile of one compiled training iteration (`Trainer.step`), the bench's config
(docs/perf.md section 11).

    python experiments/perf/profile_iteration.py rnd|ppo|far|far-start [--full-nets] [--capacity 800]
        [--calls 2] [--top 25] [--out DIR]

Builds the method's trainer, compiles it (one call), then runs `--calls` calls under
`jax.profiler.trace`. XLA:CPU records one trace event per executed HLO instruction (thunk); every
event is matched to its instruction in the compiled module, and its time is counted once per
execution (a loop body's instructions once per trip). Wall time is split so that the parts add up
to the program's span (`attributed_times`): every instant goes to the most recently started
instruction running then, or to the last one that ended where none runs, since XLA:CPU runs matrix
products asynchronously (their own event is only the launch; the untraced product that follows goes
to them). Instructions that run in parallel on the two cores therefore share the instant rather
than both counting it.

Time is grouped four ways:
- by network, pass and layer, from the JAX name stack in the instruction's metadata (e.g.
  "NatureCNNPolicy backward PatchConv_0": the policy's first convolution in a gradient's backward
  pass; "forward" without a gradient is the rollout's acting and the scoring passes);
- by kind of operation (matrix product, fusion, copy/transpose, gather/scatter, env step, ...);
- by JAX source line (the Python function and line that emitted the instruction);
- by instruction (the top `--top`), with its shape.
Writes `profile.json` and `profile.md` into `--out` (default results/perf_profile/<method>).
"""

from __future__ import annotations

import collections
import glob
import gzip
import json
import os
import re
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

from farc_jax import benchmark as bench
from farc_jax.trainer import make_train

# `%name = shape opcode(...), ... metadata={op_name="..." stack_frame_id=N}`
_INSTR = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=\s*(.+?)\s+([\w\-]+)\((.*)$")
_META_NAME = re.compile(r'op_name="([^"]*)"')
_FRAME = re.compile(r"stack_frame_id=(\d+)")
_CALLS = re.compile(r"calls=%?([\w.\-]+)")


def _source_table(text: str) -> dict[int, str]:
    """stack_frame_id -> "function:line" of the frame's own location (the module's FileNames,
    FunctionNames, FileLocations and StackFrames tables)."""
    tables, cur = {}, None
    for line in text.splitlines():
        if line in ("FileNames", "FunctionNames", "FileLocations", "StackFrames"):
            cur = tables.setdefault(line, {})
            continue
        m = re.match(r"^(\d+) (.*)$", line)
        if cur is not None and m:
            cur[int(m.group(1))] = m.group(2)
        else:
            cur = None
    funcs = {k: v.strip('"') for k, v in tables.get("FunctionNames", {}).items()}
    locs = {}
    for k, v in tables.get("FileLocations", {}).items():
        f, ln = re.search(r"function_name_id=(\d+)", v), re.search(r"line=(\d+)", v)
        locs[k] = f"{funcs.get(int(f.group(1)), '?')}:{ln.group(1)}" if f and ln else "?"
    out = {}
    for k, v in tables.get("StackFrames", {}).items():
        m = re.search(r"file_location_id=(\d+)", v)
        out[k] = locs.get(int(m.group(1)), "?") if m else "?"
    return out


def parse_hlo(text: str) -> dict[str, dict]:
    """Instruction name -> opcode, shape, JAX op_name and source of the compiled module's text.
    A fusion takes the metadata of its fused computation's root when it has none of its own."""
    frames = _source_table(text)
    instrs, comp, root = {}, None, {}
    for line in text.splitlines():
        s = line.strip()
        if s.endswith("{") and "(" in s and " = " not in s:
            comp = (s.split()[1] if s.startswith("ENTRY") else s.split()[0]).lstrip("%")
            continue
        m = _INSTR.match(line)
        if not m:
            continue
        name, shape, opcode, rest = m.groups()
        meta, frame, calls = _META_NAME.search(rest), _FRAME.search(rest), _CALLS.search(rest)
        instrs[name] = {"name": name, "opcode": opcode, "shape": shape[:80], "op_name": meta.group(1) if meta else "",
                        "source": frames.get(int(frame.group(1)), "") if frame else "",
                        "calls": calls.group(1) if calls else None}
        if comp is not None and s.startswith("ROOT"):
            root[comp] = name
    for ins in instrs.values():
        r = instrs.get(root.get(ins["calls"]))
        if r is not None and ins["opcode"] == "fusion":
            ins["fused_root"] = r["opcode"]
            if not ins["op_name"]:
                ins["op_name"], ins["source"] = r["op_name"], r["source"]
    return instrs


CONTAINERS = ("while", "call", "conditional")
"""Instructions whose event spans the instructions they run; time goes to those instead."""


def attributed_times(events: list[dict]) -> tuple[collections.Counter, float]:
    """Every instant between the first and the last event goes to exactly one instruction: the
    most recently started of those running then (on any thread), or, where none runs, the one that
    ended last. XLA:CPU runs matrix products asynchronously on its thread pool: their own event
    covers only the launch, and the untraced time that follows (the product itself) goes to them.
    Returns the times in microseconds and the span they add up to."""
    bounds = []
    for i, e in enumerate(events):
        bounds.append((e["ts"], 1, i))
        bounds.append((e["ts"] + e["dur"], 0, i))
    bounds.sort()
    out, active, last, prev = collections.Counter(), set(), None, None
    for t, is_start, i in bounds:
        if prev is not None and t > prev:
            owner = max(active, key=lambda j: events[j]["ts"]) if active else last
            if owner is not None:
                out[events[owner]["name"]] += t - prev
        prev = t
        if is_start:
            active.add(i)
        else:
            active.discard(i)
            last = i
    span = bounds[-1][0] - bounds[0][0] if bounds else 0.0
    return out, span


def kind_of(ins: dict) -> str:
    op = ins["opcode"]
    if op == "fusion":
        root = ins.get("fused_root", "")
        if root in ("dot", "convolution") or ins["name"].startswith(("ynn_fusion", "dot")):
            return "matrix product (fused)"
        return f"fusion ({root or 'elementwise'})"
    if op in ("dot", "convolution"):
        return "matrix product"
    if op in ("copy", "transpose"):
        return "copy / transpose"
    if op in ("gather", "scatter", "dynamic-slice", "dynamic-update-slice"):
        return "gather / scatter / dynamic slice"
    if op == "custom-call":
        return "custom call (env step)"
    return op


_NET = re.compile(r"(\w*(?:Policy|Predictor|Target|Torso|Net|MLP)\w*)\)*/(.*)")


def group_of(ins: dict) -> str:
    """Which network, which pass and which layer an instruction belongs to, from the JAX name
    stack: "<net> <forward | forward in grad | backward> <layer>", else the first name-stack entries."""
    n = ins["op_name"]
    if ins["opcode"] == "custom-call":
        return "custom call (env step)"
    m = _NET.search(n)
    if m:
        mode = "backward" if "transpose(jvp(" in n else "forward in grad" if "jvp(" in n else "forward"
        layer = "/".join(p for p in m.group(2).split("/")[:2] if re.match(r"^[A-Z_]\w*_\d+$", p)) or "(between layers)"
        return f"{m.group(1)} {mode} {layer}"
    parts = [p for p in n.split("/") if p and not p.startswith(("jit(_train_call)", "while", "body", "closed_call", "cond"))]
    return "other: " + ("/".join(parts[:2]) if parts else ins["opcode"])


def main() -> None:
    args = sys.argv[1:]

    def opt(flag, default):
        return type(default)(args[args.index(flag) + 1]) if flag in args else default

    calls, top = opt("--calls", 2), opt("--top", 25)
    method = next(a for a in args if a in ("ppo", "rnd", "far", "far-start"))
    full = "--full-nets" in args
    out = Path(opt("--out", f"results/perf_profile/{method}{'_full' if full else ''}"))
    out.mkdir(parents=True, exist_ok=True)

    cfg = bench.BenchConfig(full_nets=full, capacity=opt("--capacity", 800))
    trainer = make_train(bench.train_config(cfg, method))
    state = trainer.init()
    hlo = trainer._step.lower(state).compile().as_text()
    state, _ = trainer.step(state)
    instrs = parse_hlo(hlo)

    tdir = tempfile.mkdtemp(prefix="farc_prof_")
    walls = []
    with jax.profiler.trace(tdir, create_perfetto_trace=True):
        for _ in range(calls):
            t = time.perf_counter()
            state, _ = trainer.step(state)
            walls.append(time.perf_counter() - t)
    trainer.close()
    path = glob.glob(os.path.join(tdir, "**", "perfetto_trace.json.gz"), recursive=True)[0]
    data = json.load(gzip.open(path))
    events = [e for e in (data["traceEvents"] if isinstance(data, dict) else data)
              if e.get("ph") == "X" and e.get("name") in instrs and instrs[e["name"]]["opcode"] not in CONTAINERS]
    excl, span = attributed_times(events)
    counts = collections.Counter(e["name"] for e in events)
    total_us = sum(excl.values())
    wall_us = sum(walls) * 1e6

    def share(us):
        return round(100 * us / total_us, 1)

    by_kind, by_group, by_src = collections.Counter(), collections.Counter(), collections.Counter()
    runs = collections.Counter()
    for name, us in excl.items():
        ins = instrs[name]
        by_kind[kind_of(ins)] += us
        by_group[group_of(ins)] += us
        runs[group_of(ins)] += counts[name]
        by_src[ins["source"] or "(no source)"] += us
    rows = []
    for name, us in excl.most_common(top):
        ins = instrs[name]
        rows.append({"instruction": name, "opcode": ins["opcode"], "kind": kind_of(ins), "ms_per_call": us / 1e3 / calls,
                     "share": share(us), "executions_per_call": counts[name] / calls, "shape": ins["shape"],
                     "group": group_of(ins), "source": ins["source"], "op_name": ins["op_name"][-140:]})
    result = {
        "command": "python experiments/perf/profile_iteration.py " + " ".join(args),
        "method": method, "full_nets": full, "calls": calls, "wall_s_per_call": [round(w, 3) for w in walls],
        "load_avg": os.getloadavg(),
        "attributed_ms_per_call": total_us / 1e3 / calls, "attributed_over_wall": total_us / wall_us,
        "by_group": {k: {"ms_per_call": v / 1e3 / calls, "share": share(v)} for k, v in by_group.most_common(top)},
        "by_kind": {k: {"ms_per_call": v / 1e3 / calls, "share": share(v)} for k, v in by_kind.most_common()},
        "by_source": {k: {"ms_per_call": v / 1e3 / calls, "share": share(v)} for k, v in by_src.most_common(top)},
        "top": rows,
    }
    (out / "profile.json").write_text(json.dumps(result, indent=2) + "\n")
    md = [f"# {result['command']}", "",
          f"wall s per call {result['wall_s_per_call']}, load {np.round(result['load_avg'], 2).tolist()}, "
          f"time attributed to instructions {result['attributed_ms_per_call']:.0f} ms per call "
          f"({result['attributed_over_wall']:.2f} of the wall time)", ""]
    for title, table in (("network, pass, layer", result["by_group"]), ("kind", result["by_kind"]), ("source line", result["by_source"])):
        md += [f"| {title} | ms per call | share % |", "|---|---|---|"]
        md += [f"| {k} | {v['ms_per_call']:.1f} | {v['share']} |" for k, v in table.items()] + [""]
    md += ["| instruction | kind | group | ms per call | share % | runs per call | shape | source |", "|---|---|---|---|---|---|---|---|"]
    md += [f"| {r['instruction']} | {r['kind']} | {r['group']} | {r['ms_per_call']:.1f} | {r['share']} | "
           f"{r['executions_per_call']:.0f} | `{r['shape']}` | {r['source']} |" for r in rows]
    (out / "profile.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    main()
