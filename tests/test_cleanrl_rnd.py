"""The `cleanrl-rnd` preset and the options it added: CleanRL's RND agent (`nets.CleanRLRNDPolicy`),
the intrinsic head left unclipped (`ppo.clip_vloss_int`), CleanRL's masked forward loss
(`rnd.masked_loss`) and the predictor trained inside the PPO update with the policy's optimizer
(`ppo.joint_update`, `rnd.joint_optimizer`). References are NumPy or plain optax transcriptions of
what CleanRL's `ppo_rnd_envpool.py` computes."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from farc_jax import nets, ppo, rnd
from farc_jax.config import PPOConfig, RNDConfig, ConfigError, replace
from farc_jax.presets import preset


# ---- the policy --------------------------------------------------------------------------------


def _policy_and_params(num_actions=5, hidden=448, batch=(2, 3)):
    rng = np.random.default_rng(0)
    obs = jnp.asarray(rng.integers(0, 256, batch + (4, 84, 84), dtype=np.uint8))
    first = jnp.zeros(batch, bool)
    policy = nets.make_policy("cleanrl-rnd", num_actions, hidden)
    carry = policy.initial_carry(batch[1])
    params = policy.init(jax.random.PRNGKey(0), carry, obs, first)
    return policy, params, carry, obs, first


def test_cleanrl_rnd_policy_has_cleanrl_s_layers_and_init_scales():
    """Convs 32/64/64, dense 3136 -> 256 -> 448, actor 448 -> 448 -> A, extra 448 -> 448, value heads
    448 -> 1; every kernel's std is CleanRL's gain over sqrt(fan_in) (biases 0)."""
    policy, params, *_ = _policy_and_params(num_actions=18)
    p = params["params"]
    shapes = {k: v["kernel"].shape for k, v in p.items()}
    assert shapes == {
        "PatchConv_0": (8, 8, 4, 32), "PatchConv_1": (4, 4, 32, 64), "PatchConv_2": (3, 3, 64, 64),
        "Dense_0": (3136, 256), "Dense_1": (256, 448),  # torso
        "Dense_2": (448, 448), "Dense_3": (448, 18),  # actor
        "Dense_4": (448, 448),  # extra layer
        "Dense_5": (448, 1), "Dense_6": (448, 1),  # value heads ext, int
    }
    gains = {"Dense_0": np.sqrt(2), "Dense_1": np.sqrt(2), "Dense_2": 0.01, "Dense_3": 0.01, "Dense_4": 0.1}
    for name, gain in gains.items():
        k = np.asarray(p[name]["kernel"])
        assert np.std(k) == pytest.approx(gain / np.sqrt(k.shape[0]), rel=0.1), name
        assert not np.any(np.asarray(p[name]["bias"]))
    for name in ("Dense_5", "Dense_6"):  # 448 draws of one column: a looser check
        assert np.std(np.asarray(p[name]["kernel"])) == pytest.approx(0.01 / np.sqrt(448), rel=0.25)


def test_cleanrl_rnd_policy_heads_are_cleanrl_s_agent():
    """From the torso's 448 output h (captured): logits = W3 relu(W2 h) (+ biases), each value head
    w . (relu(W4 h) + h) + b, in NumPy; the carry passes through. Biases are set non-zero."""
    policy, params, carry, obs, first = _policy_and_params(num_actions=5, hidden=16)
    rng = np.random.default_rng(1)
    params = jax.tree_util.tree_map_with_path(
        lambda path, x: x + 0.1 * rng.normal(size=x.shape).astype(np.float32) if path[-1].key == "bias" else x, params)
    (c, logits, v_ext, v_int), inter = policy.apply(params, carry, obs, first, capture_intermediates=True)
    assert c is carry and logits.shape == (2, 3, 5) and v_ext.shape == v_int.shape == (2, 3)
    p = jax.tree.map(np.asarray, params["params"])
    h = np.maximum(np.asarray(inter["intermediates"]["Dense_1"]["__call__"][0]), 0.0)

    def dense(name, x):
        return x @ p[name]["kernel"] + p[name]["bias"]

    relu = lambda x: np.maximum(x, 0.0)  # noqa: E731
    np.testing.assert_allclose(logits, dense("Dense_3", relu(dense("Dense_2", h))), rtol=1e-4, atol=1e-6)
    feats = relu(dense("Dense_4", h)) + h
    np.testing.assert_allclose(v_ext, dense("Dense_5", feats)[..., 0], rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(v_int, dense("Dense_6", feats)[..., 0], rtol=1e-4, atol=1e-6)


@pytest.mark.slow
def test_cleanrl_rnd_policy_on_update_inputs_equals_policy_on_frames():
    """The PPO update's first-layer patches (`nets.update_inputs`, CPU) give the outputs of the frames."""
    policy, params, carry, obs, first = _policy_and_params(num_actions=6, hidden=32)
    inputs = nets.update_inputs("cleanrl-rnd", obs)
    assert isinstance(inputs, nets.FramePatches)
    for a, b in zip(jax.tree.leaves(policy.apply(params, carry, obs, first)),
                    jax.tree.leaves(policy.apply(params, carry, inputs, first))):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


