"""The trainer's wiring: what `Trainer._learn` hands to the pieces that tests/test_ppo.py,
test_rnd.py and test_far.py hold to their references. Each test runs the trainer's real jitted path
(preset `test`: 4 envs, 8-step rollouts, tiny nets) and checks one connection against a NumPy or
plain-Python statement of it: the carry the PPO update replays from, the episode cuts of GAE, the
valid-sample advantage normalization, the forward-filtered reward statistics, that the predictor
learns, and that packed seeds are independent runs."""

import math
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from farc_jax import far, ltm, nets, ppo, rnd, trainer
from farc_jax.config import PPOConfig, replace
from farc_jax.presets import preset
import far_reference
from np_reference import forward_filter as _np_forward_filter
from np_reference import gae_loop
from np_reference import merge as _np_merge
from trainer_runs import run_calls

pytestmark = pytest.mark.slow  # trainers, commands or subprocesses: not in `make test-fast`


SUITES = {"atari": "test", "minigrid": "minigrid-test"}
"""The tiny preset of each suite."""


def _cfg(method, suite="atari", **kw):
    return replace(preset(SUITES[suite]), method=method, **kw)


def _jitted(tr, name, make):
    """`jax.jit(make())`, made once per trainer and name (kept on the trainer, so that it goes with
    it): a fresh `jax.jit` of a bound method traces and lowers its program again at every call (and
    reads it back from the compilation cache), so the split iterations below reuse one per trainer."""
    fns = vars(tr).setdefault("_test_jitted", {})
    if name not in fns:
        fns[name] = jax.jit(make())
    return fns[name]


def _rollout(tr):
    return _jitted(tr, "rollout", lambda: tr.rollout)


def _learn(tr):
    return _jitted(tr, "learn", lambda: tr.over_seeds(tr._learn))


def _split_iteration(tr, state):
    """One iteration through the trainer's own pieces, split at the rollout: returns (agent after
    the rollout, its trajectory, the rollout's start carry, the agent after `_learn`, the metrics)."""
    agent, env, handle, traj, start_carry = _rollout(tr)(state)
    last_obs, last_first = tr.per_seed(env.obs), tr.per_seed(env.first)
    it = jnp.broadcast_to(state.iteration, (tr.S,))
    learned, metrics = _learn(tr)(agent, traj, start_carry, last_obs, last_first, it)
    return agent, traj, last_obs, learned, metrics


def _seed0(tree):
    return jax.tree.map(lambda x: x[0], tree)


def _np_rnd_input(cfg, obs):
    """RND's input before normalization, in NumPy. Atari: the last frame of the stack, channels last
    [..., 84, 84, 1]. MiniGrid: each cell's three codes one-hot (11 + 6 + 3), cells in row-major
    order [..., 980]."""
    obs = np.asarray(obs)
    if cfg.env.suite == "minigrid":
        parts = [np.eye(n, dtype=np.float32)[obs[..., i]] for i, n in enumerate(nets.GRID_CHANNELS)]
        x = np.concatenate(parts, axis=-1)
        return x.reshape(x.shape[:-3] + (-1,))
    return obs[..., -1, :, :, None].astype(np.float32)


def _rnd_inputs(tr, agent, next_obs):
    """The RND input and the shared target's features of next_obs [T, N, ...] for one seed's agent."""
    x = agent.obs_rms.normalize(jnp.asarray(_np_rnd_input(tr.cfg, next_obs)), tr.cfg.rnd.obs_clip)
    t, n = x.shape[:2]
    phi = tr.curiosity.target.apply(agent.target, x.reshape((t * n,) + x.shape[2:])).reshape(t, n, -1)
    return x, phi


def _split_to_gae(tr, state):
    """One iteration split at the rollout and again after GAE: (agent after the rollout, trajectory,
    last observation, what `score` handed on, the curiosity state after scoring, the batch GAE made,
    the agent after `_learn`, the next state); seed 0 for all but the state."""
    agent, env, handle, traj, start_carry = _rollout(tr)(state)
    last_obs, last_first = tr.per_seed(env.obs), tr.per_seed(env.first)
    it = jnp.broadcast_to(state.iteration, (tr.S,))

    def until_gae(agent, traj, start_carry, last_obs, last_first, it):
        c = dict(agent=agent, traj=traj, start_carry=start_carry, last_obs=last_obs, last_first=last_first, iteration=it)
        for name, phase in tr.learn_phases():
            c = phase(c)
            if name == "advantages":
                return c["scored"], c["cstate"], c["batch"]

    args = (agent, traj, start_carry, last_obs, last_first, it)
    scored, cstate, batch = _jitted(tr, "until_gae", lambda: tr.over_seeds(until_gae))(*args)
    learned, _ = _learn(tr)(*args)
    nxt = state.replace(agent=learned, env=env, handle=handle, iteration=state.iteration + 1)
    return (_seed0(agent), _seed0(traj), np.asarray(last_obs[0]), _seed0(scored), _seed0(cstate), _seed0(batch),
            _seed0(learned), nxt)


def _np_int_returns(tr, agent, traj, last_obs, reward):
    """The intrinsic returns GAE should make of `reward` [T, N] (NumPy GAE, the trainer's cuts)."""
    p = tr.cfg.ppo
    _, _, _, last_v = tr.policy.apply(agent.policy, agent.carry, jnp.asarray(last_obs)[None],
                                      jnp.asarray(np.zeros(last_obs.shape[0], bool))[None])
    done = np.asarray(traj.done)
    if p.int_episodic:
        terminals = np.asarray(traj.terminated) if p.bootstrap_truncation else done
        _, ret = gae_loop(reward, np.asarray(traj.v_int, np.float64), np.asarray(last_v[0], np.float64), done,
                          p.gamma_int, p.gae_lambda, terminals)
    else:
        never = np.zeros_like(done)
        _, ret = gae_loop(reward, np.asarray(traj.v_int, np.float64), np.asarray(last_v[0], np.float64), never,
                          p.gamma_int, p.gae_lambda)
    return ret


