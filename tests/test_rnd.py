import jax
import jax.numpy as jnp
import numpy as np

from farc_jax import nets, rnd


def test_mlp_shapes():
    x = jnp.ones((5, 32))
    t = nets.MLPTarget(hidden=16, features=8)
    p = t.init(jax.random.PRNGKey(0), x)
    assert t.apply(p, x).shape == (5, 8)


def test_atari_target_and_predictor_shapes_and_param_count():
    x = jnp.zeros((2, 84, 84, 1))
    target, pred = nets.AtariTarget(), nets.AtariPredictor()
    tp = target.init(jax.random.PRNGKey(0), x)
    pp = pred.init(jax.random.PRNGKey(1), x)
    assert target.apply(tp, x).shape == (2, 512)
    assert pred.apply(pp, x).shape == (2, 512)
    n_pred = sum(v.size for v in jax.tree.leaves(pp))
    # 3 convs (32/64/64) on 84x84 leave 7x7x64 = 3136 features; then 3136x512 + 2 x 512x512.
    convs = (8 * 8 * 1 * 32 + 32) + (4 * 4 * 32 * 64 + 64) + (3 * 3 * 64 * 64 + 64)
    assert n_pred == convs + 3136 * 512 + 512 + 2 * (512 * 512 + 512)


def test_rnd_input_takes_last_frame_channels_last():
    frames = jnp.arange(2 * 4 * 84 * 84, dtype=jnp.uint8).reshape(2, 4, 84, 84)
    x = nets.rnd_input(frames)
    assert x.shape == (2, 84, 84, 1)
    np.testing.assert_array_equal(x[..., 0], frames[:, -1].astype(jnp.float32))


def test_prediction_error_and_loss_by_hand():
    t = jnp.array([[1.0, 2.0], [0.0, 0.0]])
    p = jnp.array([[0.0, 0.0], [1.0, 1.0]])
    np.testing.assert_allclose(rnd.prediction_error(t, p), [2.5, 1.0])
    np.testing.assert_allclose(rnd.predictor_loss(t, p), (2.5 + 1.0) / 2)
    np.testing.assert_allclose(rnd.predictor_loss(t, p, jnp.array([0.0, 1.0])), 1.0)
    np.testing.assert_allclose(rnd.predictor_loss(t, p, jnp.zeros(2)), 0.0)


def test_predictor_loss_gradient_only_reaches_predictor():
    t = jnp.ones((3, 4))
    g_t, g_p = jax.grad(lambda a, b: rnd.predictor_loss(a, b), argnums=(0, 1))(t, jnp.zeros((3, 4)))
    assert float(jnp.abs(g_t).sum()) == 0.0
    assert float(jnp.abs(g_p).sum()) > 0.0


def test_sample_mask_share():
    m = rnd.sample_mask(jax.random.PRNGKey(0), (10000,), 0.25)
    assert abs(float(m.mean()) - 0.25) < 0.02


def test_orthogonal_kernels_are_orthogonal_with_gain():
    params = nets.MLPTarget(hidden=16, features=8).init(jax.random.PRNGKey(0), jnp.ones((1, 32)))
    ortho = nets.orthogonal_kernels(params, seed=0, gain=2.0)
    for layer, (fan_in, fan_out) in (("Dense_0", (32, 16)), ("Dense_1", (16, 8))):
        k = np.asarray(ortho["params"][layer]["kernel"])
        assert k.shape == (fan_in, fan_out)
        np.testing.assert_allclose(k.T @ k, 4.0 * np.eye(fan_out), atol=1e-5)
        np.testing.assert_array_equal(ortho["params"][layer]["bias"], params["params"][layer]["bias"])
    again = nets.orthogonal_kernels(params, seed=0, gain=2.0)
    np.testing.assert_array_equal(again["params"]["Dense_0"]["kernel"], ortho["params"]["Dense_0"]["kernel"])
