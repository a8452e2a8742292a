"""Random play's score on the MinAtar games: uniform random actions (each game's minimal action
set, as the `minatar` preset plays it) in the suite's own pool, every game that ends counted.

    python experiments/minatar_random.py --games Breakout-MinAtar SpaceInvaders-MinAtar --out docs/minatar/random.csv

Prints and writes per game: games ended, their mean score and its standard error, the mean length.
"""

from __future__ import annotations

import argparse
import csv
import sys

import jax
import numpy as np

from farc_jax.config import ConfigError, EnvConfig
from farc_jax.envs import minatar


def random_play(game: str, num_envs: int, steps: int, seed: int) -> dict:
    pool = minatar.make_pool(EnvConfig(suite="minatar", game=game, num_envs=num_envs), num_envs, seed)
    handle, carry = pool.reset()

    def step(c, key):
        handle, carry = c
        actions = jax.random.randint(key, (num_envs,), 0, pool.num_actions)
        handle, carry, out = pool.step(handle, carry, actions)
        return (handle, carry), (out.game_over, out.game_score, out.game_length)

    keys = jax.random.split(jax.random.PRNGKey(seed), steps)
    _, (over, score, length) = jax.jit(lambda c: jax.lax.scan(step, c, keys))((handle, carry))
    over, score, length = map(np.asarray, (over, score, length))
    s = score[over]
    return {"game": game, "envs": num_envs, "steps_per_env": steps, "seed": seed, "games": int(over.sum()),
            "mean_score": float(s.mean()) if s.size else float("nan"),
            "stderr": float(s.std(ddof=1) / np.sqrt(s.size)) if s.size > 1 else float("nan"),
            "mean_length": float(length[over].mean()) if s.size else float("nan")}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--games", nargs="+", default=list(minatar.GAMES))
    ap.add_argument("--envs", type=int, default=64)
    ap.add_argument("--steps", type=int, default=5000, help="steps per env")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="", help="CSV to write (none: print only)")
    a = ap.parse_args(argv)
    try:
        for game in a.games:  # every name checked before the first game plays
            minatar.check_game(game)
    except ConfigError as e:
        raise SystemExit(f"minatar_random: {e}")
    rows = []
    for game in a.games:
        r = random_play(game, a.envs, a.steps, a.seed)
        rows.append(r)
        print(f"{game}: {r['games']} games, mean score {r['mean_score']:.3f} +- {r['stderr']:.3f}, "
              f"mean length {r['mean_length']:.0f} steps", flush=True)
    if a.out:
        with open(a.out, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
