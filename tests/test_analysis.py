"""The paper's analyses: heterogeneity of random-policy frames and its command, kept checkpoints and
their resume round trip, the checkpoint probe end to end on a tiny run, and an older checkpoint's
probe scores against NumPy under its own observation statistics."""

import csv
import json

import numpy as np
import pytest

from farc_jax import analysis, run
from farc_jax.checkpoint import Checkpointer
from farc_jax.commands import heterogeneity as het_cmd
from farc_jax.commands import probe as probe_cmd
from farc_jax.analysis import far_modules, probe_ratios, ratios
from farc_jax.report.tables import read_heterogeneity_csv
from farc_jax.config import replace, to_dict
from farc_jax.presets import preset

pytestmark = pytest.mark.slow  # trainers, commands or subprocesses: not in `make test-fast`


def test_heterogeneity_of_random_frames_equals_numpy():
    frames = analysis.random_frames("Pong", 40, "raw", seed=3)
    assert frames.shape == (40, 210, 160) and frames.dtype == np.uint8
    x = frames.astype(np.float64)
    expect = np.mean(np.sqrt(np.mean((x - x.mean(axis=0)) ** 2, axis=0)))
    assert analysis.heterogeneity(frames) == pytest.approx(expect, rel=1e-12)
    np.testing.assert_array_equal(analysis.random_frames("Pong", 40, "raw", seed=3), frames)  # seeded
    small = analysis.random_frames("Pong", 10, "84", seed=3)
    assert small.shape == (10, 84, 84)


def test_heterogeneity_command_writes_the_table_and_the_rank_correlation(tmp_path, capsys):
    rc = het_cmd.main(["--games", "Pong", "Breakout", "Riverraid", "--steps", "30", "--out-dir", str(tmp_path)])
    assert rc == 0
    rows = list(csv.DictReader(open(tmp_path / "heterogeneity.csv")))
    assert [r["game"] for r in rows] == ["Pong", "Breakout", "Riverraid"]
    assert rows[0].keys() >= {"game", "policy", "source", "frames", "resolution", "heterogeneity", "paper_heterogeneity"}
    assert all(r["policy"] == "random" and r["frames"] == "30" and r["resolution"] == "raw" for r in rows)
    assert [float(r["paper_heterogeneity"]) for r in rows] == [2.2, 9.5, 30.4]
    data = json.loads((tmp_path / "heterogeneity.json").read_text())
    values = [float(r["heterogeneity"]) for r in rows]
    assert data["spearman_with_paper"] == pytest.approx(het_cmd.spearman(values, [2.2, 9.5, 30.4]))
    assert (tmp_path / "heterogeneity.png").exists() and "Spearman" in capsys.readouterr().out
    assert read_heterogeneity_csv(tmp_path / "heterogeneity.csv")["Pong"] == (values[0], "random")


def test_spearman_by_hand():
    assert het_cmd.spearman([1, 2, 3, 4], [10, 20, 30, 40]) == pytest.approx(1.0)
    assert het_cmd.spearman([1, 2, 3, 4], [4, 3, 2, 1]) == pytest.approx(-1.0)
    # ranks (1, 2, 3) against (1, 3, 2): 1 - 6 * 2 / (3 * 8) = 0.5
    assert het_cmd.spearman([5, 6, 7], [1, 9, 4]) == pytest.approx(0.5)


def test_probe_ratios_by_hand():
    scores = {100: np.array([2.0, 4.0, 0.0]), 300: np.array([1.0, 8.0, 5.0])}
    r = ratios(scores)
    np.testing.assert_allclose(r[100][:2], [1.0, 1.0])
    np.testing.assert_allclose(r[300][:2], [0.5, 2.0])
    assert np.isnan(r[300][2]) and np.isnan(r[100][2])  # the earliest score is 0 there
    raw = {"checkpoints": [{"frames": f, "intrinsic_reward": s.tolist()} for f, s in scores.items()]}
    np.testing.assert_allclose(probe_ratios(raw)[300][:2], [0.5, 2.0])


