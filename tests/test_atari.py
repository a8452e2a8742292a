"""The envpool XLA path: episode bookkeeping inside jit, on a real Riverraid pool."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from farc_jax.config import ConfigError, EnvConfig
from farc_jax.envs import atari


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
    carry = pool.reset()

    def run(handle, carry, key):
        def step(c, k):
            handle, carry = c
            actions = jax.random.randint(k, (2,), 0, pool.num_actions)
            handle, new, out = pool.step(handle, carry, actions)
            return (handle, new), (carry.first, out)

        (handle, carry), (first, outs) = jax.lax.scan(step, (handle, carry), jax.random.split(key, 40))
        return handle, first, outs

    handle, first, outs = jax.jit(run)(pool.handle, carry, jax.random.PRNGKey(0))
    pool.handle = handle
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


def test_scores_are_unclipped_and_rewards_clipped(episodes):
    _, out = episodes
    assert set(np.unique(out.reward)).issubset({-1.0, 0.0, 1.0})
    # Riverraid pays 30+ points per target: the logged game score exceeds the clipped sum of the game.
    for n in range(2):
        start = 0
        for t in np.flatnonzero(out.game_over[:, n]):
            clipped = out.reward[start : t + 1, n].sum()
            assert out.game_score[t, n] >= clipped
            if clipped > 0:
                assert out.game_score[t, n] > clipped
            start = t + 1
    assert np.all(out.game_score[~out.game_over] == 0)
