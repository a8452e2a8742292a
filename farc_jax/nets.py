"""Networks: RND target/predictor (MLP for vectors, conv for Atari and MinAtar).

Policies live beside them (added by the trainer). One shared fixed target serves every curiosity
module; its features are also the keys used by FARCuriosity's recall.
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from . import backend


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
    """RND's conv stack: 8x8/4, 4x4/2, 3x3/1 convs with leaky ReLU, on [..., 84, 84, C] inputs.

    The convolutions are `PatchConv`s: a matrix product over patches on the CPU (fast gradients,
    also inside `lax.scan`), the real convolution on accelerators; same parameters either way."""

    channels: Sequence[int] = (32, 64, 64)

    @nn.compact
    def __call__(self, x):
        for c, (k, s) in zip(self.channels, ((8, 4), (4, 2), (3, 1))):
            x = nn.leaky_relu(PatchConv(c, k, s)(x))
        return x.reshape(x.shape[:-3] + (-1,))


# The torso's submodule name is the one earlier versions gave it, so their checkpoints restore.
_TORSO = "PatchAtariTorso_0"


class AtariTarget(nn.Module):
    """Fixed random target: conv stack + one linear layer to `width` features."""

    channels: Sequence[int] = (32, 64, 64)
    width: int = 512

    @nn.compact
    def __call__(self, x):
        return _dense(self.width)(AtariTorso(self.channels, name=_TORSO)(x))


class AtariPredictor(nn.Module):
    """Trained predictor: the same conv stack + three linear layers (ReLU between)."""

    channels: Sequence[int] = (32, 64, 64)
    width: int = 512

    @nn.compact
    def __call__(self, x):
        x = AtariTorso(self.channels, name=_TORSO)(x)
        x = nn.relu(_dense(self.width)(x))
        x = nn.relu(_dense(self.width)(x))
        return _dense(self.width)(x)


def rnd_input(frames: jnp.ndarray) -> jnp.ndarray:
    """RND sees the last frame of the stack: [..., stack, 84, 84] uint8 -> [..., 84, 84, 1] float."""
    return frames[..., -1:, :, :].astype(jnp.float32).swapaxes(-3, -1).swapaxes(-3, -2)


# --------------------------------------------------------------------------------------------
# Policies. Every policy maps (carry, obs [T, B, stack, 84, 84] uint8, first [T, B] bool) to
# (carry, logits [T, B, A], value_ext [T, B], value_int [T, B]); `first` marks the first observation
# of an episode, where a recurrent policy starts from a zero state. The rollout calls it with T = 1,
# the PPO update with the whole rollout of a minibatch of envs.
# --------------------------------------------------------------------------------------------


def _frames(obs: jnp.ndarray) -> jnp.ndarray:
    """[..., stack, 84, 84] uint8 -> [..., 84, 84, stack] float in [0, 1]."""
    x = obs.astype(jnp.float32) / 255.0
    return jnp.moveaxis(x, -3, -1)


class PatchConv(nn.Module):
    """A VALID convolution computed as one matrix product over patches taken by reshapes and slices.

    Same parameters and initialization as `nn.Conv(features, (k, k), (s, s), padding="VALID")`
    (kernel [k, k, C, features] orthogonal, bias zeros) and the same result. Why: XLA:CPU computes
    the kernel gradient of a real convolution slowly, and 10-50x slower inside a loop; a matrix
    product and slices are fast everywhere. Needs `k % s == 0` and input sides divisible by `s`
    (true for the Atari torsos: 84 -> 20 -> 9 -> 7 with 8/4, 4/2, 3/1). On GPU/TPU it calls the
    real convolution (`lax.conv_general_dilated`) with the same parameters. The input may also be
    the patches themselves (`FramePatches`, the PPO update's first layer).
    """

    features: int
    kernel: int
    stride: int

    @nn.compact
    def __call__(self, x):
        k, s = self.kernel, self.stride
        given = isinstance(x, FramePatches)  # the first layer's patches, taken before the call
        if given and (k, s) != FIRST_CONV:
            raise ValueError(f"FramePatches are the {FIRST_CONV} layer's patches, not a {(k, s)} layer's.")
        c = x.channels if given else x.shape[-1]
        kernel = self.param("kernel", _ORTHO, (k, k, c, self.features))
        bias = self.param("bias", nn.initializers.zeros, (self.features,))
        if not given and not backend.is_cpu():
            # Accelerators have fast convolutions (cuDNN): use the real one there.
            *lead, h, w, _ = x.shape
            y = jax.lax.conv_general_dilated(
                x.reshape((-1, h, w, c)), kernel, (s, s), "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC")
            )
            return y.reshape(tuple(lead) + y.shape[1:]) + bias
        p = x.patches.astype(jnp.float32) / 255.0 if given else patches(x, k, s)
        return patch_matmul(p, kernel.reshape(k * k * c, self.features)) + bias


@jax.custom_vjp
def patch_matmul(p: jnp.ndarray, w: jnp.ndarray) -> jnp.ndarray:
    """`p @ w` for patches p [..., K] and a kernel w [K, F], with the kernel gradient computed as
    `(dy^T @ p)^T` over all leading axes: the same products as autodiff's `p^T @ dy`, in the form
    XLA:CPU runs faster here (docs/perf.md section 11)."""
    return p @ w


def _patch_matmul_fwd(p, w):
    return p @ w, (p, w)


def _patch_matmul_bwd(res, dy):
    p, w = res
    dw = (dy.reshape(-1, dy.shape[-1]).T @ p.reshape(-1, p.shape[-1])).T
    return dy @ w.T, dw


patch_matmul.defvjp(_patch_matmul_fwd, _patch_matmul_bwd)


def patches(x: jnp.ndarray, k: int, s: int) -> jnp.ndarray:
    """[..., H, W, C] -> [..., Ho, Wo, k*k*C]: the k x k patches at stride s (VALID), ordered
    (kh, kw, C) like an HWIO kernel; by reshapes and slices (`PatchConv`'s CPU path)."""
    *lead, h, w, c = x.shape
    ho, wo = (h - k) // s + 1, (w - k) // s + 1
    # Space to depth: [.., H/s, W/s, s, s, C]; a k x k patch is (k/s) x (k/s) neighbouring blocks.
    hb, wb = ho - 1 + k // s, wo - 1 + k // s
    x = x[..., : hb * s, : wb * s, :].reshape(tuple(lead) + (hb, s, wb, s, c))
    x = jnp.moveaxis(x, -4, -3)  # [.., hb, wb, s, s, C]
    blocks = [x[..., i : i + ho, j : j + wo, :, :, :] for i in range(k // s) for j in range(k // s)]
    p = jnp.stack(blocks, axis=-4)  # [.., ho, wo, (k/s)^2, s, s, C]
    p = p.reshape(tuple(lead) + (ho, wo, k // s, k // s, s, s, c))
    # Reorder to (bi, si, bj, sj, C) = (kh, kw, C), matching the HWIO kernel.
    p = jnp.moveaxis(p, -3, -4)  # [.., ho, wo, bi, si, bj, sj, C]
    return p.reshape(tuple(lead) + (ho, wo, k * k * c))


class FramePatches(NamedTuple):
    """The first convolution's patches of uint8 frames, taken once (`frame_patches`) and passed to
    a policy in place of its observations: `patches` [..., Ho, Wo, k*k*stack] uint8."""

    patches: jnp.ndarray

    @property
    def channels(self) -> int:
        return self.patches.shape[-1] // (FIRST_CONV[0] ** 2)


FIRST_CONV = (8, 4)
"""Kernel and stride of the Atari policies' first convolution."""


def frame_patches(obs: jnp.ndarray) -> FramePatches | jnp.ndarray:
    """[..., stack, 84, 84] uint8 frames -> their first-layer patches (`FramePatches`), on the CPU
    only. The PPO update passes these to the policy: each of its epochs x minibatches then takes its
    rows instead of gathering the patches from the frames again (docs/perf.md section 11). Elsewhere
    (accelerators use a real convolution) the frames are returned unchanged."""
    if not backend.is_cpu():
        return obs
    k, s = FIRST_CONV
    return FramePatches(patches(jnp.moveaxis(obs, -3, -1), k, s))


def _frames_or_patches(obs):
    return obs if isinstance(obs, FramePatches) else _frames(obs)


def _conv(c: int, k: int, s: int) -> nn.Module:
    return PatchConv(c, k, s)


class _Heads(nn.Module):
    """Actor logits and the two value heads (extrinsic, intrinsic)."""

    num_actions: int

    @nn.compact
    def __call__(self, x):
        logits = _dense(self.num_actions, 0.01)(x)
        v_ext = _dense(1, 1.0)(x)[..., 0]
        v_int = _dense(1, 1.0)(x)[..., 0]
        return logits, v_ext, v_int


class _FeedForward:
    """A feed-forward policy's carry: an unused [B, 1] array, kept only for the policies' common
    signature (the recurrent ones carry their LSTM state)."""

    def initial_carry(self, batch: int):
        return jnp.zeros((batch, 1), jnp.float32)


class NatureCNNPolicy(_FeedForward, nn.Module):
    """Nature DQN torso (32/8s4, 64/4s2, 64/3s1, fc `hidden`, ReLU) with actor and two value heads.

    Feed-forward: the carry is an unused [B, 1] array kept only for a common signature.
    """

    num_actions: int
    hidden: int = 512

    @nn.compact
    def __call__(self, carry, obs, first):
        x = _nature_convs(obs)
        x = nn.relu(_dense(self.hidden)(x))
        return (carry,) + _Heads(self.num_actions)(x)


def _nature_convs(obs):
    """The Nature DQN conv stack (32/8s4, 64/4s2, 64/3s1, ReLU) on frames or their first-layer
    patches, flattened; called inside a compact module, whose Conv_0..2 it makes."""
    x = _frames_or_patches(obs)
    for c, k, s in ((32, 8, 4), (64, 4, 2), (64, 3, 1)):
        x = nn.relu(_conv(c, k, s)(x))
    return x.reshape(x.shape[:-3] + (-1,))


class CleanRLRNDPolicy(_FeedForward, nn.Module):
    """CleanRL's RND agent (`ppo_rnd_envpool.py`, its `Agent`): the Nature conv torso (32/8s4,
    64/4s2, 64/3s1, ReLU), a dense layer of 256 and one of `hidden` (CleanRL's 448), ReLU; the actor
    is a dense layer of `hidden` (ReLU) then the logits; an extra dense layer of `hidden` (ReLU) whose
    output is ADDED to the torso's for the two value heads (extrinsic, intrinsic), each one linear
    output. Init gains as CleanRL's `layer_init`: sqrt(2) for the torso, 0.1 for the extra layer,
    0.01 for the actor's two layers and for both value heads; biases 0. The kernels are this
    project's QR-free Gaussians of the orthogonal scale (`scaled_normal`: variance gain**2 / fan_in)
    where CleanRL draws orthogonal matrices.

    Feed-forward (the carry is an unused [B, 1] array); obs [T, B, stack, 84, 84] uint8 (or their
    first-layer patches, `update_inputs`)."""

    num_actions: int
    hidden: int = 448

    @nn.compact
    def __call__(self, carry, obs, first):
        x = _nature_convs(obs)
        x = nn.relu(_dense(CLEANRL_RND_TORSO)(x))
        hidden = nn.relu(_dense(self.hidden)(x))
        a = nn.relu(_dense(self.hidden, 0.01)(hidden))
        logits = _dense(self.num_actions, 0.01)(a)
        features = nn.relu(_dense(self.hidden, 0.1)(hidden)) + hidden
        v_ext = _dense(1, 0.01)(features)[..., 0]
        v_int = _dense(1, 0.01)(features)[..., 0]
        return carry, logits, v_ext, v_int


CLEANRL_RND_TORSO = 256
"""Width of the dense layer after the convolutions in CleanRL's RND agent (before the 448 one)."""


class _ResetLSTM(nn.Module):
    """An LSTM scanned over time whose state is zeroed where `first` is set."""

    hidden: int

    @nn.compact
    def __call__(self, carry, xs, first):
        cell = nn.scan(
            _ResetLSTMStep,
            variable_broadcast="params",
            split_rngs={"params": False},
            in_axes=0,
            out_axes=0,
        )(self.hidden)
        return cell(carry, (xs, first))


class _ResetLSTMStep(nn.Module):
    hidden: int

    @nn.compact
    def __call__(self, carry, inputs):
        x, first = inputs
        carry = tuple(jnp.where(first[:, None], 0.0, c) for c in carry)
        carry, y = nn.OptimizedLSTMCell(self.hidden, kernel_init=_ORTHO, recurrent_kernel_init=scaled_normal(1.0))(carry, x)
        return carry, y


class LSTMPolicy(nn.Module):
    """The paper's policy: conv 16/8s4, conv 32/4s2, fc `hidden`, LSTM `hidden`, then the heads.

    The carry (c, h), each [B, hidden], flows through the rollout and is reset at episode starts.
    """

    num_actions: int
    hidden: int = 512

    def initial_carry(self, batch: int):
        z = jnp.zeros((batch, self.hidden), jnp.float32)
        return (z, z)

    @nn.compact
    def __call__(self, carry, obs, first):
        x = _frames_or_patches(obs)
        for c, k, s in ((16, 8, 4), (32, 4, 2)):
            x = nn.relu(_conv(c, k, s)(x))
        x = x.reshape(x.shape[:-3] + (-1,))
        x = nn.relu(_dense(self.hidden)(x))
        carry, y = _ResetLSTM(self.hidden)(carry, x, first)
        return (carry,) + _Heads(self.num_actions)(y)


GRID_CHANNELS = (11, 6, 3)
"""Values of MiniGrid's three view channels: object type, colour, state."""


def grid_one_hot(obs: jnp.ndarray) -> jnp.ndarray:
    """MiniGrid views [..., 7, 7, 3] uint8 -> [..., 7 * 7 * 20] float one-hot codes of every cell."""
    parts = [jax.nn.one_hot(obs[..., i].astype(jnp.int32), n) for i, n in enumerate(GRID_CHANNELS)]
    x = jnp.concatenate(parts, axis=-1)
    return x.reshape(x.shape[:-3] + (-1,))


GRID_INPUT = 7 * 7 * sum(GRID_CHANNELS)
"""Width of the one-hot view (980): the RND input on MiniGrid."""


class GridTarget(nn.Module):
    """RND's fixed random target on MiniGrid: the normalized one-hot view [B, 980] -> two leaky-ReLU
    layers of `width` -> a linear layer to `width` features (the Atari target's conv stack + linear
    layer, with dense layers for the 7x7 view)."""

    width: int = 64

    @nn.compact
    def __call__(self, x):
        for _ in range(2):
            x = nn.leaky_relu(_dense(self.width)(x))
        return _dense(self.width)(x)


class GridPredictor(nn.Module):
    """RND's trained predictor on MiniGrid: the target's two layers + three linear layers (ReLU
    between), as `AtariPredictor` adds them to the conv stack."""

    width: int = 64

    @nn.compact
    def __call__(self, x):
        for _ in range(2):
            x = nn.leaky_relu(_dense(self.width)(x))
        for _ in range(2):
            x = nn.relu(_dense(self.width)(x))
        return _dense(self.width)(x)


class GridPolicy(_FeedForward, nn.Module):
    """MiniGrid's policy: the one-hot 7x7x3 view, two ReLU layers of `hidden`, then the heads.

    Feed-forward like `NatureCNNPolicy` (the carry is an unused [B, 1] array); obs [T, B, 7, 7, 3].
    """

    num_actions: int
    hidden: int = 64

    @nn.compact
    def __call__(self, carry, obs, first):
        x = grid_one_hot(obs)
        for _ in range(2):
            x = nn.relu(_dense(self.hidden)(x))
        return (carry,) + _Heads(self.num_actions)(x)


class GridLSTMPolicy(nn.Module):
    """MiniGrid's recurrent policy: conv + LSTM on the one-hot 7x7x3 view (`grid-lstm`).

    The main experiments' policy shape (conv layers, a dense layer of `hidden`, an LSTM of `hidden`,
    the heads), sized for a 7x7 view with the conv stack common in MiniGrid work: 2x2 convolutions of
    16 channels, a 2x2 max-pool, 2x2 convolutions of 32 and 64 (7 -> 6 -> 3 -> 2 -> 1, ReLU), on
    the 20 one-hot channels of each cell. The carry (c, h) is reset at episode starts as in
    `LSTMPolicy`; obs [T, B, 7, 7, 3].
    """

    num_actions: int
    hidden: int = 128

    def initial_carry(self, batch: int):
        z = jnp.zeros((batch, self.hidden), jnp.float32)
        return (z, z)

    @nn.compact
    def __call__(self, carry, obs, first):
        x = grid_one_hot(obs).reshape(obs.shape[:-1] + (sum(GRID_CHANNELS),))
        x = nn.relu(_conv(16, 2, 1)(x))
        lead = x.shape[:-3]
        # 2x2 max-pool by a reshape (6 -> 3): its gradient is cheaper on XLA:CPU than nn.max_pool's.
        x = x.reshape(lead + (3, 2, 3, 2, 16)).max(axis=(-4, -2))
        for c in (32, 64):
            x = nn.relu(_conv(c, 2, 1)(x))
        x = x.reshape(lead + (-1,))
        x = nn.relu(_dense(self.hidden)(x))
        carry, y = _ResetLSTM(self.hidden)(carry, x, first)
        return (carry,) + _Heads(self.num_actions)(y)


GRID_POLICIES = ("grid", "grid-lstm")
"""Policies on MiniGrid's view (the others take Atari frames)."""


# --------------------------------------------------------------------------------------------
# MinAtar: observations [..., 10, 10, C] uint8 of 0/1 (envs/minatar.py).
# --------------------------------------------------------------------------------------------


def minatar_input(obs: jnp.ndarray) -> jnp.ndarray:
    """MinAtar views [..., 10, 10, C] uint8 (0/1) -> float32 (the policies' and RND's input)."""
    return obs.astype(jnp.float32)


MINATAR_CONV = (16, 3, 1)
"""The MinAtar paper's one convolution: 16 channels, 3x3, stride 1, VALID (10x10 -> 8x8x16)."""


class MinAtarPolicy(_FeedForward, nn.Module):
    """The MinAtar paper's network (Young & Tian 2019, its DQN / actor-critic torso): one 3x3
    convolution of 16 channels, stride 1, VALID (10x10 -> 8x8x16), ReLU, flatten, a dense layer of
    `hidden` (the paper's 128), ReLU, then the heads (actor and two value heads, `_Heads`).

    Feed-forward like `NatureCNNPolicy` (the carry is an unused [B, 1] array); obs [T, B, 10, 10, C].
    Departures: the init is this project's QR-free orthogonal-scale Gaussian (`scaled_normal`, gain
    sqrt(2); heads 0.01 and 1.0) where the paper used PyTorch's defaults, and a second value head
    serves the intrinsic stream."""

    num_actions: int
    hidden: int = 128

    @nn.compact
    def __call__(self, carry, obs, first):
        x = nn.relu(_conv(*MINATAR_CONV)(minatar_input(obs)))
        x = x.reshape(x.shape[:-3] + (-1,))
        x = nn.relu(_dense(self.hidden)(x))
        return (carry,) + _Heads(self.num_actions)(x)


class MinAtarMLPPolicy(_FeedForward, nn.Module):
    """PureJaxRL's `ActorCritic` (purejaxrl/ppo.py; its MinAtar config, examples/brax_minatar.ipynb,
    sets ReLU): the flattened view, a separate actor (two dense layers of `hidden` (64), ReLU, then
    the logits) and critic (two dense layers of `hidden`, ReLU, then the value). Init: gain sqrt(2),
    the logits 0.01, the value 1.0, biases 0, as PureJaxRL's orthogonal init, drawn from this
    project's QR-free Gaussian of the same scale (`scaled_normal`). The intrinsic value head (which
    PureJaxRL has not) is a second linear output on the critic's last layer.

    Feed-forward (the carry is an unused [B, 1] array); obs [T, B, 10, 10, C]."""

    num_actions: int
    hidden: int = 64

    @nn.compact
    def __call__(self, carry, obs, first):
        x = minatar_input(obs)
        x = x.reshape(x.shape[:-3] + (-1,))
        a = x
        for _ in range(2):
            a = nn.relu(_dense(self.hidden)(a))
        logits = _dense(self.num_actions, 0.01)(a)
        c = x
        for _ in range(2):
            c = nn.relu(_dense(self.hidden)(c))
        v_ext = _dense(1, 1.0)(c)[..., 0]
        v_int = _dense(1, 1.0)(c)[..., 0]
        return carry, logits, v_ext, v_int


class MinAtarTorso(nn.Module):
    """RND's conv stack at MinAtar's size: one 3x3 convolution of `channels`, stride 1, VALID, leaky
    ReLU (RND's activation), flattened: [..., 10, 10, C] -> [..., 8 * 8 * channels]."""

    channels: int = 16

    @nn.compact
    def __call__(self, x):
        _, k, s = MINATAR_CONV
        x = nn.leaky_relu(PatchConv(self.channels, k, s)(x))
        return x.reshape(x.shape[:-3] + (-1,))


class MinAtarTarget(nn.Module):
    """RND's fixed random target on MinAtar: `MinAtarTorso` + one linear layer to `width` features
    (the Atari target's shape: conv stack + linear layer)."""

    channels: int = 16
    width: int = 128

    @nn.compact
    def __call__(self, x):
        return _dense(self.width)(MinAtarTorso(self.channels)(x))


class MinAtarPredictor(nn.Module):
    """RND's trained predictor on MinAtar: the target's torso + three linear layers of `width` (ReLU
    between), as `AtariPredictor` adds them to its conv stack."""

    channels: int = 16
    width: int = 128

    @nn.compact
    def __call__(self, x):
        x = MinAtarTorso(self.channels)(x)
        x = nn.relu(_dense(self.width)(x))
        x = nn.relu(_dense(self.width)(x))
        return _dense(self.width)(x)


MINATAR_POLICIES = ("minatar", "minatar-mlp")
"""Policies on MinAtar's view."""


def update_inputs(kind: str, obs: jnp.ndarray):
    """What the PPO update gives a `kind` policy (PPOConfig.policy) for a rollout's observations
    [T, N, ...]: the first layer's patches for the Atari policies (`frame_patches`, CPU only), the
    observations themselves otherwise. Same outputs and gradients either way."""
    return obs if kind in GRID_POLICIES + MINATAR_POLICIES else frame_patches(obs)


def make_policy(kind: str, num_actions: int, hidden: int) -> nn.Module:
    """`cnn`, `lstm` or `cleanrl-rnd` (Atari), `grid` / `grid-lstm` (MiniGrid) or `minatar` / `minatar-mlp`
    (MinAtar): PPOConfig.policy."""
    if kind == "minatar":
        return MinAtarPolicy(num_actions, hidden)
    if kind == "minatar-mlp":
        return MinAtarMLPPolicy(num_actions, hidden)
    if kind == "cnn":
        return NatureCNNPolicy(num_actions, hidden)
    if kind == "lstm":
        return LSTMPolicy(num_actions, hidden)
    if kind == "cleanrl-rnd":
        return CleanRLRNDPolicy(num_actions, hidden)
    if kind == "grid":
        return GridPolicy(num_actions, hidden)
    if kind == "grid-lstm":
        return GridLSTMPolicy(num_actions, hidden)
    raise ValueError(f"unknown policy {kind!r}; choose cnn, lstm, cleanrl-rnd, grid, grid-lstm, minatar or "
                     "minatar-mlp.")