def test_far_probe_modules_by_hand():
    """FAR's routing and per-module entries of probe.json from made-up module scores, by hand."""
    m = {"slots": np.array([0, 3]), "created": np.array([0, 17]), "samples": np.array([40.0, 8.0]),
         "scores": np.array([[1.0, 2.0, 6.0, 4.0], [3.0, 1.0, 3.0, 2.0]]), "active": 3,
         "similarity": np.array([0.995, 0.2, 0.4, 0.999]), "chosen": np.array([0, 3, 3, 0])}
    first = np.array([2.0, 1.0, 3.0, 0.0])
    out = far_modules(m, first, psi=0.99)
    r = out["routing"]
    assert r["by_key"] == 0.5 and r["active_slot"] == 3 and r["steps_per_slot"] == {"0": 2, "3": 2}
    assert r["median_similarity"] == pytest.approx(0.6975)
    a, b = out["modules"]
    assert (a["slot"], a["created"], a["samples"], b["slot"], b["created"]) == (0, 0, 40.0, 3, 17)
    assert a["mean_intrinsic_reward"] == pytest.approx(3.25)
    assert a["mean_ratio_to_first"] == pytest.approx((0.5 + 2.0 + 2.0) / 3)  # the step where first is 0 is left out
    assert b["mean_ratio_to_first"] == pytest.approx((1.5 + 1.0 + 1.0) / 3)


def test_kept_checkpoints_survive_a_resume_and_feed_the_probe(tmp_path):
    """Checkpoints kept at 128 and 384 frames (calls 1 and 3 of 128 frames): the first is written
    before an interruption after call 2, the second after the resume; the rolling checkpoints still
    keep two. `farc probe` then scores the 128-frame policy's trajectory with both."""
    method = "far"
    cfg = replace(preset("test"), method=method, checkpoint_every=1, total_frames=4 * 128, run_dir=str(tmp_path),
                  name="k", checkpoint_keep_at=(128, 384))
    d = run.train(cfg, "test", progress=False, stop_after_calls=2)
    assert analysis.kept_checkpoints(d) == [128]
    run.train(cfg, "test", resume=True, progress=False)
    assert analysis.kept_checkpoints(d) == [128, 384]
    ck = Checkpointer(d / "checkpoints")
    assert ck.steps() == [3, 4]
    ck.close()
    assert probe_cmd.main([str(d), "--steps", "12"]) == 0
    data = json.loads((d / "probe.json").read_text())
    assert data["trajectory_frames"] == 128 and data["method"] == method and data["steps"] == 12
    assert [c["frames"] for c in data["checkpoints"]] == [128, 384]
    first, later = (np.asarray(c["intrinsic_reward"]) for c in data["checkpoints"])
    assert first.shape == (12,) and np.all(np.isfinite(first)) and np.all(first > 0)
    np.testing.assert_allclose(data["checkpoints"][0]["ratio_to_first"], 1.0)
    np.testing.assert_allclose(data["checkpoints"][1]["ratio_to_first"], later / first, rtol=1e-6)
    assert not np.allclose(later, first)  # the later curiosity learned
    assert (d / "probe.png").exists()
    for c in data["checkpoints"]:  # FAR's routing: every step goes to one live module
        assert sum(c["routing"]["steps_per_slot"].values()) == 12
        assert set(c["routing"]["steps_per_slot"]) <= {str(m["slot"]) for m in c["modules"]}
    # Every live module's scores hold the rule's score at the slot the rule chose, step by step.
    with analysis.RunCheckpoints(d) as ckpts:
        obs = ckpts.trajectory(ckpts.state(128), 12)
        state = ckpts.state(384)
        m, got = ckpts.modules(state, obs), ckpts.score(state, obs)
    row = np.searchsorted(m["slots"], m["chosen"])
    np.testing.assert_array_equal(m["slots"][row], m["chosen"])
    np.testing.assert_allclose(m["scores"][row, np.arange(12)], got, rtol=1e-6)


