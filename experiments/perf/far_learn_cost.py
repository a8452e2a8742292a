"""Min of 5 calls of FARCuriosity.learn (full-size nets, 8 envs x 128 steps, 4 x 4 minibatches, the
LTM donated) for one capacity and storage dtype; prints JSON with the process's peak RSS (docs/perf.md).

    python experiments/perf/far_learn_cost.py 800 bfloat16
"""
import json, os, sys, time
import numpy as np
import jax, jax.numpy as jnp
from farc_jax import curiosity, far, ltm
from farc_jax.stats import RunningMeanStd
from farc_jax import benchmark as bench
cap, dtype = int(sys.argv[1]), sys.argv[2]
cfg = bench.train_config(bench.BenchConfig(full_nets="--small" not in sys.argv, capacity=cap, far_storage_dtype=dtype), "far")
cur = curiosity.FARCuriosity(cfg, (4, 84, 84))
T, N = cfg.rollout_len, cfg.env.num_envs
rng = np.random.default_rng(0)
x = jnp.asarray(rng.normal(size=(T, N, 84, 84, 1)), jnp.float32)
phi = jnp.asarray(rng.normal(size=(T, N, cfg.rnd.width)), jnp.float32)
state = curiosity.FARCurState(
    jax.jit(lambda k: ltm.init(cur.spec, k, cfg.far.capacity, cfg.rnd.width, initial_key=phi[0, 0]))(jax.random.PRNGKey(0)),
    far.init_state(N),
    RunningMeanStd.create((84, 84, 1)),
)
slots = jnp.arange(N, dtype=jnp.int32) % 4
dec = far.Decision(event=jnp.zeros((T, N), jnp.int8), src=jnp.zeros((T, N), jnp.int32), dst=jnp.zeros((T, N), jnp.int32),
                   scored=jnp.ones((T, N), bool), start_slot=slots, gate=jnp.zeros((T, N), jnp.int8),
                   stat=jnp.full((T, N), -jnp.inf))
scored = curiosity.Scored(jnp.zeros((T, N)), jnp.zeros((T, N)), dec)
learn = jax.jit(cur.learn, donate_argnums=(0,))
t = time.perf_counter(); state, m = learn(state, x, phi, scored, jax.random.PRNGKey(1)); jax.block_until_ready(m)
comp = time.perf_counter() - t
ts = []
for i in range(5):
    t = time.perf_counter(); state, m = learn(state, x, phi, scored, jax.random.PRNGKey(i)); jax.block_until_ready(m); ts.append(time.perf_counter() - t)
import resource
print(json.dumps({"peak_rss_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20, "capacity": cap, "dtype": dtype, "load": os.getloadavg()[0], "first_s": comp, "min_s": min(ts), "median_s": float(np.median(ts))}), flush=True)
