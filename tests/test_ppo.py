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
