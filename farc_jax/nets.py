"""Networks: RND target/predictor (MLP for vectors, conv for Atari).

Policies live beside them (added by the trainer). One shared fixed target serves every curiosity
module; its features are also the keys used by FARCuriosity's recall.
"""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np


def scaled_normal(gain: float) -> nn.initializers.Initializer:
    """Gaussian kernels with variance gain**2 / fan_in: the scale of an orthogonal init of that gain.

    Why not `orthogonal`: it needs a LAPACK QR, and on XLA's CPU backend batched QRs that run
    beside other work in one program can deadlock the thread pool for good (seen here with jax
    0.10.2 on 2 cores: every worker idle, the caller waiting in BlockUntilReady). Networks here are
    initialized under `vmap` (seeds) and inside jitted code (fresh curiosity modules), so every
    kernel of the project uses this QR-free init.
    """
    return nn.initializers.variance_scaling(gain**2, "fan_in", "truncated_normal")


_ORTHO = scaled_normal(np.sqrt(2))


def orthogonal_kernels(params, seed: int, gain: float = float(np.sqrt(2))):
    """Replace every `kernel` leaf by a (gain-scaled) random orthogonal matrix, computed on the host.

    RND and PPO traditionally use orthogonal init; this gives it without any QR inside an XLA
    program (see `scaled_normal`). Kernels are flattened to [fan_in, fan_out]; biases are kept.
    Use it on parameters made once per run, outside jit.
    """
    rng = np.random.default_rng(seed)

    def ortho(path, leaf):
        if getattr(path[-1], "key", None) != "kernel":
            return leaf
        shape = leaf.shape
        rows, cols = int(np.prod(shape[:-1])), shape[-1]
        a = rng.standard_normal((max(rows, cols), min(rows, cols)))
        q, r = np.linalg.qr(a)
        q = q * np.sign(np.diag(r))  # uniform (Haar) distribution
        q = q if rows >= cols else q.T
        return jnp.asarray(gain * q.reshape(shape), leaf.dtype)

    return jax.tree_util.tree_map_with_path(ortho, params)


def _dense(features: int, gain: float = np.sqrt(2)) -> nn.Dense:
    return nn.Dense(features, kernel_init=scaled_normal(gain), bias_init=nn.initializers.zeros)


class MLPTarget(nn.Module):
    """Two-layer ReLU MLP: x -> hidden -> features."""

    hidden: int = 64
    features: int = 32

    @nn.compact
    def __call__(self, x):
        x = nn.relu(_dense(self.hidden)(x))
        return _dense(self.features)(x)


class MLPPredictor(MLPTarget):
    """Same shape as the target, trained to match it."""


class AtariTorso(nn.Module):
    """RND's conv stack: 8x8/4, 4x4/2, 3x3/1 convs with leaky ReLU, on [..., 84, 84, C] inputs."""

    channels: Sequence[int] = (32, 64, 64)

    @nn.compact
    def __call__(self, x):
        for c, (k, s) in zip(self.channels, ((8, 4), (4, 2), (3, 1))):
            x = nn.Conv(c, (k, k), (s, s), padding="VALID", kernel_init=_ORTHO, bias_init=nn.initializers.zeros)(x)
            x = nn.leaky_relu(x)
        return x.reshape(x.shape[:-3] + (-1,))


class AtariTarget(nn.Module):
    """Fixed random target: conv stack + one linear layer to `width` features."""

    channels: Sequence[int] = (32, 64, 64)
    width: int = 512

    @nn.compact
    def __call__(self, x):
        return _dense(self.width)(AtariTorso(self.channels)(x))


class AtariPredictor(nn.Module):
    """Trained predictor: the same conv stack + three linear layers (ReLU between)."""

    channels: Sequence[int] = (32, 64, 64)
    width: int = 512

    @nn.compact
    def __call__(self, x):
        x = AtariTorso(self.channels)(x)
        x = nn.relu(_dense(self.width)(x))
        x = nn.relu(_dense(self.width)(x))
        return _dense(self.width)(x)


def rnd_input(frames: jnp.ndarray) -> jnp.ndarray:
    """RND sees the last frame of the stack: [..., stack, 84, 84] uint8 -> [..., 84, 84, 1] float."""
    return frames[..., -1:, :, :].astype(jnp.float32).swapaxes(-3, -1).swapaxes(-3, -2)
