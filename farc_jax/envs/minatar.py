"""MinAtar (Young & Tian 2019) on gymnax: the games' own JAX step inside the jitted rollout.

gymnax 0.0.9 writes the MinAtar games in JAX (`gymnax.environments.minatar`); this pool vmaps their
`step_env` / `reset_env` over S x N envs and hands the trainer `envs.common`'s carry and step output,
as the JAX MultiRoom does. Facts this module relies on (checked against gymnax 0.0.9 by
tests/test_minatar.py):

* games: Asterix, Breakout, Freeway and SpaceInvaders (`GAMES`); Seaquest is registered by
  gymnax 0.0.9 but raises NotImplementedError in `gymnax.make` (its `is_terminal` calls `.item()`,
  which cannot be traced), so it is refused here;
* observation: float32 [10, 10, C] of 0/1 (C = 4 Asterix and Breakout, 6 SpaceInvaders, 7
  Freeway); stored here as uint8 [10, 10, C'] (0/1), with C' = `EnvConfig.minatar_channels` when
  that pads the game's channels with zero channels (so that two games share one shape), else C;
* actions: the game's minimal action set (3 Breakout and Freeway, 4 SpaceInvaders, 5 Asterix), or
  all 6 of MinAtar's with `EnvConfig.full_action_space`; no sticky actions (gymnax has none);
* `env.step(key, state, action, params)` splits `key` into (step, reset) keys, runs `step_env` and
  `reset_env`, and returns the reset's observation and state where the step is done;
* time limit: gymnax's `max_steps_in_episode` (1000; Freeway 2500), counted in `state.time`;
  `done` is the game's end or the limit. The pool runs `step_env` with the limit lifted, so the
  game's own end (`terminated`) and the limit (`truncated`: the limit reached without the game
  ending) are told apart; done = terminated | truncated is gymnax's done. (Freeway has no end of
  its own: every Freeway episode is truncated at 2500 steps.)
* rewards 0/1 per step in every game (so `reward_clip` changes nothing; it is not applied); no
  lives (a MinAtar episode is a game); one frame per agent step (`EnvConfig.frames_per_step`).

The pool follows envpool's reset convention so that the trainer treats every suite alike: the step
that ends an episode returns the episode's final observation (`done`); the NEXT step call is a
reset step (action ignored, reward 0, `valid` False) that returns the first observation of the next
episode, the one gymnax's auto-reset made with the done step's reset key. So every env runs
gymnax's `env.step` sequence exactly, with one reset step inserted after each episode.

Keys: env n of packed seed s (pool index s * N + n) starts from `fold_in(fold_in(PRNGKey(seed + s),
r), n)` at the pool's r-th reset (the first split of it makes the reset key), so packed seed s runs
the envs a single-seed pool with seed `seed + s` runs; each real step splits the env's key once
(`key, k = split(key)`; `k` is gymnax's step key). The envs' state (gymnax's `EnvState` of every
env and the keys) is the pool's handle, a pytree: a checkpoint holds it and a resume goes on from it.
"""

from __future__ import annotations

import warnings
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from ..config import ConfigError, EnvConfig
from .common import EnvCarry, step_out

GAMES = ("Asterix-MinAtar", "Breakout-MinAtar", "Freeway-MinAtar", "SpaceInvaders-MinAtar")
"""The gymnax MinAtar ids this suite runs."""
UNSUPPORTED = {"Seaquest-MinAtar": "gymnax 0.0.9 does not support it (gymnax.make raises NotImplementedError)"}
NO_LIMIT = 2**31 - 1
"""`max_steps_in_episode` of the step the pool runs: the game's own end only (the pool applies the limit)."""


