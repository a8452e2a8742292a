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


def predictor_loss(target_features: jax.Array, predicted: jax.Array, mask: jax.Array | None = None) -> jax.Array:
    """Mean over features of the squared error, averaged over the masked samples (RND's loss)."""
    per_sample = jnp.mean(jnp.square(predicted - jax.lax.stop_gradient(target_features)), axis=-1)
    if mask is None:
        return jnp.mean(per_sample)
    mask = mask.astype(per_sample.dtype)
    return jnp.sum(per_sample * mask) / jnp.maximum(jnp.sum(mask), 1.0)
