"""`farc report`: statistics with known answers (rliable's against a NumPy hand computation) and a
full report from synthetic run directories."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from farc_jax.analysis import far_modules, heterogeneity
from farc_jax.commands import report as report_cmd
from farc_jax.report.figures import normalized_by_mean
from farc_jax.report.reference import load_reference
from farc_jax.report.runs import PROBE_FILE, episodes_per_line, final_score, load_runs, save_probe, save_trajectory
from farc_jax.report import stats
from farc_jax.report.stats import human_normalized, relative_improvement, signs_differ
from farc_jax.report.tables import compute


def _np_iqm(values) -> float:
    """The oracle's IQM: drop int(0.25 n) values at each end of the sorted sample, average the rest."""
    x = np.sort(np.asarray(values, np.float64).reshape(-1))
    cut = int(0.25 * x.size)
    return float(x[cut:x.size - cut].mean())


def _np_aggregates(games: list[np.ndarray]) -> np.ndarray:
    """The oracle's median, IQM, mean and optimality gap of per-game score vectors."""
    means = np.array([g.mean() for g in games])
    pooled = np.concatenate(games)
    return np.array([np.median(means), _np_iqm(pooled), means.mean(), 1.0 - np.minimum(pooled, 1.0).mean()])


def _np_bootstrap(games: list[np.ndarray], statistic, reps: int, seed: int) -> np.ndarray:
    """The oracle's 95% percentile CIs [2, K] of a stratified bootstrap: every replicate resamples
    each game's seeds with replacement, game after game, drawing as rliable does (np.random.choice
    from NumPy's global state, seeded once)."""
    np.random.seed(seed)
    draws = np.array([statistic([g[np.random.choice(g.size, (g.size, 1), replace=True)[:, 0]] for g in games])
                      for _ in range(reps)])
    return np.percentile(draws, [2.5, 97.5], axis=0)


def test_aggregates_equal_a_hand_computation():
    # The IQM's known answers. n = 8: drop 2 at each end of the sorted values -> mean of 3, 4, 5, 6.
    assert stats.aggregates({"a": [8, 1, 7, 2], "b": [6, 3, 5, 4]}, reps=0)["iqm"].point == pytest.approx(4.5)
    # n = 10: drop 2 each end of [-50, 0, 1, 2, 3, 4, 5, 6, 9, 100] -> mean(1..6) = 3.5.
    assert stats.aggregates({"a": [100, -50, 3, 4, 5], "b": [6, 9, 0, 1, 2]}, reps=0)["iqm"].point == pytest.approx(3.5)
    # n = 3: int(0.75) = 0 values dropped.
    assert stats.aggregates({"a": [1, 2, 9]}, reps=0)["iqm"].point == pytest.approx(4.0)
    # A fixed small score table (seeded), games with 3 to 5 seeds: rliable's four aggregates and
    # their CIs equal the oracle's.
    rng = np.random.default_rng(7)
    table = {g: rng.normal(loc=0.4 * i, scale=0.5, size=n) for i, (g, n) in enumerate([("a", 3), ("b", 4), ("c", 3), ("d", 5)])}
    games = list(table.values())
    before = np.random.get_state()[1].copy()
    got = stats.aggregates({g: v.tolist() for g, v in table.items()}, reps=400, seed=3)
    np.testing.assert_array_equal(np.random.get_state()[1], before)  # NumPy's global state is put back
    assert list(got) == ["median", "iqm", "mean", "optimality_gap"]
    np.testing.assert_allclose([got[m].point for m in got], _np_aggregates(games), rtol=1e-12)
    ci = _np_bootstrap(games, _np_aggregates, 400, seed=3)
    np.testing.assert_allclose([got[m].low for m in got], ci[0], rtol=1e-12)
    np.testing.assert_allclose([got[m].high for m in got], ci[1], rtol=1e-12)
    assert all(got[m].low < got[m].point < got[m].high for m in got)
    # The same seed, the same CI; no finite score, no estimate; an unknown aggregate, one sentence.
    assert stats.aggregates(table, ("iqm",), reps=400, seed=3)["iqm"] == got["iqm"]
    assert math.isnan(stats.aggregates({"a": [math.nan]}, ("iqm",))["iqm"].point)
    with pytest.raises(ValueError, match="unknown aggregate 'max'"):
        stats.aggregates(table, ("max",))