def _np_rnd_scores(tr, agent, obs_rms, obs):
    """RND's probe scores of obs [T, ...] recomputed by hand: the last frame normalized by `obs_rms`
    and clipped in NumPy (float64), the target and predictor nets, then half the squared error over
    sqrt(rew_rms.var + 1e-8) in NumPy; `agent` is one seed's."""
    import jax.numpy as jnp

    from farc_jax import nets

    x = np.asarray(nets.rnd_input(jnp.asarray(obs)), np.float64)  # [T, 84, 84, 1], the last frame
    x = np.clip((x - np.asarray(obs_rms.mean, np.float64)) / np.sqrt(np.asarray(obs_rms.var, np.float64) + 1e-8),
                -tr.cfg.rnd.obs_clip, tr.cfg.rnd.obs_clip)
    x = jnp.asarray(x, jnp.float32)
    phi = np.asarray(tr.curiosity.target.apply(agent.target, x), np.float64)
    pred = np.asarray(tr.curiosity.spec.apply(agent.curiosity.params, x), np.float64)
    return 0.5 * np.sum((pred - phi) ** 2, axis=-1) / np.sqrt(float(agent.curiosity.rew_rms.var) + 1e-8)


def test_an_older_kept_checkpoint_is_probed_under_its_own_observation_statistics(tmp_path, monkeypatch):
    """probe.json's scores of the older of two kept checkpoints (128 and 256 frames of an RND run)
    equal a NumPy recomputation under that checkpoint's own obs_rms, and not the one under the newest
    checkpoint's obs_rms (the statistics keep moving, so the two tell apart). The probe's trajectory
    and restored states are recorded as `probe_run` gets them."""
    import jax

    cfg = replace(preset("test"), method="rnd", checkpoint_every=100, total_frames=2 * 128, run_dir=str(tmp_path),
                  name="k", checkpoint_keep_at=(128, 256))
    d = run.train(cfg, "test", progress=False)
    seen = {}
    state, trajectory = analysis.RunCheckpoints.state, analysis.RunCheckpoints.trajectory

    def record_state(self, checkpoint=None):
        seen["trainer"] = self.trainer
        seen[checkpoint] = state(self, checkpoint)
        return seen[checkpoint]

    def record_trajectory(self, *args, **kw):
        seen["obs"] = trajectory(self, *args, **kw)
        return seen["obs"]

    monkeypatch.setattr(analysis.RunCheckpoints, "state", record_state)
    monkeypatch.setattr(analysis.RunCheckpoints, "trajectory", record_trajectory)
    data = analysis.probe_run(d, 12, log=lambda *_: None)
    assert [c["frames"] for c in data["checkpoints"]] == [128, 256]
    older, newest = (np.asarray(c["intrinsic_reward"], np.float64) for c in data["checkpoints"])
    tr, obs = seen["trainer"], seen["obs"]
    a_old, a_new = (jax.tree.map(lambda x: x[0], seen[f].agent) for f in (128, 256))
    own = _np_rnd_scores(tr, a_old, a_old.obs_rms, obs)
    np.testing.assert_allclose(older, own, rtol=1e-4)
    np.testing.assert_allclose(newest, _np_rnd_scores(tr, a_new, a_new.obs_rms, obs), rtol=1e-4)
    under_newest = _np_rnd_scores(tr, a_old, a_new.obs_rms, obs)
    assert np.max(np.abs(under_newest / own - 1)) > 1e-2  # the newest statistics would give other scores


def test_probe_needs_kept_checkpoints(tmp_path, capsys):
    from farc_jax.cli import main

    (tmp_path / "config.json").write_text(json.dumps({**to_dict(preset("test")), "preset": "test"}))
    assert main(["probe", str(tmp_path)]) == 2
    assert "kept no checkpoints" in capsys.readouterr().err
    assert main(["probe", str(tmp_path / "nope")]) == 2


def test_rnd_probe_score_is_the_predictor_error_over_the_reward_std():
    """RND's probe score of an observation, recomputed from the predictor, the target and the
    statistics by hand (NumPy after the nets)."""
    import jax

    from farc_jax import trainer

    tr = trainer.make_train(replace(preset("test"), method="rnd"))
    try:
        state = tr.init()
        rng = np.random.default_rng(0)
        obs = rng.integers(0, 255, size=(5, 4, 84, 84)).astype(np.uint8)
        got = analysis.score_observations(tr, state, obs)
        a = jax.tree.map(lambda x: x[0], state.agent)
        np.testing.assert_allclose(got, _np_rnd_scores(tr, a, a.obs_rms, obs), rtol=1e-4)
        with pytest.raises(Exception, match="no curiosity to probe"):
            ppo = trainer.make_train(replace(preset("test"), method="ppo"))
            try:
                analysis.score_observations(ppo, ppo.init(), obs)
            finally:
                ppo.close()
    finally:
        tr.close()
