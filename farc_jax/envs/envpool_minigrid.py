"""envpool MiniGrid MultiRoom through its XLA interface, so that env steps run inside the jitted rollout.

Same shape as `envs.atari`: a pool of S x N envs, the `envs.common` `EnvCarry` carried through the
rollout and a `StepOut` per step (a MiniGrid episode is a "game": no lives). The policy sees the 7x7x3 uint8 egocentric image (object, colour, state per cell); the
7 actions are MiniGrid's (left, right, forward, pickup, drop, toggle, done).

envpool facts this module relies on (checked against envpool 1.2.5 by tests/test_minigrid.py):
* reward on reaching the goal at agent step t (t = 1 on the first step) is 1 - 0.9 t / max_steps, as
  in MiniGrid, and 0 otherwise; max_steps = 20 x rooms: 40 for N2-S4, 120 for N4-S5 and N6;
* an episode is truncated at t = max_steps. Reaching the goal ON step max_steps gives its reward 0.1
  with terminated False, truncated True (MiniGrid reports terminated and truncated True). This
  wrapper corrects it: success (reward > 0, only the goal gives reward in MultiRoom) counts as
  terminal, so `terminated = terminated or success`;
* `MiniGrid-MultiRoom-N4-S5-v0` has 6 rooms of size <= 5 (MiniGrid's legacy v0 configuration);
* after a step that ended an episode, the NEXT step call resets that env (action ignored, reward 0,
  first observation of a new episode): a "reset step", `valid` False;
* envpool's room generator, unlike MiniGrid's, can put a door on a corner of the next room, which
  then cannot be entered: many levels are unsolvable (about 30% of N2-S4, 67% of N6 and 84% of
  N4-S5 layouts; `unsolvable_fraction` measures it on the host). This cannot be corrected inside
  the XLA step; docs/minigrid.md discusses it.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from ..config import ConfigError
from .common import EnvCarry, StepOut, step_out
from .envpool_xla import native_step

MULTIROOM = ("MiniGrid-MultiRoom-N2-S4-v0", "MiniGrid-MultiRoom-N4-S5-v0", "MiniGrid-MultiRoom-N6-v0")
"""MultiRoom ids envpool 1.2.5 registers."""

OBS_SHAPE = (7, 7, 3)
NUM_ACTIONS = 7


def minigrid_envs() -> list[str]:
    """MiniGrid ids envpool registers."""
    from envpool.registration import registry

    return sorted(k for k, v in registry.specs.items() if v[0] == "envpool.minigrid" and k.startswith("MiniGrid-"))


def check_env(env_id: str) -> None:
    """Stop with one sentence when envpool does not know the MiniGrid id."""
    ids = minigrid_envs()
    if env_id not in ids:
        close = [e for e in ids if e.startswith(env_id[:18])]
        hint = f" (did you mean {', '.join(close)}?)" if close else ""
        raise ConfigError(f"unknown MiniGrid env {env_id!r}: envpool registers no {env_id}{hint}.")


@dataclass
class MiniGridPool:
    """One envpool pool of `num_envs` MiniGrid envs and its XLA step."""

    env: Any
    env_id: str
    num_envs: int
    num_actions: int
    max_steps: int
    xla_step: Callable
    handle: Any
    """envpool's XLA handle (it names the pool; the step returns it unchanged)."""
    env_step: str
    """Which XLA step steps the pool (`envpool_xla.EnvStep.kind`)."""
    obs_shape: tuple[int, ...] = OBS_SHAPE
    """Shape of one observation: the 7x7x3 uint8 view."""
    state_savable = False
    """The envs' state lives in envpool's C++ pool: a checkpoint cannot hold it (a resume restarts them)."""

    def reset(self) -> tuple[Any, EnvCarry]:
        """Reset every env (host call); returns the XLA handle and the carry for the first rollout."""
        obs, _ = self.env.reset()
        return self.handle, EnvCarry.fresh(obs["image"])

    def close(self) -> None:
        self.env.close()

    def step(self, handle: Any, carry: EnvCarry, actions: jax.Array) -> tuple[Any, EnvCarry, StepOut]:
        """One env step inside jit: pure in (handle, carry, actions) as far as XLA is concerned."""
        handle, (obs, reward, terminated, truncated, info) = self.xla_step(handle, actions.astype(jnp.int32))
        reward = reward.astype(jnp.float32)
        terminated = jnp.logical_or(terminated.astype(bool), reward > 0)  # success (only the goal rewards)
        new, out = step_out(carry, obs["image"], reward, terminated, truncated.astype(bool), info["elapsed_step"])
        return handle, new, out


def make_pool(env_id: str, num_envs: int, seed: int) -> MiniGridPool:
    """Build the pool (host call); `num_envs` is S x N for S packed seeds."""
    import envpool

    check_env(env_id)
    env = envpool.make(env_id, env_type="gymnasium", num_envs=num_envs, batch_size=num_envs, seed=int(seed))
    handle, step, kind = native_step(env)  # one compiled program for every pool of one shape (envpool_xla)
    return MiniGridPool(
        env=env,
        env_id=env_id,
        num_envs=num_envs,
        num_actions=int(env.action_space.n),
        max_steps=int(env.spec.config.max_episode_steps),
        xla_step=step,
        handle=handle,
        env_step=kind,
    )


