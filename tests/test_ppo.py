import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from farc_jax import ppo
from farc_jax.config import PPOConfig
from np_reference import gae_loop


@pytest.mark.parametrize("gamma, lam", [(0.99, 0.95), (0.9, 1.0), (0.5, 0.0)])
def test_gae_scan_equals_plain_loop(gamma, lam):
    rng = np.random.default_rng(0)
    T, N = 17, 5
    rewards = rng.normal(size=(T, N)).astype(np.float32)
    values = rng.normal(size=(T, N)).astype(np.float32)
    last = rng.normal(size=N).astype(np.float32)
    dones = rng.random((T, N)) < 0.2
    adv, ret = ppo.gae(jnp.asarray(rewards), jnp.asarray(values), jnp.asarray(last), jnp.asarray(dones), gamma, lam)
    adv_ref, ret_ref = gae_loop(rewards, values, last, dones, gamma, lam)
    np.testing.assert_allclose(np.asarray(adv), adv_ref, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(ret), ret_ref, rtol=1e-5, atol=1e-5)


def test_gae_cuts_at_done():
    # One env, done at t=0: the advantage at t=0 is r0 - v0, whatever follows.
    r = jnp.array([[1.0], [5.0]])
    v = jnp.array([[0.5], [2.0]])
    adv, _ = ppo.gae(r, v, jnp.array([10.0]), jnp.array([[True], [False]]), 0.9, 0.8)
    assert float(adv[0, 0]) == pytest.approx(0.5)
    assert float(adv[1, 0]) == pytest.approx(5.0 + 0.9 * 10.0 - 2.0)


def test_ppo_loss_hand_computed():
    """Two samples, two actions, no advantage normalization: every term by hand."""
    cfg = PPOConfig(clip_eps=0.2, vf_coef=0.5, ent_coef=0.01, norm_adv=False)
    logits = jnp.array([[0.0, math.log(3.0)], [0.0, 0.0]])  # p = (1/4, 3/4) and (1/2, 1/2)
    actions = jnp.array([1, 0])
    # Old probabilities of the taken actions: 1/2 and 1/4 -> ratios 1.5 and 2.0.
    logp_old = jnp.log(jnp.array([0.5, 0.25]))
    adv = jnp.array([1.0, -1.0])
    v_ext, ret_ext = jnp.array([1.0, 2.0]), jnp.array([0.0, 0.0])
    v_int, ret_int = jnp.array([0.0, 1.0]), jnp.array([1.0, 1.0])
    valid = jnp.array([True, True])
    loss, aux = ppo.loss_terms(logits, v_ext, v_int, actions, logp_old, adv, ret_ext, ret_int, valid, cfg, True)
    # Policy: sample 0 ratio 1.5, A=+1 -> max(-1.5, -1.2) = -1.2; sample 1 ratio 2, A=-1 -> max(2, 1.2) = 2.
    policy = (-1.2 + 2.0) / 2
    v_ext_loss = 0.5 * (1.0 + 4.0) / 2
    v_int_loss = 0.5 * (1.0 + 0.0) / 2
    h0 = -(0.25 * math.log(0.25) + 0.75 * math.log(0.75))
    h1 = math.log(2.0)
    entropy = (h0 + h1) / 2
    expected = policy + 0.5 * (v_ext_loss + v_int_loss) - 0.01 * entropy
    assert float(aux.policy_loss) == pytest.approx(policy, rel=1e-6)
    assert float(aux.value_loss_ext) == pytest.approx(v_ext_loss, rel=1e-6)
    assert float(aux.value_loss_int) == pytest.approx(v_int_loss, rel=1e-6)
    assert float(aux.entropy) == pytest.approx(entropy, rel=1e-6)
    assert float(loss) == pytest.approx(expected, rel=1e-6)
    assert float(aux.clip_frac) == pytest.approx(1.0)
    kl = ((1.5 - 1) - math.log(1.5) + (2.0 - 1) - math.log(2.0)) / 2
    assert float(aux.approx_kl) == pytest.approx(kl, rel=1e-5)


def test_ppo_loss_leaves_invalid_steps_out_of_the_policy_terms():
    cfg = PPOConfig(norm_adv=False)
    logits = jnp.zeros((3, 2))
    actions = jnp.array([0, 1, 0])
    logp_old = jnp.log(jnp.full(3, 0.5))
    adv = jnp.array([1.0, 2.0, 1000.0])
    z = jnp.zeros(3)
    _, full = ppo.loss_terms(logits, z, z, actions, logp_old, adv, z, z, jnp.array([1, 1, 0]), cfg, True)
    _, two = ppo.loss_terms(logits[:2], z[:2], z[:2], actions[:2], logp_old[:2], adv[:2], z[:2], z[:2], jnp.ones(2), cfg, True)
    assert float(full.policy_loss) == pytest.approx(float(two.policy_loss))
    assert float(full.policy_loss) == pytest.approx(-1.5)


