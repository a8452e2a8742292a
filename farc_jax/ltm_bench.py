"""Cost of FARCuriosity's LTM, the measurements of `farc bench-ltm` (`make bench-ltm`; `farc bench`
uses `time_costs` for its LTM scaling table).

Measured on the machine it runs on (meant for the CPU, with small nets), for N envs x T steps and an
LTM of `capacity` slots:

* the decision scan (`far.decide`), without and with fragmentations (the latter pays for fresh
  predictor inits), and the module update (`far.train_modules`) and scoring
  (`far.prediction_errors`), each relative to one plain RND update (one predictor, one optimizer
  step on 25% of the same batch, a static-size gather);
* the LTM memory for the full Atari predictor (params + Adam state) at `capacity` slots, computed
  from shapes with `jax.eval_shape` (nothing is allocated), in float32 and with bfloat16 storage;
* what bfloat16 storage costs: update time with bf16 storage, and the predictor loss after a fixed
  number of steps with float32, bf16 with stochastic rounding (what `storage_dtype="bfloat16"`
  does) and bf16 with round-to-nearest (shown to explain why the rounding is stochastic).

`write_markdown` writes the table (results/bench/ltm.md).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from . import far
from . import ltm as ltm_lib
from .config import ConfigError, FARConfig, check_range
from .nets import MLPTarget
from .rnd import predictor_loss, sample_indices


@dataclass(frozen=True)
class BenchLTMConfig:
    num_envs: int = 32
    """Envs N."""
    rollout_len: int = 128
    """Steps per rollout T."""
    capacity: int = 800
    """LTM slots."""
    shared_slots: int = 8
    """Distinct modules the N envs use in the update benchmark (envs share them round robin)."""
    key_dim: int = 512
    """Width of phi, the keys (512 for the Atari target)."""
    nets: tuple[str, ...] = ("conv-small", "mlp")
    """Predictors timed: "conv-small" (RND conv stack, channels 8/16/16, width 64, on 84x84x1) and/or "mlp" (64 -> 256 -> 64)."""
    repeats: int = 5
    """Timed repetitions of each measurement (the median is reported)."""
    fidelity_steps: int = 300
    """Optimizer steps of the float32-vs-bfloat16 storage fidelity check."""
    atari_channels: tuple[int, int, int] = (32, 64, 64)
    """Conv channels of the full Atari predictor whose LTM memory is computed."""
    atari_width: int = 512
    """Width of the full Atari predictor."""
    budget_gb: float = 24.0
    """Memory budget the full LTM is compared with."""
    out_dir: str = "results/bench"
    """Where ltm.json and ltm.md are written."""

    def validate(self) -> "BenchLTMConfig":
        for name in ("num_envs", "rollout_len", "capacity", "shared_slots", "key_dim", "repeats", "fidelity_steps",
                     "atari_width"):
            check_range(name, getattr(self, name), 1)
        for c in self.atari_channels:
            check_range("atari_channels", c, 1)
        check_range("budget_gb", self.budget_gb, 0.0, lo_open=True)
        for net in self.nets:
            if net not in ("conv-small", "mlp"):
                raise ConfigError(f"nets must be among conv-small and mlp, got {net!r}.")
        return self


def _ltm_with_modules(spec, capacity: int, key_dim: int, n: int):
    """A jitted LTM of `capacity` slots whose first n slots hold fresh, live modules."""

    def make(key):
        lt = ltm_lib.init(spec, key, capacity, key_dim)
        lt = ltm_lib.fresh_modules(spec, lt, jnp.arange(n), jnp.ones(n, bool), key)
        return lt.replace(live=lt.live.at[:n].set(True), last_used=lt.last_used.at[:n].set(0))

    return jax.jit(make)(jax.random.PRNGKey(0))


def _log(msg: str) -> None:
    print(f"  {msg}", flush=True)


def _timeit(fn, repeats: int) -> float:
    jax.block_until_ready(fn())  # compile + warm up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def _small_spec(net: str, storage_dtype: str = "float32") -> tuple[ltm_lib.ModuleSpec, tuple[int, ...], int]:
    if net == "mlp":
        return ltm_lib.mlp_spec(64, 256, 64, 1e-4, storage_dtype=storage_dtype), (64,), 64
    if net == "conv-small":
        return ltm_lib.atari_spec((8, 16, 16), 64, 1e-4, storage_dtype=storage_dtype), (84, 84, 1), 64
    raise SystemExit(f"unknown net {net!r}; choose conv-small or mlp.")


def time_costs(cfg: BenchLTMConfig, net: str) -> dict:
    N, T, C = cfg.num_envs, cfg.rollout_len, cfg.capacity
    spec, obs_shape, D = _small_spec(net)
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=(T, N) + obs_shape), jnp.float32)
    y = jnp.asarray(rng.normal(size=(T, N, D)), jnp.float32)
    key = jax.random.PRNGKey(0)

    # Plain RND: one predictor, one Adam step on 25% of the T*N samples (a static-size gather, as
    # the trainer does).
    params = spec.init(key)
    opt_state = spec.optimizer.init(params)

    @jax.jit
    def rnd_update(p, o, k, x, y):
        rows = sample_indices(k, T * N, 0.25)
        xb, yb = x.reshape((T * N,) + obs_shape)[rows], y.reshape(T * N, D)[rows]
        g = jax.grad(lambda q: predictor_loss(yb, spec.apply(q, xb)))(p)
        u, o = spec.optimizer.update(g, o, p)
        return optax.apply_updates(p, u), o

    t_rnd = _timeit(lambda: rnd_update(params, opt_state, key, x, y), cfg.repeats)
    _log(f"plain RND update {t_rnd:.4f} s")

    @jax.jit
    def rnd_score(p, x):
        return spec.apply(p, x.reshape((T * N,) + obs_shape))

    t_rnd_score = _timeit(lambda: rnd_score(params, x), cfg.repeats)

    # An LTM of C slots whose first `shared_slots` hold modules; envs share them round robin.
    l = _ltm_with_modules(spec, C, cfg.key_dim, cfg.shared_slots)
    slots = jnp.arange(N, dtype=jnp.int32) % cfg.shared_slots
    scored = jnp.ones((T, N), bool)

    # Donating the LTM lets XLA update it in place (what a trainer should do).
    train = jax.jit(lambda lt, k, x, y: far.train_modules(spec, lt, slots, x, y, scored, k, 0.25), donate_argnums=(0,))
    holder = {"l": jax.tree.map(jnp.copy, l)}

    def run_train():
        holder["l"], info = train(holder["l"], key, x, y)
        return info["loss"]

    t_train = _timeit(run_train, cfg.repeats)
    _log(f"far.train_modules {t_train:.4f} s")
    score = jax.jit(lambda lt, x, y: far.prediction_errors(spec, lt, slots, x, y))
    t_score = _timeit(lambda: score(holder["l"], x, y), cfg.repeats)

    # Decision scan: a calm stream (no event) and one where every env fragments at t = T/2.
    fcfg = FARConfig(capacity=C, rho=10.0, warmup=25)
    phi = jnp.asarray(rng.normal(size=(T, N, cfg.key_dim)), jnp.float32)
    calm = jnp.asarray(1.0 + 0.1 * rng.random((T, N)), jnp.float32)
    spiky = calm.at[T // 2].set(1000.0)
    state = far.FARState(slot=slots, events=jnp.zeros(N, jnp.int32))
    stats = l.replace(count=l.count.at[: cfg.shared_slots].set(100.0), mean=l.mean.at[: cfg.shared_slots].set(1.0),
                      m2=l.m2.at[: cfg.shared_slots].set(100.0 * 0.01))
    # The LTM is donated, as in the trainer: without donation every call also copies the whole LTM
    # (params and optimizer state of every slot) into its output, a cost that grows with capacity and
    # that the trainer does not pay.
    dec = jax.jit(lambda lt, s, phi: far.decide(fcfg, spec, lt, state, s, phi, key), donate_argnums=(0,))
    dec_holder = {"l": jax.tree.map(lambda a: jnp.array(a, copy=True), stats)}

    def run_decide(stream):
        dec_holder["l"], _, d = dec(dec_holder["l"], stream, phi)
        return d.event

    t_dec_calm = _timeit(lambda: run_decide(calm), cfg.repeats)
    t_dec_frag = _timeit(lambda: run_decide(spiky), cfg.repeats)
    _log(f"far.decide {t_dec_calm:.4f} s without events, {t_dec_frag:.4f} s when every env fragments")
    n_frag = int(jnp.sum(run_decide(spiky) == far.FRAGMENT))

    return {
        "net": net,
        "predictor_params": int(sum(v.size for v in jax.tree.leaves(params))),
        "rnd_update_s": t_rnd,
        "rnd_score_s": t_rnd_score,
        "far_train_modules_s": t_train,
        "far_prediction_errors_s": t_score,
        "far_decide_no_event_s": t_dec_calm,
        "far_decide_all_fragment_s": t_dec_frag,
        "fragments_in_spiky_stream": n_frag,
        "rel_train_modules": t_train / t_rnd,
        "rel_prediction_errors_vs_rnd_score": t_score / t_rnd_score,
        "rel_decide_no_event": t_dec_calm / t_rnd,
        "rel_decide_all_fragment": t_dec_frag / t_rnd,
    }


def atari_memory(cfg: BenchLTMConfig) -> dict:
    out = {}
    for dtype in ("float32", "bfloat16"):
        spec = ltm_lib.atari_spec(cfg.atari_channels, cfg.atari_width, 1e-4, storage_dtype=dtype)
        shapes = jax.eval_shape(lambda: ltm_lib.init(spec, jax.random.PRNGKey(0), cfg.capacity, cfg.atari_width))
        one = jax.eval_shape(spec.init, jax.random.PRNGKey(0))
        out[dtype] = {
            "params_per_module": int(sum(x.size for x in jax.tree.leaves(one))),
            "params_bytes": ltm_lib.nbytes(shapes.params),
            "opt_state_bytes": ltm_lib.nbytes(shapes.opt_state),
            "ltm_total_bytes": ltm_lib.nbytes(shapes),
        }
        out[dtype]["params_plus_adam_gb"] = (out[dtype]["params_bytes"] + out[dtype]["opt_state_bytes"]) / 1e9
        out[dtype]["fits_budget_with_25pct_headroom"] = out[dtype]["ltm_total_bytes"] / 1e9 <= 0.75 * cfg.budget_gb
    return out


def bf16_costs(cfg: BenchLTMConfig, net: str, costs: dict) -> dict:
    """Update time with bf16 storage, and the loss reached with each storage rounding."""
    N, T = cfg.num_envs, cfg.rollout_len
    _, obs_shape, D = _small_spec(net)
    spec16, _, _ = _small_spec(net, "bfloat16")
    rng = np.random.default_rng(1)
    x = jnp.asarray(rng.normal(size=(T, N) + obs_shape), jnp.float32)
    key = jax.random.PRNGKey(0)
    slots = jnp.arange(N, dtype=jnp.int32) % cfg.shared_slots
    scored = jnp.ones((T, N), bool)
    l16 = _ltm_with_modules(spec16, cfg.capacity, cfg.key_dim, cfg.shared_slots)
    y = jnp.asarray(rng.normal(size=(T, N, D)), jnp.float32)
    train16 = jax.jit(lambda lt, k, x, y: far.train_modules(spec16, lt, slots, x, y, scored, k, 0.25), donate_argnums=(0,))
    holder = {"l": l16}

    def run():
        holder["l"], info = train16(holder["l"], key, x, y)
        return info["loss"]

    t16 = _timeit(run, cfg.repeats)
    _log(f"far.train_modules with bf16 storage {t16:.4f} s")

    # Fidelity: a small MLP module learns a fixed random target, 4 slots, float32 vs bf16 storage.
    obs, hid, feat, C_small = 32, 64, 32, 4
    tnet = MLPTarget(hid, feat)
    tparams = tnet.init(jax.random.PRNGKey(9), jnp.zeros((1, obs)))
    xs = jnp.asarray(rng.normal(size=(64, 4, obs)), jnp.float32)
    ys = tnet.apply(tparams, xs)
    slots4 = jnp.arange(4, dtype=jnp.int32)
    results = {}
    for name, dtype, stochastic in (("float32", "float32", True), ("bf16_stochastic", "bfloat16", True), ("bf16_nearest", "bfloat16", False)):
        spec = ltm_lib.mlp_spec(obs, hid, feat, 1e-4, storage_dtype=dtype)
        spec = dataclasses.replace(spec, stochastic_rounding=stochastic)
        l = ltm_lib.init(spec, key, C_small, feat)
        l = ltm_lib.fresh_modules(spec, l, slots4, jnp.ones(4, bool), jax.random.PRNGKey(3))

        def step(lt, k, spec=spec):
            return far.train_modules(spec, lt, slots4, xs, ys, jnp.ones((64, 4), bool), k, 1.0)

        def loop(lt):
            def body(c, k):
                c, info = step(c, k)
                return c, info["loss"].mean()

            return jax.lax.scan(body, lt, jax.random.split(jax.random.PRNGKey(5), cfg.fidelity_steps))

        _, losses = jax.jit(loop)(l)
        losses = np.asarray(losses)
        results[name] = {"first_loss": float(losses[0]), "final_loss": float(losses[-10:].mean())}
    f32 = results["float32"]["final_loss"]
    for name in results:
        results[name]["final_vs_float32"] = results[name]["final_loss"] / f32
    return {"net": net, "train_modules_bf16_s": t16, "rel_train_modules_bf16_vs_f32": t16 / costs["far_train_modules_s"], "fidelity": results}


def write_markdown(path: Path, res: dict, cfg: BenchLTMConfig) -> None:
    m, b = res["atari_memory"], res["bf16"]
    f32, b16 = m["float32"], m["bfloat16"]
    lines = [
        "# LTM benchmark (`make bench-ltm`)",
        "",
        f"Machine: {res['platform']} ({res['device']}), jax {res['jax_version']}. N={cfg.num_envs} envs, T={cfg.rollout_len} steps, "
        f"capacity {cfg.capacity}, keys of width {cfg.key_dim}; {cfg.shared_slots} distinct modules shared by the envs. "
        f"Median of {cfg.repeats} runs after compilation; the LTM is donated to the jitted update. "
        f"{res['cpu_count']} CPUs, 1-minute load average {res['load_average_1min_at_start_and_end'][0]:.1f} at the start and "
        f"{res['load_average_1min_at_start_and_end'][1]:.1f} at the end (other work on a shared machine inflates the timings).",
        "",
    ]
    for c in res["costs"]:
        lines += [
            f"### predictor `{c['net']}` ({c['predictor_params']:,} params)",
            "",
            "| operation (per rollout) | seconds | relative to one plain RND update |",
            "|---|---|---|",
            f"| plain RND update (1 predictor, 1 Adam step, 25% of the samples) | {c['rnd_update_s']:.4f} | 1.00 |",
            f"| `far.train_modules` (gather, per-env grads, N x N pooling, 1 step per slot, scatter) | {c['far_train_modules_s']:.4f} | {c['rel_train_modules']:.2f} |",
            f"| `far.decide`, no event | {c['far_decide_no_event_s']:.4f} | {c['rel_decide_no_event']:.2f} |",
            f"| `far.decide`, all {c['fragments_in_spiky_stream']} envs fragment (fresh inits) | {c['far_decide_all_fragment_s']:.4f} | {c['rel_decide_all_fragment']:.2f} |",
            f"| `far.prediction_errors` (each env's module) vs plain RND scoring ({c['rnd_score_s']:.4f} s) | {c['far_prediction_errors_s']:.4f} | {c['rel_prediction_errors_vs_rnd_score']:.2f} (vs scoring) |",
            "",
        ]
    lines += [
        f"## LTM memory of the full Atari predictor at {cfg.capacity} slots (from `jax.eval_shape`)",
        "",
        "| storage | params / module | params | Adam state | whole LTM | fits 75% of "
        f"{cfg.budget_gb:g} GB |",
        "|---|---|---|---|---|---|",
    ]
    for name, x in (("float32", f32), ("bfloat16 (`storage_dtype=\"bfloat16\"`)", b16)):
        lines.append(
            f"| {name} | {x['params_per_module']:,} | {x['params_bytes'] / 1e9:.2f} GB | {x['opt_state_bytes'] / 1e9:.2f} GB | "
            f"{x['ltm_total_bytes'] / 1e9:.2f} GB | {'yes' if x['fits_budget_with_25pct_headroom'] else 'no'} |"
        )
    fid = b["fidelity"]
    lines += [
        "",
        "bfloat16 storage keeps params and Adam moments in bf16 in the LTM; modules are gathered to float32, trained in",
        "float32 and written back with stochastic rounding (unbiased, so Adam steps far below bf16's resolution",
        f"are not lost). With predictor `{b['net']}` its update costs "
        f"{b['rel_train_modules_bf16_vs_f32']:.2f}x the float32 update ({b['train_modules_bf16_s']:.4f} s).",
        "",
        f"Fidelity ({cfg.fidelity_steps} Adam steps at lr 1e-4, 4 MLP modules learning a fixed random target):",
        "",
        "| storage | first loss | final loss | final / float32 |",
        "|---|---|---|---|",
    ]
    for name, x in fid.items():
        lines.append(f"| {name} | {x['first_loss']:.4f} | {x['final_loss']:.4f} | {x['final_vs_float32']:.3f} |")
    lines += ["", "Command: `make bench-ltm` (`farc bench-ltm`); raw numbers in `ltm.json`.", ""]
    path.write_text("\n".join(lines))