def _np_merge_batch(stats, x):
    """Chan et al.'s merge of samples x [B, *shape] into per-dimension (mean, var, count), float64."""
    mean, var, count = stats
    x = np.asarray(x, np.float64)
    bm, bv, bn = x.mean(0), x.var(0), x.shape[0]
    delta, tot = bm - mean, count + bn
    return mean + delta * bn / tot, (var * count + bv * bn + delta**2 * count * bn / tot) / tot, tot


def _warmup_observations(cfg):
    """The observations the warm-up of a fresh trainer of `cfg` should merge, [steps, S x N, ...]:
    `obs_norm_steps` random-action steps of a freshly reset pool, each seed's actions from its own
    key (`fold_in(key, 1)`), as `Trainer.init` documents. Replayed on a second trainer of `cfg`."""
    tr = trainer.make_train(cfg)
    handle, env = tr.pool.reset()
    keys = tr.seed_keys()
    ks = jax.vmap(lambda k: jax.random.split(jax.random.fold_in(k, 1), tr.curiosity.obs_norm_steps))(keys)

    def step(c, k):
        handle, env = c
        actions = jax.vmap(lambda ki: jax.random.randint(ki, (tr.N,), 0, tr.pool.num_actions))(k).reshape(-1)
        handle, env, _ = tr.pool.step(handle, env, actions)
        return (handle, env), env.obs

    _, obs = jax.jit(lambda h, e, k: jax.lax.scan(step, (h, e), k))(handle, env, jnp.swapaxes(ks, 0, 1))
    tr.close()
    return np.asarray(obs)


# ----------------------------------------------------------------------------------------------
# GAE: the extrinsic stream is cut at every done, the intrinsic one only when episodic
# ----------------------------------------------------------------------------------------------


def _hand_trajectory(rng, T=7, N=3, truncated=()):
    """Episode ends at (2, 0), (5, 0) and (3, 1); env 2 never ends. The ends in `truncated` are time
    limits (done, not terminated)."""
    z = np.zeros((T, N), np.float32)
    done = np.zeros((T, N), bool)
    done[2, 0] = done[5, 0] = done[3, 1] = True
    terminated = done.copy()
    for t, n in truncated:
        terminated[t, n] = False
    f = lambda a: jnp.asarray(a)  # noqa: E731
    return trainer.Transition(
        obs=f(z), first=f(z.astype(bool)), action=f(z.astype(np.int32)), logp=f(z),
        v_ext=f(rng.normal(size=(T, N)).astype(np.float32)), v_int=f(rng.normal(size=(T, N)).astype(np.float32)),
        reward=f(rng.choice([-1.0, 0.0, 1.0], size=(T, N)).astype(np.float32)), done=f(done),
        terminated=f(terminated), valid=f(~z.astype(bool)),
        game_over=f(done), game_score=f(z), game_length=f(z.astype(np.int32)), next_game_start=f(z.astype(bool)),
    )


@pytest.mark.parametrize("int_episodic", [True, False])
def test_advantages_cut_the_extrinsic_stream_at_done(int_episodic):
    rng = np.random.default_rng(0)
    traj = _hand_trajectory(rng)
    r_int = jnp.asarray(rng.uniform(size=traj.reward.shape).astype(np.float32))
    last_ext, last_int = jnp.asarray([0.3, -0.2, 0.7]), jnp.asarray([1.1, 0.4, -0.5])
    p = PPOConfig(gamma_ext=0.97, gamma_int=0.9, gae_lambda=0.8, ext_adv_coef=2.0, int_adv_coef=0.5,
                  int_episodic=int_episodic)
    adv, ret_ext, ret_int = ppo.advantages(p, traj, r_int, last_ext, last_int, use_int=True)
    d = np.asarray(traj.done)
    a_ext, _ = gae_loop(np.asarray(traj.reward), np.asarray(traj.v_ext), np.asarray(last_ext), d, 0.97, 0.8)
    a_int, _ = gae_loop(np.asarray(r_int), np.asarray(traj.v_int), np.asarray(last_int), d if int_episodic else 0 * d,
                    0.9, 0.8)
    np.testing.assert_allclose(np.asarray(ret_ext), a_ext + np.asarray(traj.v_ext), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(ret_int), a_int + np.asarray(traj.v_int), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(adv), 2.0 * a_ext + 0.5 * a_int, rtol=1e-5, atol=1e-5)
    # Without an intrinsic reward PPO sees the extrinsic advantage alone.
    adv_ppo, _, _ = ppo.advantages(p, traj, r_int, last_ext, last_int, use_int=False)
    np.testing.assert_allclose(np.asarray(adv_ppo), 2.0 * a_ext, rtol=1e-5, atol=1e-5)
    # The cut, seen directly: what happens after env 0's done at step 2 does not reach steps 0-2.
    later = traj._replace(reward=traj.reward.at[3:, 0].add(5.0), v_ext=traj.v_ext.at[3:, 0].add(3.0))
    _, ret_later, _ = ppo.advantages(p, later, r_int, last_ext, last_int, use_int=True)
    np.testing.assert_allclose(np.asarray(ret_later[:3, 0]), np.asarray(ret_ext[:3, 0]), rtol=1e-6)
    assert not np.allclose(np.asarray(ret_later[3:, 0]), np.asarray(ret_ext[3:, 0]))


