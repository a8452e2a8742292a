"""The RND predictor update before and after the static-size 25% gather, in one process (docs/perf.md).

    python experiments/perf/predictor_subset_ab.py            # full-size nets
    python experiments/perf/predictor_subset_ab.py --small    # the small preset's nets

Times `RNDCuriosity.learn` as it is and as it was (every sample of each minibatch through the
predictor, RND's Bernoulli mask on the loss) on the same random 8 envs x 128 steps rollout, 4 epochs
x 4 minibatches, alternating the two, 8 calls each; prints the minima and medians as JSON.
"""

import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

from farc_jax import curiosity, rnd
from farc_jax import benchmark as bench


def masked_learn(cur, state, x, phi, key):
    """RNDCuriosity.learn before issue 7: the predictor on all T x N/m samples, a Bernoulli mask."""
    cfg = cur.cfg
    t, n = x.shape[:2]
    k_perm, k_mask = jax.random.split(key)
    mask = rnd.sample_mask(k_mask, (t, n), cfg.rnd.sample_share)
    idx = curiosity.minibatch_envs(k_perm, n, cfg)

    def loss_fn(p, xb, fb, mb):
        tb, nb = xb.shape[:2]
        pred = cur.spec.apply(p, xb.reshape((tb * nb,) + xb.shape[2:]))
        return rnd.predictor_loss(fb.reshape(tb * nb, -1), pred, mb.reshape(-1))

    def step(carry, ids):
        p, o = carry
        loss, g = jax.value_and_grad(loss_fn)(p, x[:, ids], phi[:, ids], mask[:, ids])
        upd, o = cur.spec.optimizer.update(g, o, p)
        return (optax.apply_updates(p, upd), o), loss

    (params, opt), losses = jax.lax.scan(step, (state.params, state.opt_state), idx)
    return state.replace(params=params, opt_state=opt), jnp.mean(losses)


def main() -> None:
    full = "--small" not in sys.argv
    cfg = bench.train_config(bench.BenchConfig(full_nets=full), "rnd")
    cur = curiosity.RNDCuriosity(cfg, (4, 84, 84))
    T, N = cfg.rollout_len, cfg.env.num_envs
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=(T, N, 84, 84, 1)), jnp.float32)
    phi = jnp.asarray(rng.normal(size=(T, N, cfg.rnd.width)), jnp.float32)
    state = jax.jit(lambda k: cur.init(k, None, None, None))(jax.random.PRNGKey(0))
    before = jax.jit(lambda s, k: masked_learn(cur, s, x, phi, k))
    after = jax.jit(lambda s, k: cur.learn(s, x, phi, None, k))
    fns = {"before": before, "after": after}
    for f in fns.values():
        jax.block_until_ready(f(state, jax.random.PRNGKey(1)))
    times = {k: [] for k in fns}
    for _ in range(8):
        for k, f in fns.items():
            t0 = time.perf_counter()
            jax.block_until_ready(f(state, jax.random.PRNGKey(1)))
            times[k].append(time.perf_counter() - t0)
    res = {"full_nets": full, "load_average": round(os.getloadavg()[0], 2)}
    for k, v in times.items():
        res[f"{k}_min_s"], res[f"{k}_median_s"] = min(v), float(np.median(v))
    res["speedup_min"] = res["before_min_s"] / res["after_min_s"]
    print(json.dumps(res))


if __name__ == "__main__":
    main()
