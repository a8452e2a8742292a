"""The trainer end to end on CPU through the real envpool XLA path (preset `test`: 4 envs, 8-step
rollouts, tiny nets). Compiled trainers are shared per module to keep the suite short."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from farc_jax import train
from farc_jax.config import ConfigError, preset, replace, to_dict
from farc_jax.log import read_jsonl
from farc_jax.stats import RunningMeanStd


def _finite_losses(m, method):
    keys = ["policy_loss", "value_loss_ext", "entropy", "approx_kl", "clip_frac"]
    if method != "ppo":
        keys += ["value_loss_int", "predictor_loss", "intrinsic_reward"]
    for k in keys:
        assert np.all(np.isfinite(m[k])), k


# ----------------------------------------------------------------------------------------------
# Intrinsic-reward normalization: over time per env, never across envs
# ----------------------------------------------------------------------------------------------


def test_intrinsic_normalization_filters_over_time_per_env():
    gamma = 0.9
    errors = np.zeros((6, 3), np.float32)
    errors[:, 0] = 1.0  # env 0 always surprised, env 1 never, env 2 once
    errors[2, 2] = 4.0
    filt0 = np.array([0.5, 0.0, 0.0], np.float32)
    rewards, rms, filt = train.normalize_intrinsic(RunningMeanStd.create(()), jnp.asarray(filt0), jnp.asarray(errors), gamma)
    # Reference: the discounted return of each env over ITS OWN time axis.
    ref = np.zeros_like(errors)
    state = filt0.copy()
    for t in range(6):
        state = gamma * state + errors[t]
        ref[t] = state
    np.testing.assert_allclose(np.asarray(filt), ref[-1], rtol=1e-6)
    ref_rms = RunningMeanStd.create(()).update(jnp.asarray(ref.reshape(-1)))
    np.testing.assert_allclose(float(rms.var), float(ref_rms.var), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(rewards), errors / np.sqrt(float(ref_rms.var) + 1e-8), rtol=1e-5)
    # The common mistake (filtering along the env axis) gives another scale on this input.
    wrong = np.zeros_like(errors)
    for t in range(6):
        s = 0.0
        for n in range(3):
            s = gamma * s + errors[t, n]
            wrong[t, n] = s
    wrong_var = float(RunningMeanStd.create(()).update(jnp.asarray(wrong.reshape(-1))).var)
    assert abs(wrong_var - float(rms.var)) > 0.05


# ----------------------------------------------------------------------------------------------
# Nets: PatchConv is a convolution
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("h, c, o, k, s", [(84, 4, 16, 8, 4), (20, 16, 32, 4, 2), (9, 8, 8, 3, 1)])
def test_patch_conv_equals_flax_conv(h, c, o, k, s):
    import flax.linen as nn

    from farc_jax.nets import PatchConv

    x = jax.random.normal(jax.random.PRNGKey(1), (2, 3, h, h, c))
    conv = nn.Conv(o, (k, k), (s, s), padding="VALID")
    params = conv.init(jax.random.PRNGKey(0), x)
    params = {"params": {"kernel": params["params"]["kernel"], "bias": jax.random.normal(jax.random.PRNGKey(2), (o,))}}
    np.testing.assert_allclose(PatchConv(o, k, s).apply(params, x), conv.apply(params, x), rtol=1e-4, atol=1e-4)


def test_patch_conv_accelerator_path_gives_the_same_result(monkeypatch):
    from farc_jax.nets import PatchConv

    x = jax.random.normal(jax.random.PRNGKey(1), (2, 5, 84, 84, 4))
    conv = PatchConv(16, 8, 4)
    params = conv.init(jax.random.PRNGKey(0), x)
    y_cpu = conv.apply(params, x)
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    np.testing.assert_allclose(conv.apply(params, x), y_cpu, rtol=1e-4, atol=1e-4)


def test_patch_rnd_nets_equal_the_rnd_nets():
    from farc_jax import nets

    x = jax.random.normal(jax.random.PRNGKey(0), (3, 84, 84, 1))
    ref = nets.AtariPredictor((4, 8, 8), 16)
    p = ref.init(jax.random.PRNGKey(1), x)["params"]
    torso = {f"PatchConv_{i}": p["AtariTorso_0"][f"Conv_{i}"] for i in range(3)}
    q = {"PatchAtariTorso_0": torso, **{k: v for k, v in p.items() if k != "AtariTorso_0"}}
    out = nets.PatchAtariPredictor((4, 8, 8), 16).apply({"params": q}, x)
    np.testing.assert_allclose(out, ref.apply({"params": p}, x), rtol=1e-4, atol=1e-4)
    tgt = nets.AtariTarget((4, 8, 8), 16)
    p = tgt.init(jax.random.PRNGKey(2), x)["params"]
    q = {"PatchAtariTorso_0": {f"PatchConv_{i}": p["AtariTorso_0"][f"Conv_{i}"] for i in range(3)}, "Dense_0": p["Dense_0"]}
    np.testing.assert_allclose(
        nets.PatchAtariTarget((4, 8, 8), 16).apply({"params": q}, x), tgt.apply({"params": p}, x), rtol=1e-4, atol=1e-4
    )


# ----------------------------------------------------------------------------------------------
# Shared trainers
# ----------------------------------------------------------------------------------------------


def _cfg(method, **kw):
    cfg = preset("test")
    return replace(cfg, method=method, **kw)


def _trained(cfg, calls):
    """A trainer of `cfg` after `calls` jitted calls: yields (trainer, state, per-call metrics)."""
    tr = train.make_train(cfg)
    state = tr.init()
    out = []
    for _ in range(calls):
        state, m = tr.call(state)
        out.append(m)
    yield tr, state, out
    tr.close()


@pytest.fixture(scope="module")
def ppo_run():
    yield from _trained(_cfg("ppo"), 2)


@pytest.fixture(scope="module")
def rnd_run():
    yield from _trained(_cfg("rnd"), 3)


def _far_cfg():
    cfg = _cfg("far")
    # Low thresholds: fragment at any surprisal above the module mean after 4 samples, never skip
    # on key similarity, recall at any similarity above 0.5. Short episodes exercise the LSTM resets.
    return replace(
        cfg,
        env=replace(cfg.env, max_episode_steps=10),
        ppo=replace(cfg.ppo, policy="lstm"),
        far=replace(cfg.far, rho=1.0, psi=0.5, cos_skip=1.5, warmup=4),
    )


@pytest.fixture(scope="module")
def far_run():
    yield from _trained(_far_cfg(), 4)


def test_ppo_metrics_finite(ppo_run):
    tr, state, out = ppo_run
    for m in out:
        _finite_losses(m, "ppo")
    assert int(state.iteration) == 2
    assert np.all(np.isnan(out[0]["intrinsic_reward"]))


def test_rnd_metrics_finite_and_predictor_learns(rnd_run):
    tr, state, out = rnd_run
    for m in out:
        _finite_losses(m, "rnd")
        assert m["last_n_modules"][0] == 1
    # Observation statistics were initialized from random steps and keep merging rollouts.
    assert float(state.agent.obs_rms.count[0]) > tr.cfg.rnd.init_norm_steps * tr.N
    assert float(state.agent.curiosity.rew_rms.count[0]) > 0


def test_far_metrics_finite_with_fragmentations_and_recalls(far_run):
    tr, state, out = far_run
    for m in out:
        _finite_losses(m, "far")
    frags = sum(float(m["sum_fragmentations"][0]) for m in out)
    recalls = sum(float(m["sum_recalls"][0]) for m in out)
    assert frags > 0
    assert recalls > 0
    assert out[-1]["last_n_modules"][0] > 1
    assert out[-1]["last_n_modules"][0] <= tr.cfg.far.capacity


def test_lstm_state_resets_at_episode_starts(far_run):
    """Replaying a rollout from another start state changes nothing after each env's first episode
    start, and replaying it with the episode starts ignored does; the update's replay from the
    stored start state reproduces the rollout's log-probabilities."""
    tr, state, _ = far_run
    ones = jax.tree.map(jnp.ones_like, state.agent.carry)
    state = state.replace(agent=state.agent.replace(carry=ones))
    agent, env, handle, traj, start_carry = jax.jit(tr._rollout)(state, tr.pool.handle)
    tr.pool.handle = handle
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
    tr, state, _ = request.getfixturevalue(run)
    real, calls = tr.target, []

    class Counting:
        def apply(self, params, x):
            calls.append(x.shape)
            return real.apply(params, x)

    monkeypatch.setattr(tr, "target", Counting())
    # A fresh function, so the trace is not taken from the cache of the fixture's jitted call.
    jax.make_jaxpr(lambda s, h: tr._train_call(s, h))(state, tr.pool.handle)  # compiles nothing
    assert calls == [(tr.T * tr.N, 84, 84, 1)]