@pytest.mark.parametrize("int_episodic", [True, False])
def test_advantages_bootstrap_at_a_time_limit(int_episodic):
    """Env 1's episode end at step 3 is a time limit: step 3 bootstraps from the value of the final
    observation (v[4], the reset step's observation) in both streams and takes nothing else from
    step 4 on; with `bootstrap_truncation` False the limit is terminal, as before the option."""
    rng = np.random.default_rng(3)
    traj = _hand_trajectory(rng, truncated=[(3, 1)])
    r_int = jnp.asarray(rng.uniform(size=traj.reward.shape).astype(np.float32))
    last_ext, last_int = jnp.asarray([0.3, -0.2, 0.7]), jnp.asarray([1.1, 0.4, -0.5])
    p = PPOConfig(gamma_ext=0.97, gamma_int=0.9, gae_lambda=0.8, ext_adv_coef=1.0, int_adv_coef=1.0,
                  int_episodic=int_episodic)
    _, ret_ext, ret_int = ppo.advantages(p, traj, r_int, last_ext, last_int, use_int=True)
    d, term = np.asarray(traj.done), np.asarray(traj.terminated)
    v, vi, r = np.asarray(traj.v_ext), np.asarray(traj.v_int), np.asarray(traj.reward)
    a_ext, _ = gae_loop(r, v, np.asarray(last_ext), d, 0.97, 0.8, terminals=term)
    np.testing.assert_allclose(np.asarray(ret_ext), a_ext + v, rtol=1e-5, atol=1e-5)
    assert np.isclose(float(ret_ext[3, 1]), r[3, 1] + 0.97 * v[4, 1], atol=1e-5)  # the bootstrap, by hand
    never = 0 * d
    a_int, _ = gae_loop(np.asarray(r_int), vi, np.asarray(last_int), d if int_episodic else never, 0.9, 0.8,
                        terminals=term if int_episodic else never)
    np.testing.assert_allclose(np.asarray(ret_int), a_int + vi, rtol=1e-5, atol=1e-5)
    # Rewards after the limit do not reach step 3; the final observation's value does.
    later = traj._replace(reward=traj.reward.at[4:, 1].add(5.0))
    _, ret_later, _ = ppo.advantages(p, later, r_int, last_ext, last_int, use_int=True)
    np.testing.assert_allclose(np.asarray(ret_later[:4, 1]), np.asarray(ret_ext[:4, 1]), rtol=1e-6)
    # The old behaviour: the limit is terminal.
    old = replace(p, bootstrap_truncation=False)
    _, ret_old, _ = ppo.advantages(old, traj, r_int, last_ext, last_int, use_int=True)
    a_old, _ = gae_loop(r, v, np.asarray(last_ext), d, 0.97, 0.8)
    np.testing.assert_allclose(np.asarray(ret_old), a_old + v, rtol=1e-5, atol=1e-5)
    assert np.isclose(float(ret_old[3, 1]), r[3, 1], atol=1e-5)
    # Terminal ends (env 0) are the same under both.
    np.testing.assert_allclose(np.asarray(ret_old[:3, 0]), np.asarray(ret_ext[:3, 0]), rtol=1e-6)


# ----------------------------------------------------------------------------------------------
# Advantage normalization: over the valid samples only
# ----------------------------------------------------------------------------------------------


def test_advantage_normalization_ignores_invalid_samples():
    rng = np.random.default_rng(1)
    T, N, A = 6, 4, 5
    cfg = PPOConfig(norm_adv=True, clip_eps=0.1)
    logits = jnp.asarray(rng.normal(size=(T, N, A)).astype(np.float32))
    actions = jnp.asarray(rng.integers(0, A, size=(T, N)).astype(np.int32))
    lp = np.take_along_axis(np.asarray(jax.nn.log_softmax(logits)), np.asarray(actions)[..., None], -1)[..., 0]
    logp_old = jnp.asarray(lp + rng.normal(scale=0.2, size=(T, N)).astype(np.float32))  # ratios away from 1
    valid = rng.uniform(size=(T, N)) > 0.3
    valid[0, 0] = False
    adv = rng.normal(size=(T, N)).astype(np.float32)
    v = jnp.zeros((T, N))

    def terms(a):
        return ppo.loss_terms(logits, v, v, actions, logp_old, jnp.asarray(a), v, v, jnp.asarray(valid), cfg, True)

    loss, aux = terms(adv)
    wild = np.where(valid, adv, 1e3).astype(np.float32)  # invalid samples must not move the statistics
    loss_wild, aux_wild = terms(wild)
    np.testing.assert_allclose(float(loss_wild), float(loss), rtol=1e-6)
    np.testing.assert_allclose(float(aux_wild.policy_loss), float(aux.policy_loss), rtol=1e-6)
    # NumPy: normalize with the valid samples' mean and std, clipped objective averaged over them.
    a = adv[valid].astype(np.float64)
    a = (a - a.mean()) / (a.std() + 1e-8)
    ratio = np.exp(lp[valid] - np.asarray(logp_old)[valid])
    pg = np.maximum(-a * ratio, -a * np.clip(ratio, 0.9, 1.1))
    np.testing.assert_allclose(float(aux.policy_loss), pg.mean(), rtol=1e-5)


