"""What every env suite hands the trainer: the carry of the jitted rollout and one step's output.

`envs.atari` and `envs.envpool_minigrid` (envpool's XLA step) and `envs.multiroom` (a step written in
JAX) all build a pool of S x N envs whose step runs inside jit and return these two structures, so
the rollout, the curiosity methods and the metrics run on any suite.
A "game" is what the score is reported over: an Atari game spans all its lives (with episodic life
every life loss ends the agent's episode but not the game); a MiniGrid episode is one game.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class EnvCarry:
    """Per-env state carried through the jitted rollout (leading axis: all S x N envs)."""

    obs: jax.Array
    """[E, ...] uint8: what the agent sees now (Atari [stack, 84, 84]; MiniGrid [7, 7, 3])."""
    first: jax.Array
    """[E] bool: `obs` is the first observation of an agent episode (a recurrent policy restarts)."""
    reset_step: jax.Array
    """[E] bool: the last step ended an episode, so the next step call is envpool's reset step."""
    game_start: jax.Array
    """[E] bool: `obs` is the first observation of a new game (real reset, not a life loss)."""
    score: jax.Array
    """[E] float32: unclipped score accumulated over the current game."""
    game_over: jax.Array
    """[E] bool: the last step ended the game, so the next reset step starts a new game."""

    @classmethod
    def fresh(cls, obs) -> "EnvCarry":
        """The carry right after a host reset of every env: first observations `obs` [E, ...]."""
        n = obs.shape[0]
        return cls(
            obs=jnp.asarray(obs),
            first=jnp.ones(n, bool),
            reset_step=jnp.zeros(n, bool),
            game_start=jnp.ones(n, bool),
            score=jnp.zeros(n, jnp.float32),
            game_over=jnp.zeros(n, bool),
        )


@struct.dataclass
class StepOut:
    """What one env step returns to the rollout (leading axis E)."""

    obs: jax.Array
    """[E, ...] uint8: the next observation."""
    reward: jax.Array
    """[E] float32: reward used for learning (Atari: sign-clipped when `reward_clip`)."""
    done: jax.Array
    """[E] bool: the agent's episode ended (terminated, a life loss with episodic life, or truncated)."""
    terminated: jax.Array
    """[E] bool: the episode ended by the MDP (goal, game over or life loss), not by the time limit;
    `done & ~terminated` is a truncation."""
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
    game_rooms: jax.Array | None = None
    """[E] float32: rooms the game that ended reached (0 where `game_over` is False); None in suites
    without rooms (only the JAX MultiRoom measures this exploration frontier)."""
    game_cells: jax.Array | None = None
    """[E] float32: distinct cells the agent stood on in the game that ended (0 where `game_over` is
    False); None in suites without a grid."""


def step_out(carry: EnvCarry, obs, reward, terminated, truncated, elapsed, frontier=None) -> tuple[EnvCarry, StepOut]:
    """Carry and step output of a suite without lives (a MiniGrid episode is a game), given the env's
    (obs, reward, terminated, truncated, elapsed steps) of a step that followed envpool's convention:
    after a step that ends an episode, the next call is a reset step (`carry.reset_step`).
    `frontier`: the running (rooms reached, distinct cells visited) [E] of each env's episode,
    reported when it ends (`StepOut.game_rooms`, `game_cells`)."""
    done = jnp.logical_or(terminated, truncated)
    ended = (lambda v: jnp.where(done, v.astype(jnp.float32), 0.0))
    rooms, cells = (None, None) if frontier is None else (ended(frontier[0]), ended(frontier[1]))
    score = carry.score + reward
    out = StepOut(
        obs=obs,
        reward=reward,
        done=done,
        terminated=terminated,
        valid=jnp.logical_not(carry.reset_step),
        game_over=done,
        game_score=jnp.where(done, score, 0.0),
        game_length=jnp.where(done, elapsed.astype(jnp.int32), 0),
        next_game_start=carry.reset_step,
        game_rooms=rooms,
        game_cells=cells,
    )
    new = EnvCarry(
        obs=obs,
        first=carry.reset_step,
        reset_step=done,
        game_start=carry.reset_step,
        score=jnp.where(done, 0.0, score),
        game_over=done,
    )
    return new, out


__all__ = ["EnvCarry", "StepOut", "step_out"]