def test_update_keeps_whole_envs_with_their_carry():
    """Minibatches are whole envs: the carry handed to the net belongs to the envs of the batch.

    The fake net's extrinsic value is obs - carry (env id minus env id), so the value loss is zero
    exactly when obs columns and carries stay paired under the epoch permutations."""
    T, N = 6, 8
    cfg = PPOConfig(num_epochs=3, num_minibatches=4, norm_adv=False)
    ids = jnp.arange(N, dtype=jnp.float32)

    def apply_fn(params, carry, obs, first):
        logits = jnp.broadcast_to(params["w"], obs.shape + (2,))
        v_ext = obs - carry[None, :]
        return carry, logits, v_ext, jnp.zeros_like(obs)

    batch = ppo.Batch(
        obs=jnp.broadcast_to(ids, (T, N)),
        first=jnp.zeros((T, N), bool),
        actions=jnp.zeros((T, N), jnp.int32),
        logp=jnp.full((T, N), jnp.log(0.5)),
        advantages=jnp.ones((T, N)),
        ret_ext=jnp.zeros((T, N)),
        ret_int=jnp.zeros((T, N)),
        valid=jnp.ones((T, N), bool),
        carry=ids,
    )
    params = {"w": jnp.zeros(2)}
    opt = optax.sgd(0.1)
    new, _, aux = ppo.update(params, opt.init(params), batch, jax.random.PRNGKey(0), apply_fn, opt, cfg, True)
    assert float(aux.value_loss_ext) == 0.0
    # Positive advantages on action 0 push its logit up.
    assert float(new["w"][0]) > float(new["w"][1])


@pytest.mark.slow
def test_update_on_first_layer_patches_equals_update_on_frames():
    """The trainer gives the update `nets.update_inputs(policy, frames)` (the first layer's patches
    of the whole rollout): whole epochs of minibatches then reach the same params as on frames."""
    from farc_jax import nets

    T, N = 4, 4
    rng = np.random.default_rng(0)
    obs = jnp.asarray(rng.integers(0, 256, (T, N, 4, 84, 84), dtype=np.uint8))
    policy = nets.make_policy("cnn", 3, 16)
    cfg = PPOConfig(num_epochs=2, num_minibatches=2)
    carry = policy.initial_carry(N)
    first = jnp.zeros((T, N), bool)
    params = policy.init(jax.random.PRNGKey(0), carry, obs, first)
    opt = ppo.make_optimizer(1e-3, 0.5)

    def batch(o):
        return ppo.Batch(obs=o, first=first, actions=jnp.asarray(rng.integers(0, 3, (T, N))), logp=jnp.full((T, N), -1.1),
                         advantages=jnp.asarray(np.linspace(-1, 1, T * N).reshape(T, N), jnp.float32),
                         ret_ext=jnp.ones((T, N)), ret_int=jnp.zeros((T, N)), valid=jnp.ones((T, N), bool), carry=carry)

    rng = np.random.default_rng(1)
    on_frames = batch(obs)
    rng = np.random.default_rng(1)
    on_patches = batch(nets.update_inputs("cnn", obs))
    assert isinstance(on_patches.obs, nets.FramePatches)
    outs = [ppo.update(params, opt.init(params), b, jax.random.PRNGKey(3), policy.apply, opt, cfg, True)[0]
            for b in (on_frames, on_patches)]
    for a, b in zip(jax.tree.leaves(outs[0]), jax.tree.leaves(outs[1])):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    # The update did move the params (the comparison is not between two untouched copies).
    assert max(float(jnp.abs(a - b).max()) for a, b in zip(jax.tree.leaves(outs[0]), jax.tree.leaves(params))) > 1e-4


def test_annealed_rate_is_cleanrl_s_per_iteration_rule():
    """`lr_anneal_frames`: the step Adam takes under a constant gradient is the rate itself, so the
    steps of 5 iterations x 3 updates equal CleanRL's `frac * lr`, frac = 1 - (iteration - 1) / I,
    with I = anneal frames // frames per iteration (here 40 // 10 = 4); past I the rate is 0."""
    p = PPOConfig(lr=0.5, lr_anneal_frames=40, num_epochs=3, num_minibatches=1, max_grad_norm=0.0)
    opt = ppo.policy_optimizer(p, frames_per_iteration=10)
    x, state, steps = jnp.zeros(()), None, []
    state = opt.init(x)
    for _ in range(5 * 3):
        upd, state = opt.update(jnp.ones(()), state, x)
        steps.append(-float(upd))
        x = optax.apply_updates(x, upd)
    want = [0.5 * max(0.0, 1.0 - (it - 1) / 4) for it in range(1, 6) for _ in range(3)]
    np.testing.assert_allclose(steps, want, rtol=1e-4, atol=1e-6)
    # The default keeps the rate constant.
    const = ppo.policy_optimizer(PPOConfig(lr=0.5, max_grad_norm=0.0), frames_per_iteration=10)
    s = const.init(x)
    for _ in range(12):
        upd, s = const.update(jnp.ones(()), s, x)
    assert -float(upd) == pytest.approx(0.5, rel=1e-4)