@pytest.mark.parametrize("int_episodic", [True, False])
def test_value_losses_leave_out_reset_steps_when_bootstrapping(int_episodic):
    """A reset step's value target (its observation is an episode's final one) must not train the
    value that a time limit bootstraps from: with `bootstrap_truncation` it is left out of the
    extrinsic value loss (and of the intrinsic one when episodic); without, every sample counts."""
    rng = np.random.default_rng(2)
    T, N, A = 6, 4, 3
    logits = jnp.zeros((T, N, A))
    actions = jnp.zeros((T, N), jnp.int32)
    valid = rng.uniform(size=(T, N)) > 0.3
    valid[0, 0] = False
    v = jnp.asarray(rng.normal(size=(T, N)).astype(np.float32))
    ret = rng.normal(size=(T, N)).astype(np.float32)
    wild = np.where(valid, ret, 1e3).astype(np.float32)

    def losses(cfg, r):
        r = jnp.asarray(r)
        _, aux = ppo.loss_terms(logits, v, v, actions, jnp.zeros((T, N)), jnp.zeros((T, N)), r, r,
                                jnp.asarray(valid), cfg, True)
        return float(aux.value_loss_ext), float(aux.value_loss_int)

    cfg = PPOConfig(int_episodic=int_episodic)
    ext, int_ = losses(cfg, ret)
    np.testing.assert_allclose(ext, 0.5 * np.mean((np.asarray(v) - ret)[valid] ** 2), rtol=1e-5)
    ext_w, int_w = losses(cfg, wild)
    assert ext_w == pytest.approx(ext, rel=1e-6)
    assert (int_w == pytest.approx(int_, rel=1e-6)) == int_episodic  # non-episodic: every sample counts
    old = replace(cfg, bootstrap_truncation=False)
    np.testing.assert_allclose(losses(old, ret)[0], 0.5 * np.mean((np.asarray(v) - ret) ** 2), rtol=1e-5)


# ----------------------------------------------------------------------------------------------
# The LSTM update replays each env from the rollout's START carry
# ----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def lstm_one_minibatch():
    """One epoch of one minibatch: the update's only forward pass sees the rollout's own params. A
    ratio clip of 1e-5 turns `clip_frac` into a count of samples whose ratio is not 1 to 1e-5."""
    base = preset("test")
    cfg = _cfg("ppo", ppo=replace(base.ppo, policy="lstm", num_epochs=1, num_minibatches=1, clip_eps=1e-5))
    tr, state, out = run_calls(cfg, 3)
    yield tr, state, out
    tr.close()


def test_first_minibatch_ratio_is_one_with_an_lstm_policy(lstm_one_minibatch):
    """Replaying the rollout from its start carry reproduces the rollout's log-probabilities, so
    the PPO ratio of the first minibatch is 1 up to float rounding: KL ~ 0, no ratio off 1 by 1e-5.
    (Replayed from the final carry instead, 94% of the samples are off from the second call on; the
    first call cannot tell, since every env starts an episode at its first step.)"""
    _, _, out = lstm_one_minibatch
    for m in out:
        assert float(m["approx_kl"][0]) < 1e-9, float(m["approx_kl"][0])
        assert float(m["clip_frac"][0]) == 0.0


def test_lstm_carry_matters_for_the_replay(lstm_one_minibatch):
    """The test above can fail: replaying from the rollout's final carry gives other log-probs."""
    tr, state, _ = lstm_one_minibatch
    agent, env, handle, traj, start_carry = jax.jit(tr.rollout)(state)
    params, t0 = _seed0(agent.policy), _seed0(traj)
    apply = jax.jit(tr.policy.apply)

    def logp(carry):
        _, logits, _, _ = apply(params, carry, t0.obs, t0.first)
        return np.asarray(jnp.take_along_axis(jax.nn.log_softmax(logits), t0.action[..., None], -1)[..., 0])

    np.testing.assert_allclose(logp(_seed0(start_carry)), np.asarray(t0.logp), rtol=1e-4, atol=1e-5)
    wrong = logp(_seed0(agent.carry)) - np.asarray(t0.logp)
    assert np.max(np.abs(wrong)) > 1e-4


# ----------------------------------------------------------------------------------------------
# Reward statistics: the forward-filtered intrinsic returns, per module
# ----------------------------------------------------------------------------------------------


def _rnd_fixture_cfg(suite):
    # Every sample trains the predictor, at a high lr: its loss moves visibly within a few calls.
    base = preset(SUITES[suite])
    return _cfg("rnd", suite, rnd=replace(base.rnd, lr=1e-3, sample_share=1.0))


def _far_fixture_cfg(suite):
    base = preset(SUITES[suite])
    return _cfg(
        "far",
        suite,
        # Short Atari episodes, so that envs restart; MultiRoom-N2's episodes are at most 40 steps.
        env=replace(base.env, max_episode_steps=10) if suite == "atari" else base.env,
        # 10 slots: no LTM axis of the size of another axis (8: the Atari kernels), so that an
        # LTM-sized copy is recognized by its shape.
        far=replace(base.far, rho=1.0, psi=0.5, cos_skip=1.0, warmup=4, capacity=10),
    )


@pytest.fixture(scope="module", params=list(SUITES))
def rnd_trainer(request):
    tr = trainer.make_train(_rnd_fixture_cfg(request.param))
    yield tr
    tr.close()