# ---- the intrinsic head unclipped ----------------------------------------------------------------


def test_clip_vloss_int_false_clips_the_extrinsic_head_alone():
    """CleanRL's RND value loss: the extrinsic head 0.5 * mean(max(unclipped, clipped)), the intrinsic
    head 0.5 * mean((v - R)^2); the default (clip_vloss_int True) clips both."""
    rng = np.random.default_rng(0)
    n, eps = 64, 0.1
    v, v_old, ret, vi, vi_old, ret_i = (rng.normal(size=n).astype(np.float32) for _ in range(6))
    clip_ref = lambda v, vo, r: 0.5 * np.mean(np.maximum((v - r) ** 2, (vo + np.clip(v - vo, -eps, eps) - r) ** 2))  # noqa: E731
    z, ones = jnp.zeros(n), jnp.ones(n, bool)
    args = (jnp.zeros((n, 3)), jnp.asarray(v), jnp.asarray(vi), jnp.zeros(n, jnp.int32), z, z, jnp.asarray(ret),
            jnp.asarray(ret_i), ones)
    olds = (jnp.asarray(v_old), jnp.asarray(vi_old))
    assert PPOConfig().clip_vloss_int is True
    _, ext_only = ppo.loss_terms(*args, PPOConfig(clip_eps=eps, clip_vloss=True, clip_vloss_int=False), True, *olds)
    _, both = ppo.loss_terms(*args, PPOConfig(clip_eps=eps, clip_vloss=True), True, *olds)
    assert float(ext_only.value_loss_ext) == pytest.approx(clip_ref(v, v_old, ret), rel=1e-5)
    assert float(ext_only.value_loss_int) == pytest.approx(0.5 * np.mean((vi - ret_i) ** 2), rel=1e-5)
    assert float(both.value_loss_int) == pytest.approx(clip_ref(vi, vi_old, ret_i), rel=1e-5)
    assert float(both.value_loss_int) > float(ext_only.value_loss_int)
    # Without clip_vloss the option changes nothing.
    _, plain = ppo.loss_terms(*args, PPOConfig(clip_vloss_int=False), True)
    assert float(plain.value_loss_ext) == pytest.approx(0.5 * np.mean((v - ret) ** 2), rel=1e-5)


# ---- CleanRL's masked forward loss ------------------------------------------------------------


