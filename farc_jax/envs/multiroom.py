"""MiniGrid MultiRoom written in JAX, on levels made by MiniGrid's own generator.

Why: envpool's MultiRoom generator can put a door on a corner of the next room, so that most N6
levels cannot be solved (docs/minigrid.md). MiniGrid's generator never does. Here the levels come
from the `minigrid` package itself (`MultiRoomEnv._gen_grid`, run on the host once per pool into a
bank of `num_levels` levels), and the dynamics and the observation are MiniGrid's, rewritten as
branchless array code, so the env steps inside the jitted rollout, batched over all envs.

MiniGrid facts reproduced here (and checked step by step against the `minigrid` package by
tests/test_multiroom.py):
* grid 25 x 25 of cells (object, colour, state); MultiRoom has walls, closed doors and one goal;
* actions: 0 left, 1 right, 2 forward, 3 pickup, 4 drop, 5 toggle, 6 done (3, 4, 6 do nothing:
  there is nothing to pick up); forward enters an empty cell, an open door or the goal; toggle
  opens or closes the door in front;
* with `room_colours`, the floor of room k is tiled with MiniGrid's `Floor` of colour k mod 6
  (red, green, blue, purple, yellow, grey; `paint_rooms`): an object the agent walks over and sees
  through, seen as (3, colour, 0), so that each room looks different (a heterogeneous MultiRoom);
  with `floor_colour`, every room's floor in that one colour (the appearance shift of `farc shift`);
* reward 1 - 0.9 t / max_steps on entering the goal at step t (t = 1 on the first step), which ends
  the episode; truncation at t = max_steps (20 x rooms: 40 for N2-S4, 120 for N4-S5 and N6);
* exploration frontier (not MiniGrid's; `farc shift` reports it): each episode's rooms reached
  (rooms whose inside the agent stood in, the start room included; MultiRoom's rooms form a chain, so
  this is how far along it got) and distinct cells the agent stood on, reported when it ends
  (`StepOut.game_rooms`, `game_cells`);
* observation: the 7 x 7 x 3 egocentric view (agent at column 3 of the last row, looking up the
  view), cells behind walls and closed doors hidden by MiniGrid's `process_vis` (encoded 0), the
  agent's own cell shown empty, cells outside the grid shown as walls.

The pool follows envpool's reset convention so that the trainer treats both backends alike: after
a step that ends an episode, the NEXT step call starts a new level (action ignored, reward 0,
`valid` False). Each reset draws a level uniformly from the bank with the pool's own key.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ..config import ConfigError
from .common import EnvCarry, step_out

MULTIROOM = ("MiniGrid-MultiRoom-N2-S4-v0", "MiniGrid-MultiRoom-N4-S5-v0", "MiniGrid-MultiRoom-N6-v0")
OBS_SHAPE = (7, 7, 3)
NUM_ACTIONS = 7
VIEW = 7

EMPTY, WALL, FLOOR, DOOR, GOAL = 1, 2, 3, 4, 8  # MiniGrid's OBJECT_TO_IDX
GREY = 5  # COLOR_TO_IDX["grey"]: the colour of walls
OPEN, CLOSED = 0, 1  # door states
_DIR_VEC = np.array([(1, 0), (0, 1), (-1, 0), (0, -1)], np.int32)  # MiniGrid's DIR_TO_VEC


def check_env(env_id: str) -> None:
    """Stop with one sentence when `env_id` is not one of MiniGrid's MultiRoom ids."""
    if env_id not in MULTIROOM:
        raise ConfigError(
            f"the jax MiniGrid backend runs MultiRoom only ({', '.join(MULTIROOM)}), got {env_id!r}; "
            "other MiniGrid ids need the envpool backend (farc train: --env.minigrid-backend envpool; "
            "farc minigrid: --backend envpool)."
        )