def test_rnd_reward_statistics_equal_a_numpy_forward_filter(rnd_trainer):
    tr = rnd_trainer
    state, _ = tr.step(tr.init())  # a filter and statistics that are not at their start values
    agent, traj, last_obs, learned, _ = _split_iteration(tr, state)
    a0, t0 = _seed0(agent), _seed0(traj)
    next_obs = jnp.concatenate([t0.obs[1:], last_obs[0][None]], axis=0)
    x, phi = _rnd_inputs(tr, a0, next_obs)
    t, n = x.shape[:2]
    pred = tr.curiosity.spec.apply(a0.curiosity.params, x.reshape((t * n,) + x.shape[2:])).reshape(t, n, -1)
    err = 0.5 * np.sum(np.square(np.asarray(pred, np.float64) - np.asarray(phi, np.float64)), axis=-1)
    filt, filtered = _np_forward_filter(a0.rew_filter, err, tr.cfg.ppo.gamma_int)
    old = a0.curiosity.rew_rms
    mean, var, count = _np_merge(float(old.mean), float(old.var), float(old.count), filtered)
    new = _seed0(learned.curiosity.rew_rms)
    np.testing.assert_allclose(np.asarray(_seed0(learned.rew_filter)), filt, rtol=1e-4)
    np.testing.assert_allclose([float(new.mean), float(new.var), float(new.count)], [mean, var, count], rtol=1e-4)
    # The filter runs over time: the raw errors' statistics are measurably different.
    _, var_raw, _ = _np_merge(float(old.mean), float(old.var), float(old.count), err)
    assert abs(var_raw - var) > 0.01 * var


@pytest.fixture(scope="module", params=list(SUITES))
def far_trainer(request):
    tr, state, _ = run_calls(_far_fixture_cfg(request.param), 3)  # envs spread over several modules
    yield tr, state
    tr.close()


def test_far_training_call_updates_the_ltm_in_place(far_trainer):
    """The compiled training call duplicates no LTM array: every module's params and optimizer state
    are updated in place. (A rescoring read that nothing ordered before the predictor update made
    XLA copy all params every iteration, 1.8 GB at 800 small Atari modules: docs/perf.md.) Copies
    that change an array's layout, and copies inside fusions (index maps, not buffers), are not
    duplicates."""
    tr, state = far_trainer
    lt = state.agent.curiosity.ltm
    leaves = [x for x in jax.tree.leaves((lt.params, lt.opt_state)) if x.ndim >= 3]  # [S, C, ...] weights
    shapes = {tuple(x.shape) for x in leaves} | {tuple(x.shape[1:]) for x in leaves}  # with and without seeds
    duplicates, copies = _top_level_copies(tr._step.lower(state).compile().as_text())
    assert copies, "the parse should find XLA's copies (the program has small ones)"
    copied = sum(math.prod(c) for c in duplicates if c in shapes)
    params = sum(x.size for x in jax.tree.leaves(lt.params))
    # What remains: the first layer's kernel (params and Adam moments) copied once per call
    # between loops that store it in two layouts: 3 x 256 of the Atari test module's 8,196
    # params. Before the fix every param was copied twice per call (2.0 x params).
    assert copied < 0.25 * params, (copied, params, [c for c in duplicates if c in shapes])


def _top_level_copies(hlo: str) -> tuple[list[tuple[int, ...]], int]:
    """Shapes of the copies outside fused computations whose result has its operand's layout (a
    duplicate buffer), and the number of copies outside fusions."""
    defs, found, fused = {}, [], False
    inst = re.compile(r"^\s+(?:ROOT )?(%[\w.\-]+) = (\w+\[[\d,]*\](?:\{[\d,]*\})?)\S* (\w[\w\-]*)\(([^)]*)\)")
    for line in hlo.splitlines():
        if line and not line[0].isspace():
            fused = line.startswith("%fused") or line.startswith("fused")
            continue
        m = inst.match(line)
        if not m:
            continue
        name, shape, op, args = m.groups()
        defs[name] = shape
        if op == "copy" and not fused:
            found.append((shape, args.split(",")[0].strip()))
    dup = [tuple(int(d) for d in re.search(r"\[([\d,]*)\]", shape).group(1).split(",") if d)
           for shape, src in found if defs.get(src) == shape]
    return dup, len(found)


def _errors_under(tr, ltm_state, slots, x, phi):
    """[T, N] float64 error of sample (t, n) under module slots[t, n] (slots [N] or [T, N])."""
    slots = np.broadcast_to(np.asarray(slots), x.shape[:2])
    err = np.zeros(x.shape[:2], np.float64)
    for k in sorted(set(slots.ravel().tolist())):
        params = _seed0(ltm.gather(tr.curiosity.spec, ltm_state, jnp.asarray([k]))[0])
        pred = np.asarray(jax.vmap(lambda xi: tr.curiosity.spec.apply(params, xi), in_axes=1, out_axes=1)(x), np.float64)
        e = 0.5 * np.sum(np.square(pred - np.asarray(phi, np.float64)), -1)
        err = np.where(slots == k, e, err)
    return err