def test_masked_loss_is_cleanrl_s_forward_loss():
    """mse over features per sample, times a Bernoulli(share) mask drawn as `rnd.sample_mask` draws it,
    summed, over max(mask count, 1): in NumPy."""
    rng = np.random.default_rng(0)
    b, f, share = 200, 7, 0.25
    phi, pred = rng.normal(size=(b, f)).astype(np.float32), rng.normal(size=(b, f)).astype(np.float32)
    key = jax.random.PRNGKey(3)
    mask = np.asarray(jax.random.uniform(key, (b,)) < share, np.float32)
    assert 0 < mask.sum() < b
    ref = np.sum(np.mean((pred - phi) ** 2, axis=-1) * mask) / max(mask.sum(), 1.0)
    got = rnd.masked_loss(jnp.asarray(phi), jnp.asarray(pred), key, share)
    assert float(got) == pytest.approx(ref, rel=1e-5)
    # The gradient reaches the prediction of the masked samples only.
    g = np.asarray(jax.grad(lambda p: rnd.masked_loss(jnp.asarray(phi), p, key, share))(jnp.asarray(pred)))
    assert np.all(g[mask == 0] == 0) and np.all(np.any(g[mask == 1] != 0, axis=-1))
    # share 1 is the plain mean; a mask that takes no sample gives 0.
    assert float(rnd.masked_loss(jnp.asarray(phi), jnp.asarray(pred), key, 1.0)) == pytest.approx(
        np.mean((pred - phi) ** 2), rel=1e-5)
    assert float(rnd.masked_loss(jnp.asarray(phi), jnp.asarray(pred), key, 1e-9)) == 0.0


# ---- the joint update ---------------------------------------------------------------------------

T, N, D = 6, 8, 3


def _toy_batch():
    """A linear policy on [T, N, D] vector observations and a linear predictor of a fixed target."""
    rng = np.random.default_rng(0)
    f32 = lambda *s: jnp.asarray(rng.normal(size=s).astype(np.float32))  # noqa: E731
    x = f32(T, N, D)
    batch = ppo.Batch(obs=x, first=jnp.zeros((T, N), bool), actions=jnp.asarray(rng.integers(0, 2, (T, N))),
                      logp=jnp.full((T, N), jnp.log(0.5)), advantages=f32(T, N), ret_ext=f32(T, N),
                      ret_int=f32(T, N), valid=jnp.ones((T, N), bool), carry=jnp.zeros((N, 1)),
                      extra=(x, 10.0 * f32(T, N, 4)))  # a large target: the predictor's gradient dominates
    policy = {"w": f32(D, 2), "v": f32(D, 2)}
    predictor = {"w": f32(D, 4)}
    return batch, policy, predictor


def _apply(params, carry, obs, first):
    v = obs @ params["v"]
    return carry, obs @ params["w"], v[..., 0], v[..., 1]


def _extra(share):
    def loss(q, extra, key):
        x, phi = (a.reshape((-1,) + a.shape[2:]) for a in extra)
        return rnd.masked_loss(phi, x @ q["w"], key, share)

    return loss


