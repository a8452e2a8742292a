"""envpool Atari through its XLA interface, so that env steps run inside the jitted rollout.

The paper's preprocessing is envpool's: 84x84 gray frames, a stack of 4, frame skip 4, episodic life,
reward sign-clip, up to 30 no-op starts, sticky actions and an episode limit (all from `EnvConfig`).

envpool facts this module relies on (checked against envpool 1.2.5):
* the `reward` it returns is the clipped one; `info["reward"]` is the unclipped game score increment;
* with episodic life, `terminated` is True at every life loss, `info["terminated"]` only at game over;
* after a step that ended an episode (terminated or truncated), the NEXT step call resets that env: it
  ignores the action and returns the first observation of the new episode with reward 0. That call is
  a "reset step" here: its action had no effect, so the trainer leaves it out of the policy loss;
* `info["elapsed_step"]` counts agent steps of the whole game (life losses do not reset it).

envpool's XLA step cannot be vmapped, so S seeds share ONE pool of S x N envs; the agent reshapes.
The pool's internal state cannot be saved: a resumed run starts from freshly reset envs.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ..config import ConfigError, EnvConfig


def atari_games() -> list[str]:
    """Game names envpool registers as Atari (`<game>-v5`)."""
    from envpool.registration import registry

    return sorted(k[: -len("-v5")] for k, v in registry.specs.items() if k.endswith("-v5") and v[0] == "envpool.atari")


def check_game(game: str) -> None:
    """Stop with one sentence when envpool does not know the game."""
    games = atari_games()
    if game not in games:
        close = [g for g in games if g.lower().startswith(game[:3].lower())]
        hint = f" (did you mean {', '.join(close)}?)" if close else ""
        raise ConfigError(f"unknown Atari game {game!r}: envpool registers no {game}-v5{hint}.")


@struct.dataclass
class EnvCarry:
    """Per-env state carried through the jitted rollout (leading axis: all S x N envs)."""

    obs: jax.Array
    """[E, stack, 84, 84] uint8: what the agent sees now."""
    first: jax.Array
    """[E] bool: `obs` is the first observation of an agent episode (a recurrent policy restarts)."""
    reset_step: jax.Array
    """[E] bool: the last step ended an episode, so the next step call is envpool's reset step."""
    game_start: jax.Array
    """[E] bool: `obs` is the first observation of a new game (real reset, not a life loss)."""
    score: jax.Array
    """[E] float32: unclipped game score accumulated over all lives of the current game."""
    game_over: jax.Array
    """[E] bool: the last step ended the game, so the next reset step starts a new game."""


@struct.dataclass
class StepOut:
    """What one env step returns to the rollout (leading axis E)."""

    obs: jax.Array
    """[E, stack, 84, 84] uint8: the next observation."""
    reward: jax.Array
    """[E] float32: reward used for learning (sign-clipped when `reward_clip`)."""
    done: jax.Array
    """[E] bool: the agent's episode ended (terminated, a life loss with episodic life, or truncated)."""
    valid: jax.Array
    """[E] bool: the action had an effect (False on envpool's reset step)."""
    game_over: jax.Array
    """[E] bool: the game ended here (all lives lost or truncated): `game_score` is final."""
    game_score: jax.Array
    """[E] float32: unclipped score of the game that ended (0 where `game_over` is False)."""
    game_length: jax.Array
    """[E] int32: agent steps of the game that ended (0 where `game_over` is False)."""
    next_game_start: jax.Array
    """[E] bool: the next observation is the first one of a new game."""


@dataclass
class AtariPool:
    """One envpool pool of `num_envs` Atari envs and its XLA step."""

    env: Any
    num_envs: int
    num_actions: int
    xla_step: Callable
    handle: Any

    def reset(self) -> EnvCarry:
        """Reset every env (host call) and return the carry for the first rollout."""
        obs, _ = self.env.reset()
        n = self.num_envs
        return EnvCarry(
            obs=jnp.asarray(obs),
            first=jnp.ones(n, bool),
            reset_step=jnp.zeros(n, bool),
            game_start=jnp.ones(n, bool),
            score=jnp.zeros(n, jnp.float32),
            game_over=jnp.zeros(n, bool),
        )

    def step(self, handle: Any, carry: EnvCarry, actions: jax.Array) -> tuple[Any, EnvCarry, StepOut]:
        """One env step inside jit: pure in (handle, carry, actions) as far as XLA is concerned."""
        handle, (obs, reward, terminated, truncated, info) = self.xla_step(handle, actions.astype(jnp.int32))
        done = jnp.logical_or(terminated, truncated)
        game_over = jnp.logical_or(info["terminated"].astype(bool), truncated)
        valid = jnp.logical_not(carry.reset_step)
        score = carry.score + info["reward"].astype(jnp.float32)
        out = StepOut(
            obs=obs,
            reward=reward.astype(jnp.float32),
            done=done,
            valid=valid,
            game_over=game_over,
            game_score=jnp.where(game_over, score, 0.0),
            game_length=jnp.where(game_over, info["elapsed_step"].astype(jnp.int32), 0),
            next_game_start=jnp.logical_and(carry.reset_step, carry.game_over),
        )
        new = EnvCarry(
            obs=obs,
            first=carry.reset_step,
            reset_step=done,
            game_start=out.next_game_start,
            score=jnp.where(game_over, 0.0, score),
            game_over=game_over,
        )
        return handle, new, out


def make_pool(cfg: EnvConfig, num_envs: int, seed: int) -> AtariPool:
    """Build the pool (host call); `num_envs` is S x N for S packed seeds."""
    import envpool

    check_game(cfg.game)
    env = envpool.make(
        f"{cfg.game}-v5",
        env_type="gymnasium",
        num_envs=num_envs,
        batch_size=num_envs,
        episodic_life=cfg.episodic_life,
        reward_clip=cfg.reward_clip,
        noop_max=cfg.noop_max,
        repeat_action_probability=cfg.sticky_actions,
        max_episode_steps=cfg.max_episode_steps,
        frame_skip=cfg.frame_skip,
        stack_num=cfg.stack,
        seed=int(seed),
    )
    handle, _recv, _send, step = env.xla()
    return AtariPool(env=env, num_envs=num_envs, num_actions=int(env.action_space.n), xla_step=step, handle=handle)


__all__ = ["AtariPool", "EnvCarry", "StepOut", "atari_games", "check_game", "make_pool"]