# ---------------------------------------------------------------------------------------------
# Host-side level analysis (envpool's debug states: grid [width, height, (type, colour, state)])

_DIRS = ((1, 0), (0, 1), (-1, 0), (0, -1))
_PASSABLE = (1, 3, 4, 8)  # empty, floor, door, goal


def _grid(state: Any) -> np.ndarray:
    return np.asarray(state.grid).reshape(state.width, state.height, 3)


def shortest_path(state: Any, target: tuple[int, int] | None = None) -> list[tuple[int, int]] | None:
    """Cells from the agent to `target` (default: the goal) through empty cells and doors (BFS).

    None if unreachable. Walls are never passable in MultiRoom and doors are closed but not locked,
    so None for the goal means the level cannot be solved.
    """
    g = _grid(state)
    start = tuple(state.agent_pos)
    goal = tuple(state.goal_pos) if target is None else tuple(target)
    prev: dict[tuple[int, int], Any] = {start: None}
    queue = deque([start])
    while queue:
        c = queue.popleft()
        if c == goal:
            path = [c]
            while prev[path[-1]] is not None:
                path.append(prev[path[-1]])
            return path[::-1]
        for dx, dy in _DIRS:
            n = (c[0] + dx, c[1] + dy)
            if 0 <= n[0] < g.shape[0] and 0 <= n[1] < g.shape[1] and n not in prev and g[n][0] in _PASSABLE:
                prev[n] = c
                queue.append(n)
    return None


def solve_actions(state: Any, target: tuple[int, int] | None = None) -> list[int] | None:
    """Actions (turn, toggle closed doors, forward) that walk the shortest path to `target` (goal)."""
    path = shortest_path(state, target)
    if path is None:
        return None
    g = _grid(state)
    acts, d = [], int(state.agent_dir)
    for a, b in zip(path, path[1:]):
        want = _DIRS.index((b[0] - a[0], b[1] - a[1]))
        while d != want:
            if (want - d) % 4 == 1:
                acts.append(1)
                d = (d + 1) % 4
            else:
                acts.append(0)
                d = (d - 1) % 4
        if g[b][0] == 4 and g[b][2] != 0:
            acts.append(5)
        acts.append(2)
    return acts


def dead_end_doors(state: Any) -> list[tuple[int, int]]:
    """Doors with walls on three sides: placed on a corner of the next room, they lead nowhere."""
    g = _grid(state)
    out = []
    for x, y in np.argwhere(g[..., 0] == 4):
        if sum(g[x + dx, y + dy, 0] != 2 for dx, dy in _DIRS) < 2:
            out.append((int(x), int(y)))
    return out


def unsolvable_fraction(env_id: str, num_levels: int = 500, seed: int = 0) -> float:
    """Fraction of envpool's freshly reset levels whose goal cannot be reached (host call)."""
    import envpool

    env = envpool.make(env_id, env_type="gymnasium", num_envs=num_levels, seed=int(seed))
    env.reset()
    states = env.debug_states(list(range(num_levels)))
    env.close()
    return sum(shortest_path(s) is None for s in states) / num_levels


def oracle_return(env_id: str, num_levels: int = 500, seed: int = 0) -> float:
    """Mean return of a shortest-path agent over envpool's freshly reset levels (0 on the unsolvable
    ones): the best mean return any policy can reach on this env (host call)."""
    import envpool

    check_env(env_id)
    env = envpool.make(env_id, env_type="gymnasium", num_envs=num_levels, seed=int(seed))
    env.reset()
    limit = int(env.spec.config.max_episode_steps)
    states = env.debug_states(list(range(num_levels)))
    env.close()
    total = 0.0
    for s in states:
        acts = solve_actions(s)
        if acts is not None and len(acts) <= limit:
            total += 1.0 - 0.9 * len(acts) / limit
    return total / num_levels


def record_views(env_id: str, num_envs: int, steps: int, seed: int = 0) -> np.ndarray:
    """Egocentric views [steps * num_envs, 7, 7, 3] of a uniform random policy (host steps)."""
    import envpool

    check_env(env_id)
    env = envpool.make(env_id, env_type="gymnasium", num_envs=num_envs, seed=int(seed))
    obs, _ = env.reset()
    rng = np.random.default_rng(seed)
    views = [obs["image"]]
    for _ in range(steps - 1):
        obs, *_ = env.step(rng.integers(0, NUM_ACTIONS, size=num_envs))
        views.append(obs["image"])
    env.close()
    return np.stack(views).reshape((-1,) + OBS_SHAPE)


__all__ = [
    "EnvCarry",
    "MULTIROOM",
    "MiniGridPool",
    "NUM_ACTIONS",
    "OBS_SHAPE",
    "oracle_return",
    "StepOut",
    "check_env",
    "dead_end_doors",
    "make_pool",
    "minigrid_envs",
    "record_views",
    "shortest_path",
    "solve_actions",
    "unsolvable_fraction",
]
