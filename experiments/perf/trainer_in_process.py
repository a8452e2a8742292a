"""Time a method's trainer in this process, the bench's config, to compare with `farc bench`'s
worker processes (docs/perf.md section 7).

    python experiments/perf/trainer_in_process.py far [rnd ...] [--full-nets] [--calls 3]

One trainer at a time: build, compile (one call), then `--calls` timed calls; prints the seconds.
"""

import sys
import time

import numpy as np

from farc_jax import benchmark as bench
from farc_jax.trainer import make_train


def time_calls(cfg: bench.BenchConfig, method: str, calls: int) -> tuple[list[float], list[float]]:
    """Build the method's trainer in this process, compile it (one call), then time `calls` calls:
    (seconds, CPU seconds of this process) per call."""
    trainer = make_train(bench.train_config(cfg, method))
    state = trainer.init()
    state, _ = trainer.step(state)
    times, cpu = [], []
    for _ in range(calls):
        t, c = time.perf_counter(), time.process_time()
        state, _ = trainer.step(state)
        times.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    trainer.close()
    return times, cpu


def main() -> None:
    args = sys.argv[1:]
    calls = int(args[args.index("--calls") + 1]) if "--calls" in args else 3
    cfg = bench.BenchConfig(full_nets="--full-nets" in args)
    methods = [a for a in args if a in ("ppo", "rnd", "far", "far-start")]
    for m in methods:
        times, _ = time_calls(cfg, m, calls)
        print(f"{m} in-process: {np.round(times, 2).tolist()} s per iteration", flush=True)


if __name__ == "__main__":
    main()
