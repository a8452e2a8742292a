"""Heterogeneous "rooms" toy: why FARCuriosity exists, on a CPU (`farc rooms` / `make rooms`).

K rooms are visited in sequence, like the stages of Jamesbond; every room draws its observations from
its own Gaussian (own mean, own per-dimension spread). N envs walk through the rooms with a stagger
(env n enters each room `stagger` rollouts after env n-1), so envs sit in different rooms at the same
time and later arrivals can recall the module an earlier env made. RND (one predictor) and
FARCuriosity (an LTM of predictors, `farc_jax.far`) train online on the same observations with the
same optimizer budget. Measured:

* forgetting: prediction error on a fixed probe set of room k after all rooms, relative to its value
  when the last env left room k: `E_end / E_left - 1` (0 = nothing forgotten). For FAR a probe is
  scored by the module the recall rule picks (the best key if its cosine similarity >= psi, else
  env 0's current module), i.e. the module an agent coming back would use.
* fragment quality (the paper left it unassessed): purity and normalized mutual information between
  the module each sample is assigned to (after the step's decision) and the room it came from.

Everything of one seed is one jitted `lax.scan` over rollouts; seeds are a Python loop.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import tyro

from .. import far
from .. import ltm as ltm_lib
from ..config import ConfigError, FARConfig
from ..log import save_config
from ..nets import MLPTarget
from ..stats import purity_nmi


@dataclass(frozen=True)
class RoomsConfig:
    rooms: int = 4
    """Number of rooms K, visited in order 1..K."""
    rollouts_per_room: int = 40
    """Rollouts each env spends in a room (the last room: until the run ends)."""
    stagger: int = 3
    """Rollouts between env n's and env n+1's entry into each room."""
    num_envs: int = 4
    """Parallel envs N."""
    rollout_len: int = 32
    """Steps per env per rollout T (one decision scan and one training phase per rollout)."""
    obs_dim: int = 16
    """Size of an observation vector."""
    room_scale: float = 2.0
    """Std of the entries of each room's mean vector."""
    room_noise: tuple[float, float] = (0.05, 0.2)
    """Range of each room's per-dimension observation std (drawn uniformly per room and dimension)."""
    hidden: int = 64
    """Hidden width of the two-layer ReLU MLPs (target and predictors)."""
    features: int = 32
    """Output width of target and predictors (the target's output is also FAR's key)."""
    lr: float = 3e-3
    """Adam learning rate of every predictor."""
    updates_per_rollout: int = 4
    """Optimizer steps per rollout (each on a fresh selection of `sample_share` of the samples), the same for RND and FAR."""
    sample_share: float = 0.25
    """Share of samples that train a predictor in each step (a fixed count, `rnd.sample_count`)."""
    far: FARConfig = field(
        default_factory=lambda: FARConfig(capacity=32, rho=2.0, psi=0.99, cos_skip=0.75, warmup=25, events_per_rollout=1)
    )
    """FARCuriosity settings; rho is 2 here (paper: 10) because in runs this short a module's surprisal mean since it was made is dominated by its own initial learning transient."""
    probe_size: int = 256
    """Fixed probe observations per room for the forgetting measurement."""
    seeds: int = 5
    """Independent seeds (rooms, networks and observations all differ)."""
    seed: int = 0
    """Base PRNG seed; seed s uses seed + s."""
    out_dir: str = "results/rooms"
    """Where summary.json, rooms.csv, rooms.png and config.json are written."""

    @property
    def num_rollouts(self) -> int:
        return self.rooms * self.rollouts_per_room + (self.num_envs - 1) * self.stagger

    def validate(self) -> "RoomsConfig":
        def check(cond, msg):
            if not cond:
                raise ConfigError(msg)

        check(self.rooms >= 2, f"rooms must be at least 2 (forgetting needs a later room), got {self.rooms}.")
        for name in ("rollouts_per_room", "num_envs", "rollout_len", "obs_dim", "hidden", "features",
                     "updates_per_rollout", "probe_size", "seeds"):
            check(getattr(self, name) > 0, f"{name} must be positive, got {getattr(self, name)}.")
        check(self.stagger >= 0, f"stagger must be non-negative, got {self.stagger}.")
        check(0 < self.sample_share <= 1, f"sample_share must be in (0, 1], got {self.sample_share}.")
        check(self.far.capacity >= self.num_envs, f"far.capacity {self.far.capacity} is smaller than num_envs={self.num_envs}.")
        check(0 < self.room_noise[0] <= self.room_noise[1], f"room_noise must be 0 < low <= high, got {self.room_noise}.")
        return self