def test_one_seed_in_a_game_leaves_the_ci_not_available():
    got = stats.aggregates({"a": [0.5], "b": [1.0, 2.0]}, reps=100)
    assert got["iqm"].point == pytest.approx(_np_iqm([0.5, 1.0, 2.0])) and got["median"].point == pytest.approx(1.0)
    assert not any(e.has_ci for e in got.values()) and math.isnan(got["iqm"].low)
    p, games = stats.probability_of_improvement({"a": [2.0]}, {"a": [1.0]}, reps=100)
    assert (p.point, games, p.has_ci) == (1.0, ["a"], False)


def test_probability_of_improvement():
    x = {"a": [1.0, 2.0, 3.0], "b": [5.0, 6.0]}
    # One method above the other on every run of every game: 1.0, and its CI is [1, 1].
    p, games = stats.probability_of_improvement({g: [v + 10 for v in vs] for g, vs in x.items()}, x, reps=200)
    assert (p.point, p.low, p.high, games) == (1.0, 1.0, 1.0, ["a", "b"])
    assert stats.probability_of_improvement(x, {g: [v + 10 for v in vs] for g, vs in x.items()}, reps=0)[0].point == 0.0
    # Two identical score sets: 0.5, the same seeds in another order too; the CI holds 0.5.
    assert stats.probability_of_improvement(x, x, reps=0)[0].point == 0.5
    p, _ = stats.probability_of_improvement(x, {g: vs[::-1] for g, vs in x.items()}, reps=300)
    assert p.point == 0.5 and p.low < 0.5 < p.high
    # By hand: game a, X = 3 4 1 against Y = 2 2 -> 4 of 6 pairs above; game b, 1 tie of 1 -> 1/2;
    # game c only in X is left out.
    p, games = stats.probability_of_improvement({"a": [3.0, 4.0, 1.0], "b": [7.0], "c": [1.0]}, {"a": [2.0, 2.0], "b": [7.0]},
                                                reps=0)
    assert p.point == pytest.approx((4 / 6 + 0.5) / 2) and games == ["a", "b"]
    assert stats.probability_of_improvement({"a": [1.0]}, {"b": [1.0]})[1] == []


def test_performance_profiles_count_the_runs_above_each_threshold():
    taus = np.array([0.0, 1.5, 2.5, 10.0])
    got = stats.performance_profiles({"m": {"a": [1.0, 2.0], "b": [3.0, 4.0]}, "one": {"a": [1.0], "b": [3.0]}}, taus, reps=200)
    profile, band = got["m"]
    np.testing.assert_allclose(profile, [1.0, 0.75, 0.5, 0.0])
    assert band.shape == (2, 4) and np.all(band[0] <= profile) and np.all(profile <= band[1])
    np.testing.assert_allclose(band[:, -1], 0.0)  # no resample has a run above 10
    np.testing.assert_allclose(got["one"][0], [1.0, 0.5, 0.5, 0.0])
    assert got["one"][1] is None  # one seed per game: no band


def test_human_normalization_uses_the_reference_scores():
    refs = load_reference()
    assert len(refs) == 16
    pong = refs["Pong"]
    assert (pong.random, pong.human) == (-20.7, 14.6)
    assert human_normalized(14.6, pong.random, pong.human) == pytest.approx(1.0)
    assert human_normalized(-20.7, pong.random, pong.human) == pytest.approx(0.0)
    bo = refs["Breakout"]
    assert human_normalized(30.5 + 28.8, bo.random, bo.human) == pytest.approx(2.0)
    assert refs["Jamesbond"].paper == {"ppo": 3060.7, "rnd": 2946.2, "far": 13073.0}


def test_relative_improvement_sign_rule():
    assert relative_improvement(110.0, 100.0) == pytest.approx(0.1)
    assert relative_improvement(90.0, 100.0) == pytest.approx(-0.1)
    # Both negative: the formula's sign is flipped, so "less negative" is an improvement.
    assert relative_improvement(-1.0, -4.1) == pytest.approx((4.1 - 1.0) / 4.1)  # Pitfall in the paper
    assert relative_improvement(-8.0, -5.1) == pytest.approx(-(8.0 - 5.1) / 5.1)  # Tennis in the paper
    assert math.isnan(relative_improvement(5.0, 0.0))
    # Mixed signs: the formula as written (the report flags these games).
    assert relative_improvement(5.0, -5.0) == pytest.approx(-2.0)
    assert signs_differ(5.0, -5.0) and not signs_differ(-1.0, -4.1)


