#!/bin/bash
# XLA CPU flag candidates against the default (docs/perf.md): the rnd bench with full-size nets and
# the min-of-8 time of the predictor update and scoring, each flag in its own process, twice.
# Run from the repository root: bash experiments/perf/xla_flags.sh  (about 15 minutes on 2 cores)
PY=${PY:-.venv/bin/python}
OUT=${OUT:-results/perf/xla}
mkdir -p "$OUT"
FLAGS=("" "--xla_cpu_prefer_vector_width=512" "--xla_cpu_use_onednn=true" "--xla_cpu_use_xnnpack=true")
for rep in 1 2; do
  for i in "${!FLAGS[@]}"; do
    f=${FLAGS[$i]}
    echo "== rep $rep flags '${f:-default}' (load $(cut -d' ' -f1 /proc/loadavg))"
    XLA_FLAGS="$f" $PY -m farc_jax.cli bench --full-nets --methods rnd --iterations 3 --ltm-capacities \
      --env-steps 128 --out-dir "$OUT/bench_${i}_$rep" | grep "steps/s"
    XLA_FLAGS="$f" $PY - <<'PYEOF'
import json, os, time
import jax, jax.numpy as jnp, numpy as np
from farc_jax import curiosity
from farc_jax import benchmark as bench
cfg = bench.train_config(bench.BenchConfig(full_nets=True), "rnd")
cur = curiosity.RNDCuriosity(cfg, (4, 84, 84))
T, N = cfg.rollout_len, cfg.env.num_envs
rng = np.random.default_rng(0)
x = jnp.asarray(rng.normal(size=(T, N, 84, 84, 1)), jnp.float32)
phi = jnp.asarray(rng.normal(size=(T, N, 512)), jnp.float32)
state = jax.jit(lambda k: cur.init(k, None, None, None))(jax.random.PRNGKey(0))
learn = jax.jit(cur.learn)
score = jax.jit(lambda s, x: cur._errors(s.params, x, phi))
def best(f, n=8):
    jax.block_until_ready(f())
    ts = []
    for _ in range(n):
        t = time.perf_counter(); jax.block_until_ready(f()); ts.append(time.perf_counter() - t)
    return min(ts)
print(json.dumps({"flags": os.environ.get("XLA_FLAGS", ""), "load": os.getloadavg()[0],
                  "learn_min_s": best(lambda: learn(state, x, phi, None, jax.random.PRNGKey(1))),
                  "score_min_s": best(lambda: score(state, x))}))
PYEOF
  done
done
