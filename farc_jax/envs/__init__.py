"""Env suites behind one interface: `make_pool(env_cfg, num_envs, seed)` and `check(env_cfg)`.

Each pool has `reset() -> (handle, EnvCarry)` (a host call), `step(handle, carry, actions) -> (handle,
carry, StepOut)` (inside jit), `num_envs`, `num_actions` and `obs_shape`; the structures are
`envs.common`'s. The handle is envpool's XLA handle, or the JAX env's state (the MultiRoom's, gymnax
MinAtar's): the caller threads it through jit with the carry (the trainer keeps it in its train
state), and a pool holds no state that changes under jit.
"""

from __future__ import annotations

from ..config import EnvConfig


def check(cfg: EnvConfig) -> None:
    """Stop with one sentence when envpool (or gymnax, for MinAtar) does not know the game / env id of
    `cfg`, or the suite's settings do not fit it."""
    if cfg.suite == "minatar":
        from . import minatar

        minatar.check_env(cfg)
    elif cfg.suite == "minigrid" and cfg.minigrid_backend == "jax":
        from . import multiroom

        multiroom.check_env(cfg.game)
    elif cfg.suite == "minigrid":
        from . import envpool_minigrid as minigrid

        minigrid.check_env(cfg.game)
    else:
        from . import atari

        atari.check_game(cfg.game)


def make_pool(cfg: EnvConfig, num_envs: int, seed: int):
    """The pool of `num_envs` envs (S x N for S packed seeds) of `cfg`'s suite."""
    if cfg.suite == "minatar":
        from . import minatar

        return minatar.make_pool(cfg, num_envs, seed)
    if cfg.suite == "minigrid" and cfg.minigrid_backend == "jax":
        from . import multiroom

        return multiroom.make_pool(cfg.game, num_envs, seed, cfg.num_levels, cfg.room_colours, cfg.floor_colour)
    if cfg.suite == "minigrid":
        from . import envpool_minigrid as minigrid

        return minigrid.make_pool(cfg.game, num_envs, seed)
    from . import atari

    return atari.make_pool(cfg, num_envs, seed)
