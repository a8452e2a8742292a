"""Nets: the patch convolution and the RND nets built on it equal flax's convolution; the Atari
policies give the same outputs and gradients on the update's first-layer patches as on frames; the
MiniGrid conv + LSTM policy resets at episode starts."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from farc_jax import nets


# ----------------------------------------------------------------------------------------------
# Nets: PatchConv is a convolution
# ----------------------------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("h, c, o, k, s", [(84, 4, 16, 8, 4), (20, 16, 32, 4, 2), (9, 8, 8, 3, 1)])
def test_patch_conv_equals_flax_conv(h, c, o, k, s):
    import flax.linen as nn

    from farc_jax.nets import PatchConv

    x = jax.random.normal(jax.random.PRNGKey(1), (2, 3, h, h, c))
    conv = nn.Conv(o, (k, k), (s, s), padding="VALID")
    params = conv.init(jax.random.PRNGKey(0), x)
    params = {"params": {"kernel": params["params"]["kernel"], "bias": jax.random.normal(jax.random.PRNGKey(2), (o,))}}
    np.testing.assert_allclose(PatchConv(o, k, s).apply(params, x), conv.apply(params, x), rtol=1e-4, atol=1e-4)
    # ... and so is its gradient, for the kernel and the input (block_conv for k >= 2 s, else patches).
    g = jax.random.normal(jax.random.PRNGKey(3), conv.apply(params, x).shape)
    grads = [jax.grad(lambda p, x: jnp.sum(net.apply(p, x) * g), argnums=(0, 1))(params, x) for net in (PatchConv(o, k, s), conv)]
    for a, b in zip(jax.tree.leaves(grads[0]), jax.tree.leaves(grads[1])):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)


@pytest.mark.slow
def test_patch_conv_accelerator_path_gives_the_same_result(monkeypatch):
    from farc_jax.nets import PatchConv

    x = jax.random.normal(jax.random.PRNGKey(1), (2, 5, 84, 84, 4))
    conv = PatchConv(16, 8, 4)
    params = conv.init(jax.random.PRNGKey(0), x)
    y_cpu = conv.apply(params, x)
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    np.testing.assert_allclose(conv.apply(params, x), y_cpu, rtol=1e-4, atol=1e-4)


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["cnn", "lstm"])
def test_policy_on_update_inputs_equals_policy_on_frames(kind):
    """The PPO update gives the Atari policies their first layer's patches (`nets.update_inputs`):
    the outputs and every parameter's gradient are those of the policy on the frames."""
    rng = np.random.default_rng(0)
    obs = jnp.asarray(rng.integers(0, 256, (5, 3, 4, 84, 84), dtype=np.uint8))
    first = jnp.asarray(rng.random((5, 3)) < 0.2)
    policy = nets.make_policy(kind, 6, 32)
    carry = policy.initial_carry(3)
    params = policy.init(jax.random.PRNGKey(0), carry, obs, first)
    inputs = nets.update_inputs(kind, obs)
    assert isinstance(inputs, nets.FramePatches) and inputs.patches.dtype == jnp.uint8
    assert inputs.patches.shape == (5, 3, 20, 20, 8 * 8 * 4)

    def loss(p, o):
        _, logits, v_ext, v_int = policy.apply(p, carry, o, first)
        return jnp.sum(jnp.sin(logits)) + jnp.sum(v_ext**2) + jnp.sum(v_int)

    for a, b in zip(jax.tree.leaves(policy.apply(params, carry, obs, first)),
                    jax.tree.leaves(policy.apply(params, carry, inputs, first))):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    for a, b in zip(jax.tree.leaves(jax.grad(loss)(params, obs)), jax.tree.leaves(jax.grad(loss)(params, inputs))):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)


def test_update_inputs_leave_other_observations_and_accelerators_alone(monkeypatch):
    grid = jnp.zeros((2, 3, 7, 7, 3), jnp.uint8)
    assert nets.update_inputs("grid-lstm", grid) is grid
    frames = jnp.zeros((2, 3, 4, 84, 84), jnp.uint8)
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    assert nets.update_inputs("cnn", frames) is frames


@pytest.mark.slow
def test_patch_matmul_gradients_equal_autodiff_of_the_product():
    p = jax.random.normal(jax.random.PRNGKey(0), (2, 7, 5, 12))
    w = jax.random.normal(jax.random.PRNGKey(1), (12, 3))
    g = jax.random.normal(jax.random.PRNGKey(2), (2, 7, 5, 3))
    ours = jax.grad(lambda p, w: jnp.sum(nets.patch_matmul(p, w) * g), argnums=(0, 1))(p, w)
    ref = jax.grad(lambda p, w: jnp.sum((p @ w) * g), argnums=(0, 1))(p, w)
    np.testing.assert_allclose(nets.patch_matmul(p, w), p @ w, rtol=1e-6)
    for a, b in zip(ours, ref):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)