def test_clipped_value_loss_is_cleanrl_s():
    """`clip_vloss`: 0.5 * mean(max((v - R)^2, (v_old + clip(v - v_old, -eps, eps) - R)^2)), against a
    NumPy transcription of CleanRL's; without the option the plain squared error."""
    rng = np.random.default_rng(0)
    n = 64
    v, v_old, ret = (rng.normal(size=n).astype(np.float32) for _ in range(3))
    eps = 0.1
    ref = 0.5 * np.mean(np.maximum((v - ret) ** 2, (v_old + np.clip(v - v_old, -eps, eps) - ret) ** 2))
    z, ones = jnp.zeros(n), jnp.ones(n, bool)
    args = (jnp.zeros((n, 3)), jnp.asarray(v), jnp.asarray(v), jnp.zeros(n, jnp.int32), z, z, jnp.asarray(ret),
            jnp.asarray(ret), ones)
    _, clipped = ppo.loss_terms(*args, PPOConfig(clip_eps=eps, clip_vloss=True), True, jnp.asarray(v_old), jnp.asarray(v_old))
    _, plain = ppo.loss_terms(*args, PPOConfig(clip_eps=eps), True)
    assert float(clipped.value_loss_ext) == pytest.approx(ref, rel=1e-5)
    assert float(clipped.value_loss_int) == pytest.approx(ref, rel=1e-5)
    assert float(plain.value_loss_ext) == pytest.approx(0.5 * np.mean((v - ret) ** 2), rel=1e-5)
    assert float(clipped.value_loss_ext) > float(plain.value_loss_ext)
    with pytest.raises(ValueError, match="rollout's values"):
        ppo.loss_terms(*args, PPOConfig(clip_vloss=True), True)


def test_sample_minibatches_draw_across_time_and_envs():
    """`minibatch` samples: the rollout becomes one step of T * N samples (sample t * N + n is env n's
    step t, the carry tiled), and a minibatch then holds samples of many envs and steps, where an
    envs minibatch holds whole envs."""
    T, N = 6, 4
    tn = jnp.arange(T * N).reshape(T, N)
    b = ppo.Batch(obs=tn, first=tn, actions=tn, logp=tn, advantages=tn, ret_ext=tn, ret_int=tn, valid=tn,
                  carry=jnp.arange(N)[:, None] * 10, v_ext=tn, v_int=None)
    s = ppo.samples_batch(b)
    assert s.obs.shape == (1, T * N) and np.array_equal(np.asarray(s.obs[0]), np.arange(T * N))
    assert s.v_int is None and np.array_equal(np.asarray(s.carry[:, 0]), np.tile(np.arange(N) * 10, T))

    seen = {}
    for how in ("envs", "samples"):
        cfg = PPOConfig(num_epochs=1, num_minibatches=2, minibatch=how, norm_adv=False)
        got = []

        def apply_fn(params, carry, obs, first):
            got.append(obs)  # traced: the minibatch's shape, and its ids through a host callback below
            jax.debug.callback(lambda o: seen.setdefault(how, []).append(np.asarray(o)), obs)
            return carry, jnp.zeros(obs.shape + (2,)) + params["w"], jnp.zeros(obs.shape), jnp.zeros(obs.shape)

        params = {"w": jnp.zeros(2)}
        opt = optax.sgd(0.1)
        ppo.update(params, opt.init(params), b._replace(v_ext=None), jax.random.PRNGKey(0), apply_fn, opt, cfg, True)
        jax.effects_barrier()
        assert got[0].shape == ((T, N // 2) if how == "envs" else (1, T * N // 2))
    envs_ids = [np.unique(m % N) for m in seen["envs"]]
    assert all(len(e) == N // 2 for e in envs_ids)  # whole envs: 2 envs, every step
    sample_ids = np.concatenate([m.ravel() for m in seen["samples"]])
    assert sorted(sample_ids.tolist()) == list(range(T * N))  # every sample once per epoch
    assert all(len(np.unique(m % N)) == N and len(np.unique(m // N)) > 1 for m in seen["samples"])