def test_heterogeneity_of_a_synthetic_trajectory():
    frames = np.zeros((4, 84, 84), np.uint8)
    frames[1::2, :42, :] = 10  # top half alternates 0, 10, 0, 10: std 5; bottom half constant: std 0
    assert heterogeneity(frames) == pytest.approx(2.5)
    assert heterogeneity(np.full((5, 84, 84), 200, np.uint8)) == 0.0
    # Mean over pixels of the per-pixel std across time (population std).
    x = np.random.default_rng(1).integers(0, 256, size=(7, 6, 5)).astype(np.uint8)
    expected = np.mean([[np.std(x[:, h, w].astype(float)) for w in range(5)] for h in range(6)])
    assert heterogeneity(x) == pytest.approx(expected)
    with pytest.raises(ValueError):
        heterogeneity(np.zeros((84, 84)))


def test_final_score_uses_the_last_100_episodes():
    # Per-line counts: 50 episodes at 1, 60 at 2, 60 at 3 -> the last 2 lines hold 120 episodes.
    rows = [
        {"episodic_return": 1.0, "episodes": 50},
        {"episodic_return": None, "episodes": 0},
        {"episodic_return": 2.0, "episodes": 60},
        {"episodic_return": 3.0, "episodes": 60},
    ]
    assert final_score(rows) == pytest.approx((2 * 60 + 3 * 60) / 120)
    assert final_score(rows, last_episodes=10) == pytest.approx(3.0)
    # Without an `episodes` field each line with a return is one episode.
    bare = [{"episodic_return": r["episodic_return"]} for r in rows]
    assert episodes_per_line(bare) == [1, 0, 1, 1]
    assert final_score(bare) == pytest.approx(2.0)
    # Fewer than 100 episodes: all of them.
    assert final_score(rows[:1]) == 1.0
    assert math.isnan(final_score([{"episodic_return": None, "episodes": 0}]))


def test_identical_seeds_leave_nothing_to_resample():
    got = stats.aggregates({"a": [1.0, 1.0], "b": [2.0, 2.0], "c": [5.0, 5.0]}, ("iqm",), reps=200)["iqm"]
    assert got.point == got.low == got.high == pytest.approx(_np_iqm([1, 1, 2, 2, 5, 5]))


# ---------------------------------------------------------------------------------------------
# Synthetic run directories
# ---------------------------------------------------------------------------------------------

SCORES = {  # (game, method) -> final score per seed (seeds 0, 1)
    ("Pong", "ppo"): [-20.7, -3.05],
    ("Pong", "rnd"): [14.6, -3.05],
    ("Pong", "far"): [14.6, 14.6],
    ("Breakout", "ppo"): [1.7, 1.7],
    ("Breakout", "rnd"): [30.5, 59.3],
    ("Breakout", "far"): [59.3, 88.1],
}


def write_run(root: Path, name: str, game: str, method: str, finals: list[float], total_frames=4096, rho=10.0, psi=0.99, done=True):
    d = root / name
    d.mkdir(parents=True)
    cfg = {"method": method, "env": {"game": game}, "far": {"rho": rho, "psi": psi}, "total_frames": total_frames, "seed": 0, "num_seeds": len(finals), "preset": "test"}
    (d / "config.json").write_text(json.dumps(cfg))
    lines = []
    for it in range(1, 6):
        for seed, final in enumerate(finals):
            # Early lines: 100 episodes at a score of -1000 that the final score must not see.
            ret = -1000.0 if it <= 2 else (final if it >= 4 else None)
            eps = 100 if it <= 2 else (50 if it >= 4 else 0)
            lines.append({
                "seed": seed, "step": it * 256, "frames": it * 1024, "episodic_return": ret, "episodes": eps,
                "intrinsic_reward": 0.1, "first_obs_intrinsic": 0.1 * it if method != "ppo" else None,
                "n_modules": (it + seed) if method == "far" else None,
                "fragmentations": 1 if method == "far" else 0, "recalls": 0,
            })
    (d / "metrics.jsonl").write_text("".join(json.dumps(l) + "\n" for l in lines))
    if done:
        (d / "done.json").write_text("{}")
    return d