# ---------------------------------------------------------------------------------------------
# Level bank (host)
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LevelBank:
    """Levels of MiniGrid's MultiRoom generator: `cells` [L, 25, 25, 3] uint8 (object, colour, state
    as MiniGrid encodes the full grid, empty cells (1, 0, 0)), `pos` [L, 2] int32 (x, y) and `dir`
    [L] int32 of the agent, `rooms` [L, 25, 25] int8 (the index of the room whose inside a cell is,
    in MiniGrid's order from the start room to the goal's; -1 on walls, doors and outside); level k
    is `gym.make(env_id).reset(seed=seeds[k])`."""

    env_id: str
    cells: np.ndarray
    pos: np.ndarray
    dir: np.ndarray
    max_steps: int
    seeds: np.ndarray
    rooms: np.ndarray
    room_colours: bool = False
    floor_colour: str = ""

    def __len__(self) -> int:
        return len(self.dir)


def minigrid_env(env_id: str):
    """The `minigrid` package's env (unwrapped) for `env_id` (host)."""
    import gymnasium as gym
    import minigrid

    check_env(env_id)
    if env_id not in gym.registry:
        minigrid.register_minigrid_envs()
    return gym.make(env_id).unwrapped


def paint_rooms(env, colour: str | None = None) -> None:
    """Tile every empty cell inside room k of a freshly generated MultiRoom `env` with MiniGrid's
    `Floor` of colour k mod 6 (COLOR_TO_IDX order: red, green, blue, purple, yellow, grey), or of
    `colour` in every room. Walls, doors and the goal stay; the agent stands on its room's floor."""
    from minigrid.core.constants import IDX_TO_COLOR
    from minigrid.core.world_object import Floor

    for k, room in enumerate(env.rooms):
        (x0, y0), (w, h) = room.top, room.size
        colour_k = colour or IDX_TO_COLOR[k % len(IDX_TO_COLOR)]
        for x in range(x0 + 1, x0 + w - 1):
            for y in range(y0 + 1, y0 + h - 1):
                if env.grid.get(x, y) is None:
                    env.grid.set(x, y, Floor(colour_k))


def room_map(env) -> np.ndarray:
    """[W, H] int8: the index of the room of a freshly generated MultiRoom `env` whose inside each
    cell is (-1 on walls, doors and outside any room)."""
    out = np.full((env.width, env.height), -1, np.int8)
    for k, room in enumerate(env.rooms):
        (x0, y0), (w, h) = room.top, room.size
        out[x0 + 1 : x0 + w - 1, y0 + 1 : y0 + h - 1] = k
    return out


def make_bank(env_id: str, num_levels: int, seed: int, room_colours: bool = False, floor_colour: str = "") -> LevelBank:
    """Run MiniGrid's generator `num_levels` times (host; about 1 ms per N6 level), with each room's
    floor painted in its own colour if `room_colours`, or every floor in `floor_colour` (`paint_rooms`).

    Level k uses the reset seed `seed * 1_000_003 + k`, so a level can be rebuilt with the
    `minigrid` package alone (the tests do)."""
    if num_levels < 1:
        raise ConfigError(f"the level bank needs at least one level, got {num_levels}.")
    env = minigrid_env(env_id)
    seeds = np.arange(num_levels, dtype=np.int64) + int(seed) * 1_000_003
    cells = np.empty((num_levels, env.width, env.height, 3), np.uint8)
    pos = np.empty((num_levels, 2), np.int32)
    dirs = np.empty(num_levels, np.int32)
    rooms = np.empty((num_levels, env.width, env.height), np.int8)
    for k, s in enumerate(seeds):
        env.reset(seed=int(s))
        if room_colours or floor_colour:
            paint_rooms(env, floor_colour or None)
        cells[k] = env.grid.encode()
        pos[k] = env.agent_pos
        dirs[k] = env.agent_dir
        rooms[k] = room_map(env)
    return LevelBank(env_id, cells, pos, dirs, int(env.max_steps), seeds, rooms, bool(room_colours), floor_colour)


# ---------------------------------------------------------------------------------------------
# Dynamics and observation (jit, batched over envs)
# ---------------------------------------------------------------------------------------------


