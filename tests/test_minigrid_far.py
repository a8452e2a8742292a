"""`farc minigrid-far`: PPO vs RND vs FARCuriosity on MiniGrid. The summary against a hand
computation, and the command end to end on a tiny configuration (the trainer's real path: the RND
input, nets and FAR decisions on MiniGrid are held to their references in test_trainer_wiring.py)."""

import csv
import json

import numpy as np
import pytest

from farc_jax import experiment
from farc_jax.commands import minigrid, minigrid_far
from farc_jax.config import ConfigError

pytestmark = pytest.mark.slow  # trainers, commands or subprocesses: not in `make test-fast`


def _line(seed, step, ret, eps, first, **kw):
    return {"seed": seed, "step": step, "episodic_return": ret, "episodes": eps, "first_obs_intrinsic": first,
            "n_modules": kw.get("modules"), "fragmentations": kw.get("frag"), "recalls": kw.get("rec"),
            **({"frag_fired": kw["fired"], "frag_cos_blocked": kw["blocked"]} if "fired" in kw else {})}


def test_summary_scores_the_last_tenth_and_the_late_first_observation_reward():
    steps = [100 * i for i in range(1, 11)]  # last 10%: step 1000; last quarter: 800 to 1000 (> 750)
    rnd = [_line(s, t, 0.0, 2, 1.0) for s in (0, 1, 2) for t in steps[:-1]]
    rnd += [_line(0, 1000, 0.2, 2, 1.0), _line(1, 1000, 0.4, 2, 1.0), _line(2, 1000, 0.6, 2, 1.0)]
    # FAR: the first observation's reward doubles in the last quarter for seed 0 (forgetting), not seed 1.
    far = []
    for s, late in ((0, 2.0), (1, 1.0)):
        for t in steps:
            far.append(_line(s, t, 0.5 if t == 1000 else 0.0, 1, late if t > 750 else 1.0, modules=3, frag=1, rec=2,
                             fired=3 + s, blocked=s))
    runs = {
        "rnd": {"method": "rnd", "rho": None, "finished": True, "wall_s": 10.0, "steps": 1000, "metrics": rnd},
        "far": {"method": "far", "rho": 10.0, "finished": False, "wall_s": None, "steps": 1000, "metrics": far},
    }
    rows = {r["label"]: r for r in minigrid_far.summarize(runs, reps=200)}
    assert rows["rnd"]["final_return_per_seed"] == "0.2000 0.4000 0.6000"
    assert rows["rnd"]["final_return_mean"] == pytest.approx(0.4)
    assert rows["rnd"]["final_return_iqm"] == pytest.approx(0.4)  # three seeds: int(0.75) = 0 trimmed, the mean
    assert 0.2 <= rows["rnd"]["iqm_ci_low"] < rows["rnd"]["iqm_ci_high"] <= 0.6
    assert rows["rnd"]["first_obs_late_over_mean"] == pytest.approx(1.0)
    # Over training: the mean over a seed's 10 lines (9 at 0, the last at 0.2, 0.4, 0.6), then over seeds.
    assert rows["rnd"]["return_over_training"] == pytest.approx(np.mean([0.02, 0.04, 0.06]))
    # seed 0: late mean 2.0 over a mean of (7 * 1 + 3 * 2) / 10 = 1.3; seed 1: 1.0.
    assert rows["far"]["first_obs_late_over_mean"] == pytest.approx((2.0 / 1.3 + 1.0) / 2)
    assert rows["far"]["final_return_mean"] == pytest.approx(0.5)
    assert rows["far"]["relative_improvement_over_rnd"] == pytest.approx((0.5 - 0.4) / 0.4)
    assert rows["far"]["fragmentations_per_seed"] == "10 10" and rows["far"]["recalls_per_seed"] == "20 20"
    assert rows["far"]["live_modules_per_seed"] == "3 3"
    assert rows["far"]["fired_per_seed"] == "30 40" and rows["far"]["cos_blocked_per_seed"] == "0 10"
    assert rows["rnd"]["fired_per_seed"] == ""  # no gates logged
    assert np.isnan(rows["rnd"]["relative_improvement_over_rnd"])
    # P(FAR > RND) over seeds: each FAR seed's 0.5 is above RND's 0.2 and 0.4, below its 0.6 -> 2/3.
    far = rows["far"]
    assert far["p_above_rnd"] == pytest.approx(2 / 3) and 0.0 <= far["p_above_rnd_low"] < 2 / 3 < far["p_above_rnd_high"] <= 1.0
    assert np.isnan(far["p_above_ppo"]) and np.isnan(rows["rnd"]["p_above_rnd"])  # no PPO run; RND is not FAR
    lines = minigrid_far.improvement_lines(list(rows.values()))
    assert lines[2] == (f"- P(far > rnd) = **0.67** (95% CI [{far['p_above_rnd_low']:.2f}, {far['p_above_rnd_high']:.2f}])")
    assert [r["label"] for r in minigrid_far.summarize(runs, reps=10)] == ["rnd", "far"]


