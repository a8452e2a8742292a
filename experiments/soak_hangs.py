"""Soak test of the hang watchdog (not in CI): N short `farc train` runs back to back, each in its own
process, counting how they ended: finished (exit 0), ended by the watchdog (exit 75), or otherwise.

    .venv/bin/python experiments/soak_hangs.py --runs 20
    .venv/bin/python experiments/soak_hangs.py --runs 10 -- --preset small --total-frames 40960

Arguments after `--` go to every `farc train` (they replace the defaults below). The counts, the
exit status and seconds of every run, and the machine's load average go to
`results/soak/hangs.json`; every run's output to `results/soak/logs/`.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

DEFAULT = ["--preset", "test", "--method", "far", "--num-seeds", "2", "--iters-per-call", "4",
           "--total-frames", str(40 * 4 * 8 * 4 * 4), "--hang-factor", "20", "--hang-floor-s", "60"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--out", default="results/soak")
    ap.add_argument("--timeout-s", type=float, default=1800.0, help="kill a run that outlives even the watchdog")
    ap.add_argument("train_args", nargs="*", help="arguments for farc train (after --)")
    a = ap.parse_args()
    if a.runs < 1:
        ap.error("--runs must be at least 1")
    out = Path(a.out)
    (out / "logs").mkdir(parents=True, exist_ok=True)
    train_args = a.train_args or DEFAULT
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(a.runs):
            cmd = [sys.executable, "-m", "farc_jax.cli", "train", *train_args, "--run-dir", tmp, "--name", f"soak{i}"]
            t0 = time.time()
            with open(out / "logs" / f"run{i}.log", "w") as log:
                try:
                    rc = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, timeout=a.timeout_s).returncode
                except subprocess.TimeoutExpired:
                    rc = 124
            secs = time.time() - t0
            results.append({"run": i, "exit": rc, "seconds": round(secs, 1)})
            print(f"run {i + 1}/{a.runs}: exit {rc} after {secs:.0f} s", flush=True)
    counts = {"finished": sum(r["exit"] == 0 for r in results), "hangs": sum(r["exit"] == 75 for r in results),
              "other": sum(r["exit"] not in (0, 75) for r in results)}
    record = {"train_args": train_args, "runs": a.runs, **counts, "load_avg_end": os.getloadavg(),
              "date": time.strftime("%Y-%m-%d %H:%M:%S"), "results": results}
    (out / "hangs.json").write_text(json.dumps(record, indent=2) + "\n")
    print(f"{counts['finished']} finished, {counts['hangs']} hangs, {counts['other']} other; {out / 'hangs.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
