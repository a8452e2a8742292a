"""The learning comparison's two scripts (docs/learning.md): `cleanrl_learning.run_seed` on a stand-in
for CleanRL's adapted script (its output parsed into the per-seed CSVs, a progress line as it runs),
and `compare.py` reading farc's metrics file as kept in docs/ (gzipped) beside those CSVs: the
table's windowed returns against a hand computation, and every output written."""

import csv
import gzip
import json
import re
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "experiments" / "learning"))
import cleanrl_learning  # noqa: E402
import compare  # noqa: E402
from cleanrl_learning import cleanrl_ab  # noqa: E402  (experiments/perf, on the path cleanrl_learning adds)

STAND_IN = '''
import os, sys
stop = int(os.environ["FARC_STOP_STEPS"])
step = 0
while step < stop:
    step += 1024
    print(f"global_step={step - 512}, episodic_return=[{step / 1024:.1f}]")
    print("SPS:", 300)
    print(f"iteration_stats global_step={step} policy_loss=-0.01 value_loss=0.5 entropy=1.3 approx_kl=0.002 "
          f"clipfrac=0.1 lr=0.00025", flush=True)
'''
"""What the adapted script prints per 1,024-step iteration: one game (return = the iteration's
number), its SPS and its losses."""


def _cleanrl_side(tmp_path, capsys, seeds=(1, 2)):
    script = tmp_path / "stand_in.py"
    script.write_text(STAND_IN)
    out = tmp_path / "cleanrl"
    out.mkdir()
    for seed in seeds:
        done = cleanrl_learning.run_seed(sys.executable, script, seed, 102_400, out, [])
        assert done["episodes"] == 100 and done["iterations"] == 100
    # the first iteration past 50,000 steps (49 x 1,024)
    assert "seed 1: 50,176 of 102,400 steps, 300 steps/s" in capsys.readouterr().out.splitlines()[0]
    return out


def test_a_seed_s_output_becomes_its_csvs(tmp_path, capsys):
    out = _cleanrl_side(tmp_path, capsys, seeds=(1,))
    with open(out / "returns_s1.csv") as f:
        rows = list(csv.DictReader(f))
    assert (rows[0], rows[-1]) == ({"global_step": "512", "episodic_return": "1.0"},
                                   {"global_step": "101888", "episodic_return": "100.0"})
    with open(out / "iterations_s1.csv") as f:
        it = list(csv.DictReader(f))
    assert it[-1]["global_step"] == "102400" and float(it[-1]["approx_kl"]) == 0.002 and it[-1]["sps"] == "300"
    assert (out / "log_s1.txt").read_text().count("iteration_stats") == 100


def test_compare_reads_farc_s_gzipped_metrics_and_windows_both_sides(tmp_path, capsys):
    cleanrl = _cleanrl_side(tmp_path, capsys)
    metrics = tmp_path / "farc_metrics.jsonl.gz"
    lines = [{"seed": s, "step": 10_240 * k, "episodic_return": float(k + s), "episodes": 2, "entropy": 1.0,
              "approx_kl": 0.01, "clip_frac": 0.2, "value_loss_ext": 0.3, "policy_loss": 0.0}
             for k in range(1, 11) for s in (0, 1, 2)]
    metrics.write_bytes(gzip.compress("".join(json.dumps(x) + "\n" for x in lines).encode()))
    out = tmp_path / "out"
    assert compare.main(["--farc", str(metrics), "--cleanrl", str(cleanrl), "--name", "t", "--out", str(out),
                         "--steps", "102400", "--every", "51200", "--window", "20480", "--bin", "10240"]) == 0
    table = (out / "t.md").read_text()
    # farc at 51,200: the lines at 40,960 and 51,200 (k = 4, 5) are in the window; seed s: 4.5 + s.
    # The IQM of 3 values with rliable's 25% trim on each side is their middle: 5.5.
    assert "| farc | 0, 1, 2 | 5.5" in table, table
    # CleanRL at 51,200: games at 31,232-50,688 ending in (30,720, 51,200]: returns 31..50 -> 40.5 each seed.
    assert "| CleanRL | 1, 2 | 40.5" in table, table
    with open(out / "t_returns.csv") as f:
        rows = list(csv.DictReader(f))
    assert {r["side"] for r in rows} == {"farc", "CleanRL"} and len(rows) == 10 * 5
    assert (out / "t_dynamics.csv").exists() and (out / "t.png").stat().st_size > 10_000


RND_STATS = ("intrinsic_error=50.0 intrinsic_reward=0.2 reward_rms_var=9.0 predictor_loss=0.19 value_loss_ext=0.001 "
             "value_loss_int=0.02 policy_loss=-0.001 entropy=2.8 approx_kl=0.0005 clipfrac=0.01 extrinsic_reward=0.0 "
             "lr=0.0001")
