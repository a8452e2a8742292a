"""The grid toy of the paper's Sec. 3.3 in pure JAX.

A `size x size` grid whose cells carry fixed random observation vectors. The agent starts at the
start cell and random-walks up/down/left/right, choosing uniformly among the moves that stay on the
grid and do not re-enter the start cell. An episode reset puts it back on the start cell.

Episode schedules are described by two integers so that they can be vmapped together:
`first_len` (length of episode 1) and `growth` (how much each next episode is longer).
* reset_free: one endless episode (first_len larger than the run);
* fixed:      first_len = L, growth = 0;
* growing:    episode n lasts unit * n steps: first_len = unit, growth = unit.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

SCHEDULES = ("reset_free", "fixed", "growing")

# up, down, left, right as (d_row, d_col)
MOVES = jnp.array([[-1, 0], [1, 0], [0, -1], [0, 1]], dtype=jnp.int32)


def make_grid(key: jax.Array, size: int, obs_dim: int) -> jax.Array:
    """Fixed U(0,1) observation vector per cell: [size * size, obs_dim], cell index = row * size + col."""
    return jax.random.uniform(key, (size * size, obs_dim), jnp.float32)


def schedule_params(name: str, steps: int, fixed_len: int, growing_unit: int) -> tuple[int, int]:
    """(first_len, growth) of a named schedule."""
    if name == "reset_free":
        return steps + 1, 0
    if name == "fixed":
        return fixed_len, 0
    if name == "growing":
        return growing_unit, growing_unit
    raise ValueError(f"unknown schedule {name!r}; choose one of {', '.join(SCHEDULES)}.")


def legal_moves(pos: jax.Array, size: int, start: jax.Array) -> jax.Array:
    """Boolean [4]: the moves from `pos` ([2] int) that stay on the grid and avoid the start cell."""
    nxt = pos[None, :] + MOVES
    inside = jnp.all((nxt >= 0) & (nxt < size), axis=-1)
    not_start = jnp.any(nxt != start[None, :], axis=-1)
    return inside & not_start


def random_move(pos: jax.Array, u: jax.Array, size: int, start: jax.Array) -> jax.Array:
    """Move uniformly among the legal moves; `u` is a U[0,1) draw. Branchless."""
    legal = legal_moves(pos, size, start)
    n_legal = jnp.sum(legal)
    k = jnp.minimum(jnp.floor(u * n_legal).astype(jnp.int32), n_legal - 1)
    # index of the k-th legal move: first position where the running count of legal moves exceeds k
    choice = jnp.argmax(jnp.cumsum(legal) > k)
    return pos + MOVES[choice]


def walk(
    key: jax.Array, steps: int, size: int, start: tuple[int, int], first_len: jax.Array, growth: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """The walk of one run: cell index at every step [steps] and the episode-start flag [steps].

    The walk does not depend on what the predictor learns, so it is generated once, ahead of
    training. At an episode start the agent stands on the start cell.
    """
    start_arr = jnp.asarray(start, jnp.int32)
    us = jax.random.uniform(key, (steps,))

    def step(carry, xs):
        pos, next_reset, ep_len = carry
        t, u = xs
        reset = t == next_reset
        pos = jnp.where(reset, start_arr, pos)
        ep_len = jnp.where(reset & (t > 0), ep_len + growth, ep_len)
        next_reset = jnp.where(reset, next_reset + ep_len, next_reset)
        cell = pos[0] * size + pos[1]
        pos = random_move(pos, u, size, start_arr)
        return (pos, next_reset, ep_len), (cell, reset)

    init = (start_arr, jnp.asarray(0, jnp.int32), jnp.asarray(first_len, jnp.int32))
    _, (cells, resets) = jax.lax.scan(step, init, (jnp.arange(steps, dtype=jnp.int32), us))
    return cells, resets