class _ConvTorso(nn.Module):
    """RND's conv stack written with flax's own convolution: the reference for `nets.AtariTorso`."""

    channels: tuple = (32, 64, 64)

    @nn.compact
    def __call__(self, x):
        for c, (k, s) in zip(self.channels, ((8, 4), (4, 2), (3, 1))):
            x = nn.leaky_relu(nn.Conv(c, (k, k), (s, s), padding="VALID")(x))
        return x.reshape(x.shape[:-3] + (-1,))


class _ConvPredictor(nn.Module):
    channels: tuple = (4, 8, 8)
    width: int = 16

    @nn.compact
    def __call__(self, x):
        x = _ConvTorso(self.channels)(x)
        x = nn.relu(nn.Dense(self.width)(x))
        x = nn.relu(nn.Dense(self.width)(x))
        return nn.Dense(self.width)(x)


class _ConvTarget(nn.Module):
    channels: tuple = (4, 8, 8)
    width: int = 16

    @nn.compact
    def __call__(self, x):
        return nn.Dense(self.width)(_ConvTorso(self.channels)(x))


@pytest.mark.slow
def test_rnd_nets_equal_the_same_nets_with_flax_convolutions():
    """AtariPredictor and AtariTarget (PatchConv on the CPU) compute what the same architecture built
    from `nn.Conv` computes with the same parameters."""
    x = jax.random.normal(jax.random.PRNGKey(0), (3, 84, 84, 1))
    for ours, ref, seed in ((nets.AtariPredictor((4, 8, 8), 16), _ConvPredictor(), 1),
                            (nets.AtariTarget((4, 8, 8), 16), _ConvTarget(), 2)):
        p = ref.init(jax.random.PRNGKey(seed), x)["params"]
        torso = {f"PatchConv_{i}": p["_ConvTorso_0"][f"Conv_{i}"] for i in range(3)}
        q = {"PatchAtariTorso_0": torso, **{k: v for k, v in p.items() if k != "_ConvTorso_0"}}
        np.testing.assert_allclose(ours.apply({"params": q}, x), ref.apply({"params": p}, x), rtol=1e-4, atol=1e-4)


@pytest.mark.slow
def test_grid_lstm_policy_resets_at_episode_starts_and_steps_like_a_sequence():
    """`grid-lstm` over a sequence equals stepping it one observation at a time (the rollout's
    calls), and where `first` is set its output equals a fresh start from a zero carry."""
    pol = nets.make_policy("grid-lstm", 7, 16)
    rng = np.random.default_rng(0)
    T, B = 6, 3
    obs = jnp.asarray(rng.integers(0, 3, (T, B, 7, 7, 3)), jnp.uint8)
    first = jnp.asarray(rng.random((T, B)) < 0.3).at[0].set(True)
    carry0 = pol.initial_carry(B)
    params = pol.init(jax.random.PRNGKey(0), carry0, obs, first)
    apply = jax.jit(pol.apply)
    _, logits, v_ext, v_int = apply(params, carry0, obs, first)
    assert logits.shape == (T, B, 7) and v_ext.shape == v_int.shape == (T, B)
    carry = jax.tree_util.tree_map(lambda z: z + 5.0, carry0)  # junk: reset by first[0]
    for t in range(T):
        carry, lt, _, _ = apply(params, carry, obs[t:t + 1], first[t:t + 1])
        np.testing.assert_allclose(lt[0], logits[t], rtol=1e-5, atol=1e-6)
        for b in np.flatnonzero(np.asarray(first[t])):
            _, fresh, _, _ = apply(params, pol.initial_carry(1), obs[t:t + 1, b:b + 1], first[t:t + 1, b:b + 1])
            np.testing.assert_allclose(fresh[0, 0], logits[t, b], rtol=1e-5, atol=1e-6)
    # The output depends on the past: without resets, step 1 differs from a fresh start.
    _, no_reset, _, _ = apply(params, carry0, obs, jnp.zeros_like(first).at[0].set(True))
    _, fresh1, _, _ = apply(params, carry0, obs[1:2], jnp.ones((1, B), bool))
    assert not np.allclose(no_reset[1], fresh1[0], atol=1e-4)