def test_far_reward_statistics_equal_a_numpy_forward_filter(far_trainer):
    """The decision pass: each env's start module scores its rollout, surprisal = error / std of its
    statistics merged (a copy) with the env's forward-filtered errors. From an env's event on, the
    module it switched to scores its samples; the env's filter runs over the final errors, and each
    module's reward statistics merge the filtered values of exactly the samples it scored, pooled
    over the envs (docs/far.md, "After an event")."""
    tr, state = far_trainer
    agent, traj, last_obs, learned, _ = _split_iteration(tr, state)
    a0, t0 = _seed0(agent), _seed0(traj)
    next_obs = jnp.concatenate([t0.obs[1:], last_obs[0][None]], axis=0)
    x, phi = _rnd_inputs(tr, a0, next_obs)
    ltm0, start = a0.curiosity.ltm, np.asarray(a0.curiosity.far.slot)
    assert len(set(start.tolist())) > 1, "the fixture should spread the envs over several modules"
    gamma = tr.cfg.ppo.gamma_int
    # The decision pass, in NumPy.
    err0 = _errors_under(tr, ltm0, start, x, phi)
    _, filtered0 = _np_forward_filter(a0.rew_filter, err0, gamma)
    std0 = np.zeros(len(start))
    for k in set(start.tolist()):
        _, var, _ = _np_merge(float(ltm0.rew.mean[k]), float(ltm0.rew.var[k]), float(ltm0.rew.count[k]), filtered0[:, start == k])
        std0[start == k] = np.sqrt(var + 1e-8)
    surprisal = (err0 / std0[None]).astype(np.float32)
    # The decision itself (held to its own reference in test_far.py), with the trainer's key.
    k_score = jax.random.split(a0.rng, 4)[1]
    decided, _, dec = far.decide(tr.cfg.far, tr.curiosity.spec, ltm0, a0.curiosity.far, jnp.asarray(surprisal), phi, k_score)
    dst, event = np.asarray(dec.dst), np.asarray(dec.event)
    assert (event != far.NONE).any(), "the fixture should have events in this rollout"
    # ... and on these features (Atari's conv target, MiniGrid's dense one) the decision is the
    # plain-Python reference's: every event, source and destination, the env's slots after the
    # rollout, and the bookkeeping of every slot.
    r_ltm = far_reference.from_ltm(ltm0)
    r_slots, _, records, margin = far_reference.decide(tr.cfg.far, r_ltm, start.tolist(), np.asarray(a0.curiosity.far.events).tolist(),
                                             surprisal.astype(np.float64), np.asarray(phi, np.float64))
    assert margin > 1e-5, f"a float32 tie at a threshold ({margin}): change the fixture's seed"
    records = np.asarray(records)
    np.testing.assert_array_equal(event, records[..., 0])
    np.testing.assert_array_equal(np.asarray(dec.src), records[..., 1])
    np.testing.assert_array_equal(dst, records[..., 2])
    np.testing.assert_array_equal(np.asarray(dec.gate), records[..., 4])
    np.testing.assert_array_equal(np.asarray(_seed0(learned.curiosity.far.slot)), r_slots)
    for name in ("live", "key_valid", "last_used", "parent", "created", "count"):
        np.testing.assert_array_equal(np.asarray(getattr(decided, name)),
                                      [getattr(r_ltm.slots[c], name) for c in range(r_ltm.capacity)], err_msg=name)
    # The final pass: each sample under the module it belongs to.
    err = _errors_under(tr, decided, dst, x, phi)
    filt, filtered = _np_forward_filter(a0.rew_filter, err, gamma)
    np.testing.assert_allclose(np.asarray(_seed0(learned.rew_filter)), filt, rtol=1e-4)
    new = _seed0(learned.curiosity.ltm).rew
    fresh = set(dst[event == far.FRAGMENT].tolist())
    for k in sorted(set(dst.ravel().tolist())):
        old = (0.0, 1.0, 1e-4) if k in fresh else (float(ltm0.rew.mean[k]), float(ltm0.rew.var[k]), float(ltm0.rew.count[k]))
        ref = _np_merge(*old, filtered[dst == k])
        got = [float(new.mean[k]), float(new.var[k]), float(new.count[k])]
        np.testing.assert_allclose(got, ref, rtol=1e-4, err_msg=f"slot {k}")


# ----------------------------------------------------------------------------------------------
# The two normalizations: the input statistics keep moving, the reward is error / reward std
# ----------------------------------------------------------------------------------------------


def _np_normalized(cfg, stats, obs):
    """RND's input of obs [..., *obs_shape] normalized by (mean, var) and clipped, in float64."""
    mean, var, _ = stats
    return np.clip((_np_rnd_input(cfg, obs) - mean) / np.sqrt(var + 1e-8), -cfg.rnd.obs_clip, cfg.rnd.obs_clip)


def _np_errors(tr, agent, params_of, slots, x):
    """[T, N] float64 error of sample (t, n) under the predictor params_of(slot) (slots [T, N]), the
    shared target's features computed on the same input."""
    t, n = x.shape[:2]
    flat = jnp.asarray(x.reshape((t * n,) + x.shape[2:]), jnp.float32)
    phi = np.asarray(tr.curiosity.target.apply(agent.target, flat), np.float64)
    err = np.zeros(t * n)
    for k in sorted(set(np.asarray(slots).ravel().tolist())):
        pred = np.asarray(tr.curiosity.spec.apply(params_of(k), flat), np.float64)
        err = np.where(np.asarray(slots).ravel() == k, 0.5 * np.sum(np.square(pred - phi), -1), err)
    return err.reshape(t, n)


@pytest.fixture(scope="module", params=[(m, s) for m in ("rnd", "far") for s in SUITES], ids=lambda p: "-".join(p))
def normalization_run(request):
    """Three iterations of a fresh trainer of the wiring fixtures' configs (RND: every sample trains
    at lr 1e-3; FAR: settings that fragment and recall), each split at the rollout and after GAE,
    beside the NumPy running statistics of exactly the observations it should have merged: the
    replayed warm-up, then every rollout's next observations. Seed 0."""
    method, suite = request.param
    cfg = _rnd_fixture_cfg(suite) if method == "rnd" else _far_fixture_cfg(suite)
    warm = _warmup_observations(cfg)
    tr = trainer.make_train(cfg)
    state = tr.init()
    shape = tr.curiosity.input_shape
    stats = (np.zeros(shape), np.ones(shape), 1e-4)
    for obs in warm:
        stats = _np_merge_batch(stats, _np_rnd_input(cfg, obs[: tr.N]))
    record = {"cfg": cfg, "tr": tr, "method": method, "warm_np": stats, "warm": _seed0(state.agent.obs_rms), "steps": []}
    for _ in range(3):
        agent, traj, last_obs, scored, cstate, batch, learned, state = _split_to_gae(tr, state)
        next_obs = np.concatenate([np.asarray(traj.obs[1:]), last_obs[None]], 0)
        before = stats
        stats = _np_merge_batch(stats, _np_rnd_input(cfg, next_obs).reshape((-1,) + shape))
        record["steps"].append(dict(agent=agent, traj=traj, last_obs=last_obs, next_obs=next_obs, scored=scored,
                                    cstate=cstate, batch=batch, learned=learned, before=before, after=stats))
    yield record
    tr.close()