@pytest.fixture
def runs_dir(tmp_path):
    root = tmp_path / "runs"
    for (game, method), finals in SCORES.items():
        write_run(root, f"{game}_{method}_s0-1", game, method, finals)
    # A trajectory for Pong (heterogeneity 2.5) and a probe file for Pong FAR.
    frames = np.zeros((4, 84, 84), np.uint8)
    frames[1::2, :42, :] = 10
    save_trajectory(root / "Pong_far_s0-1", frames, frames_trained=4096)
    save_probe(root / "Pong_far_s0-1", "Pong", "far", 0, 20_000_000,
                      {f: [1.0 / (i + 1)] * 10 for i, f in enumerate([20_000_000, 60_000_000, 100_000_000])})
    # FAR's routing and modules (as `farc probe` adds them) on the 60M checkpoint.
    path = root / "Pong_far_s0-1" / PROBE_FILE
    probe = json.loads(path.read_text())
    probe["checkpoints"][1].update(far_modules(
        {"slots": np.array([0, 2]), "created": np.array([0, 9]), "samples": np.array([10.0, 5.0]),
         "scores": np.array([[0.5] * 10, [4.0] * 10]), "active": 2, "similarity": np.array([1.0] * 3 + [0.1] * 7),
         "chosen": np.array([0] * 3 + [2] * 7)}, np.ones(10), psi=0.99))
    path.write_text(json.dumps(probe))
    # Sensitivity runs on Jamesbond in a sub-folder, with a sweep's _sweep folder beside them.
    sens = root / "sensitivity"
    write_run(sens, "Jamesbond_rnd_s0-1", "Jamesbond", "rnd", [100.0, 200.0], total_frames=8192)
    for rho, psi, f in [(5.0, 0.99, 300.0), (10.0, 0.99, 400.0), (10.0, 0.95, 500.0)]:
        write_run(sens, f"Jamesbond_far_rho{rho:g}_psi{psi:g}_s0-1", "Jamesbond", "far", [f, f + 10], total_frames=8192, rho=rho, psi=psi)
    (sens / "_sweep" / "x").mkdir(parents=True)
    (sens / "_sweep" / "x" / "config.json").write_text("{}")
    (sens / "_sweep" / "x" / "metrics.jsonl").write_text("")
    return root