@pytest.mark.parametrize("minibatch", ["samples", "envs"])
def test_joint_update_is_one_clipped_adam_step_on_the_summed_loss(minibatch):
    """Each minibatch: gradient of (PPO loss + masked predictor loss) over both nets, ONE global-norm
    clip over both, ONE Adam step: against a loop written with optax, the minibatches, their order and
    their mask keys as `joint_update` documents them (the permutation of `update`; keys from a fold of
    the epoch's key)."""
    cfg = PPOConfig(num_epochs=2, num_minibatches=2, minibatch=minibatch, clip_vloss=False)
    batch, policy, predictor = _toy_batch()
    share = 0.5
    opt = ppo.make_optimizer(1e-2, 0.5)
    both = {"policy": policy, "extra": predictor}
    key = jax.random.PRNGKey(7)
    new, _, aux, fwd = ppo.joint_update(both, opt.init(both), batch, key, _apply, opt, cfg, True, _extra(share))

    # The reference loop.
    b = ppo.samples_batch(batch) if minibatch == "samples" else batch
    cols = b.actions.shape[1]
    ref, state, fwds = both, opt.init(both), []
    for k in jax.random.split(key, cfg.num_epochs):
        perm = np.asarray(jax.random.permutation(k, cols)).reshape(cfg.num_minibatches, -1)
        mkeys = jax.random.split(jax.random.fold_in(k, 1), cfg.num_minibatches)
        for idx, mk in zip(perm, mkeys):
            mb = jax.tree.map(lambda a: a[:, idx], b._replace(carry=None))

            def total(p):
                _, logits, ve, vi = _apply(p["policy"], None, mb.obs, mb.first)
                pl, _ = ppo.loss_terms(logits, ve, vi, mb.actions, mb.logp, mb.advantages, mb.ret_ext, mb.ret_int,
                                       mb.valid, cfg, True)
                x, phi = (a.reshape((-1,) + a.shape[2:]) for a in mb.extra)
                fl = rnd.masked_loss(phi, x @ p["extra"]["w"], mk, share)
                return pl + fl, fl

            (_, fl), g = jax.value_and_grad(total, has_aux=True)(ref)
            fwds.append(float(fl))
            norm = float(optax.tree.norm(g))
            assert norm > 0.5  # the clip is at work
            g = jax.tree.map(lambda a: a * 0.5 / norm, g)
            upd, state = optax.adam(1e-2, eps=1e-5).update(g, state[1], ref)
            state = (optax.EmptyState(), state)
            ref = optax.apply_updates(ref, upd)
    for a, r in zip(jax.tree.leaves(new), jax.tree.leaves(ref)):
        np.testing.assert_allclose(a, r, rtol=1e-5, atol=1e-6)
    assert float(fwd) == pytest.approx(np.mean(fwds), rel=1e-5)
    assert np.isfinite(float(aux.policy_loss))


def test_joint_update_with_a_zero_extra_loss_is_update():
    """The policy's minibatches and steps are `update`'s: with an extra loss of 0 (no gradient) and no
    clip, the policy ends where `update` leaves it, bit for bit, and the extra params do not move."""
    cfg = PPOConfig(num_epochs=2, num_minibatches=4, minibatch="samples")
    batch, policy, predictor = _toy_batch()
    opt = ppo.make_optimizer(1e-2, 0.0)
    key = jax.random.PRNGKey(2)
    alone, _, aux = ppo.update(policy, opt.init(policy), batch._replace(extra=None), key, _apply, opt, cfg, True)
    both = {"policy": policy, "extra": predictor}
    zero = lambda q, extra, k: 0.0 * jnp.sum(q["w"])  # noqa: E731
    new, _, aux2, fwd = ppo.joint_update(both, opt.init(both), batch, key, _apply, opt, cfg, True, zero)
    for a, r in zip(jax.tree.leaves(new["policy"]), jax.tree.leaves(alone)):
        np.testing.assert_array_equal(a, r)
    np.testing.assert_array_equal(new["extra"]["w"], predictor["w"])
    assert float(fwd) == 0.0 and float(aux2.policy_loss) == float(aux.policy_loss)


# ---- the preset ------------------------------------------------------------------------------------


def test_the_preset_has_cleanrl_s_rnd_settings():
    cfg = preset("cleanrl-rnd").validate()
    e, p, r = cfg.env, cfg.ppo, cfg.rnd
    assert cfg.method == "rnd" and e.suite == "atari" and e.game == "MontezumaRevenge"
    assert (e.num_envs, cfg.rollout_len) == (128, 128)
    assert (e.sticky_actions, e.episodic_life, e.reward_clip, e.noop_max, e.fire_reset) == (0.25, True, True, 30, True)
    assert (e.max_episode_steps, e.frame_skip, e.stack) == (27_000, 4, 4)
    assert (p.policy, p.hidden, p.minibatch, p.num_epochs, p.num_minibatches) == ("cleanrl-rnd", 448, "samples", 4, 4)
    assert (p.gamma_ext, p.gamma_int, p.gae_lambda, p.int_episodic, p.bootstrap_truncation) == (0.999, 0.99, 0.95, False, False)
    assert (p.ext_adv_coef, p.int_adv_coef, p.norm_adv) == (2.0, 1.0, True)
    assert (p.lr, p.max_grad_norm, p.clip_eps, p.clip_vloss, p.clip_vloss_int) == (1e-4, 0.5, 0.1, True, False)
    assert (p.ent_coef, p.vf_coef) == (0.001, 0.5)
    # CleanRL anneals over 2e9 agent steps: 122,070 iterations of 128 x 128 steps, at any env count.
    assert p.lr_anneal_frames // (128 * 128 * e.frame_skip) == 2_000_000_000 // (128 * 128)
    assert p.lr_anneal_frames // (128 * 16 * e.frame_skip) == 2_000_000_000 // (128 * 16)
    assert (r.sample_share, r.obs_clip, r.init_norm_rollouts, r.channels, r.width, r.joint_optimizer) == (
        0.25, 5.0, 50, (32, 64, 64), 512, True)
    assert (cfg.iters_per_call, cfg.log_every) == (1, 1)  # a metrics line per iteration