def _assert_stats(rms, stats, what):
    np.testing.assert_allclose(np.asarray(rms.mean, np.float64), stats[0], rtol=1e-4, atol=1e-5, err_msg=f"mean, {what}")
    np.testing.assert_allclose(np.asarray(rms.var, np.float64), stats[1], rtol=2e-3, atol=1e-5, err_msg=f"var, {what}")
    assert float(rms.count) == pytest.approx(stats[2], rel=1e-6), what


def test_observation_statistics_merge_the_warmup_and_every_rollout(normalization_run):
    """The RND input statistics equal a float64 running mean/var (Chan's merge) of the warm-up's
    observations and then every rollout's next observations, call after call; they move with each
    rollout; and every module's input is normalized with them (RND's predictor, and FAR's module of
    each sample, score exactly the NumPy-normalized input)."""
    r = normalization_run
    _assert_stats(r["warm"], r["warm_np"], "after the warm-up")
    prev = np.asarray(r["warm"].mean)
    for i, st in enumerate(r["steps"]):
        _assert_stats(st["learned"].obs_rms, st["after"], f"after rollout {i + 1}")
        now = np.asarray(st["learned"].obs_rms.mean)
        assert np.abs(now - prev).max() > 1e-6, f"the statistics did not move in rollout {i + 1}"
        prev = now
        # The samples of this rollout were scored on inputs normalized by the statistics before its merge.
        x = _np_normalized(r["cfg"], st["before"], st["next_obs"])
        if r["method"] == "rnd":
            slots, params_of = np.zeros(x.shape[:2], int), lambda k: st["agent"].curiosity.params
        else:
            mem = st["cstate"].ltm
            slots = np.asarray(st["scored"].aux.dst)
            params_of = lambda k: _seed0(ltm.gather(r["tr"].curiosity.spec, mem, jnp.asarray([k]))[0])  # noqa: E731
        err = _np_errors(r["tr"], st["agent"], params_of, slots, x)
        np.testing.assert_allclose(np.asarray(st["scored"].error, np.float64), err, rtol=2e-3, atol=1e-5)


def test_gae_receives_the_error_over_the_scoring_modules_reward_std(normalization_run):
    """The intrinsic reward GAE receives, rebuilt from the returns it made, is the prediction error
    divided by sqrt(var + 1e-8) of the right reward statistics after this rollout's merge: RND's
    one `rew_rms`; for FAR the statistics of the module that scored each sample, from an env's
    event on the module it switched to (a fresh module's start from 0 / 1 / 1e-4)."""
    r = normalization_run
    tr, gamma, events = r["tr"], r["cfg"].ppo.gamma_int, 0
    for st in r["steps"]:
        agent, err = st["agent"], np.asarray(st["scored"].error, np.float64)
        _, filtered = _np_forward_filter(agent.rew_filter, err, gamma)
        if r["method"] == "rnd":
            old = agent.curiosity.rew_rms
            _, var, _ = _np_merge(float(old.mean), float(old.var), float(old.count), filtered)
            std = np.full(err.shape, np.sqrt(var + 1e-8))
        else:
            dec, rew = st["scored"].aux, agent.curiosity.ltm.rew
            dst, event = np.asarray(dec.dst), np.asarray(dec.event)
            events += int((event != far.NONE).sum())
            fresh = set(dst[event == far.FRAGMENT].tolist())
            std = np.zeros(err.shape)
            for k in set(dst.ravel().tolist()):
                old = (0.0, 1.0, 1e-4) if k in fresh else (float(rew.mean[k]), float(rew.var[k]), float(rew.count[k]))
                std[dst == k] = np.sqrt(_np_merge(*old, filtered[dst == k])[1] + 1e-8)
        want = _np_int_returns(tr, agent, st["traj"], st["last_obs"], err / std)
        np.testing.assert_allclose(np.asarray(st["batch"].ret_int, np.float64), want, rtol=2e-3, atol=1e-4)
        # The normalization is not the identity here: the raw errors would give other returns.
        raw = _np_int_returns(tr, agent, st["traj"], st["last_obs"], err)
        assert np.abs(raw - want).max() > 10 * (1e-4 + 2e-3 * np.abs(want).max())
    if r["method"] == "far":
        assert events > 0, "the fixture should have events in these rollouts"


# ----------------------------------------------------------------------------------------------
# The predictor learns
# ----------------------------------------------------------------------------------------------