def room_schedule(cfg: RoomsConfig) -> np.ndarray:
    """[R, N] room of env n during rollout r."""
    r = np.arange(cfg.num_rollouts)[:, None]
    n = np.arange(cfg.num_envs)[None, :]
    return np.clip((r - n * cfg.stagger) // cfg.rollouts_per_room, 0, cfg.rooms - 1).astype(np.int32)


def left_rollout(cfg: RoomsConfig) -> np.ndarray:
    """[K-1] the rollout after which the last env has left room k."""
    return np.array([(k + 1) * cfg.rollouts_per_room + (cfg.num_envs - 1) * cfg.stagger - 1 for k in range(cfg.rooms - 1)])


def make_run(cfg: RoomsConfig):
    """`run(key) -> dict of per-rollout arrays` for one seed, jitted as one scan over rollouts."""
    K, N, T, D = cfg.rooms, cfg.num_envs, cfg.rollout_len, cfg.obs_dim
    P = cfg.probe_size
    spec = ltm_lib.mlp_spec(D, cfg.hidden, cfg.features, cfg.lr)
    target = MLPTarget(cfg.hidden, cfg.features)
    schedule = jnp.asarray(room_schedule(cfg))
    psi = cfg.far.psi

    def run(key):
        k_room, k_noise, k_target, k_rnd, k_far, k_probe, k_first, k_loop = jax.random.split(key, 8)
        means = cfg.room_scale * jax.random.normal(k_room, (K, D))
        lo, hi = cfg.room_noise
        stds = jax.random.uniform(k_noise, (K, D), minval=lo, maxval=hi)
        target_params = target.init(k_target, jnp.zeros((1, D)))
        phi = lambda x: target.apply(target_params, x)  # noqa: E731

        probe_x = means[:, None, :] + stds[:, None, :] * jax.random.normal(k_probe, (K, P, D))
        probe_x = probe_x.reshape(K * P, D)
        probe_y = phi(probe_x)
        first_obs = means[0] + stds[0] * jax.random.normal(k_first, (D,))

        rnd_ltm = ltm_lib.init(spec, k_rnd, 1, cfg.features)
        far_ltm = ltm_lib.init(spec, k_far, cfg.far.capacity, cfg.features, initial_key=phi(first_obs[None])[0])
        state = far.init_state(N)
        zeros = jnp.zeros((N,), jnp.int32)

        def probe_errors(l, slots):
            """[C, K*P] error of every probe under every slot's module."""
            params, _ = ltm_lib.gather(spec, l, slots)
            pred = jax.vmap(spec.apply, in_axes=(0, None))(params, probe_x)
            return 0.5 * jnp.sum(jnp.square(pred - probe_y[None]), axis=-1)

        def train(l, slots, x, y, scored, k):
            for ki in jax.random.split(k, cfg.updates_per_rollout):
                l, _ = far.train_modules(spec, l, slots, x, y, scored, ki, cfg.sample_share)
            return l

        def train_far(l, dec, x, y, k):
            for ki in jax.random.split(k, cfg.updates_per_rollout):
                l, _, _ = far.train_segments(spec, l, dec, x, y, ki, cfg.sample_share, cfg.far.rescore_after_event,
                                             cfg.far.events_per_rollout)
            return l

        def rollout(carry, inputs):
            rnd_l, far_l, st = carry
            rooms, k = inputs
            k_obs, k_rnd_train, k_dec, k_far_train = jax.random.split(k, 4)
            x = means[rooms][None] + stds[rooms][None] * jax.random.normal(k_obs, (T, N, D))
            y = phi(x)

            # RND: one module, every env's samples pooled into it.
            rnd_l = train(rnd_l, zeros, x, y, jnp.ones((T, N), bool), k_rnd_train)

            # FARCuriosity as the trainer runs it (`far.score_and_decide`; the toy's intrinsic return is
            # the raw error, gamma = 0); then every sample trains the module that scored it.
            far_l, st, _, _, _, dec = far.score_and_decide(cfg.far, spec, far_l, st, x, y, jnp.zeros((N,), jnp.float32),
                                                           0.0, k_dec, cfg.far.rescore_after_event)
            far_l = train_far(far_l, dec, x, y, k_far_train)

            # Probes: RND's single module; FAR's module picked by the recall rule.
            rnd_probe = probe_errors(rnd_l, jnp.zeros((1,), jnp.int32))[0]
            all_far = probe_errors(far_l, jnp.arange(cfg.far.capacity))
            best, best_slot = ltm_lib.best_key(far_l, probe_y)
            use = jnp.where(best >= psi, best_slot, st.slot[0])
            far_probe = all_far[use, jnp.arange(K * P)]
            out = {
                "rnd_probe": rnd_probe.reshape(K, P).mean(-1),
                "far_probe": far_probe.reshape(K, P).mean(-1),
                "far_best_probe": jnp.where(far_l.live[:, None], all_far, jnp.inf).min(0).reshape(K, P).mean(-1),
                "n_modules": ltm_lib.n_live(far_l),
                "fragments": jnp.sum(dec.event == far.FRAGMENT),
                "recalls": jnp.sum(dec.event == far.RECALL),
                # module identity = (slot, creation stamp), robust to LRU reuse of a slot
                "label_slot": dec.dst,
                "label_created": far_l.created[dec.dst],
            }
            return (rnd_l, far_l, st), out

        keys = jax.random.split(k_loop, cfg.num_rollouts)
        _, outs = jax.lax.scan(rollout, (rnd_ltm, far_ltm, state), (schedule, keys))
        return outs

    return jax.jit(run)


def run_experiment(cfg: RoomsConfig) -> tuple[dict, list[dict]]:
    """All seeds; returns (summary, per-rollout rows)."""
    run = make_run(cfg)
    schedule = room_schedule(cfg)
    left = left_rollout(cfg)
    per_seed, rows = [], []
    for s in range(cfg.seeds):
        outs = jax.tree.map(np.asarray, run(jax.random.PRNGKey(cfg.seed + s)))
        f_rnd = outs["rnd_probe"][-1, :-1] / outs["rnd_probe"][left, np.arange(cfg.rooms - 1)] - 1
        f_far = outs["far_probe"][-1, :-1] / outs["far_probe"][left, np.arange(cfg.rooms - 1)] - 1
        labels = outs["label_slot"].astype(np.int64) * (cfg.num_rollouts * cfg.rollout_len + 1) + outs["label_created"]
        rooms = np.broadcast_to(schedule[:, None, :], labels.shape)
        purity, nmi = purity_nmi(labels.reshape(-1), rooms.reshape(-1))
        per_seed.append(
            {
                "seed": cfg.seed + s,
                "forgetting_rnd": float(f_rnd[0]),
                "forgetting_far": float(f_far[0]),
                "forgetting_rnd_rooms": f_rnd.tolist(),
                "forgetting_far_rooms": f_far.tolist(),
                "nmi_far": nmi,
                "purity_far": purity,
                "n_fragments": int(outs["fragments"].sum()),
                "n_recalls": int(outs["recalls"].sum()),
                "n_modules": int(outs["n_modules"][-1]),
            }
        )
        for r in range(cfg.num_rollouts):
            row = {"seed": cfg.seed + s, "rollout": r, "step": (r + 1) * cfg.rollout_len, "room_env0": int(schedule[r, 0])}
            for k in range(cfg.rooms):
                row[f"rnd_err_room{k + 1}"] = float(outs["rnd_probe"][r, k])
                row[f"far_err_room{k + 1}"] = float(outs["far_probe"][r, k])
                row[f"far_best_err_room{k + 1}"] = float(outs["far_best_probe"][r, k])
            row.update(n_modules=int(outs["n_modules"][r]), fragments=int(outs["fragments"][r]), recalls=int(outs["recalls"][r]))
            rows.append(row)
    mean = lambda k: float(np.mean([p[k] for p in per_seed]))  # noqa: E731
    summary = {
        "forgetting_rnd": mean("forgetting_rnd"),
        "forgetting_far": mean("forgetting_far"),
        "forgetting_rnd_all_rooms": float(np.mean([p["forgetting_rnd_rooms"] for p in per_seed])),
        "forgetting_far_all_rooms": float(np.mean([p["forgetting_far_rooms"] for p in per_seed])),
        "nmi_far": mean("nmi_far"),
        "purity_far": mean("purity_far"),
        "n_fragments": mean("n_fragments"),
        "n_recalls": mean("n_recalls"),
        "n_modules": mean("n_modules"),
        "far_forgets_less_every_seed": all(p["forgetting_far"] < p["forgetting_rnd"] for p in per_seed),
        "seeds": per_seed,
        "definitions": {
            "forgetting": "room-1 probe prediction error at the end / at the rollout the last env left room 1, minus 1",
            "forgetting_*_all_rooms": "the same averaged over rooms 1..K-1",
            "purity_far, nmi_far": "module assignment (after each step's decision) of every sample vs its room; "
            "NMI with arithmetic normalization",
        },
    }
    return summary, rows


def write_csv(path: Path, rows: list[dict]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def plot(path: Path, rows: list[dict], cfg: RoomsConfig) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    seeds = sorted({r["seed"] for r in rows})
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    curves = (
        ("rnd_err_room1", "RND", "C3", "-"),
        ("far_err_room1", "FAR (module chosen by the recall rule)", "C0", "-"),
        ("far_best_err_room1", "FAR (best stored module)", "C0", ":"),
    )
    for col, label, color, style in curves:
        ys = np.array([[r[col] for r in rows if r["seed"] == s] for s in seeds])
        axes[0].plot(np.arange(ys.shape[1]), np.median(ys, 0), style, color=color, label=label)
        axes[0].fill_between(np.arange(ys.shape[1]), ys.min(0), ys.max(0), color=color, alpha=0.1)
    for r_left in left_rollout(cfg):
        axes[0].axvline(r_left, color="grey", lw=0.5)
    axes[0].set_yscale("log")
    axes[0].set_xlabel("rollout (grey: last env leaves a room)")
    axes[0].set_ylabel("room-1 probe prediction error")
    axes[0].set_title(f"forgetting of room 1: median and range over {len(seeds)} seeds")
    axes[0].legend(fontsize=8)
    ys = np.array([[r["n_modules"] for r in rows if r["seed"] == s] for s in seeds])
    axes[1].plot(ys.T, color="C0", alpha=0.7)
    axes[1].set_xlabel("rollout")
    axes[1].set_ylabel("live FAR modules")
    axes[1].set_title("LTM size per seed")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


@dataclasses.dataclass(frozen=True)
class RoomsArgs:
    cfg: tyro.conf.OmitArgPrefixes[RoomsConfig] = RoomsConfig()
    """Experiment settings."""


def main(argv: list[str] | None = None) -> int:
    args = tyro.cli(RoomsArgs, args=argv, description=__doc__.split("\n")[0])
    cfg = args.cfg.validate()
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    print(f"rooms toy: {cfg.rooms} rooms, {cfg.num_envs} envs, {cfg.num_rollouts} rollouts x {cfg.rollout_len} steps, "
          f"{cfg.seeds} seeds on {jax.devices()[0].platform}", flush=True)
    t0 = time.perf_counter()
    summary, rows = run_experiment(cfg)
    wall = time.perf_counter() - t0
    summary["wall_seconds"] = round(wall, 2)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    write_csv(out / "rooms.csv", rows)
    plot(out / "rooms.png", rows, cfg)
    save_config(out, cfg, extra={"jax_version": jax.__version__, "platform": jax.devices()[0].platform, "wall_seconds": round(wall, 2)})
    for k in ("forgetting_rnd", "forgetting_far", "nmi_far", "purity_far", "n_fragments", "n_recalls", "n_modules"):
        print(f"  {k:<16} {summary[k]:.3f}")
    print(f"done in {wall:.1f} s; wrote {out}/summary.json, rooms.csv, rooms.png, config.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
