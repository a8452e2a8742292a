"""The JAX MultiRoom against the `minigrid` package, step by step, on the same levels."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from farc_jax.config import ConfigError
from farc_jax.envs import envpool_minigrid as mg
from farc_jax.envs import multiroom as mr

pytestmark = pytest.mark.slow  # trainers, commands or subprocesses: not in `make test-fast`

# Random actions with forward and toggle favoured, so that doors get opened and rooms crossed.
ACTION_P = [0.15, 0.15, 0.4, 0.05, 0.05, 0.15, 0.05]

move = jax.jit(mr.move, static_argnums=5)
observe = jax.jit(mr.observe)


def replay(env_id, num_levels, steps, seed, room_colours=False):
    """Play every bank level in both envs (even levels: the shortest path, odd ones: random actions)
    until the episode ends; returns counts of compared steps, goals and truncations."""
    bank = mr.make_bank(env_id, num_levels, seed, room_colours)
    ref = mr.minigrid_env(env_id)
    assert bank.max_steps == ref.max_steps
    rng = np.random.default_rng(seed)
    compared = goals = truncations = 0
    for k in range(num_levels):
        obs, _ = ref.reset(seed=int(bank.seeds[k]))
        if room_colours:
            mr.paint_rooms(ref)
            obs = ref.gen_obs()
        cells, pos = jnp.asarray(bank.cells[k : k + 1]), jnp.asarray(bank.pos[k : k + 1])
        d, t = jnp.asarray(bank.dir[k : k + 1]), jnp.zeros(1, jnp.int32)
        np.testing.assert_array_equal(np.asarray(observe(cells, pos, d))[0], obs["image"])
        plan = mg.solve_actions(mr.level_state(bank, k)) if k % 2 == 0 else []
        for s in range(steps):
            a = plan[s] if s < len(plan) else int(rng.choice(7, p=ACTION_P))
            obs, reward, terminated, truncated, _ = ref.step(a)
            cells, pos, d, t, r, term, trunc = move(cells, pos, d, t, jnp.array([a]), bank.max_steps)
            np.testing.assert_array_equal(np.asarray(observe(cells, pos, d))[0], obs["image"], err_msg=f"level {k} step {s}")
            assert float(r[0]) == pytest.approx(reward, abs=1e-6)
            assert (bool(term[0]), bool(trunc[0])) == (terminated, truncated)
            compared += 1
            if terminated or truncated:
                goals += terminated
                truncations += truncated and not terminated
                break
    return compared, goals, truncations


@pytest.mark.parametrize("env_id", mr.MULTIROOM)
def test_steps_observations_and_rewards_equal_minigrid(env_id):
    compared, goals, truncations = replay(env_id, num_levels=16, steps=130, seed=1)
    assert goals >= 8  # every planned level reaches the goal (rewarded)
    assert compared > 16 * 10
    if env_id.endswith("N6-v0"):
        assert truncations >= 1  # random play runs into the 120-step limit


def test_room_colours_paint_each_room_and_step_like_minigrid_on_floors():
    """The heterogeneous variant: MiniGrid's own env with the same Floor tiles placed gives the same
    views, moves and rewards, and each room's floor has its own colour."""
    env_id = "MiniGrid-MultiRoom-N4-S5-v0"
    compared, goals, _ = replay(env_id, num_levels=8, steps=130, seed=2, room_colours=True)
    assert goals >= 4 and compared > 8 * 10
    bank = mr.make_bank(env_id, 8, seed=2, room_colours=True)
    ref = mr.minigrid_env(env_id)
    for k in range(8):
        ref.reset(seed=int(bank.seeds[k]))
        cells = bank.cells[k]
        for i, room in enumerate(ref.rooms):
            (x0, y0), (w, h) = room.top, room.size
            inner = cells[x0 + 1 : x0 + w - 1, y0 + 1 : y0 + h - 1]
            assert not (inner[..., 0] == mr.EMPTY).any()
            floor = inner[..., 0] == mr.FLOOR
            assert floor.sum() >= (w - 2) * (h - 2) - 1  # all but the goal
            assert (inner[floor][:, 1] == i % 6).all()
    plain = mr.make_bank(env_id, 8, seed=2)
    np.testing.assert_array_equal(plain.pos, bank.pos)  # same levels, painted
    assert not (plain.cells[..., 0] == mr.FLOOR).any()


def test_every_level_is_solvable_unlike_envpool():
    bank = mr.make_bank("MiniGrid-MultiRoom-N6-v0", 200, seed=0)
    assert all(mg.shortest_path(mr.level_state(bank, k)) is not None for k in range(len(bank)))
    assert not any(mg.dead_end_doors(mr.level_state(bank, k)) for k in range(len(bank)))
    assert 0.5 < mr.oracle_return(bank, 200) < 0.8