def test_report_from_synthetic_runs(runs_dir):
    assert report_cmd.main([str(runs_dir), "--bootstrap", "100"]) == 0
    out = runs_dir / "report"
    md = (out / "report.md").read_text()
    for png in ("learning_curves.png", "first_obs_intrinsic.png", "iqm.png", "fragments_vs_heterogeneity.png", "checkpoint_probe.png",
                "first_obs_intrinsic_normalized.png", "relative_vs_heterogeneity.png", "relative_vs_fragments.png",
                "performance_profiles.png"):
        assert (out / png).stat().st_size > 1000, png
        assert f"]({png})" in md

    refs = load_reference()
    runs = load_runs(runs_dir)
    assert len(runs) == 12 + 8  # 6 main dirs x 2 seeds + 4 sensitivity dirs x 2 seeds; _sweep skipped
    rep = compute(runs, refs, reps=100)  # the command's replicates: the same CIs as report.md
    # Final scores are the last lines' returns (the -1000 episodes are more than 100 episodes ago).
    for key, finals in SCORES.items():
        assert rep.scores[key] == pytest.approx(finals), key
    # Human-normalized: Pong FAR 14.6 -> 1.0; Breakout RND 30.5, 59.3 -> 1.0, 2.0.
    assert rep.normalized[("Pong", "far")] == pytest.approx([1.0, 1.0])
    assert rep.normalized[("Breakout", "rnd")] == pytest.approx([1.0, 2.0])
    # IQM pools (seed, game). The Jamesbond RND run and the rho 10 / psi 0.99 FAR run are default
    # settings, so they join the main table. RND: Pong 1.0, 0.5; Breakout 1.0, 2.0; Jamesbond
    # (100 - 29) / 273.8, (200 - 29) / 273.8 -> sorted 0.259 0.5 0.624 1 1 2 -> drop one at each end.
    jb = [(100 - 29) / 273.8, (200 - 29) / 273.8]
    rnd = rep.aggregates["rnd"]
    assert rnd["iqm"].point == pytest.approx((0.5 + jb[1] + 1.0 + 1.0) / 4)
    assert rep.pooled["rnd"] == (6, ["Breakout", "Jamesbond", "Pong"])
    # The games' means 0.75, 1.5, 0.442: median 0.75, mean 0.897; the optimality gap clips at 1:
    # 1 - mean(1, 0.5, 1, 1, 0.259, 0.624).
    assert rnd["median"].point == pytest.approx(0.75)
    assert rnd["mean"].point == pytest.approx((0.75 + 1.5 + np.mean(jb)) / 3)
    assert rnd["optimality_gap"].point == pytest.approx(1 - (3.5 + jb[0] + jb[1]) / 6)
    assert all(e.low <= e.point <= e.high for e in rnd.values())
    jf = [(400 - 29) / 273.8, (410 - 29) / 273.8]
    # FAR: Pong 1, 1; Breakout 2, 3; Jamesbond 1.355, 1.391 -> mean of 1, 1.355, 1.391, 2.
    assert rep.aggregates["far"]["iqm"].point == pytest.approx((1.0 + jf[0] + jf[1] + 2.0) / 4)
    assert rep.aggregates["far"]["optimality_gap"].point == 0.0  # every FAR score is at or above human level
    # PPO: Pong 0, 0.5; Breakout 0, 0 -> mean of 0, 0.
    assert rep.aggregates["ppo"]["iqm"].point == pytest.approx(0.0)
    # P(FAR > RND) from the final scores, by hand: Pong FAR 14.6 14.6 vs RND 14.6 -3.05 -> (0.5 + 1 + 0.5 + 1) / 4;
    # Breakout 59.3 88.1 vs 30.5 59.3 -> (1 + 0.5 + 1 + 1) / 4; Jamesbond 400 410 vs 100 200 -> 1.
    p_rnd, games = rep.improvement["rnd"]
    assert p_rnd.point == pytest.approx((0.75 + 0.875 + 1.0) / 3) and sorted(games) == ["Breakout", "Jamesbond", "Pong"]
    assert p_rnd.low <= p_rnd.point <= p_rnd.high <= 1.0
    assert rep.improvement["ppo"][0].point == pytest.approx(1.0) and sorted(rep.improvement["ppo"][1]) == ["Breakout", "Pong"]
    # Performance profiles: FAR's runs are all at or above 1, PPO's all at or below 0.5.
    taus = rep.profile_taus
    assert taus[0] == 0.0 and taus[-1] == pytest.approx(3.0)
    np.testing.assert_allclose(rep.profiles["far"][0][taus < 1.0], 1.0)
    np.testing.assert_allclose(rep.profiles["ppo"][0][taus >= 0.5], 0.0)
    # Relative improvement from the means: Pong FAR 14.6 vs RND 5.775; Breakout 73.7 vs 44.9.
    assert rep.relative["Pong"] == pytest.approx((14.6 - 5.775) / 5.775)
    assert rep.relative["Breakout"] == pytest.approx((73.7 - 44.9) / 44.9)
    assert rep.heterogeneity["Pong"] == (pytest.approx(2.5), 1)
    # n_modules at the last line: it = 5 plus the seed -> 5 and 6.
    assert rep.fragments["Pong"][0] == pytest.approx(5.5)
    assert rep.fragments["Pong"][2] == pytest.approx(5.0)  # 5 fragmentations per seed
    # Sensitivity: only the Jamesbond runs (the main table has one FAR setting per game).
    assert set(rep.sensitivity) == {"Jamesbond"}
    table = rep.sensitivity["Jamesbond"]["table"]
    assert table[(5.0, 0.99)] == pytest.approx([300.0, 310.0]) and table["rnd"] == pytest.approx([100.0, 200.0])
    assert len(rep.probes) == 1
    assert "| Pong | 0 | 60.0M | 30.0% | 2 | 0: 0.500, 2: 4.000 |" in md

    # The paper's numbers stand beside ours.
    pong_row = next(l for l in md.splitlines() if l.startswith("| Pong |") and "±" in l and "14.600 ± 0.000" not in l)
    assert "14.6 ± 0.0 | 20.6" in pong_row  # FAR ours, FAR paper
    assert "| RND | 0.750 [" in md and f"| {rnd['iqm'].point:.3f} [{rnd['iqm'].low:.3f}, {rnd['iqm'].high:.3f}] |" in md
    assert "| 6 | 0.68 |" in md and "[n/a]" not in md
    opening = md.splitlines()[4]
    assert opening.startswith(f"**P(FAR > RND) = {p_rnd.point:.2f}** (95% CI [{p_rnd.low:.2f}, {p_rnd.high:.2f}]; 3 games); "
                              "**P(FAR > PPO) = 1.00**"), opening
    assert "2.5 (n=1) | 2.2" in md  # Pong heterogeneity, paper 2.2
    assert "5339.8 (rho table)" in md and "12719.5 (psi table)" in md
    assert "**Final score**" in md and "last 100 finished episodes" in md
    rows = list(__import__("csv").DictReader((out / "scores.csv").read_text().splitlines()))
    assert len(rows) == 20
    pong_rnd = [r for r in rows if r["run"] == "Pong_rnd_s0-1"]
    assert [float(r["final_score"]) for r in pong_rnd] == pytest.approx([14.6, -3.05])
    assert [float(r["human_normalized"]) for r in pong_rnd] == pytest.approx([1.0, 0.5])
    # PPO has no Jamesbond run: its IQM pools other games than RND's and FAR's, and the report says so.
    assert "PPO: Breakout, Pong; RND: Breakout, Jamesbond, Pong" in md