"""What the adapted `ppo_rnd_envpool.py` prints after `iteration_stats global_step=...`."""


def test_each_cleanrl_script_gets_its_own_adaptations_and_another_is_refused():
    assert cleanrl_learning.adaptations_for(Path("x/ppo_rnd_envpool.py")) is cleanrl_learning.RND_ADAPTATIONS
    assert cleanrl_learning.adaptations_for(Path("ppo_atari_envpool.py")) is cleanrl_learning.PPO_ADAPTATIONS
    # the RND script's stats line names every dynamic compare.py's rnd kind reads from CleanRL's side
    printed = "".join(new for _, new, _ in cleanrl_learning.RND_ADAPTATIONS)
    assert all(f" {col}=" in printed for _, col in compare.KINDS["rnd"].values())
    with pytest.raises(SystemExit, match=re.escape("ppo_continuous_action.py is not one of the scripts this runs")):
        cleanrl_learning.adaptations_for(Path("ppo_continuous_action.py"))


def test_a_native_run_adapts_only_the_stop_and_the_stats_line():
    """`--native` (CleanRL's own envpool 0.x and gym 0.23): none of the envpool 1.x adaptations,
    the script's import of gym and its env_type kept; the RND script has no native run."""
    script = Path("ppo_atari_envpool.py")
    native = cleanrl_learning.adaptations_for(script, native=True)
    assert native == cleanrl_learning.PPO_ADAPTATIONS[-2:]
    assert not set(map(tuple, native)) & set(map(tuple, cleanrl_ab.ENVPOOL_ADAPTATIONS))
    source = "".join(old + "# between\n" for old, _, _ in cleanrl_learning.PPO_ADAPTATIONS)
    out = cleanrl_learning.adapt(source, script, native=True)
    assert "import gym\n" in out and 'env_type="gym"' in out and "FARC_STOP_STEPS" in out and "iteration_stats" in out
    with pytest.raises(SystemExit, match="with --native"):
        cleanrl_learning.adaptations_for(Path("ppo_rnd_envpool.py"), native=True)


def test_the_per_env_filter_run_only_drops_the_rnd_script_s_transposition():
    """`--per-env-filter`: the RND script's adaptations plus one, which iterates the [steps, envs]
    rewards over steps (a filter state per env) instead of over `.T` (a state per step index)."""
    script = Path("ppo_rnd_envpool.py")
    both = cleanrl_learning.adaptations_for(script, per_env_filter=True)
    assert both == cleanrl_learning.RND_ADAPTATIONS + cleanrl_learning.PER_ENV_FILTER
    ((old, new, _),) = cleanrl_learning.PER_ENV_FILTER
    assert old.endswith("numpy().T]") and new == old[: -len(".T]")] + "]"
    with pytest.raises(SystemExit, match="--per-env-filter changes ppo_rnd_envpool.py"):
        cleanrl_learning.adaptations_for(Path("ppo_atari_envpool.py"), per_env_filter=True)


def test_compare_s_rnd_kind_tables_every_rnd_dynamic_with_the_seeds_range(tmp_path, capsys):
    script = tmp_path / "stand_in.py"
    stats = 'policy_loss=-0.01 value_loss=0.5 entropy=1.3 approx_kl=0.002 "\n          f"clipfrac=0.1 lr=0.00025'
    assert stats in STAND_IN
    script.write_text(STAND_IN.replace(stats, RND_STATS))
    cleanrl = tmp_path / "cleanrl"
    cleanrl.mkdir()
    cleanrl_learning.run_seed(sys.executable, script, 1, 20_480, cleanrl, [])
    rnd = {k: 1.0 for k, _ in compare.KINDS["rnd"].values()}
    lines = [{"seed": s, "step": 1024 * k, "episodic_return": 0.0, "episodes": 1, **rnd,
              "intrinsic_reward": 0.1 * (s + 1)} for k in range(1, 21) for s in (0, 1)]
    metrics = tmp_path / "metrics.jsonl"
    metrics.write_text("".join(json.dumps(x) + "\n" for x in lines))
    out = tmp_path / "out"
    assert compare.main(["--kind", "rnd", "--farc", str(metrics), "--cleanrl", str(cleanrl), "--name", "r",
                         "--out", str(out), "--steps", "20480", "--every", "10240", "--window", "10240",
                         "--bin", "1024"]) == 0
    table = (out / "r.md").read_text()
    assert "| intrinsic_reward | farc | 0.15 [0.1, 0.2] | 0.15 [0.1, 0.2] |" in table, table
    assert "| predictor_loss | CleanRL | 0.19 [0.19, 0.19] |" in table, table
    with open(out / "r_dynamics.csv") as f:
        header = next(csv.reader(f))
    assert header == ["side", "seed", "step", *compare.KINDS["rnd"]]
