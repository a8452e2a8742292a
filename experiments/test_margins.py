"""The margins that size the learning tests: each test's run on 5 fresh seeds packed in one pool,
with the test's own assertion checked at every call, so the smallest size that holds on all five
can be read off (the figures are in each test's docstring).

    .venv/bin/python experiments/test_margins.py counts [--seed 100] [--steps 450000]

`counts`: tests/test_minigrid_train.py::test_counts_beat_ppo_on_a_small_multiroom (the `minigrid`
preset on MultiRoom-N4-S5, count gamma = 1 against plain PPO): the extrinsic return each seed has
collected by every call, and whether `min(count) > max(1, 3 max(ppo))` holds there.
"""

from __future__ import annotations

import argparse

import numpy as np

from farc_jax import trainer
from farc_jax.config import replace
from farc_jax.presets import preset


def collected(method: str, steps: int, seed: int, seeds: int = 5) -> list[tuple[int, np.ndarray]]:
    """(steps per seed, return collected so far per seed) after every call of the test's config."""
    base = preset("minigrid")
    cfg = replace(base, method=method, seed=seed, num_seeds=seeds, total_frames=steps,
                  env=replace(base.env, game="MiniGrid-MultiRoom-N4-S5-v0", num_levels=2000),
                  count=replace(base.count, table_size=1 << 19))
    tr = trainer.make_train(cfg)
    state, total, out = tr.init(), np.zeros(seeds), []
    for i in range(tr.num_calls):
        state, m = tr.step(state)
        total = total + np.asarray(m["score_sum"])
        out.append(((i + 1) * cfg.iters_per_call * tr.frames_per_iter, total.copy()))
    tr.close()
    return out


def counts(seed: int, steps: int) -> None:
    curious, plain = collected("count", steps, seed), collected("ppo", steps, seed)
    print("steps per seed | count: collected per seed | ppo: collected per seed | assertion")
    for (s, c), (_, p) in zip(curious, plain):
        holds = c.min() > max(1.0, 3.0 * p.max())
        print(f"{s} | {' '.join(f'{v:.1f}' for v in c)} | {' '.join(f'{v:.1f}' for v in p)} | {'holds' if holds else ''}")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("test", choices=("counts",))
    ap.add_argument("--seed", type=int, default=100, help="base seed of the 5 packed seeds (the tests use 0)")
    ap.add_argument("--steps", type=int, default=450_000)
    args = ap.parse_args(argv)
    counts(args.seed, args.steps)


if __name__ == "__main__":
    main()