def test_visibility_equals_process_vis_on_random_views():
    """The unrolled mask against MiniGrid's own loop, on random occluder patterns (walls, doors)."""
    from minigrid.core.grid import Grid
    from minigrid.core.world_object import Door, Wall

    rng = np.random.default_rng(0)
    kinds = rng.integers(0, 4, size=(64, 7, 7))  # 0 empty, 1 wall, 2 closed door, 3 open door
    kinds[:, 3, 6] = 0
    want = []
    for v in kinds:
        g = Grid(7, 7)
        for i in range(7):
            for j in range(7):
                if v[i, j]:
                    g.set(i, j, Wall() if v[i, j] == 1 else Door("red", is_open=v[i, j] == 3))
        want.append(g.process_vis((3, 6)))
    got = mr.visibility(jnp.asarray((kinds == 0) | (kinds == 3)))
    np.testing.assert_array_equal(np.asarray(got), np.stack(want))


def test_pool_follows_envpools_reset_step():
    pool = mr.make_pool("MiniGrid-MultiRoom-N2-S4-v0", 2, seed=0, num_levels=8)
    handle, carry = pool.reset()
    assert carry.obs.shape == (2, 7, 7, 3) and carry.obs.dtype == jnp.uint8 and bool(carry.first.all())
    step = jax.jit(pool.step)
    done = np.zeros(2, bool)
    for _ in range(pool.max_steps):  # "done" no-ops until the limit
        handle, carry, out = step(handle, carry, jnp.full(2, 6))
        assert bool(out.valid.all()) and float(out.reward.sum()) == 0.0
        done = np.asarray(out.done)
        if done.any():
            break
    assert done.all() and not np.asarray(out.terminated).any()
    np.testing.assert_array_equal(np.asarray(out.game_length), [pool.max_steps] * 2)
    handle, carry, reset = step(handle, carry, jnp.full(2, 2))
    assert not np.asarray(reset.valid).any() and bool(carry.first.all()) and bool(reset.next_game_start.all())
    assert int(handle.t.max()) == 0
    # The new level is one of the bank's, as its first observation shows.
    firsts = np.asarray(observe(jnp.asarray(pool.bank.cells), jnp.asarray(pool.bank.pos), jnp.asarray(pool.bank.dir)))
    for e in range(2):
        assert any((np.asarray(carry.obs[e]) == f).all() for f in firsts)


def test_unknown_id_and_bad_bank():
    with pytest.raises(ConfigError, match="MultiRoom only.*envpool backend"):
        mr.check_env("MiniGrid-Empty-5x5-v0")
    with pytest.raises(ConfigError, match="at least one level"):
        mr.make_bank("MiniGrid-MultiRoom-N2-S4-v0", 0, 0)


def test_frontier_counts_rooms_and_cells_as_minigrids_rooms_give_them():
    """Each finished episode's rooms reached and distinct cells visited, from the pool's jitted step,
    against a hand count over the agent's positions, with the rooms read from the `minigrid` package's
    own level (its `rooms` rectangles), not from the bank's room map."""
    env_id = "MiniGrid-MultiRoom-N4-S5-v0"
    pool = mr.make_pool(env_id, 4, seed=3, num_levels=6)
    ref = mr.minigrid_env(env_id)
    handle, carry = pool.reset()
    step = jax.jit(pool.step)
    rng = np.random.default_rng(0)
    seen = [[tuple(np.asarray(handle.pos[e]))] for e in range(4)]
    level = [int(np.flatnonzero((pool.bank.cells == np.asarray(handle.cells[e])).all((1, 2, 3)))[0]) for e in range(4)]
    ended, most_rooms = 0, 0
    for _ in range(600):
        handle, carry, out = step(handle, carry, jnp.asarray(rng.choice(7, size=4, p=ACTION_P)))
        pos, valid = np.asarray(handle.pos), np.asarray(out.valid)
        for e in range(4):
            if not valid[e]:  # envpool's reset step: a new level
                assert float(out.game_rooms[e]) == 0 and float(out.game_cells[e]) == 0
                seen[e] = [tuple(pos[e])]
                level[e] = int(np.flatnonzero((pool.bank.cells == np.asarray(handle.cells[e])).all((1, 2, 3)))[0])
                continue
            seen[e].append(tuple(pos[e]))
            if bool(out.game_over[e]):
                ref.reset(seed=int(pool.bank.seeds[level[e]]))
                inside = lambda p, r: r.top[0] < p[0] < r.top[0] + r.size[0] - 1 and r.top[1] < p[1] < r.top[1] + r.size[1] - 1  # noqa: E731
                rooms = {k for p in seen[e] for k, r in enumerate(ref.rooms) if inside(p, r)}
                assert float(out.game_rooms[e]) == len(rooms) and float(out.game_cells[e]) == len(set(seen[e]))
                ended, most_rooms = ended + 1, max(most_rooms, len(rooms))
            else:
                assert float(out.game_rooms[e]) == 0 and float(out.game_cells[e]) == 0
    assert ended >= 8 and most_rooms >= 2  # episodes ended, and some crossed a door
