"""Grid-toy forgetting experiment (paper Sec. 3.3, Fig. 2): `farc toy` / `make toy`.

RND (two-layer ReLU MLP target and predictor) is trained online, batch 1, on the observation the
random walker stands on. We watch the prediction error of the START observation:
* reset_free: measured every `measure_every` steps (the walker never comes back);
* fixed / growing: measured each time an episode starts, i.e. each visit of the start, before the
  predictor trains on it.

All schedules x seeds run in ONE jitted program: `vmap` over runs, `lax.scan` over blocks of
`unroll` steps. Three things keep it fast: the walk is generated ahead of training (it does not
depend on the predictor), the fixed target's features are computed once for the 100 cells, and the
start error is evaluated once per block rather than every step.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import tyro

from ..config import ToyConfig
from ..envs import grid_toy
from ..log import save_config
from ..nets import MLPPredictor, MLPTarget, orthogonal_kernels


def _mse(pred: jax.Array, target: jax.Array) -> jax.Array:
    return jnp.mean(jnp.square(pred - target), axis=-1)


def make_run(cfg: ToyConfig):
    """Return `run(key, first_len, growth, measure_every, target_params, params) -> (flags, errors)`
    for ONE run.

    flags/errors have one entry per block of `cfg.unroll` steps: errors[b] is the start error
    before block b, flags[b] says whether that is a measurement point of the run's schedule.
    """
    target_net = MLPTarget(cfg.hidden, cfg.feature_dim)
    pred_net = MLPPredictor(cfg.hidden, cfg.feature_dim)
    opt = optax.adam(cfg.lr)
    n_blocks = cfg.steps // cfg.unroll
    start_cell = cfg.start[0] * cfg.grid_size + cfg.start[1]

    def run(key, first_len, growth, measure_every, target_params, params):
        k_grid, k_walk = jax.random.split(key)
        grid = grid_toy.make_grid(k_grid, cfg.grid_size, cfg.obs_dim)
        target_feats = target_net.apply(target_params, grid)  # once for all cells
        opt_state = opt.init(params)

        cells, resets = grid_toy.walk(k_walk, cfg.steps, cfg.grid_size, cfg.start, first_len, growth)
        t = jnp.arange(cfg.steps)
        # reset-free runs never reset after t=0; they are measured on a clock instead
        periodic = (t % measure_every) == 0
        flags = jnp.where(first_len > cfg.steps, periodic, resets)

        start_x, start_y = grid[start_cell], target_feats[start_cell]

        def loss_fn(p, x, y):
            return _mse(pred_net.apply(p, x), y)

        def train_step(carry, cell):
            p, s = carry
            grads = jax.grad(loss_fn)(p, grid[cell], target_feats[cell])
            updates, s = opt.update(grads, s, p)
            return (optax.apply_updates(p, updates), s), None

        def block(carry, block_cells):
            err = loss_fn(carry[0], start_x, start_y)
            carry, _ = jax.lax.scan(train_step, carry, block_cells, unroll=cfg.unroll)
            return carry, err

        _, errors = jax.lax.scan(block, (params, opt_state), cells.reshape(n_blocks, cfg.unroll))
        return flags[:: cfg.unroll], errors

    return run


def init_networks(cfg: ToyConfig, seeds: list[int]):
    """Orthogonally initialized target and predictor per run, stacked on a leading run axis.

    Made on the host, outside the jitted program (see `nets.orthogonal_kernels`). A seed gives the
    same networks under every schedule, so the schedules are compared on paired runs.
    """
    dummy = jnp.zeros((1, cfg.obs_dim))
    targets, preds = [], []
    for s in seeds:
        base = 1000 * (cfg.seed + s)
        targets.append(orthogonal_kernels(MLPTarget(cfg.hidden, cfg.feature_dim).init(jax.random.PRNGKey(base), dummy), base + 1))
        preds.append(orthogonal_kernels(MLPPredictor(cfg.hidden, cfg.feature_dim).init(jax.random.PRNGKey(base + 2), dummy), base + 3))
    stack = lambda trees: jax.tree.map(lambda *xs: jnp.stack(xs), *trees)  # noqa: E731
    return stack(targets), stack(preds)


@functools.lru_cache(maxsize=4)
def _compiled(cfg: ToyConfig):
    return jax.jit(jax.vmap(make_run(cfg)))


def run_experiment(cfg: ToyConfig) -> dict[str, np.ndarray]:
    """Run every schedule x seed; return the measurements as flat numpy columns."""
    cfg.validate()
    n_blocks = cfg.steps // cfg.unroll
    schedules, seeds, firsts, growths, periods = [], [], [], [], []
    for name in grid_toy.SCHEDULES:
        first_len, growth = grid_toy.schedule_params(name, cfg.steps, cfg.fixed_len, cfg.growing_unit)
        for s in range(cfg.seeds):
            schedules.append(name)
            seeds.append(s)
            firsts.append(first_len)
            growths.append(growth)
            periods.append(cfg.measure_every)
    keys = jnp.stack([jax.random.PRNGKey(cfg.seed + s) for s in seeds])
    target_params, pred_params = init_networks(cfg, seeds)
    run = _compiled(cfg)
    flags, errors = run(keys, jnp.asarray(firsts), jnp.asarray(growths), jnp.asarray(periods), target_params, pred_params)
    flags, errors = np.asarray(flags), np.asarray(errors)

    cols = {"schedule": [], "seed": [], "step": [], "start_error": []}
    steps = np.arange(n_blocks) * cfg.unroll
    for r, (name, s) in enumerate(zip(schedules, seeds)):
        idx = np.nonzero(flags[r])[0]
        cols["schedule"] += [name] * len(idx)
        cols["seed"] += [s] * len(idx)
        cols["step"] += steps[idx].tolist()
        cols["start_error"] += errors[r, idx].tolist()
    return {k: np.asarray(v) for k, v in cols.items()}


def write_csv(path: Path, cols: dict[str, np.ndarray]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["schedule", "seed", "step", "start_error"])
        for row in zip(cols["schedule"], cols["seed"], cols["step"], cols["start_error"]):
            w.writerow([row[0], int(row[1]), int(row[2]), f"{float(row[3]):.6g}"])


def binned_curve(steps: np.ndarray, values: np.ndarray, seeds: np.ndarray, n_bins: int, total: int):
    """Per-seed means in equal step bins, then mean and standard error over seeds (NaN-free bins only)."""
    edges = np.linspace(0, total, n_bins + 1)
    uniq = np.unique(seeds)
    per_seed = np.full((len(uniq), n_bins), np.nan)
    for i, s in enumerate(uniq):
        m = seeds == s
        b = np.clip(np.digitize(steps[m], edges) - 1, 0, n_bins - 1)
        for j in range(n_bins):
            sel = values[m][b == j]
            if sel.size:
                per_seed[i, j] = sel.mean()
    centers = 0.5 * (edges[:-1] + edges[1:])
    ok = ~np.isnan(per_seed).any(axis=0)
    mean = per_seed[:, ok].mean(0)
    se = per_seed[:, ok].std(0, ddof=1) / np.sqrt(len(uniq)) if len(uniq) > 1 else np.zeros(ok.sum())
    return centers[ok], mean, se


def plot(path: Path, cols: dict[str, np.ndarray], cfg: ToyConfig, n_bins: int = 50) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    titles = {"reset_free": "reset-free", "fixed": f"fixed length {cfg.fixed_len}", "growing": f"episode n: {cfg.growing_unit}n steps"}
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    for ax, name in zip(axes, grid_toy.SCHEDULES):
        m = cols["schedule"] == name
        x, mean, se = binned_curve(cols["step"][m], cols["start_error"][m], cols["seed"][m], n_bins, cfg.steps)
        ax.plot(x, mean, color="C0")
        ax.fill_between(x, mean - se, mean + se, color="C0", alpha=0.3)
        ax.set_title(titles[name])
        ax.set_xlabel("training step")
        ax.set_yscale("log")
    axes[0].set_ylabel("prediction error of the start observation")
    fig.suptitle(f"RND on the grid toy: mean ± s.e. over {cfg.seeds} seeds")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


@dataclasses.dataclass(frozen=True)
class ToyArgs:
    cfg: tyro.conf.OmitArgPrefixes[ToyConfig] = ToyConfig()
    """Experiment settings."""
    bench: bool = False
    """Also time the run again after compilation and print compile and run seconds."""


def main(argv: list[str] | None = None) -> int:
    args = tyro.cli(ToyArgs, args=argv, description=__doc__.split("\n")[0])
    cfg = args.cfg.validate()
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    print(
        f"grid toy: {cfg.steps:,} steps x {len(grid_toy.SCHEDULES)} schedules x {cfg.seeds} seeds "
        f"on {jax.devices()[0].platform}",
        flush=True,
    )
    t0 = time.perf_counter()
    cols = run_experiment(cfg)
    wall = time.perf_counter() - t0
    print(f"done in {wall:.1f} s (compile included)", flush=True)
    extra = {"wall_seconds": round(wall, 2)}
    if args.bench:
        # second call: the jit cache holds the program, so this is run time alone
        t1 = time.perf_counter()
        run_experiment(cfg)
        run_s = time.perf_counter() - t1
        extra.update(run_seconds=round(run_s, 2), compile_seconds=round(wall - run_s, 2))
        print(f"run {run_s:.1f} s, compile and set-up {wall - run_s:.1f} s", flush=True)
    write_csv(out / "start_error.csv", cols)
    plot(out / "fig2.png", cols, cfg)
    save_config(out, cfg, extra={"jax_version": jax.__version__, "platform": jax.devices()[0].platform, **extra})
    for name in grid_toy.SCHEDULES:
        m = cols["schedule"] == name
        e = cols["start_error"][m]
        print(f"  {name:<10} {m.sum():>6} measurements, first {e[:3].mean():.4g}, min {e.min():.4g}, last {e[-3:].mean():.4g}")
    print(f"wrote {out}/start_error.csv, fig2.png, config.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