def test_the_new_options_default_to_today_s_behaviour_and_are_checked():
    assert PPOConfig().clip_vloss_int is True and RNDConfig().joint_optimizer is False
    for name in ("paper", "rnd", "small", "cleanrl-ppo", "test", "minatar"):
        cfg = preset(name)
        assert cfg.ppo.clip_vloss_int and not cfg.rnd.joint_optimizer, name
    cfg = preset("cleanrl-rnd")
    with pytest.raises(ConfigError, match="joint_optimizer is for method rnd"):
        replace(cfg, method="far", far=replace(cfg.far, capacity=128)).validate()
    replace(cfg, ppo=replace(cfg.ppo, minibatch="envs")).validate()  # whole envs work too


def _tiny(cfg):
    return replace(cfg, env=replace(cfg.env, num_envs=4), rollout_len=8, ppo=replace(cfg.ppo, hidden=32),
                   rnd=replace(cfg.rnd, channels=(4, 8, 8), width=16, init_norm_rollouts=1), total_frames=4 * 8 * 4)


@pytest.mark.slow
def test_a_tiny_cleanrl_rnd_trainer_trains_the_predictor_with_the_policy_s_optimizer():
    """One iteration of the preset at toy size: the predictor moved, its own Adam state did not (the
    policy's optimizer holds both nets), and every metric the comparison reads is finite."""
    from farc_jax.trainer import make_train

    tr = make_train(_tiny(preset("cleanrl-rnd")))
    try:
        st = tr.init()
        before = jax.tree.map(np.array, st.agent.curiosity)
        policy_before = jax.tree.map(np.array, st.agent.policy)
        st, m = tr.step(st)
    finally:
        tr.close()
    after = st.agent.curiosity
    assert any(np.any(a != b) for a, b in zip(jax.tree.leaves(after.params), jax.tree.leaves(before.params)))
    for a, b in zip(jax.tree.leaves(after.opt_state), jax.tree.leaves(before.opt_state)):
        np.testing.assert_array_equal(a, b)
    assert any(np.any(a != b) for a, b in zip(jax.tree.leaves(st.agent.policy), jax.tree.leaves(policy_before)))
    assert set(st.agent.policy_opt[1][0].mu) == {"policy", "extra"}  # Adam's moments of both nets
    for k in ("intrinsic_error", "intrinsic_reward", "predictor_loss", "value_loss_int", "value_loss_ext",
              "entropy", "approx_kl", "clip_frac"):
        assert np.all(np.isfinite(m[k])), k


@pytest.mark.slow
def test_the_preset_s_train_call_lowers_to_a_gpu_program():
    """tests/test_gpu_program.py's check, for this preset at its own size (128 envs), method rnd."""
    import warnings

    from farc_jax import gpu_program
    from farc_jax.envs import envpool_xla

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        low, kind = gpu_program.lower_train_call(preset("cleanrl-rnd"))
    c = gpu_program.train_call_census(low)
    assert gpu_program.problems(c) == []
    assert kind.startswith(envpool_xla.OWN) and c.convolutions > 0 and c.whiles >= 2