def check_game(game: str) -> None:
    """Stop with one sentence when `game` is not one of the MinAtar games of gymnax this suite runs."""
    if game in UNSUPPORTED:
        raise ConfigError(f"MinAtar game {game!r} is not available: {UNSUPPORTED[game]}; "
                          f"choose one of {', '.join(GAMES)}.")
    if game not in GAMES:
        raise ConfigError(f"unknown MinAtar game {game!r}; choose one of {', '.join(GAMES)}.")


def gymnax_env(game: str, full_action_space: bool = False):
    """gymnax's env and default params of `game` (the minimal action set unless `full_action_space`)."""
    import gymnax

    check_game(game)
    with _quiet():
        return gymnax.make(game, use_minimal_action_set=not full_action_space)


def game_channels(game: str) -> int:
    """Channels of `game`'s own observation (Asterix 4, Breakout 4, Freeway 7, SpaceInvaders 6)."""
    return int(gymnax_env(game)[0].obs_shape[-1])


def obs_channels(cfg: EnvConfig) -> int:
    """Channels of the pool's observation: `cfg.minatar_channels`, or the game's own when 0."""
    return cfg.minatar_channels or game_channels(cfg.game)


def check_env(cfg: EnvConfig) -> None:
    """Stop with one sentence when the game is unknown or `minatar_channels` cannot hold its channels."""
    check_game(cfg.game)
    own = game_channels(cfg.game)
    if cfg.minatar_channels < 0 or 0 < cfg.minatar_channels < own:
        raise ConfigError(
            f"env.minatar_channels {cfg.minatar_channels} is fewer than {cfg.game}'s {own} channels; use 0 "
            f"(the game's own) or at least {own} (zero channels pad the rest).")


