"""How well FAR's keys can address the phases of the MiniGrid phase shift (docs/shift.md, "Keys").

At initialization (random policy, phase A's observation statistics after the warm-up), collect
`--size` observations of A (MultiRoom-N4-S5) and of B (the same levels, floors painted), take the
shared target's features phi and measure, over the unit features:

* exemplar keys (the paper: one observation's phi): the cosine of an observation to a random
  exemplar of its own phase and of the other phase, and how often an observation is nearer an
  exemplar of its own phase than one of the other (`--pairs` random pairs);
* centroid keys (`far.key_mode centroid`): the cosine of an observation to its own phase's and to
  the other phase's centroid, and how often it is nearer its own;
* the quantiles of those cosines, which is what psi (recall) and cos_skip (the cosine gate) are
  compared with;
* window queries (`far.query_window`): the unit mean of an env's last k unit features (every
  window of k consecutive steps of one env) against the two centroids.

    python experiments/shift_keys.py --out docs/shift/keys.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax
import numpy as np

from farc_jax import shift
from farc_jax import shift_bench
from farc_jax.trainer import Trainer

QUANTILES = (0.05, 0.25, 0.5, 0.75, 0.95)


def unit(x: np.ndarray) -> np.ndarray:
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)


def quantiles(x: np.ndarray) -> dict[str, float]:
    return {f"q{int(q * 100):02d}": float(np.quantile(x, q)) for q in QUANTILES} | {"mean": float(np.mean(x))}


def windows(u: np.ndarray, num_envs: int, k: int) -> np.ndarray:
    """Unit means of every k consecutive unit features of one env (step-major rows [P, F])."""
    out = []
    for n in range(num_envs):
        seq = u[n::num_envs]
        c = np.cumsum(np.concatenate([np.zeros((1, u.shape[1])), seq]), axis=0)
        out.append(c[k:] - c[:-k])
    return unit(np.concatenate(out))


def measure(feats: dict[str, np.ndarray], pairs: int, rng: np.random.Generator, num_envs: int,
            ks=(4, 16, 32)) -> dict:
    """Exemplar, centroid and window-query similarities of unit features [P, F] of phases A and B."""
    u = {k: unit(v) for k, v in feats.items()}
    out: dict = {}
    for own, other in (("A", "B"), ("B", "A")):
        centroid_own, centroid_other = unit(u[own].mean(0)), unit(u[other].mean(0))
        c_own, c_other = u[own] @ centroid_own, u[own] @ centroid_other
        e_own = u[own][rng.integers(len(u[own]), size=pairs)]
        e_other = u[other][rng.integers(len(u[other]), size=pairs)]
        ex_own, ex_other = u[own] @ e_own.T, u[own] @ e_other.T  # [P, pairs]
        out[own] = {
            "centroid_nearer_own": float(np.mean(c_own > c_other)),
            "exemplar_nearer_own": float(np.mean(ex_own > ex_other)),
            "cos_to_own_centroid": quantiles(c_own), "cos_to_other_centroid": quantiles(c_other),
            "cos_to_own_exemplar": quantiles(ex_own.ravel()), "cos_to_other_exemplar": quantiles(ex_other.ravel()),
        }
        for k in ks:
            q = windows(u[own], num_envs, k)
            q_own, q_other = q @ centroid_own, q @ centroid_other
            out[own][f"window{k}"] = {"nearer_own": float(np.mean(q_own > q_other)),
                                      "cos_to_own_centroid": quantiles(q_own), "cos_to_other_centroid": quantiles(q_other)}
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=1024, help="observations per phase")
    ap.add_argument("--pairs", type=int, default=200, help="random exemplar keys per phase")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="", help="write the measurement as JSON here")
    args = ap.parse_args(argv)
    sargs = shift_bench.resolved(shift_bench.ShiftArgs(methods=("far",), seeds=1, seed=args.seed))
    cfg = shift_bench.run_config(sargs, "far", None)
    feats = {}
    state = None
    for name in ("A", "B"):
        trainer = Trainer(shift.phase_config(cfg, name))
        if state is None:
            state = trainer.init()  # A's warm-up statistics, used for both phases
        else:
            state = trainer.restart_envs(state)
        probe = shift.collect(trainer, state, args.size, name, 0)
        agent = jax.tree.map(lambda v: v[0], state.agent)
        _, phi = trainer.curiosity.features(agent.target, agent.obs_rms, probe.obs[0][:, None])
        feats[name] = np.asarray(phi[:, 0], np.float64)
        trainer.close()
    result = {"size": args.size, "pairs": args.pairs, "seed": args.seed, "config": sargs.game,
              "b": list(sargs.b), **measure(feats, args.pairs, np.random.default_rng(args.seed), cfg.env.num_envs)}
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text + "\n")
    return result


if __name__ == "__main__":
    main()
