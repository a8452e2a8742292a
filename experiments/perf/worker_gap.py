"""Does a trainer run slower in `farc bench`'s worker process than in a process of its own?
(docs/perf.md section 13)

    python experiments/perf/worker_gap.py [--method rnd] [--full-nets] [--rounds 4] [--calls 3]
        [--out results/perf_worker_gap]

Every round starts two fresh processes one after the other, the order alternating:
* `main`: the trainer is built and stepped in the process's main thread, as `farc train` runs it;
* `worker`: the process does what `farc bench` does first (the env ceiling, the matmul peak), then
  times the same trainer through `bench.time_trainers`, i.e. in a spawned worker process.
Both compile once and time `--calls` calls of the bench's config. Prints and writes the median
seconds and CPU seconds per iteration of each, the CPU the bench's parent used meanwhile, and the
worker/main ratio per round.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np


def inner(mode: str, method: str, full: bool, calls: int) -> dict:
    """Seconds and CPU seconds (of the process that runs the trainer) of each timed call; for
    `worker`, also the CPU seconds the parent used while the worker compiled and ran."""
    from farc_jax import benchmark as bench

    cfg = bench.BenchConfig(full_nets=full, methods=(method,), rounds=calls, iterations=1, phase_methods=())
    if mode == "worker":
        bench.env_ceiling(cfg)
        bench.matmul_peak()
        c0 = time.process_time()
        r = bench.time_trainers(cfg)["methods"][method]
        return {"times": r["iteration_s_all"], "cpu_median": r["iteration_cpu_s"], "parent_cpu_s": time.process_time() - c0}
    from trainer_in_process import time_calls  # this script's folder

    times, cpu = time_calls(cfg, method, calls)
    return {"times": times, "cpu_median": float(np.median(cpu))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--method", default="rnd", choices=("ppo", "rnd", "far", "far-start"))
    ap.add_argument("--full-nets", action="store_true")
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--calls", type=int, default=3)
    ap.add_argument("--out", type=Path, default=Path("results/perf_worker_gap"))
    ap.add_argument("--inner", choices=("main", "worker"), help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.inner:
        print(json.dumps(inner(a.inner, a.method, a.full_nets, a.calls)))
        return
    a.out.mkdir(parents=True, exist_ok=True)
    rounds = []
    for r in range(a.rounds):
        order = ("main", "worker") if r % 2 == 0 else ("worker", "main")
        got = {}
        for mode in order:
            cmd = [sys.executable, __file__, "--inner", mode, "--method", a.method, "--calls", str(a.calls)]
            cmd += ["--full-nets"] if a.full_nets else []
            load = os.getloadavg()[0]
            p = subprocess.run(cmd, capture_output=True, text=True, check=True)
            got[mode] = {**json.loads(p.stdout.strip().splitlines()[-1]), "load_before": load}
        ratio = float(np.median(got["worker"]["times"]) / np.median(got["main"]["times"]))
        rounds.append({"order": order, "ratio": ratio, **got})
        print(f"round {r + 1}: main {np.median(got['main']['times']):.2f} s ({got['main']['cpu_median']:.2f} CPU s), "
              f"worker {np.median(got['worker']['times']):.2f} s ({got['worker']['cpu_median']:.2f} CPU s; parent "
              f"{got['worker']['parent_cpu_s']:.2f} CPU s in all) per iteration: worker/main {ratio:.3f}", flush=True)
    ratios = [x["ratio"] for x in rounds]
    res = {"command": "python experiments/perf/worker_gap.py " + " ".join(sys.argv[1:]), "rounds": rounds,
           "worker_over_main_median": float(np.median(ratios)), "min": min(ratios), "max": max(ratios)}
    (a.out / "worker_gap.json").write_text(json.dumps(res, indent=2) + "\n")
    print(f"worker/main: median {res['worker_over_main_median']:.3f} ({res['min']:.3f}-{res['max']:.3f})")


if __name__ == "__main__":
    main()
