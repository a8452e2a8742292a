"""The grid toy's RND runs (paper Sec. 3.3, Fig. 2), the library side of `farc toy`.

RND (two-layer ReLU MLP target and predictor) is trained online, batch 1, on the observation the
random walker stands on; the prediction error of the START observation is watched:
* reset_free: measured every `measure_every` steps (the walker never comes back);
* fixed / growing: measured each time an episode starts, i.e. each visit of the start, before the
  predictor trains on it.

All schedules x seeds run in ONE jitted program (`compiled`): `vmap` over runs, `lax.scan` over
blocks of `unroll` steps. Three things keep it fast: the walk is generated ahead of training (it does
not depend on the predictor), the fixed target's features are computed once for the 100 cells, and
the start error is evaluated once per block rather than every step.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax

from .config import ToyConfig
from .envs import grid_toy
from .nets import MLPPredictor, MLPTarget, orthogonal_kernels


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
def compiled(cfg: ToyConfig):
    """The jitted program of every run at once: `make_run` vmapped over a leading run axis."""
    return jax.jit(jax.vmap(make_run(cfg)))


def run_arguments(cfg: ToyConfig) -> tuple[list[str], list[int], tuple]:
    """(schedule of each run, seed of each run, the program's run arguments but the networks: keys,
    first episode lengths, growths, measuring periods), every schedule x seed."""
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
    return schedules, seeds, (keys, jnp.asarray(firsts), jnp.asarray(growths), jnp.asarray(periods))


def run_experiment(cfg: ToyConfig) -> dict[str, np.ndarray]:
    """Run every schedule x seed; return the measurements as flat numpy columns."""
    cfg.validate()
    n_blocks = cfg.steps // cfg.unroll
    schedules, seeds, args = run_arguments(cfg)
    target_params, pred_params = init_networks(cfg, seeds)
    flags, errors = compiled(cfg)(*args, target_params, pred_params)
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


__all__ = ["compiled", "init_networks", "make_run", "run_arguments", "run_experiment"]
