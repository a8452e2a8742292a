import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from farc_jax import curiosity, nets, rnd
from farc_jax.config import replace
from farc_jax.presets import preset


def test_mlp_shapes():
    x = jnp.ones((5, 32))
    t = nets.MLPTarget(hidden=16, features=8)
    p = t.init(jax.random.PRNGKey(0), x)
    assert t.apply(p, x).shape == (5, 8)


@pytest.mark.slow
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


@pytest.mark.parametrize("count, share", [(256, 0.25), (10, 0.25), (3, 0.1), (7, 1.0), (33, 0.5)])
def test_sample_indices_are_distinct_in_range_and_of_static_size(count, share):
    k = rnd.sample_count(count, share)
    assert k == max(1, round(share * count))
    draw = jax.jit(rnd.sample_indices, static_argnums=(1, 2))
    for seed in range(3):
        idx = np.asarray(draw(jax.random.PRNGKey(seed), count, share))
        assert idx.shape == (k,) and idx.dtype == np.int32
        assert len(np.unique(idx)) == k
        assert idx.min() >= 0 and idx.max() < count


def test_sample_indices_pick_every_sample_equally_often():
    count, share, draws = 20, 0.25, 4000
    idx = jax.vmap(lambda k: rnd.sample_indices(k, count, share))(jax.random.split(jax.random.PRNGKey(0), draws))
    freq = np.bincount(np.asarray(idx).ravel(), minlength=count) / draws
    np.testing.assert_allclose(freq, 5 / 20, atol=0.03)  # k / count, binomial sd ~0.007


# ----------------------------------------------------------------------------------------------
# RND's predictor update on a static-size subset equals the masked full-batch update
# ----------------------------------------------------------------------------------------------


def _rnd_setup():
    cfg = replace(preset("test"), method="rnd")
    cur = curiosity.RNDCuriosity(cfg, (4, 84, 84))
    T, N = cfg.rollout_len, cfg.env.num_envs
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=(T, N, 84, 84, 1)), jnp.float32)
    phi = jnp.asarray(rng.normal(size=(T, N, cfg.rnd.width)), jnp.float32)
    return cfg, cur, x, phi


def _rnd_state(cur, seed):
    """A predictor state with random params made on the host (compiling the nets' init takes seconds)."""
    shapes = jax.eval_shape(lambda k: cur.init(k, None, None, None), jax.random.PRNGKey(0))
    rng = np.random.default_rng(seed)
    params = jax.tree.map(lambda s: jnp.asarray(0.1 * rng.normal(size=s.shape), s.dtype), shapes.params)
    return shapes.replace(params=params, opt_state=cur.spec.optimizer.init(params), rew_rms=None)


def _masked_full_loss(cur, params, x, phi, ids, rows):
    """RND's loss over ALL T x len(ids) samples of the minibatch, masked by the indicator of `rows`."""
    T, N = x.shape[:2]
    mask = jnp.zeros(T * N).at[rows].set(1.0).reshape(T, N)[:, ids]
    xb, fb = x[:, ids], phi[:, ids]
    pred = cur.spec.apply(params, xb.reshape((-1,) + xb.shape[2:]))
    return rnd.predictor_loss(fb.reshape(-1, fb.shape[-1]), pred, mask.reshape(-1))


def test_rnd_subset_gradient_equals_masked_full_batch_gradient():
    cfg, cur, x, phi = _rnd_setup()
    T, N = x.shape[:2]
    params = _rnd_state(cur, 1).params
    ids = jnp.array([3, 1], jnp.int32)
    rows = curiosity.minibatch_rows(jax.random.PRNGKey(2), T, N, ids, cfg.rnd.sample_share)
    r = np.asarray(rows)
    assert r.shape == (rnd.sample_count(T * 2, cfg.rnd.sample_share),)
    assert len(np.unique(r)) == len(r) and set((r % N).tolist()) <= {1, 3}
    flat = x.reshape((T * N,) + x.shape[2:]), phi.reshape(T * N, -1)
    subset = jax.jit(jax.value_and_grad(lambda p, r: curiosity.rnd_subset_loss(cur.spec.apply, p, *flat, r)))
    full = jax.jit(jax.value_and_grad(lambda p, r: _masked_full_loss(cur, p, x, phi, ids, r)))
    loss_s, g_s = subset(params, rows)
    loss_f, g_f = full(params, rows)
    np.testing.assert_allclose(float(loss_s), float(loss_f), rtol=1e-5)
    for a, b in zip(jax.tree.leaves(g_s), jax.tree.leaves(g_f)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-7)


@pytest.mark.slow
def test_rnd_learn_equals_masked_full_batch_updates():
    """RNDCuriosity.learn (epochs x minibatches, subset gathers) against a plain loop of Adam steps on
    the masked full-batch loss, with the same env permutations and the same selected samples."""
    cfg, cur, x, phi = _rnd_setup()
    T, N = x.shape[:2]
    state = _rnd_state(cur, 1)
    key = jax.random.PRNGKey(5)
    new, metrics = jax.jit(cur.learn)(state, x, phi, None, key)
    # The same draws learn makes (documented order: split into permutation and row keys).
    k_perm, k_rows = jax.random.split(key)
    idx = curiosity.minibatch_envs(k_perm, N, cfg)
    keys = jax.random.split(k_rows, idx.shape[0])

    @jax.jit
    def reference_step(p, o, ids, k):
        rows = curiosity.minibatch_rows(k, T, N, ids, cfg.rnd.sample_share)
        loss, g = jax.value_and_grad(lambda q: _masked_full_loss(cur, q, x, phi, ids, rows))(p)
        upd, o = cur.spec.optimizer.update(g, o, p)
        return optax.apply_updates(p, upd), o, loss

    p, o, losses = state.params, state.opt_state, []
    for ids, k in zip(idx, keys):
        p, o, loss = reference_step(p, o, ids, k)
        losses.append(float(loss))
    np.testing.assert_allclose(float(metrics["predictor_loss"]), np.mean(losses), rtol=1e-5)
    for a, b in zip(jax.tree.leaves(new.params), jax.tree.leaves(p)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-6)