@struct.dataclass
class GridState:
    """What the envs of a pool are (leading axis E) and the level bank they draw from."""

    cells: jax.Array
    """[E, W, H, 3] uint8: the current levels (door states change)."""
    pos: jax.Array
    """[E, 2] int32: agent (x, y)."""
    dir: jax.Array
    """[E] int32: agent direction (0 right, 1 down, 2 left, 3 up)."""
    t: jax.Array
    """[E] int32: agent steps in the current episode."""
    rooms: jax.Array
    """[E, W, H] int8: the current levels' room maps (`LevelBank.rooms`)."""
    visited: jax.Array
    """[E, W, H] bool: the cells the agent stood on in this episode."""
    n_cells: jax.Array
    """[E] int32: how many (the episode's distinct cells visited)."""
    room_bits: jax.Array
    """[E] int32: bit k set once the agent stood inside room k in this episode."""
    key: jax.Array
    """PRNG key of the level draws."""
    bank_cells: jax.Array
    bank_pos: jax.Array
    bank_dir: jax.Array
    bank_rooms: jax.Array


def view_coords(pos, d):
    """World (x, y) [E, 7, 7, 2] of each view cell (vx, vy): the agent sits at (3, 6) looking towards
    vy = 0, its right is +vx (what MiniGrid's slice + rotate_left gives)."""
    dv = jnp.asarray(_DIR_VEC)[d]  # [E, 2]
    rv = jnp.stack([-dv[:, 1], dv[:, 0]], -1)  # MiniGrid's right_vec
    vx = jnp.arange(VIEW)[:, None]
    vy = jnp.arange(VIEW)[None, :]
    fwd = (VIEW - 1 - vy)[None, :, :, None]
    right = (vx - VIEW // 2)[None, :, :, None]
    return pos[:, None, None, :] + fwd * dv[:, None, None, :] + right * rv[:, None, None, :]


def visibility(see_behind):
    """MiniGrid's `Grid.process_vis` on [E, 7, 7] bools (indexed [x, y]), unrolled: row by row from
    the agent's row (y = 6) up, light spreads right then left through cells one can see behind, and
    from each lit see-through cell into the row above."""
    false = jnp.zeros(see_behind.shape[0], bool)
    mask = [[false] * VIEW for _ in range(VIEW)]  # mask[i][j]: [E] bools
    mask[VIEW // 2][VIEW - 1] = ~false
    for j in reversed(range(VIEW)):
        for i in range(VIEW - 1):
            go = mask[i][j] & see_behind[:, i, j]
            mask[i + 1][j] = mask[i + 1][j] | go
            if j > 0:
                mask[i + 1][j - 1] = mask[i + 1][j - 1] | go
                mask[i][j - 1] = mask[i][j - 1] | go
        for i in reversed(range(1, VIEW)):
            go = mask[i][j] & see_behind[:, i, j]
            mask[i - 1][j] = mask[i - 1][j] | go
            if j > 0:
                mask[i - 1][j - 1] = mask[i - 1][j - 1] | go
                mask[i][j - 1] = mask[i][j - 1] | go
    return jnp.stack([jnp.stack(col, -1) for col in mask], 1)  # [E, 7(x), 7(y)]


def observe(cells, pos, d):
    """The 7 x 7 x 3 uint8 egocentric view of each env [E, 7, 7, 3]."""
    w, h = cells.shape[1], cells.shape[2]
    xy = view_coords(pos, d)
    x, y = xy[..., 0], xy[..., 1]
    inside = (x >= 0) & (x < w) & (y >= 0) & (y < h)
    e = jnp.arange(cells.shape[0])[:, None, None]
    view = cells[e, jnp.clip(x, 0, w - 1), jnp.clip(y, 0, h - 1)]  # [E, 7, 7, 3]
    wall = jnp.asarray([WALL, GREY, 0], jnp.uint8)
    view = jnp.where(inside[..., None], view, wall)
    obj, state = view[..., 0], view[..., 2]
    see_behind = (obj != WALL) & ~((obj == DOOR) & (state != OPEN))
    vis = visibility(see_behind)
    view = jnp.where(vis[..., None], view, jnp.uint8(0))
    return view.at[:, VIEW // 2, VIEW - 1].set(jnp.asarray([EMPTY, 0, 0], jnp.uint8))


def move(cells, pos, d, t, actions, max_steps):
    """One MiniGrid step of every env: (cells, pos, dir, t, reward, terminated, truncated)."""
    e = jnp.arange(cells.shape[0])
    t = t + 1
    front = pos + jnp.asarray(_DIR_VEC)[d]
    fx = jnp.clip(front[:, 0], 0, cells.shape[1] - 1)
    fy = jnp.clip(front[:, 1], 0, cells.shape[2] - 1)
    cell = cells[e, fx, fy]  # [E, 3]
    obj, state = cell[:, 0], cell[:, 2]
    door = obj == DOOR
    enter = (actions == 2) & ((obj == EMPTY) | (obj == FLOOR) | (obj == GOAL) | (door & (state == OPEN)))
    goal = (actions == 2) & (obj == GOAL)
    toggle = (actions == 5) & door
    new_state = jnp.where(toggle, jnp.where(state == OPEN, CLOSED, OPEN), state).astype(jnp.uint8)
    cells = cells.at[e, fx, fy, 2].set(new_state)
    d = jnp.where(actions == 0, (d + 3) % 4, jnp.where(actions == 1, (d + 1) % 4, d))
    pos = jnp.where(enter[:, None], front, pos)
    reward = jnp.where(goal, 1.0 - 0.9 * t.astype(jnp.float32) / max_steps, 0.0).astype(jnp.float32)
    return cells, pos, d, t, reward, goal, t >= max_steps


@dataclass
class MultiRoomPool:
    """A pool of `num_envs` JAX MultiRoom envs; the handle is their `GridState` (threaded through jit)."""

    env_id: str
    num_envs: int
    bank: LevelBank
    seed: int
    num_actions: int = NUM_ACTIONS
    obs_shape: tuple[int, ...] = OBS_SHAPE

    @property
    def max_steps(self) -> int:
        """Agent steps before truncation (the bank's levels all share it)."""
        return self.bank.max_steps

    @property
    def env_step(self) -> str:
        """Which step steps the pool (as envpool pools say it)."""
        return "the JAX MultiRoom's own step (pure JAX: the envs' state lives on the device)"

    state_savable = True
    """The envs' state is the handle, a pytree: a checkpoint holds it and a resume goes on from it."""

    def __post_init__(self):
        self._reset = jax.jit(partial(_reset_all, num_envs=self.num_envs))
        self._bank = (jnp.asarray(self.bank.cells), jnp.asarray(self.bank.pos), jnp.asarray(self.bank.dir),
                      jnp.asarray(self.bank.rooms))
        self.resets = 0
        """Resets so far: the next reset draws its levels with key `fold_in(PRNGKey(seed), resets)`.
        A checkpoint records it (a phase-shift run restarts its envs at each switch), so that a
        resumed run's later resets draw the levels the uncut run drew."""

    def reset(self) -> tuple[GridState, EnvCarry]:
        """Start every env on a freshly drawn level; returns the envs' state (the handle) and the
        carry for the first rollout. Each reset draws other levels (the n-th reset's key is
        `fold_in(PRNGKey(seed), n)`)."""
        key = jax.random.fold_in(jax.random.PRNGKey(self.seed), self.resets)
        self.resets += 1
        handle, obs = self._reset(key, *self._bank)
        return handle, EnvCarry.fresh(obs)

    def step(self, handle: GridState, carry: EnvCarry, actions: jax.Array):
        """One env step inside jit, with envpool's reset step after an episode ends."""
        s = handle
        key, new = _draw(s.key, s.bank_cells, s.bank_pos, s.bank_dir, s.bank_rooms, self.num_envs)
        cells, pos, d, t, reward, terminated, truncated = move(
            s.cells, s.pos, s.dir, s.t, actions.astype(jnp.int32), self.max_steps
        )
        r = carry.reset_step
        cells = jnp.where(r[:, None, None, None], new["cells"], cells)
        pos = jnp.where(r[:, None], new["pos"], pos)
        d = jnp.where(r, new["dir"], d)
        t = jnp.where(r, 0, t)
        reward = jnp.where(r, 0.0, reward)
        terminated, truncated = terminated & ~r, truncated & ~r
        rooms = jnp.where(r[:, None, None], new["rooms"], s.rooms)
        visited, n_cells, room_bits = _visit(jnp.where(r[:, None, None], False, s.visited), jnp.where(r, 0, s.n_cells),
                                             jnp.where(r, 0, s.room_bits), rooms, pos)
        obs = observe(cells, pos, d)
        handle = s.replace(cells=cells, pos=pos, dir=d, t=t, rooms=rooms, visited=visited, n_cells=n_cells,
                           room_bits=room_bits, key=key)
        frontier = (jax.lax.population_count(room_bits), n_cells)
        new, out = step_out(carry, obs, reward, terminated, truncated, t, frontier)
        return handle, new, out

    def close(self) -> None:
        """Nothing to release (the envs are arrays)."""


def _draw(key, bank_cells, bank_pos, bank_dir, bank_rooms, num_envs):
    """A uniformly drawn bank level per env: (next key, its cells, pos, dir and room map)."""
    key, k = jax.random.split(key)
    idx = jax.random.randint(k, (num_envs,), 0, bank_dir.shape[0])
    return key, {"cells": bank_cells[idx], "pos": bank_pos[idx], "dir": bank_dir[idx], "rooms": bank_rooms[idx]}


def _visit(visited, n_cells, room_bits, rooms, pos):
    """The frontier after each env's agent stands on `pos`: (visited, distinct cells, room bits)."""
    e = jnp.arange(pos.shape[0])
    x, y = pos[:, 0], pos[:, 1]
    n_cells = n_cells + (~visited[e, x, y]).astype(jnp.int32)
    room = rooms[e, x, y].astype(jnp.int32)
    room_bits = room_bits | jnp.where(room >= 0, jnp.left_shift(1, jnp.maximum(room, 0)), 0)
    return visited.at[e, x, y].set(True), n_cells, room_bits


def _reset_all(key, bank_cells, bank_pos, bank_dir, bank_rooms, num_envs):
    key, new = _draw(key, bank_cells, bank_pos, bank_dir, bank_rooms, num_envs)
    cells, pos, d, rooms = new["cells"], new["pos"], new["dir"], new["rooms"]
    zero = jnp.zeros(num_envs, jnp.int32)
    visited, n_cells, room_bits = _visit(jnp.zeros(rooms.shape, bool), zero, zero, rooms, pos)
    state = GridState(cells=cells, pos=pos, dir=d, t=zero, rooms=rooms, visited=visited, n_cells=n_cells,
                      room_bits=room_bits, key=key, bank_cells=bank_cells, bank_pos=bank_pos, bank_dir=bank_dir,
                      bank_rooms=bank_rooms)
    return state, observe(cells, pos, d)


def make_pool(env_id: str, num_envs: int, seed: int, num_levels: int, room_colours: bool = False,
              floor_colour: str = "") -> MultiRoomPool:
    """Build the bank (MiniGrid's generator, host) and the pool of `num_envs` (S x N) envs."""
    bank = make_bank(env_id, num_levels, seed, room_colours, floor_colour)
    return MultiRoomPool(env_id=env_id, num_envs=num_envs, bank=bank, seed=int(seed))


def level_state(bank: LevelBank, k: int):
    """Level k as the host-side solvers of `envs.envpool_minigrid` read it (grid, agent, goal)."""
    from types import SimpleNamespace

    cells = bank.cells[k]
    goal = np.argwhere(cells[..., 0] == GOAL)[0]
    return SimpleNamespace(grid=cells.reshape(-1), width=cells.shape[0], height=cells.shape[1],
                           agent_pos=tuple(int(v) for v in bank.pos[k]), agent_dir=int(bank.dir[k]),
                           goal_pos=(int(goal[0]), int(goal[1])))


def oracle_return(bank: LevelBank, num_levels: int = 500) -> float:
    """Mean return of a shortest-path agent over the first `num_levels` levels of the bank."""
    from .envpool_minigrid import solve_actions

    n = min(num_levels, len(bank))
    total = 0.0
    for k in range(n):
        acts = solve_actions(level_state(bank, k))
        if acts is not None and len(acts) <= bank.max_steps:
            total += 1.0 - 0.9 * len(acts) / bank.max_steps
    return total / n


__all__ = ["GridState", "LevelBank", "MULTIROOM", "MultiRoomPool", "check_env", "level_state", "make_bank",
           "make_pool", "minigrid_env", "move", "observe", "oracle_return", "paint_rooms", "room_map",
           "view_coords",
           "visibility"]