def test_a_report_over_one_seed_per_game_marks_its_cis_not_available(tmp_path):
    root = tmp_path / "runs"
    for (game, method), finals in SCORES.items():
        write_run(root, f"{game}_{method}_s0", game, method, finals[:1])
    assert report_cmd.main([str(root), "--bootstrap", "50"]) == 0
    md = (root / "report" / "report.md").read_text()
    assert (root / "report" / "performance_profiles.png").stat().st_size > 1000
    assert "| RND | 1.000 [n/a] | 1.000 [n/a] | 1.000 [n/a] | 0.000 [n/a] | 2 | 0.68 |" in md
    assert "[n/a]: no CI, because a game has a single seed." in md
    assert "**P(FAR > RND) = 0.75** (CI n/a: a game has a single seed; 2 games)" in md.splitlines()[4]


def test_report_rejects_an_empty_folder(tmp_path, capsys):
    assert report_cmd.main([str(tmp_path)]) == 2
    assert "no run directories" in capsys.readouterr().err


def test_a_run_without_metric_lines_is_listed(tmp_path):
    d = tmp_path / "runs" / "Pong_far_s0-1"
    d.mkdir(parents=True)
    (d / "config.json").write_text(json.dumps({"method": "far", "env": {"game": "Pong"}, "seed": 0, "num_seeds": 2, "total_frames": 2048}))
    (d / "metrics.jsonl").write_text("")
    write_run(tmp_path / "runs", "Pong_rnd_s0", "Pong", "rnd", [1.0])
    assert report_cmd.main([str(tmp_path / "runs"), "--bootstrap", "50"]) == 0
    md = (tmp_path / "runs" / "report" / "report.md").read_text()
    assert "| Pong_far_s0-1 | 1 | Pong | FARCuriosity | rho=10 psi=0.99 | – / 2048 | 0 | no |" in md
    assert "| Pong | 5120 | 1.0 ± 0.0 | 20.5 | – | 20.6 |" in md
    assert "| Pong | – | 2.2 | – | – | – |" in md  # no FAR metric lines: no module counts
    assert "pool different games" not in md  # only RND has aggregates
    assert "P(FAR > RND), P(FAR > PPO): no game has FAR and RND or PPO main-table runs." in md


def test_first_obs_normalization_by_its_mean():
    np.testing.assert_allclose(normalized_by_mean(np.array([1.0, 2.0, 3.0])), [0.5, 1.0, 1.5])
    assert np.isnan(normalized_by_mean(np.zeros(3))).all()


def test_heterogeneity_csv_fills_games_without_a_trajectory(runs_dir, tmp_path):
    csv_path = tmp_path / "heterogeneity.csv"
    csv_path.write_text("game,policy,source,frames,resolution,heterogeneity,paper_heterogeneity\n"
                        "Pong,random,uniform random,100,raw,9.0,2.2\n"
                        "Breakout,random,uniform random,100,raw,3.0,9.5\n"
                        "Breakout,checkpoint,runs/x,100,84,4.0,9.5\n")
    rep = compute(load_runs(runs_dir), load_reference(), reps=50, heterogeneity_csv=csv_path)
    assert rep.heterogeneity["Pong"] == (pytest.approx(2.5), 1)  # its trajectory.npz wins
    assert rep.heterogeneity["Breakout"] == (4.0, 1)  # the checkpoint policy's row before the random one


@pytest.mark.slow
def test_report_files_go_to_a_wandb_run_offline(runs_dir, monkeypatch):
    pytest.importorskip("wandb")
    monkeypatch.setenv("WANDB_SILENT", "true")
    assert report_cmd.main([str(runs_dir), "--bootstrap", "50", "--wandb", "--wandb-mode", "offline",
                            "--wandb-group", "smoke"]) == 0
    (folder,) = list((runs_dir / "report" / "wandb").glob("offline-run-*"))
    saved = {p.name for p in (folder / "files").iterdir()}
    assert {"report.md", "scores.csv"} <= saved and any(n.endswith(".png") for n in saved)