@contextmanager
def _quiet():
    """gymnax's MinAtar observations scatter ints into bool arrays, which JAX warns about while
    tracing (a FutureWarning per trace); the values are 0/1 and exact."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="scatter inputs have incompatible types", category=FutureWarning)
        yield


def _strong(tree):
    """The same leaves without weak types (gymnax's reset makes some Python ints), so that a
    restored checkpoint's state has the types of a fresh one."""
    return jax.tree.map(lambda x: jnp.asarray(x).astype(jnp.asarray(x).dtype), tree)


@struct.dataclass
class MinAtarState:
    """What the envs of a pool are (leading axis E): the pool's handle, threaded through jit."""

    env: Any
    """gymnax's `EnvState` of the game, every leaf [E, ...]; after a done step, the next episode's
    first state (gymnax's auto-reset)."""
    key: jax.Array
    """[E, 2] uint32: each env's key; every real step splits it once."""


@dataclass
class MinAtarPool:
    """A pool of `num_envs` (S x N) gymnax MinAtar envs; the handle is their `MinAtarState`."""

    game: str
    num_envs: int
    seed: int
    envs_per_seed: int
    channels: int
    full_action_space: bool = False

    state_savable = True
    """The envs' state is the handle, a pytree: a checkpoint holds it and a resume goes on from it."""

    def __post_init__(self):
        self.env, self.params = gymnax_env(self.game, self.full_action_space)
        self.game_params = self.params.replace(max_steps_in_episode=NO_LIMIT)
        self.num_actions = int(self.env.num_actions)
        self.obs_shape = (10, 10, self.channels)
        self._reset = jax.jit(self._reset_all)
        self.resets = 0
        """Resets so far: the next reset starts env n of packed seed s from
        `fold_in(fold_in(PRNGKey(seed + s), resets), n)`. A checkpoint records it (a phase-shift run
        restarts its envs at each switch), so that a resumed run's later resets draw what the uncut
        run drew."""

    @property
    def max_steps(self) -> int:
        """Agent steps before truncation (gymnax's `max_steps_in_episode`)."""
        return int(self.params.max_steps_in_episode)

    @property
    def env_step(self) -> str:
        """Which step steps the pool (as envpool pools say it)."""
        return "gymnax's MinAtar step (pure JAX: the envs' state lives on the device)"

    def env_keys(self, resets: int) -> jax.Array:
        """[E, 2] the envs' keys at the `resets`-th reset (see the module's docstring)."""
        n = self.envs_per_seed
        seeds = jnp.arange(self.num_envs) // n + self.seed
        idx = jnp.arange(self.num_envs) % n

        def key(s, i):
            return jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(s), resets), i)

        return jax.vmap(key)(seeds, idx)

    def observe(self, obs) -> jax.Array:
        """gymnax's float32 [..., 10, 10, C] 0/1 observation -> uint8 [..., 10, 10, channels]."""
        obs = obs.astype(jnp.uint8)
        pad = self.channels - obs.shape[-1]
        return jnp.pad(obs, [(0, 0)] * (obs.ndim - 1) + [(0, pad)]) if pad else obs

    def _reset_all(self, keys):
        def one(key):
            key, k = jax.random.split(key)
            obs, state = self.env.reset_env(k, self.params)
            return obs, state, key

        with _quiet():
            obs, state, keys = jax.vmap(one)(keys)
        return MinAtarState(env=_strong(state), key=keys), self.observe(obs)

    def reset(self) -> tuple[MinAtarState, EnvCarry]:
        """Start every env on a fresh episode (each reset draws other episodes; keys as `env_keys`
        says); returns the envs' state (the handle) and the carry for the first rollout."""
        keys = self.env_keys(self.resets)
        self.resets += 1
        handle, obs = self._reset(keys)
        return handle, EnvCarry.fresh(obs)

    def step(self, handle: MinAtarState, carry: EnvCarry, actions: jax.Array):
        """One env step inside jit, with envpool's reset step after an episode ends."""
        env, params, limit = self.env, self.params, self.max_steps

        def one(key, state, action, reset_step):
            next_key, k = jax.random.split(key)
            k_step, k_reset = jax.random.split(k)  # gymnax's `env.step` split
            obs, stepped, reward, ended, _ = env.step_env(k_step, state, action, self.game_params)
            stepped = _strong(stepped)
            truncated = jnp.logical_and(stepped.time >= limit, jnp.logical_not(ended))
            done = jnp.logical_or(ended, truncated)
            _, fresh = env.reset_env(k_reset, params)
            after = jax.tree.map(lambda a, b: jax.lax.select(done, a, b), _strong(fresh), stepped)
            # The reset step: nothing moves; the observation is the new episode's first.
            after = jax.tree.map(lambda a, b: jax.lax.select(reset_step, a, b), state, after)
            obs = jnp.where(reset_step, env.get_obs(state, params), obs)
            key = jnp.where(reset_step, key, next_key)
            no = jnp.logical_not(reset_step)
            return (after, key, obs, jnp.where(reset_step, 0.0, reward).astype(jnp.float32),
                    jnp.logical_and(ended, no), jnp.logical_and(truncated, no), stepped.time)

        with _quiet():
            state, keys, obs, reward, terminated, truncated, elapsed = jax.vmap(one)(
                handle.key, handle.env, actions.astype(jnp.int32), carry.reset_step)
        new, out = step_out(carry, self.observe(obs), reward, terminated, truncated, elapsed)
        return MinAtarState(env=state, key=keys), new, out

    def close(self) -> None:
        """Nothing to release (the envs are arrays)."""


def make_pool(cfg: EnvConfig, num_envs: int, seed: int) -> MinAtarPool:
    """The pool of `num_envs` (S x N for S packed seeds, N = `cfg.num_envs`) envs of `cfg.game`."""
    check_env(cfg)
    return MinAtarPool(game=cfg.game, num_envs=num_envs, seed=int(seed), envs_per_seed=cfg.num_envs,
                       channels=obs_channels(cfg), full_action_space=cfg.full_action_space)


__all__ = ["GAMES", "MinAtarPool", "MinAtarState", "check_env", "check_game", "game_channels", "gymnax_env",
           "make_pool", "obs_channels"]