def test_far_storage_dtype_selects_the_ltm_storage():
    for dtype in ("float32", "bfloat16"):
        cfg = _cfg("far", far=replace(preset("test").far, storage_dtype=dtype))
        cur = train.FARCuriosity(cfg)
        shapes = jax.eval_shape(cur.init, jax.random.PRNGKey(0), jnp.zeros(cfg.rnd.width))  # allocates nothing
        stored = [x.dtype for x in jax.tree.leaves((shapes.ltm.params, shapes.ltm.opt_state)) if x.dtype != jnp.int32]
        assert cur.spec.dtype == jnp.dtype(dtype)
        assert stored and all(d == cur.spec.array_dtype for d in stored)  # bfloat16 as uint16 bit patterns
        assert all(d.itemsize == jnp.dtype(dtype).itemsize for d in stored)


# ----------------------------------------------------------------------------------------------
# Command line, bad input, run directory, resume
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "args, message",
    [
        (["--env.game", "Riverrad"], "unknown Atari game"),
        (["--env.num-envs", "5"], "not divisible by num_minibatches"),
        (["--far.capacity", "2"], "smaller than num_envs"),
        (["--rollout-len", "0"], "rollout_len must be positive"),
        (["--preset", "nope"], "unknown preset"),
    ],
)
def test_bad_input_stops_before_compile(args, message, capsys, tmp_path):
    rc = train.main(["--preset", "test", "--run-dir", str(tmp_path)] + args)
    assert rc == 2
    err = capsys.readouterr().err
    assert message in err
    assert err.count("\n") == 1
    assert not any(tmp_path.iterdir())


