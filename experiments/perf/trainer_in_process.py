"""Time a method's trainer in this process, the bench's config, to compare with `farc bench`'s
worker processes (docs/perf.md section 7).

    python experiments/perf/trainer_in_process.py far [rnd ...] [--full-nets] [--calls 3]

One trainer at a time: build, compile (one call), then `--calls` timed calls; prints the seconds.
"""

import sys
import time

import numpy as np

from farc_jax.commands import bench
from farc_jax.trainer import make_train


def main() -> None:
    args = sys.argv[1:]
    calls = int(args[args.index("--calls") + 1]) if "--calls" in args else 3
    cfg = bench.BenchConfig(full_nets="--full-nets" in args)
    methods = [a for a in args if a in ("ppo", "rnd", "far", "far-start")]
    for m in methods:
        trainer = make_train(bench.train_config(cfg, m))
        state = trainer.init()
        state, _ = trainer.step(state)
        times = []
        for _ in range(calls):
            t = time.perf_counter()
            state, _ = trainer.step(state)
            times.append(time.perf_counter() - t)
        print(f"{m} in-process: {np.round(times, 2).tolist()} s per iteration", flush=True)
        trainer.close()
        del state, trainer


if __name__ == "__main__":
    main()
