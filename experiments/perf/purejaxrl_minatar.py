"""PureJaxRL's `ppo.py`, unchanged, on a gymnax MinAtar game: its steps/s and returns on this box, the
peer of farc's MinAtar trainer (docs/minatar.md, docs/perf.md).

    git clone https://github.com/luchris429/purejaxrl /tmp/purejaxrl
    python3 -m venv /tmp/pjrl-venv
    /tmp/pjrl-venv/bin/pip install -c constraints.txt jax jaxlib flax optax numpy gymnax==0.0.9 six distrax
    /tmp/pjrl-venv/bin/python experiments/perf/purejaxrl_minatar.py --purejaxrl /tmp/purejaxrl \\
        --game Breakout-MinAtar --steps 1000000 --seeds 0 1 2 --out results/purejaxrl/breakout.json

`make_train` is imported from the given checkout's `purejaxrl/ppo.py` (its `wrappers.py` beside it)
and called with the settings of PureJaxRL's MinAtar notebook (`examples/brax_minatar.ipynb`: 64 envs
x 128 steps, lr 5e-3 annealed, 4 epochs x 8 minibatches, gamma 0.99, GAE 0.95, clip 0.2, entropy
0.01, value coefficient 0.5, max grad norm 0.5, ReLU MLP 64-64) and `--steps` total timesteps. Per
seed the program is lowered and compiled first (timed apart), then run: steps/s is the run's alone.
The returns come from the run's own episode statistics (`LogWrapper`: every finished episode's
return at its step). One JSON: per seed compile_s, run_s, steps_per_s, the mean return of the
episodes that ended in the last tenth of the steps and per 100k-step window, the load average.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

NOTEBOOK = {"LR": 5e-3, "NUM_ENVS": 64, "NUM_STEPS": 128, "UPDATE_EPOCHS": 4, "NUM_MINIBATCHES": 8, "GAMMA": 0.99,
            "GAE_LAMBDA": 0.95, "CLIP_EPS": 0.2, "ENT_COEF": 0.01, "VF_COEF": 0.5, "MAX_GRAD_NORM": 0.5,
            "ACTIVATION": "relu", "ANNEAL_LR": True}
"""PureJaxRL's MinAtar notebook's config (its ENV_NAME and TOTAL_TIMESTEPS come from the arguments)."""


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--purejaxrl", type=Path, required=True, help="a checkout of luchris429/purejaxrl")
    ap.add_argument("--game", default="Breakout-MinAtar")
    ap.add_argument("--steps", type=float, default=1e6)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--window", type=int, default=100_000)
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args()
    sys.path.insert(0, str(a.purejaxrl / "purejaxrl"))
    import jax
    import numpy as np
    from ppo import make_train  # PureJaxRL's, unchanged

    config = {**NOTEBOOK, "ENV_NAME": a.game, "TOTAL_TIMESTEPS": a.steps}
    steps_per_update = config["NUM_ENVS"] * config["NUM_STEPS"]
    res = {"config": config, "jax": jax.__version__, "load_average_start": os.getloadavg()[0], "seeds": []}
    for seed in a.seeds:
        rng = jax.random.PRNGKey(seed)
        t0 = time.perf_counter()
        compiled = jax.jit(make_train(dict(config))).lower(rng).compile()
        compile_s = time.perf_counter() - t0
        t1 = time.perf_counter()
        out = jax.block_until_ready(compiled(rng))
        run_s = time.perf_counter() - t1
        info = jax.device_get(out["metrics"])
        done = np.asarray(info["returned_episode"])  # [updates, steps, envs]
        rets = np.asarray(info["returned_episode_returns"])
        u, t, _ = np.nonzero(done)
        step = (u * config["NUM_STEPS"] + t + 1) * config["NUM_ENVS"]
        r = rets[done]
        total = int(done.shape[0] * steps_per_update)
        last = r[step > 0.9 * total]
        windows = {int(e): float(r[(step > e - a.window) & (step <= e)].mean()) if ((step > e - a.window) & (step <= e)).any()
                   else None for e in range(a.window, total + 1, a.window)}
        row = {"seed": seed, "compile_s": compile_s, "run_s": run_s, "steps": total, "steps_per_s": total / run_s,
               "episodes": int(done.sum()), "final_return": float(last.mean()) if last.size else None,
               "return_by_window": windows, "load_average_end": os.getloadavg()[0]}
        res["seeds"].append(row)
        print(f"seed {seed}: {row['steps_per_s']:,.0f} steps/s (compile {compile_s:.1f} s), final return "
              f"{row['final_return']}", flush=True)
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
