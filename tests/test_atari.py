"""The envpool XLA path: episode bookkeeping inside jit, on a real Riverraid pool."""

import jax
import numpy as np
import pytest

from farc_jax.config import ConfigError, EnvConfig
from farc_jax.envs import atari

pytestmark = pytest.mark.slow  # trainers, commands or subprocesses: not in `make test-fast`


def test_unknown_game_stops_with_one_sentence():
    with pytest.raises(ConfigError, match="unknown Atari game 'Riverrad'.*Riverraid"):
        atari.check_game("Riverrad")
    atari.check_game("Riverraid")
    assert "Jamesbond" in atari.atari_games()
    assert "Ant" not in atari.atari_games()


@pytest.fixture(scope="module")
def episodes():
    """Two envs, episodes truncated after 12 steps, no episodic life; 40 random steps in one jit."""
    cfg = EnvConfig(num_envs=2, max_episode_steps=12, episodic_life=False)
    pool = atari.make_pool(cfg, 2, seed=3)
    handle, carry = pool.reset()

    def run(handle, carry, key):
        def step(c, k):
            handle, carry = c
            actions = jax.random.randint(k, (2,), 0, pool.num_actions)
            handle, new, out = pool.step(handle, carry, actions)
            return (handle, new), (carry.first, out)

        (handle, carry), (first, outs) = jax.lax.scan(step, (handle, carry), jax.random.split(key, 40))
        return handle, first, outs

    _, first, outs = jax.jit(run)(handle, carry, jax.random.PRNGKey(0))
    out = jax.tree.map(np.asarray, outs)
    yield np.asarray(first), out
    pool.env.close()


def test_truncation_ends_the_game_and_the_next_step_is_a_reset_step(episodes):
    first, out = episodes
    for n in range(2):
        ends = np.flatnonzero(out.done[:, n])
        assert len(ends) >= 2
        for t in ends:
            assert out.game_over[t, n]
            assert out.game_length[t, n] == 12
            if t + 1 < len(out.valid):
                # envpool's reset step: the action is ignored, reward 0, a new game's first frame.
                assert not out.valid[t + 1, n]
                assert out.reward[t + 1, n] == 0
                assert out.next_game_start[t + 1, n]
            if t + 2 < len(first):
                assert first[t + 2, n]  # the policy sees the new game's first frame after it
        # Every step that is not a reset step is valid.
        assert out.valid[:, n].sum() == len(out.valid) - np.sum(ends + 1 < len(out.valid))
    assert first[0].all()


@pytest.fixture(scope="module")
def lives():
    """Riverraid with episodic life, 2 envs, 1000 random steps in one jit; the same actions replayed
    through envpool's host API on a second pool of the same seed, whose info (lives, unclipped
    reward, game over, elapsed steps) is the reference."""
    cfg = EnvConfig(num_envs=2, episodic_life=True, max_episode_steps=4500)
    pool, host = atari.make_pool(cfg, 2, seed=3), atari.make_pool(cfg, 2, seed=3)
    handle, carry = pool.reset()
    steps = 1000

    def run(handle, carry, key):
        def step(c, k):
            handle, carry = c
            actions = jax.random.randint(k, (2,), 0, pool.num_actions)
            handle, new, out = pool.step(handle, carry, actions)
            return (handle, new), (actions, out)

        (handle, _), (actions, outs) = jax.lax.scan(step, (handle, carry), jax.random.split(key, steps))
        return handle, actions, outs

    _, actions, outs = jax.jit(run)(handle, carry, jax.random.PRNGKey(1))
    _, info0 = host.env.reset()
    ref = {k: [] for k in ("lives", "reward", "terminated", "truncated", "elapsed_step", "clipped")}
    for a in np.asarray(actions):
        _, r, _, trunc, info = host.env.step(a)
        for k in ("lives", "reward", "terminated", "elapsed_step"):
            ref[k].append(np.asarray(info[k]))
        ref["truncated"].append(np.asarray(trunc))
        ref["clipped"].append(np.asarray(r))
    ref = {k: np.stack(v) for k, v in ref.items()}
    yield jax.tree.map(np.asarray, outs), ref, np.asarray(info0["lives"])
    pool.close()
    host.close()


def test_episodic_life_ends_episodes_at_life_losses_and_games_at_game_over(lives):
    out, ref, lives0 = lives
    game_over = ref["terminated"].astype(bool) | ref["truncated"].astype(bool)
    np.testing.assert_array_equal(out.game_over, game_over)
    np.testing.assert_array_equal(out.reward, ref["clipped"])
    prev = np.concatenate([lives0[None], ref["lives"][:-1]])
    life_loss = (ref["lives"] < prev) & ~game_over
    # An agent episode ends at every life loss, a game only at the real game over.
    np.testing.assert_array_equal(out.done & ~out.game_over, life_loss)
    for n in range(2):
        ends = np.flatnonzero(out.game_over[:, n])
        assert len(ends) >= 1, "no game ended within the window: pick another key"
        assert life_loss[: ends[0], n].sum() >= 2
        # The first game spans every life: one agent episode per life, the last ending at game over.
        assert out.done[: ends[0] + 1, n].sum() == lives0[n]
        np.testing.assert_array_equal(out.game_length[ends, n], ref["elapsed_step"][ends, n])
        # After a life loss the next step is a reset step inside the same game; after a game over it
        # starts a new game.
        for t in np.flatnonzero(out.done[:, n])[:-1]:
            assert not out.valid[t + 1, n]
            assert out.next_game_start[t + 1, n] == out.game_over[t, n]
    assert np.all(out.game_length[~out.game_over] == 0)


def test_scores_are_unclipped_and_rewards_clipped(lives):
    out, ref, _ = lives
    assert set(np.unique(out.reward)).issubset({-1.0, 0.0, 1.0})
    assert np.sum(out.reward != 0) >= 10
    np.testing.assert_array_equal(out.reward, np.sign(ref["reward"]))
    checked = 0
    for n in range(2):
        start = 0
        for t in np.flatnonzero(out.game_over[:, n]):
            clipped = out.reward[start : t + 1, n].sum()
            # The game's score is every unclipped point of all its lives.
            np.testing.assert_allclose(out.game_score[t, n], ref["reward"][start : t + 1, n].sum())
            assert clipped > 0
            assert out.game_score[t, n] > clipped  # Riverraid pays 30 points and more per target
            checked += 1
            start = t + 1
    assert checked >= 2
    assert np.all(out.game_score[~out.game_over] == 0)