def test_rnd_predictor_loss_on_a_fixed_batch_falls(rnd_trainer):
    tr = rnd_trainer
    state = tr.init()
    agent, env, handle, traj, _ = _rollout(tr)(state)
    x, phi = _rnd_inputs(tr, _seed0(state.agent), _seed0(traj).obs)  # a fixed batch, fixed statistics
    t, n = x.shape[:2]
    x, phi = x.reshape((t * n,) + x.shape[2:]), phi.reshape(t * n, -1)
    loss = jax.jit(lambda p: rnd.predictor_loss(phi, tr.curiosity.spec.apply(p, x)))
    losses = [float(loss(_seed0(state.agent.curiosity.params)))]
    for _ in range(4):
        state, _ = tr.step(state)
        losses.append(float(loss(_seed0(state.agent.curiosity.params))))
    assert all(b < a for a, b in zip(losses, losses[1:])), losses
    # Measured: 7.07 -> 6.66 and 4.24 -> 4.08 over 4 calls (two pool states); without learning, flat.
    assert losses[-1] < 0.98 * losses[0], losses


# ----------------------------------------------------------------------------------------------
# Packed seeds are independent runs
# ----------------------------------------------------------------------------------------------


def _run_calls(cfg, calls):
    tr, state, out = run_calls(cfg, calls)
    tr.close()
    return tr, state, out


def test_init_resets_the_pool_only_after_the_warmup_steps_have_run(monkeypatch):
    """`init` steps envpool's envs for the observation statistics in a jitted program that JAX
    dispatches without waiting, then resets the pool on the host. The reset must wait for that
    program: a reset in the middle of its steps changes the statistics and the first observations.
    Whether an unwaited reset lands in the middle depends on timing (with warm caches it did 2 runs
    in 3, a check of the resulting state alone caught it no more often), so the order is checked
    directly: recorders on the warm-up program, `trainer.wait_for_envs` and the pool's reset must
    see the warm-up dispatched, then a wait on the handle it returned, then the reset, with that
    handle ready when the reset runs. (A host callback cannot hold the program back instead: XLA's
    CPU client runs a program with host callbacks inline, not asynchronously.) The init's state
    must also equal that of an init composed from its pieces with an explicit wait."""
    cfg = replace(_cfg("rnd"), num_seeds=2)
    ref = trainer.make_train(cfg)
    handle, env = ref.pool.reset()
    keys = ref.seed_keys()
    agent = jax.jit(ref.over_seeds(ref._init_agent))(keys, ref.per_seed(env.obs))
    _, rms = jax.block_until_ready(ref._init_norm(handle, env, agent.obs_rms, keys))
    _, env0 = ref.pool.reset()
    want = (np.asarray(rms.mean), np.asarray(rms.var), np.asarray(env0.obs))
    ref.close()

    tr = trainer.make_train(cfg)
    events, warm = [], []
    init_norm, real_wait, real_reset = tr._init_norm, trainer.wait_for_envs, tr.pool.reset

    def record_warmup(*args):
        out = init_norm(*args)
        warm.append(out[0])
        events.append("warm-up dispatched")
        return out

    def record_wait(h):
        events.append("wait on the warm-up's handle" if warm and h is warm[-1] else "wait on another handle")
        real_wait(h)

    def record_reset():
        if warm:
            events.append("reset, warm-up done" if all(x.is_ready() for x in jax.tree.leaves(warm[-1]))
                          else "reset, warm-up still running")
        else:
            events.append("reset")
        return real_reset()

    monkeypatch.setattr(tr, "_init_norm", record_warmup)
    monkeypatch.setattr(tr.pool, "reset", record_reset)
    monkeypatch.setattr(trainer, "wait_for_envs", record_wait)
    try:
        state = tr.init()
        got = (np.asarray(state.agent.obs_rms.mean), np.asarray(state.agent.obs_rms.var), np.asarray(state.env.obs))
    finally:
        tr.close()
    assert events == ["reset", "warm-up dispatched", "wait on the warm-up's handle", "reset, warm-up done"], events
    for a, b in zip(got, want):
        np.testing.assert_array_equal(a, b)


def test_packed_seeds_equal_separate_single_seed_runs():
    """S = 2 seeds packed in one pool and one vmapped program give, seed for seed, the metrics and
    params of two single-seed runs with seeds 0 and 1: same envs (envpool seed (seed + s) * N + n),
    same keys, no data shared between seeds. Equal up to float rounding: the packed program runs the
    seeds under vmap, a single seed without it."""
    cfg = _cfg("rnd")
    tr, packed, out_p = _run_calls(replace(cfg, num_seeds=2), 2)
    assert tr.pool.num_envs == 2 * cfg.env.num_envs
    for m in out_p:
        assert m["policy_loss"].shape == (2,)
        for k in ("policy_loss", "value_loss_ext", "value_loss_int", "predictor_loss", "entropy", "intrinsic_reward"):
            assert np.all(np.isfinite(m[k])), k
    for s in range(2):
        _, single, out_s = _run_calls(replace(cfg, seed=s), 2)
        for mp, ms in zip(out_p, out_s):
            for k in ms.names():
                np.testing.assert_allclose(mp[k][s], ms[k][0], rtol=2e-3, atol=1e-4, err_msg=k)
        # Adam moves a param by about lr (1e-4) per step whatever its gradient's size, so where a
        # gradient is at rounding level (a bias at 0) its sign, and the step, may differ: 4 steps here.
        for a, b in zip(jax.tree.leaves(packed.agent.policy), jax.tree.leaves(single.agent.policy)):
            np.testing.assert_allclose(np.asarray(a[s]), np.asarray(b[0]), rtol=1e-3, atol=1e-3)
    # The two seeds are different runs.
    assert not np.allclose(out_p[-1]["intrinsic_error"][0], out_p[-1]["intrinsic_error"][1])
    w = jax.tree.leaves(packed.agent.policy)[0]
    assert not np.allclose(np.asarray(w[0]), np.asarray(w[1]))
