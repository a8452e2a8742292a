"""FAR's time per iteration against the LTM's capacity on MiniGrid (small nets, so the LTM's share
shows), beside RND's: one trainer per capacity (and one RND trainer) in this process, timed round
robin, with FAR's events counted.

    python experiments/perf/far_ltm_capacity.py [--capacities 16 32 128] [--seeds 1] [--rounds 3]

Prints one JSON line per round and a summary (median s per iteration, events)."""

import argparse
import json
import time

import numpy as np

from farc_jax import trainer
from farc_jax.config import replace
from farc_jax.presets import preset


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--capacities", type=int, nargs="+", default=[16, 32, 128])
    ap.add_argument("--seeds", type=int, default=1)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    base = preset("minigrid")
    runs = {}
    for cap in ["rnd"] + args.capacities:
        cfg = replace(base, method="rnd" if cap == "rnd" else "far", num_seeds=args.seeds, iters_per_call=2,
                      env=replace(base.env, game="MiniGrid-MultiRoom-N4-S5-v0"),
                      far=base.far if cap == "rnd" else replace(base.far, capacity=cap))
        tr = trainer.make_train(cfg)
        state, _ = tr.step(tr.init())  # compile
        runs[cap] = [tr, state]
    times = {cap: [] for cap in runs}
    events = {cap: 0 for cap in runs}
    for rnd in range(args.rounds):
        for cap, (tr, state) in runs.items():
            t0 = time.perf_counter()
            state, m = tr.step(state)
            dt = (time.perf_counter() - t0) / tr.cfg.iters_per_call
            runs[cap][1] = state
            times[cap].append(dt)
            if cap != "rnd":
                events[cap] += int(np.sum(m["fragmentations"]) + np.sum(m["recalls"]))
        print(json.dumps({"round": rnd, **{str(c): round(t[-1], 3) for c, t in times.items()}}), flush=True)
    print(json.dumps({"s_per_iteration_median": {str(c): round(float(np.median(t)), 3) for c, t in times.items()},
                      "events": {str(c): e for c, e in events.items()}}))


if __name__ == "__main__":
    main()