def test_resume_with_an_incompatible_config_is_refused(tmp_path):
    run = tmp_path / "r"
    run.mkdir()
    cfg = preset("test")
    (run / "config.json").write_text(json.dumps({**to_dict(cfg), "preset": "test"}))
    with pytest.raises(ConfigError, match="cannot resume .* env.num_envs was 4 and is now 8"):
        train.parse_args(["--resume", str(run), "--env.num-envs", "8"])
    cfg2, name, resume = train.parse_args(["--resume", str(run), "--total-frames", "999"])
    assert cfg2.total_frames == 999 and name == "test" and resume == run
    assert cfg2.env == cfg.env


def _rows(path):
    rows = read_jsonl(path)
    for r in rows:
        r.pop("sps")
        r.pop("time")
    return rows


def test_resume_after_a_crash_continues_the_run(tmp_path, monkeypatch, capsys):
    """Run A goes through uninterrupted; run B's third call returns a non-finite loss, which stops
    it with its last good checkpoint (call 2) kept; resuming B finishes it. B's lines up to the
    crash equal A's, the resumed lines continue where the checkpoint left off."""
    cfg = _cfg("ppo", checkpoint_every=1, total_frames=4 * 8 * 4 * 4, run_dir=str(tmp_path))
    a = train.train(replace(cfg, name="a"), "test", progress=False)
    assert (a / "done.json").exists()
    rows_a = _rows(a / "metrics.jsonl")
    assert [r["iteration"] for r in rows_a] == [1, 2, 3, 4]
    assert json.loads((a / "config.json").read_text())["preset"] == "test"
    assert any((a / "tb").iterdir())  # TensorBoard event file

    real_call = train.Trainer.call
    calls = {"n": 0}

    def crashing_call(self, state):
        state, m = real_call(self, state)
        calls["n"] += 1
        if calls["n"] == 3:
            m = dict(m, policy_loss=np.full_like(m["policy_loss"], np.nan))
        return state, m

    monkeypatch.setattr(train.Trainer, "call", crashing_call)
    cfg_b = replace(cfg, name="b")
    with pytest.raises(SystemExit) as exc:
        train.train(cfg_b, "test", progress=False)
    assert exc.value.code == 1
    assert "non-finite policy_loss" in capsys.readouterr().out
    b = tmp_path / "b"
    assert not (b / "done.json").exists()
    from farc_jax.checkpoint import Checkpointer

    ck = Checkpointer(b / "checkpoints")
    assert ck.latest() == 2
    ck.close()
    monkeypatch.setattr(train.Trainer, "call", real_call)

    messages = []
    train.train(cfg_b, "test", resume=True, progress=False, log=messages.append)
    assert any("envs restarted" in m for m in messages)
    assert "envs restarted" in (b / "events.log").read_text()
    rows_b = _rows(b / "metrics.jsonl")
    assert [r["iteration"] for r in rows_b] == [1, 2, 3, 4]
    assert rows_b[:2] == rows_a[:2]
    for r in rows_b[2:]:
        assert all(r[k] is not None for k in ("policy_loss", "value_loss_ext", "entropy"))
    assert json.loads((b / "done.json").read_text())["iteration"] == 4


def test_checkpoint_round_trip_restores_the_train_state(ppo_run, tmp_path):
    from farc_jax.checkpoint import Checkpointer

    tr, state, _ = ppo_run
    ck = Checkpointer(tmp_path / "ck")
    ck.save(7, state, {"iteration": int(state.iteration)})
    ck.wait()
    call, restored, meta = ck.restore(state)
    ck.close()
    assert call == 7 and meta["iteration"] == 2
    for x, y in zip(jax.tree.leaves(state), jax.tree.leaves(restored)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
