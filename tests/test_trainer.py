"""The trainer end to end on CPU through the real envpool XLA path (preset `test`: 4 envs, 8-step
rollouts, tiny nets). Compiled trainers are shared per module to keep the suite short."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from farc_jax import curiosity, trainer
from farc_jax.config import replace
from farc_jax.presets import preset
from farc_jax.stats import RunningMeanStd
from trainer_runs import run_calls

pytestmark = pytest.mark.slow  # trainers, commands or subprocesses: not in `make test-fast`


def _finite_losses(m, method):
    keys = ["policy_loss", "value_loss_ext", "entropy", "approx_kl", "clip_frac"]
    if method != "ppo":
        keys += ["value_loss_int", "predictor_loss", "intrinsic_reward"]
    for k in keys:
        assert np.all(np.isfinite(m[k])), k



# ----------------------------------------------------------------------------------------------
# Shared trainers
# ----------------------------------------------------------------------------------------------


def _cfg(method, **kw):
    cfg = preset("test")
    return replace(cfg, method=method, **kw)


def _host_copy(tree):
    return jax.tree.map(lambda x: np.array(x, copy=True), tree)


def _trained(cfg, calls):
    """A trainer of `cfg` after `calls` jitted calls: yields (trainer, state, per-call metrics, host
    copies of the initial agent's target and policy params)."""
    initial = {}
    tr, state, out = run_calls(cfg, calls, on_init=lambda s: initial.update(
        target=_host_copy(s.agent.target), policy=_host_copy(s.agent.policy)))
    yield tr, state, out, initial
    tr.close()


@pytest.fixture(scope="module")
def ppo_run():
    yield from _trained(_cfg("ppo"), 2)


@pytest.fixture(scope="module")
def rnd_run():
    yield from _trained(_cfg("rnd"), 3)


def _far_cfg():
    cfg = _cfg("far")
    # Low thresholds: fragment at any surprisal above the module mean after 4 samples, skip only on
    # an identical key (cos_skip 1, the top of its range), recall at any similarity above 0.5. Short episodes exercise the LSTM resets.
    return replace(
        cfg,
        env=replace(cfg.env, max_episode_steps=10),
        ppo=replace(cfg.ppo, policy="lstm"),
        far=replace(cfg.far, rho=1.0, psi=0.5, cos_skip=1.0, warmup=4),
    )


@pytest.fixture(scope="module")
def far_run():
    yield from _trained(_far_cfg(), 4)


def test_ppo_metrics_finite(ppo_run):
    tr, state, out, _ = ppo_run
    for m in out:
        _finite_losses(m, "ppo")
    assert int(state.iteration) == 2
    assert np.all(np.isnan(out[0]["intrinsic_reward"]))


def test_rnd_metrics_finite_and_predictor_learns(rnd_run):
    tr, state, out, _ = rnd_run
    for m in out:
        _finite_losses(m, "rnd")
        assert m["n_modules"][0] == 1
        assert np.isnan(m["frag_tested"][0])  # FAR's gates only
    # Observation statistics were initialized from random steps and keep merging rollouts.
    assert tr.curiosity.obs_norm_steps == tr.cfg.rnd.init_norm_rollouts * tr.T
    assert float(state.agent.obs_rms.count[0]) > tr.curiosity.obs_norm_steps * tr.N
    assert float(state.agent.curiosity.rew_rms.count[0]) > 0


def test_far_metrics_finite_with_fragmentations_and_recalls(far_run):
    tr, state, out, _ = far_run
    for m in out:
        _finite_losses(m, "far")
    frags = sum(float(m["fragmentations"][0]) for m in out)
    recalls = sum(float(m["recalls"][0]) for m in out)
    assert frags > 0
    assert recalls > 0
    # The test's gates: every fragmentation was a tested sample whose test fired and passed the
    # cosine gate (a fired one may still find no free slot).
    tested, fired, blocked = (sum(float(m[k][0]) for m in out) for k in ("frag_tested", "frag_fired", "frag_cos_blocked"))
    assert tested >= fired >= blocked >= 0 and fired - blocked >= frags
    assert all(float(m["frag_stat_max"][0]) >= tr.cfg.far.rho for m in out if float(m["fragmentations"][0]) > 0)
    assert out[-1]["n_modules"][0] > 1
    assert out[-1]["n_modules"][0] <= tr.cfg.far.capacity


def test_lstm_state_resets_at_episode_starts(far_run):
    """Replaying a rollout from another start state changes nothing after each env's first episode
    start, and replaying it with the episode starts ignored does; the update's replay from the
    stored start state reproduces the rollout's log-probabilities."""
    tr, state, _, _ = far_run
    ones = jax.tree.map(jnp.ones_like, state.agent.carry)
    state = state.replace(agent=state.agent.replace(carry=ones))
    agent, env, handle, traj, start_carry = jax.jit(tr.rollout)(state)
    params = jax.tree.map(lambda x: x[0], agent.policy)
    obs, first = traj.obs[0], traj.first[0]
    actions = traj.action[0]
    start = jax.tree.map(lambda x: x[0], start_carry)
    apply = jax.jit(tr.policy.apply)

    def logp(carry, f):
        _, logits, _, _ = apply(params, carry, obs, f)
        lp = jax.nn.log_softmax(logits)
        return np.asarray(jnp.take_along_axis(lp, actions[..., None], -1)[..., 0])

    replay = logp(start, first)
    np.testing.assert_allclose(replay, np.asarray(traj.logp[0]), rtol=1e-4, atol=1e-5)
    zeros = jax.tree.map(jnp.zeros_like, start)
    from_zero = logp(zeros, first)
    no_reset = logp(start, jnp.zeros_like(first))
    f = np.asarray(first)
    checked = 0
    for n in range(f.shape[1]):
        starts = np.flatnonzero(f[:, n])
        if len(starts) == 0 or starts[0] == 0:
            continue
        s = starts[0]
        np.testing.assert_allclose(from_zero[s:, n], replay[s:, n], rtol=1e-4, atol=1e-5)
        assert not np.allclose(from_zero[:s, n], replay[:s, n])
        assert not np.allclose(no_reset[s:, n], replay[s:, n])
        checked += 1
    assert checked > 0, "no episode started inside the rollout"


@pytest.mark.parametrize("run", ["rnd_run", "far_run"])
def test_target_features_are_computed_once_per_iteration(run, request, monkeypatch):
    """The fixed target runs once per iteration, on the whole rollout (Trainer._learn); scoring, FAR's
    decisions and every epoch and minibatch of the predictor update reuse those features."""
    tr, state, _, _ = request.getfixturevalue(run)
    real, calls = tr.curiosity.target, []

    class Counting:
        def apply(self, params, x):
            calls.append(x.shape)
            return real.apply(params, x)

    monkeypatch.setattr(tr.curiosity, "target", Counting())
    # A fresh function, so the trace is not taken from the cache of the fixture's jitted call.
    jax.make_jaxpr(lambda s: tr._train_call(s))(state)  # compiles nothing
    assert calls == [(tr.T * tr.N, 84, 84, 1)]


@pytest.mark.parametrize("run", ["rnd_run", "far_run"])
def test_the_target_params_are_bit_identical_after_training(run, request):
    """RND's target is a fixed random net (FAR's modules share it): after the fixture's training calls,
    in which the policy's params moved, every target param holds the bits it was initialized with."""
    tr, state, _, initial = request.getfixturevalue(run)
    assert int(state.iteration) > 0
    before, tree = jax.tree.flatten(initial["target"])
    after, tree_after = jax.tree.flatten(jax.device_get(state.agent.target))
    assert tree_after == tree and len(before) >= 2
    for b, a in zip(before, after):
        assert a.dtype == b.dtype and a.shape == b.shape and np.asarray(a).tobytes() == b.tobytes()
    policy = zip(jax.tree.leaves(initial["policy"]), jax.tree.leaves(jax.device_get(state.agent.policy)))
    assert any(not np.array_equal(b, a) for b, a in policy)  # the same calls trained the policy


def test_far_storage_dtype_selects_the_ltm_storage():
    for dtype in ("float32", "bfloat16"):
        cfg = _cfg("far", far=replace(preset("test").far, storage_dtype=dtype))
        cur = curiosity.FARCuriosity(cfg, (4, 84, 84))

        def init(k):
            return cur.init(k, cur.init_target(k), RunningMeanStd.create((84, 84, 1)), jnp.zeros((4, 4, 84, 84), jnp.uint8))

        shapes = jax.eval_shape(init, jax.random.PRNGKey(0))  # allocates nothing
        stored = [x.dtype for x in jax.tree.leaves((shapes.ltm.params, shapes.ltm.opt_state)) if x.dtype != jnp.int32]
        assert cur.spec.dtype == jnp.dtype(dtype)
        assert stored and all(d == cur.spec.array_dtype for d in stored)  # bfloat16 as uint16 bit patterns
        assert all(d.itemsize == jnp.dtype(dtype).itemsize for d in stored)


def test_checkpoint_round_trip_restores_the_train_state(ppo_run, tmp_path):
    from farc_jax.checkpoint import Checkpointer

    tr, state, _, _ = ppo_run
    ck = Checkpointer(tmp_path / "ck")
    ck.save(7, trainer.checkpoint_tree(state), {"iteration": int(state.iteration)})
    ck.wait()
    call, saved, meta = ck.restore(trainer.checkpoint_tree(state))
    ck.close()
    assert call == 7 and meta["iteration"] == 2
    restored = tr.restore(state, saved)
    for x, y in zip(jax.tree.leaves(state.agent.policy), jax.tree.leaves(restored.agent.policy)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert int(restored.iteration) == 2 and bool(restored.env.first.all())


def test_a_fresh_a_restarted_and_a_restored_state_run_one_train_program(tmp_path):
    """`init`, `restart_envs` (a phase switch) and `restore` (a resume) all hand the train call a
    state committed to the device (`trainer.on_device`), so it is one program throughout: the jitted
    call's cache holds one entry after a fresh call, a call after an env restart and a call after a
    checkpoint's restore. (A committed state and an uncommitted one lower to two programs, so a
    resumed run could not reuse the fresh run's program from a compilation cache.)"""
    from farc_jax.checkpoint import Checkpointer

    tr, state, _ = run_calls(_cfg("ppo"), 1)
    state, _ = tr.step(tr.restart_envs(state))
    ck = Checkpointer(tmp_path / "ck")
    ck.save(2, trainer.checkpoint_tree(state), {"iteration": int(state.iteration)})
    ck.wait()
    _, saved, _ = ck.restore(trainer.checkpoint_tree(state))
    ck.close()
    state, _ = tr.step(tr.restore(state, saved))
    assert tr._step._cache_size() == 1
    assert {x.sharding for x in jax.tree.leaves(state)} == {jax.sharding.SingleDeviceSharding(jax.devices()[0])}
    tr.close()


@struct.dataclass
class _OldTrainState:
    """The train state as checkpoints were written before the env handle joined it."""

    agent: object
    env: object
    iteration: object


def test_a_checkpoint_of_the_old_layout_restores(rnd_run, tmp_path):
    """Run directories written before the handle moved into the state still resume: their tree
    (agent, env, iteration as a dataclass) restores into `checkpoint_tree`."""
    from farc_jax.checkpoint import Checkpointer

    tr, state, _, _ = rnd_run
    ck = Checkpointer(tmp_path / "ck")
    ck.save(3, _OldTrainState(agent=state.agent, env=state.env, iteration=state.iteration), {"iteration": 3})
    ck.wait()
    _, saved, _ = ck.restore(trainer.checkpoint_tree(state))
    ck.close()
    for x, y in zip(jax.tree.leaves(state.agent), jax.tree.leaves(saved["agent"])):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    state, m = tr.step(tr.restore(state, saved))  # and it trains on
    assert int(state.iteration) == 4 and np.all(np.isfinite(m["predictor_loss"]))


def test_init_is_a_function_of_the_keys():
    tr = trainer.make_train(_cfg("ppo", num_seeds=2))
    try:
        keys = tr.seed_keys()
        np.testing.assert_array_equal(np.asarray(keys), np.stack([jax.random.PRNGKey(0), jax.random.PRNGKey(1)]))
        a, b = tr.init(keys), tr.init(keys)
        c = tr.init(keys[::-1])
        for x, y, z in zip(jax.tree.leaves(a.agent.policy), jax.tree.leaves(b.agent.policy), jax.tree.leaves(c.agent.policy)):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
            np.testing.assert_array_equal(np.asarray(x)[::-1], np.asarray(z))  # seed s's params follow its key
        with pytest.raises(ValueError, match="one raw key per packed seed"):
            tr.init(jax.random.PRNGKey(0))
    finally:
        tr.close()


def test_metrics_reduce_by_their_declared_reduction():
    rng = np.random.default_rng(0)
    values = {k: rng.normal(size=(5, 2)).astype(np.float32) for k in ("episodes", "policy_loss", "n_modules", "frag_stat_max")}
    m = trainer.Metrics.make(**values)
    assert np.isnan(np.asarray(m.recalls)) and np.isnan(np.asarray(m["table_load"]))  # not given: NaN
    m = jax.tree.map(lambda v: np.broadcast_to(v, (5, 2)), m)  # as the trainer's vmap and scan give them
    r = jax.tree.map(lambda *v: np.stack(v), *[m, m]).reduce(axis=0, xp=np)  # host path: two calls
    np.testing.assert_allclose(r.episodes, 2 * values["episodes"], rtol=1e-6)
    r = m.reduce(axis=0)  # device path: the iterations of one call
    np.testing.assert_allclose(r.episodes, values["episodes"].sum(0), rtol=1e-6)
    np.testing.assert_allclose(r.policy_loss, values["policy_loss"].mean(0), rtol=1e-6)
    np.testing.assert_array_equal(r.n_modules, values["n_modules"][-1])
    np.testing.assert_array_equal(r.frag_stat_max, values["frag_stat_max"].max(0))
    assert {trainer.Metrics.reduction(k) for k in trainer.Metrics.names()} == {"sum", "mean", "max", "last"}
    with pytest.raises(TypeError, match="unknown metrics"):
        trainer.Metrics.make(retrun=1.0)
