"""Every command a user runs, run as a user runs it: `python -m farc_jax.cli <command>` in a
subprocess, at the smallest size that still goes through the command's real path, for the commands
and README make targets no other test runs end to end: the README's first command (`make atari`,
the small preset's FAR on Riverraid), `farc toy` with its files and `--bench` (`make toy`,
`make toy-bench`), `farc heterogeneity --runs` on a run's policy, `farc shift --suite atari`, `farc
sweep` with real `farc train` children and `farc report` on what they wrote, `farc bench-ltm`.
`farc bench` with its worker processes runs in tests/test_gpu_check.py (the GPU check's two bench
steps at the check's tiny size)."""

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow  # subprocesses that train: not in `make test-fast`

ROOT = Path(__file__).parent.parent


def farc(*args, timeout=600) -> str:
    """Run `farc <args>` as the Makefile does; fail with its output's tail if it exits non-zero."""
    p = subprocess.run([sys.executable, "-m", "farc_jax.cli", *map(str, args)], cwd=ROOT, capture_output=True,
                       text=True, timeout=timeout, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    assert p.returncode == 0, f"farc {' '.join(map(str, args))} exited {p.returncode}:\n{p.stdout[-2000:]}\n{p.stderr[-3000:]}"
    return p.stdout


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    """`make atari`'s command (the small preset, FAR, Riverraid) cut to 2 iterations of 8-step rollouts."""
    runs = tmp_path_factory.mktemp("runs")
    farc("train", "--preset", "small", "--env.game", "Riverraid", "--method", "far", "--total-frames", "512",
         "--rollout-len", "8", "--iters-per-call", "1", "--run-dir", runs, "--name", "small_far")
    return runs / "small_far"


def test_make_atari_s_command_trains_and_writes_its_run_directory(small_run):
    conf = json.loads((small_run / "config.json").read_text())
    assert conf["method"] == "far" and conf["env"]["game"] == "Riverraid" and conf["ppo"]["policy"] == "lstm"
    lines = [json.loads(x) for x in (small_run / "metrics.jsonl").read_text().splitlines()]
    assert [x["iteration"] for x in lines] == [1, 2] and lines[-1]["frames"] == 512
    assert (small_run / "done.json").exists() and any((small_run / "checkpoints").iterdir())


def test_heterogeneity_of_a_run_s_policy(small_run, tmp_path):
    out = tmp_path / "het"
    farc("heterogeneity", "--runs", small_run, "--steps", "30", "--out-dir", out)
    with open(out / "heterogeneity.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["game"] for r in rows] == ["Riverraid"]
    assert (out / "heterogeneity.png").stat().st_size > 1000 and (out / "config.json").exists()


def test_toy_writes_its_csv_figure_and_config_and_times_itself(tmp_path):
    out = tmp_path / "toy"
    printed = farc("toy", "--steps", "2000", "--seeds", "2", "--out-dir", out, "--bench")
    assert "compile and set-up" in printed
    with open(out / "start_error.csv") as f:
        rows = list(csv.DictReader(f))
    assert {r["schedule"] for r in rows} == {"reset_free", "fixed", "growing"}
    assert {r["seed"] for r in rows} == {"0", "1"}
    conf = json.loads((out / "config.json").read_text())
    assert conf["steps"] == 2000 and conf["run_seconds"] > 0 and (out / "fig2.png").stat().st_size > 10_000


def test_shift_on_the_atari_suite(tmp_path):
    out = tmp_path / "shift"
    farc("shift", "--suite", "atari", "--phases", "A:128", "B:128", "A:128", "--methods", "rnd", "far", "--seeds", "1",
         "--probe-size", "16", "--window", "128", "--out", out, "--set", "env.num_envs=4", "rollout_len=8",
         "iters_per_call=1", "log_every=1", "checkpoint_every=1", "ppo.hidden=16", "ppo.num_minibatches=2",
         "ppo.num_epochs=1", "rnd.width=16", "rnd.channels=[4,8,8]", "far.capacity=8")
    with open(out / "summary.csv") as f:
        rows = list(csv.DictReader(f))
    assert {r["method"] for r in rows} >= {"rnd"} and len(rows) >= 2
    conf = json.loads((out / "runs" / "rnd" / "config.json").read_text())
    assert conf["env"]["game"] == "Riverraid" and conf["shift"]["b"] == ["game=Jamesbond"]
    assert (out / "shift.png").stat().st_size > 10_000 and "forgetting" in (out / "summary.md").read_text()


def test_sweep_runs_real_training_children_and_the_report_reads_them(tmp_path):
    runs = tmp_path / "sweep"
    spec = tmp_path / "tiny.toml"
    # Riverraid, the `test` preset's own game: the children's train calls are then the programs the
    # other tests of that preset compile (test_analysis.py, test_video.py, test_faults.py, ...), and
    # the session's compilation cache serves them.
    spec.write_text(f'name = "tiny"\nrun_dir = "{runs}"\npreset = "test"\ngames = ["Riverraid"]\n'
                    'methods = ["ppo", "far"]\nseeds = [0]\n\n[overrides]\ntotal_frames = 256\n\n[local]\njobs = 1\n'
                    'timeout_min = 5\n')
    printed = farc("sweep", spec)
    assert "sweep tiny: 2 ok (2 runs)" in printed
    for name in ("Riverraid_ppo_s0", "Riverraid_far_s0"):
        assert (runs / name / "done.json").exists(), name
    farc("report", runs, "--out", tmp_path / "report", "--bootstrap", "100")
    with open(tmp_path / "report" / "scores.csv") as f:
        rows = list(csv.DictReader(f))
    assert {r["method"] for r in rows} == {"ppo", "far"} and {r["game"] for r in rows} == {"Riverraid"}


def test_bench_ltm_writes_its_tables(tmp_path):
    out = tmp_path / "ltm"
    farc("bench-ltm", "--num-envs", "4", "--rollout-len", "8", "--capacity", "8", "--shared-slots", "2", "--nets", "mlp",
         "--repeats", "1", "--fidelity-steps", "5", "--out-dir", out)
    res = json.loads((out / "ltm.json").read_text())
    assert res and (out / "ltm.md").read_text().startswith("#")
