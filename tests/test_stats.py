import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from farc_jax.stats import RunningMeanStd, forward_filter, normalize_intrinsic


@settings(deadline=None, max_examples=25)
@given(st.lists(st.integers(1, 7), min_size=1, max_size=5), st.integers(0, 2**31 - 1))
def test_running_mean_std_matches_numpy_over_all_batches(batch_sizes, seed):
    rng = np.random.default_rng(seed)
    batches = [rng.normal(3.0, 2.0, size=(n, 3)).astype(np.float32) for n in batch_sizes]
    rms = RunningMeanStd.create((3,), eps=1e-4)
    for b in batches:
        rms = rms.update(jnp.asarray(b))
    data = np.concatenate(batches)
    # The eps pseudo-samples (mean 0, var 1) are part of the statistic, as in RND.
    eps = 1e-4
    n = len(data)
    mean = (data.sum(0)) / (n + eps)
    m2 = ((data - data.mean(0)) ** 2).sum(0) + eps * 1.0 + (data.mean(0) ** 2) * n * eps / (n + eps)
    np.testing.assert_allclose(rms.mean, mean, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(rms.var, m2 / (n + eps), rtol=1e-3, atol=1e-4)
    np.testing.assert_allclose(rms.count, n + eps, rtol=1e-6)


def test_running_mean_std_per_pixel_shape():
    x = np.random.default_rng(0).random((5, 4, 84, 84, 1)).astype(np.float32)
    rms = RunningMeanStd.create((84, 84, 1), eps=1e-12).update(jnp.asarray(x))
    np.testing.assert_allclose(rms.mean, x.reshape(-1, 84, 84, 1).mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(rms.var, x.reshape(-1, 84, 84, 1).var(0), rtol=1e-3, atol=1e-6)


def test_forward_filter_runs_over_time_per_env():
    rng = np.random.default_rng(1)
    rewards = rng.random((6, 3)).astype(np.float32)
    init = rng.random(3).astype(np.float32)
    gamma = 0.9
    state, filtered = forward_filter(jnp.asarray(init), jnp.asarray(rewards), gamma)
    expected = np.zeros_like(rewards)
    for env in range(3):
        acc = init[env]
        for t in range(6):
            acc = gamma * acc + rewards[t, env]
            expected[t, env] = acc
    np.testing.assert_allclose(filtered, expected, rtol=1e-6)
    np.testing.assert_allclose(state, expected[-1], rtol=1e-6)


def test_forward_filter_is_not_a_filter_across_envs():
    # One env with a large reward must not leak into its neighbour's filtered value.
    rewards = jnp.zeros((4, 2)).at[0, 0].set(10.0)
    _, filtered = forward_filter(jnp.zeros(2), rewards, 0.99)
    assert float(jnp.abs(filtered[:, 1]).max()) == 0.0
    assert float(filtered[3, 0]) > 9.0


def test_reward_normalization_uses_filtered_values():
    rewards = jax.random.uniform(jax.random.PRNGKey(0), (8, 4))
    _, rms, state = normalize_intrinsic(RunningMeanStd.create(), jnp.zeros(4), rewards, 0.99)
    _, filtered = forward_filter(jnp.zeros(4), rewards, 0.99)
    np.testing.assert_allclose(rms.mean, filtered.mean() * 32 / (32 + 1e-4), rtol=1e-4)
    np.testing.assert_allclose(state, filtered[-1])


# ----------------------------------------------------------------------------------------------
# Intrinsic-reward normalization: over time per env, never across envs
# ----------------------------------------------------------------------------------------------


def test_intrinsic_normalization_filters_over_time_per_env():
    gamma = 0.9
    errors = np.zeros((6, 3), np.float32)
    errors[:, 0] = 1.0  # env 0 always surprised, env 1 never, env 2 once
    errors[2, 2] = 4.0
    filt0 = np.array([0.5, 0.0, 0.0], np.float32)
    rewards, rms, filt = normalize_intrinsic(RunningMeanStd.create(()), jnp.asarray(filt0), jnp.asarray(errors), gamma)
    # Reference: the discounted return of each env over ITS OWN time axis.
    ref = np.zeros_like(errors)
    state = filt0.copy()
    for t in range(6):
        state = gamma * state + errors[t]
        ref[t] = state
    np.testing.assert_allclose(np.asarray(filt), ref[-1], rtol=1e-6)
    ref_rms = RunningMeanStd.create(()).update(jnp.asarray(ref.reshape(-1)))
    np.testing.assert_allclose(float(rms.var), float(ref_rms.var), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(rewards), errors / np.sqrt(float(ref_rms.var) + 1e-8), rtol=1e-5)
    # The common mistake (filtering along the env axis) gives another scale on this input.
    wrong = np.zeros_like(errors)
    for t in range(6):
        s = 0.0
        for n in range(3):
            s = gamma * s + errors[t, n]
            wrong[t, n] = s
    wrong_var = float(RunningMeanStd.create(()).update(jnp.asarray(wrong.reshape(-1))).var)
    assert abs(wrong_var - float(rms.var)) > 0.05
