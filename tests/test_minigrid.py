"""envpool MiniGrid MultiRoom through the XLA path: reward and episode limit against MiniGrid's rule."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from farc_jax.config import ConfigError
from farc_jax.envs import envpool_minigrid as mg

pytestmark = pytest.mark.slow  # trainers, commands or subprocesses: not in `make test-fast`

DONE = 6  # MiniGrid's "done" action: a no-op in MultiRoom


def test_ids_and_unknown_env():
    ids = mg.minigrid_envs()
    for e in mg.MULTIROOM:
        assert e in ids
    with pytest.raises(ConfigError, match="unknown MiniGrid env 'MiniGrid-MultiRoom-N3-v0'.*N6"):
        mg.check_env("MiniGrid-MultiRoom-N3-v0")


def play(env_id, seed, episodes, pads):
    """Play episodes through the jitted XLA step, choosing actions on the host.

    Solvable levels: `pads[k]` no-op actions (k-th solvable level), then the shortest solution (clipped so the goal is
    reached by the limit). Unsolvable levels: no-ops until truncation. Returns one record per episode.
    """
    pool = mg.make_pool(env_id, 1, seed)
    handle, carry = pool.reset()
    assert carry.obs.shape == (1, 7, 7, 3) and carry.obs.dtype == jnp.uint8
    assert pool.num_actions == 7
    step = jax.jit(pool.step)
    records = []
    solved = 0
    for _ in range(episodes):
        state = pool.env.debug_states([0])[0]
        assert state.max_steps == pool.max_steps
        acts = mg.solve_actions(state)
        solvable = acts is not None
        if solvable:
            pad = min(pads[solved % len(pads)], pool.max_steps - len(acts))
            solved += 1
            seq = [DONE] * pad + acts
        else:
            seq = [DONE] * (pool.max_steps + 5)
        outs = []
        for a in seq:
            handle, carry, out = step(handle, carry, jnp.array([a], jnp.int32))
            outs.append(jax.tree.map(lambda x: np.asarray(x)[0], out))
            if outs[-1].done:
                break
        handle, carry, reset = step(handle, carry, jnp.array([2], jnp.int32))
        records.append((solvable, len(seq), outs, jax.tree.map(lambda x: np.asarray(x)[0], reset), np.asarray(carry.first)[0]))
    pool.env.close()
    return pool.max_steps, records


@pytest.mark.parametrize("env_id,limit", [("MiniGrid-MultiRoom-N2-S4-v0", 40), ("MiniGrid-MultiRoom-N6-v0", 120)])
def test_reward_and_limit_follow_minigrid(env_id, limit):
    # Pads 10**3 push the goal onto the last allowed step: MiniGrid's reward 0.1 there.
    max_steps, records = play(env_id, seed=5, episodes=10, pads=[0, 3, 10, 10**3])
    assert max_steps == limit
    seen = {"goal": 0, "goal_on_last_step": 0, "timeout": 0}
    for solvable, planned, outs, reset, first in records:
        last = outs[-1]
        t = len(outs)
        assert last.done and last.game_over and last.game_length == t
        assert all(not o.done for o in outs[:-1]) and all(o.valid for o in outs)
        assert all(o.reward == 0 for o in outs[:-1])
        if solvable:
            # MiniGrid: 1 - 0.9 * step_count / max_steps, step_count counting the goal step.
            assert t == planned
            np.testing.assert_allclose(last.reward, 1 - 0.9 * t / limit, rtol=1e-6)
            assert last.reward > 0 and last.terminated  # terminal even on the limit step
            seen["goal_on_last_step" if t == limit else "goal"] += 1
        else:
            assert t == limit and last.reward == 0 and not last.terminated
            seen["timeout"] += 1
        np.testing.assert_allclose(last.game_score, last.reward)
        # The next call is envpool's reset step: action ignored, reward 0, a new episode's first view.
        assert not reset.valid and reset.reward == 0 and not reset.done and reset.next_game_start
        assert first
    assert all(v > 0 for v in seen.values()), seen


def test_envpool_goal_on_limit_step_is_reported_truncated_not_terminated():
    """The raw envpool flags this wrapper corrects (MiniGrid sets terminated and truncated)."""
    import envpool

    env = envpool.make("MiniGrid-MultiRoom-N2-S4-v0", env_type="gymnasium", num_envs=1, seed=5)
    env.reset()
    found = False
    for _ in range(6):
        acts = mg.solve_actions(env.debug_states([0])[0])
        seq = [DONE] * (40 - len(acts)) + acts if acts is not None else [DONE] * 40
        for a in seq:
            _, r, te, tr, info = env.step(np.array([a]))
        assert tr[0] and info["elapsed_step"][0] == 40
        if acts is not None:
            np.testing.assert_allclose(r[0], 0.1, rtol=1e-5)
            assert not te[0]
            found = True
        env.step(np.array([DONE]))
    env.close()
    assert found


def test_envpool_generates_unsolvable_levels():
    # A door on a corner of the next room leads into its wall: no path to the goal exists.
    frac = mg.unsolvable_fraction("MiniGrid-MultiRoom-N2-S4-v0", num_levels=200, seed=0)
    assert 0.15 < frac < 0.5
    assert mg.unsolvable_fraction("MiniGrid-MultiRoom-N6-v0", num_levels=200, seed=0) > 0.4


def test_a_dead_end_door_really_blocks_the_agent():
    """Walk into a dead-end door of an unsolvable level: no move leaves it except back."""
    import envpool

    env = envpool.make("MiniGrid-MultiRoom-N2-S4-v0", env_type="gymnasium", num_envs=1, seed=1)
    env.reset()
    for _ in range(20):
        state = env.debug_states([0])[0]
        doors = mg.dead_end_doors(state)
        if mg.shortest_path(state) is None and doors and mg.shortest_path(state, doors[0]) is not None:
            break
        for _ in range(41):  # no-ops to the limit, then the reset step
            env.step(np.array([DONE]))
    else:
        pytest.fail("no unsolvable level with a reachable dead-end door in 20 levels")
    path = mg.shortest_path(state, doors[0])

    def act(*actions):
        for a in actions:
            _, _, te, tr, info = env.step(np.array([a]))
            assert not (te[0] or tr[0])  # all within one episode
        return tuple(info["agent_pos"][0])

    assert act(*mg.solve_actions(state, doors[0])) == doors[0]
    reached = set()
    for _ in range(4):  # face each direction in turn and try to step forward
        pos = act(2)
        reached.add(pos)
        if pos != doors[0]:
            assert act(0, 0, 2, 0, 0) == doors[0]  # step back in, facing the same way
        act(1)
    env.close()
    assert reached <= {doors[0], path[-2]}


def test_episode_statistics_inside_jit():
    pool = mg.make_pool("MiniGrid-MultiRoom-N2-S4-v0", 4, seed=1)
    handle, carry = pool.reset()

    def run(handle, carry, key):
        def body(c, k):
            handle, carry = c
            handle, carry, out = pool.step(handle, carry, jax.random.randint(k, (4,), 0, 7))
            return (handle, carry), out

        (handle, carry), outs = jax.lax.scan(body, (handle, carry), jax.random.split(key, 200))
        return handle, outs

    _, outs = jax.jit(run)(handle, carry, jax.random.PRNGKey(0))
    out = jax.tree.map(np.asarray, outs)
    pool.env.close()
    assert out.obs.shape == (200, 4, 7, 7, 3)
    for n in range(4):
        ends = np.flatnonzero(out.done[:, n])
        assert len(ends) >= 4  # 40-step limit
        start = 0
        for e in ends:
            ep = slice(start, e + 1)
            assert out.game_length[e, n] == np.sum(out.valid[ep, n])
            np.testing.assert_allclose(out.game_score[e, n], out.reward[ep, n].sum(), rtol=1e-6)
            assert out.game_length[e, n] <= 40
            if e + 1 < 200:
                assert not out.valid[e + 1, n]
            start = e + 1
        assert np.all(out.game_score[~out.done[:, n], n] == 0)
