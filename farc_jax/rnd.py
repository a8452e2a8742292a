"""Random Network Distillation: intrinsic reward and predictor loss as pure functions."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def prediction_error(target_features: jax.Array, predicted: jax.Array) -> jax.Array:
    """Per-sample squared error summed over features, halved (RND's raw intrinsic reward)."""
    return 0.5 * jnp.sum(jnp.square(predicted - jax.lax.stop_gradient(target_features)), axis=-1)


def sample_mask(key: jax.Array, shape: tuple[int, ...], share: float) -> jax.Array:
    """RND's random training mask: each sample trains the predictor with probability `share`."""
    return (jax.random.uniform(key, shape) < share).astype(jnp.float32)


def sample_count(count: int, share: float) -> int:
    """How many of `count` samples train the predictor: max(1, round(share * count)), a Python int.

    `round` is Python's (halves go to the even neighbour). Static, so the training batch has a fixed
    shape that XLA can compile once.
    """
    return max(1, round(share * count))


def sample_indices(key: jax.Array, count: int, share: float) -> jax.Array:
    """Indices of the samples that train the predictor: k = `sample_count(count, share)` DISTINCT
    indices in [0, count), drawn uniformly without replacement (the first k of a random permutation).

    This replaces RND's Bernoulli mask (`sample_mask`: each sample independently with probability
    `share`, so the number trained is Binomial(count, share)) by a FIXED number k of samples, chosen
    uniformly among all subsets of that size. Each sample is still picked with probability k / count
    (= share up to rounding); the loss is the mean over the k samples. The point is speed: the
    predictor's forward and backward passes run on a static-size gather of k samples instead of on
    all `count` with most of them masked out. `count` must be a static Python int. Returns int32 [k].
    """
    k = sample_count(count, share)
    return jax.random.permutation(key, count)[:k].astype(jnp.int32)


def predictor_loss(target_features: jax.Array, predicted: jax.Array, mask: jax.Array | None = None) -> jax.Array:
    """Mean over features of the squared error, averaged over the masked samples (RND's loss)."""
    per_sample = jnp.mean(jnp.square(predicted - jax.lax.stop_gradient(target_features)), axis=-1)
    if mask is None:
        return jnp.mean(per_sample)
    mask = mask.astype(per_sample.dtype)
    return jnp.sum(per_sample * mask) / jnp.maximum(jnp.sum(mask), 1.0)


def masked_loss(target_features: jax.Array, predicted: jax.Array, key: jax.Array, share: float) -> jax.Array:
    """CleanRL's forward loss (`ppo_rnd_envpool.py`, `update_proportion`) on [B, F] features: each
    sample counts with probability `share` (`sample_mask`), and the loss is the mean over the counted
    samples of the per-sample mean squared error (0 when none counts)."""
    return predictor_loss(target_features, predicted, sample_mask(key, predicted.shape[:1], share))