def test_gate_windows_sum_each_window_over_seeds():
    def line(seed, step, tested, fired, blocked, frag, stat):
        return {"seed": seed, "step": step, "frag_tested": tested, "frag_fired": fired, "frag_cos_blocked": blocked,
                "fragmentations": frag, "recalls": 0, "frag_stat_max": stat}

    far = [line(s, t, 10, 3, 1, 1, 2.0 + t / 100 + s) for s in (0, 1) for t in (100, 200, 300, 400)]
    old = [{"seed": 0, "step": 100, "fragmentations": 1, "recalls": 0}]  # logged before the gates existed
    resumed = old + [line(0, 400, 5, 1, 1, 0, 3.0)]  # ... and resumed after: only its last window counts
    runs = {"far": {"method": "far", "rho": 10.0, "steps": 400, "metrics": far},
            "far_rho5": {"method": "far", "rho": 5.0, "steps": 100, "metrics": old},
            "far_rho7": {"method": "far", "rho": 7.0, "steps": 400, "metrics": resumed},
            "rnd": {"method": "rnd", "rho": None, "steps": 400, "metrics": far}}
    g = minigrid_far.gate_windows(runs, (150, 300, 1000))
    assert [(r["label"], r["steps_from"], r["steps_to"]) for r in g] == [
        ("far", 0, 150), ("far", 150, 300), ("far", 300, 400), ("far_rho7", 300, 400)]
    assert (g[3]["tested"], g[3]["fragmentations"], g[3]["seeds"]) == (5, 0, 1)
    # Window 150-300 holds the lines at 200 and 300 of both seeds: 4 lines.
    assert (g[1]["tested"], g[1]["fired"], g[1]["cos_blocked"], g[1]["fragmentations"], g[1]["seeds"]) == (40, 12, 4, 4, 2)
    assert g[1]["stat_max"] == 2.0 + 3 + 1 and g[0]["tested"] == 20 and g[2]["stat_max"] == 2.0 + 4 + 1


def test_bad_arguments_stop_with_one_sentence():
    with pytest.raises(ConfigError, match="--methods"):
        experiment.configurations(("rnd", "count"), ())
    with pytest.raises(ConfigError, match="key=value"):
        experiment.parse_set(("ppo.ent_coef",))
    with pytest.raises(ConfigError, match="no field"):
        minigrid_far.run_config(minigrid_far.MinigridFarArgs(set=("ppo.entcoef=0.1",)), "rnd", None)
    assert experiment.parse_set(("ppo.int_episodic=true", "ppo.policy=grid-lstm", "far.rho=5")) == [
        ("ppo.int_episodic", True), ("ppo.policy", "grid-lstm"), ("far.rho", 5)]
    names = [c[0] for c in experiment.configurations(("rnd", "far"), (5.0, 20))]
    assert names == ["rnd", "far", "far_rho5", "far_rho20"]
    coloured = minigrid_far.MinigridFarArgs(room_colours=True)
    assert minigrid_far.run_config(coloured, "far", 5.0).env.room_colours
    assert not minigrid_far.run_config(minigrid_far.MinigridFarArgs(), "far", 5.0).env.room_colours
    assert minigrid_far.env_name(coloured).endswith("coloured rooms")


def test_farc_minigrid_far_writes_curves_figure_summary_and_config(tmp_path, capsys):
    tiny = ["rollout_len=8", "ppo.hidden=16", "ppo.num_minibatches=2", "ppo.num_epochs=1", "rnd.width=16",
            "rnd.init_norm_rollouts=1", "far.capacity=8", "iters_per_call=2", "log_every=1"]
    args = ["--steps", "128", "--seeds", "2", "--num-envs", "4", "--env-id", "MiniGrid-MultiRoom-N2-S4-v0",
            "--levels", "16", "--out", str(tmp_path), "--methods", "ppo", "--rhos", "2", "--set", *tiny]
    assert minigrid_far.main(args) == 0
    out = capsys.readouterr().out
    assert "PPO vs RND vs FARCuriosity" in out
    with open(tmp_path / "curves.csv") as f:
        rows = list(csv.DictReader(f))
    assert tuple(rows[0]) == minigrid_far.CURVE_FIELDS
    assert {r["label"] for r in rows} == {"ppo", "far_rho2"}
    assert {r["seed"] for r in rows} == {"0", "1"}
    assert all(r["n_modules"] != "" and r["frag_tested"] != "" for r in rows if r["method"] == "far")
    assert all(r["first_obs_intrinsic"] == "" and r["n_modules"] == "" for r in rows if r["method"] == "ppo")
    with open(tmp_path / "summary.csv") as f:
        summary = {r["label"]: r for r in csv.DictReader(f)}
    assert list(summary) == ["ppo", "far_rho2"]
    assert summary["far_rho2"]["rho"] == "2.0" and summary["ppo"]["rho"] == ""
    assert (tmp_path / "minigrid_far.png").stat().st_size > 10_000
    with open(tmp_path / "gates.csv") as f:
        gates = list(csv.DictReader(f))
    assert [g["label"] for g in gates] == ["far_rho2"] and int(gates[0]["tested"]) > 0
    conf = json.loads((tmp_path / "config.json").read_text())
    assert conf["runs"]["far_rho2"]["trainer_config"]["far"]["rho"] == 2.0
    assert conf["runs"]["ppo"]["trainer_config"]["env"]["num_levels"] == 16
    # A finished configuration is reused, not retrained.
    assert minigrid_far.main(args) == 0
    assert "far_rho2: already done" in capsys.readouterr().out
