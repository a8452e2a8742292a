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
The step is envpool's, through targets whose compiled program does not name the pool (`envpool_xla`):
pools of one shape share their programs in the compilation cache, in one process and across processes.
The pool's internal state cannot be saved: a resumed run starts from freshly reset envs.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import jax
import jax.numpy as jnp
from ..config import ConfigError, EnvConfig
from .common import EnvCarry, StepOut
from .envpool_xla import native_step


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


@dataclass
class AtariPool:
    """One envpool pool of `num_envs` Atari envs and its XLA step."""

    env: Any
    num_envs: int
    num_actions: int
    xla_step: Callable
    handle: Any
    """envpool's XLA handle (it names the pool; the step returns it unchanged)."""
    env_step: str
    """Which XLA step steps the pool (`envpool_xla.EnvStep.kind`)."""
    obs_shape: tuple[int, ...] = (4, 84, 84)
    """Shape of one observation: (stack, 84, 84) uint8."""
    state_savable = False
    """The envs' state lives in envpool's C++ pool: a checkpoint cannot hold it (a resume restarts them)."""

    def reset(self) -> tuple[Any, EnvCarry]:
        """Reset every env (host call); returns the XLA handle and the carry for the first rollout."""
        obs, _ = self.env.reset()
        return self.handle, EnvCarry.fresh(obs)

    def close(self) -> None:
        self.env.close()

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
            terminated=jnp.logical_and(done, jnp.logical_not(truncated.astype(bool))),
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


def envpool_settings(cfg: EnvConfig, num_envs: int, seed: int) -> dict:
    """The `envpool.make` arguments of a pool of `num_envs` envs of `cfg` (besides the task id).

    envpool seeds env i of a pool with `pool seed + i`; the pool seed is `seed * N`, so env n of
    packed seed s gets `(seed + s) * N + n`: the envs a single-seed run with seed `seed + s` has."""
    return dict(env_type="gymnasium", num_envs=num_envs, batch_size=num_envs, episodic_life=cfg.episodic_life,
                reward_clip=cfg.reward_clip, noop_max=cfg.noop_max, use_fire_reset=cfg.fire_reset,
                repeat_action_probability=cfg.sticky_actions, max_episode_steps=cfg.max_episode_steps,
                frame_skip=cfg.frame_skip, stack_num=cfg.stack, full_action_space=cfg.full_action_space,
                seed=int(seed) * cfg.num_envs)


def make_pool(cfg: EnvConfig, num_envs: int, seed: int) -> AtariPool:
    """Build the pool (host call); `num_envs` is S x N for S packed seeds (N = `cfg.num_envs`),
    seeded as `envpool_settings` says."""
    import envpool

    check_game(cfg.game)
    env = envpool.make(f"{cfg.game}-v5", **envpool_settings(cfg, num_envs, seed))
    handle, step, kind = native_step(env)
    return AtariPool(env=env, num_envs=num_envs, num_actions=int(env.action_space.n), xla_step=step, handle=handle,
                     env_step=kind, obs_shape=(cfg.stack, 84, 84))


__all__ = ["AtariPool", "EnvCarry", "StepOut", "atari_games", "check_game", "envpool_settings", "make_pool"]
