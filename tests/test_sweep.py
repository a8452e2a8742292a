"""Sweep launcher: spec expansion, stable names, skip/resume, failure isolation, submitit path."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from farc_jax import sweep
from farc_jax.commands import sweep as sweep_cmd
from farc_jax.sweep import SpecError, expand, load_spec, run_local, run_submitit, summarize
from farc_jax.sweep.spec import _flag, _seed_chunks

pytestmark = pytest.mark.slow  # trainers, commands or subprocesses: not in `make test-fast`

SWEEPS = Path(__file__).resolve().parents[1] / "experiments" / "sweeps"

# The start of every stand-in for `farc train`: make the run directory and record the arguments.
RECORD_CALL = """
import json, pathlib, sys
a = sys.argv[1:]
d = pathlib.Path(a[a.index('--run-dir') + 1]) / a[a.index('--name') + 1]
d.mkdir(parents=True, exist_ok=True)
with open(d / 'calls.jsonl', 'a') as f:
    f.write(json.dumps(a) + '\\n')
"""

# A stand-in for `farc train`: records its arguments, fails for Breakout, else marks the run done.
FAKE_TRAIN = RECORD_CALL + """
print('training', d.name)
if 'Breakout' in d.name:
    raise SystemExit(3)
(d / 'done.json').write_text('{}')
"""
FAKE = [sys.executable, "-c", FAKE_TRAIN]


def small_spec(tmp_path: Path, **extra) -> sweep.Spec:
    data = {
        "name": "t",
        "preset": "test",
        "games": ["Pong", "Breakout"],
        "methods": ["rnd", "far"],
        "seeds": [0],
        "overrides": {"total_frames": 256},
        **extra,
    }
    return expand(data, run_dir=str(tmp_path / "runs"))


def test_paper_main_has_144_runs_with_unique_stable_names():
    spec = load_spec(SWEEPS / "paper_main.toml")
    names = [r.name for r in spec.runs]
    assert len(names) == 144 == len(set(names))
    assert names == [r.name for r in load_spec(SWEEPS / "paper_main.toml").runs]
    assert names[0] == "Riverraid_ppo_s0" and "Tennis_far_s2" in names
    run = spec.runs[0]
    args = run.train_args()
    assert args[args.index("--preset") + 1] == "paper"
    assert args[args.index("--total-frames") + 1] == "100000000"
    assert len({r.game for r in spec.runs}) == 16


def test_dry_run_lists_every_run(capsys):
    assert sweep_cmd.main([str(SWEEPS / "paper_main.toml"), "--dry-run", "--gpus", "none"]) == 0
    lines = [l for l in capsys.readouterr().out.splitlines() if "\t[" in l]
    assert len(lines) == 144
    assert all("farc_jax.cli train" in l and "--name" in l for l in lines)


def test_all_shipped_specs_expand():
    counts = {p.stem: len(load_spec(p).runs) for p in SWEEPS.glob("*.toml")}
    assert counts["paper_main"] == 144
    # ppo+rnd x 3 seeds, rho {5,10,15} x 3, psi {0.95,0.975} x 3 (psi 0.99 = the rho 10 run).
    assert counts["sensitivity"] == 21
    assert counts["smoke"] >= 2 and counts["first_obs"] == 6 and counts["checkpoint_probe"] == 2
    # The MiniGrid search: at least 8 count-based configurations, each 2 seeds in one process.
    search = load_spec(SWEEPS / "minigrid_search.toml").runs
    assert len(search) >= 8 and all(r.seeds == (0, 1) for r in search)
    assert sum(r.method == "count" for r in search) >= 8


def test_grid_tags_duplicates_and_flags():
    spec = load_spec(SWEEPS / "sensitivity.toml")
    names = [r.name for r in spec.runs]
    assert "Jamesbond_far_rho5_s0" in names and "Jamesbond_far_psi0.975_s2" in names
    assert "Jamesbond_far_psi0.99_s0" not in names
    assert ("Jamesbond_far_psi0.99_s0", "Jamesbond_far_rho10_s0") in spec.duplicates
    run = next(r for r in spec.runs if r.name == "Jamesbond_far_rho5_s1")
    args = run.train_args()
    assert args[args.index("--far.rho") + 1] == "5"
    assert args[args.index("--far.psi") + 1] == "0.99"
    assert args[args.index("--seed") + 1] == "1"
    assert _flag("env.episodic_life", False) == ["--env.no-episodic-life"]
    assert _flag("ppo.int_episodic", True) == ["--ppo.int-episodic"]
    assert _flag("rnd.channels", [4, 8, 8]) == ["--rnd.channels", "4", "8", "8"]


def test_seed_packing(tmp_path):
    assert _seed_chunks([0, 1, 2, 5], True) == [(0, 1, 2), (5,)]
    assert _seed_chunks([0, 1, 2, 3], 2) == [(0, 1), (2, 3)]
    assert _seed_chunks([2, 0, 1], False) == [(0,), (1,), (2,)]
    spec = small_spec(tmp_path, seeds=[0, 1, 2], pack_seeds=True)
    assert [r.name for r in spec.runs][:2] == ["Pong_rnd_s0-2", "Pong_far_s0-2"]
    args = spec.runs[0].train_args()
    assert args[args.index("--num-seeds") + 1] == "3" and args[args.index("--seed") + 1] == "0"


def test_bad_specs_say_why(tmp_path):
    with pytest.raises(SpecError, match="unknown method"):
        small_spec(tmp_path, methods=["dqn"])
    with pytest.raises(SpecError, match="unknown spec key"):
        small_spec(tmp_path, gamez=["Pong"])
    with pytest.raises(SpecError, match="set by the sweep"):
        small_spec(tmp_path, overrides={"seed": 3})
    with pytest.raises(SpecError, match="give one of the groups a `tag`"):
        small_spec(tmp_path, groups=[{"overrides": {"far.rho": 5}}, {"overrides": {"far.rho": 6}}])


def test_skip_finished_resume_and_failure_isolation(tmp_path):
    spec = small_spec(tmp_path)
    by = {r.name: r for r in spec.runs}
    done = by["Pong_rnd_s0"]
    done.path.mkdir(parents=True)
    (done.path / "done.json").write_text("{}")
    interrupted = by["Pong_far_s0"]
    (interrupted.path / "checkpoints" / "3").mkdir(parents=True)
    # Stopped before its first checkpoint (metrics but no numbered checkpoint): started again.
    stale = by["Breakout_rnd_s0"]
    (stale.path / "checkpoints" / "1.orbax-checkpoint-tmp-0").mkdir(parents=True)
    (stale.path / "metrics.jsonl").write_text("{}\n")
    assert done.status() == "done" and interrupted.status() == "resume" and stale.status() == "restart"
    assert "--resume" not in stale.command(FAKE)

    results = run_local(spec.runs, FAKE, gpus=[], jobs=2, echo=lambda *_: None)
    status = {r.name: r.status for r in results}
    assert status == {"Pong_rnd_s0": "skipped", "Pong_far_s0": "ok", "Breakout_rnd_s0": "failed", "Breakout_far_s0": "failed"}
    assert not (done.path / "calls.jsonl").exists()  # finished run not launched again
    calls = [json.loads(l) for l in (interrupted.path / "calls.jsonl").read_text().splitlines()]
    assert calls[0][-2:] == ["--resume", str(interrupted.path)]
    moved = list((tmp_path / "runs" / "_sweep" / "stale").iterdir())
    assert [m.name.split(".")[0] for m in moved] == ["Breakout_rnd_s0"] and (moved[0] / "metrics.jsonl").exists()
    assert len((stale.path / "calls.jsonl").read_text().splitlines()) == 1
    failed = [r for r in results if r.status == "failed"]
    assert all(r.returncode == 3 and "training Breakout" in Path(r.log).read_text() for r in failed)

    lines: list[str] = []
    summary = json.loads(summarize(results, spec, echo=lines.append).read_text())
    assert summary["counts"] == {"failed": 2, "ok": 1, "skipped": 1}
    text = "\n".join(lines)
    assert "failures:" in text and str(sweep.log_path(by["Breakout_far_s0"])) in text

    # Second pass: everything that finished is skipped, only the failures are retried.
    again = {r.name: r.status for r in run_local(spec.runs, FAKE, gpus=[], jobs=1, echo=lambda *_: None)}
    assert again["Pong_far_s0"] == "skipped" and again["Breakout_rnd_s0"] == "failed"


def test_gpu_slots():
    slots = sweep.local_slots(["0", "1"], runs_per_gpu=2, jobs=1)
    assert [s["CUDA_VISIBLE_DEVICES"] for s in slots] == ["0", "1", "0", "1"]
    assert all(s["XLA_PYTHON_CLIENT_PREALLOCATE"] == "false" for s in slots)
    cpu = sweep.local_slots([], runs_per_gpu=1, jobs=3)
    assert len(cpu) == 3 and all(s["JAX_PLATFORMS"] == "cpu" for s in cpu)


def test_local_queue_sets_cuda_visible_devices(tmp_path):
    spec = small_spec(tmp_path, games=["Pong"], seeds=[0, 1])
    probe = [sys.executable, "-c", FAKE_TRAIN.replace("print('training', d.name)", "import os; print('CVD=' + os.environ['CUDA_VISIBLE_DEVICES'])")]
    results = run_local(spec.runs, probe, gpus=["7"], runs_per_gpu=1, echo=lambda *_: None)
    assert all(r.status == "ok" and r.where == "gpu 7" for r in results)
    assert all("CVD=7" in Path(r.log).read_text() for r in results)


def test_submitit_local_executor(tmp_path):
    pytest.importorskip("submitit")
    spec = small_spec(tmp_path, methods=["far"])
    done = spec.runs[0]
    results = run_submitit(spec.runs, FAKE, spec=spec, cluster="local", wait=True, echo=lambda *_: None)
    status = {r.name: r.status for r in results}
    assert status == {"Pong_far_s0": "ok", "Breakout_far_s0": "failed"}
    assert (done.path / "done.json").exists()
    assert (tmp_path / "runs" / "_sweep" / "submitit").is_dir()
    # Finished runs are not submitted again.
    again = run_submitit(spec.runs[:1], FAKE, spec=spec, cluster="local", wait=True, echo=lambda *_: None)
    assert [r.status for r in again] == ["skipped"]


def test_train_job_requeues_itself():
    run = expand({"games": ["Pong"], "methods": ["far"], "seeds": [0]}, run_dir="runs/x").runs[0]
    job = sweep.TrainJob(run, FAKE)
    delayed = job.checkpoint()
    assert isinstance(delayed.function, sweep.TrainJob) and delayed.function.run == run


def test_command_line_runs_a_spec_file(tmp_path, capsys):
    spec = tmp_path / "mini.toml"
    spec.write_text(
        'preset = "test"\ngames = ["Pong", "Breakout"]\nmethods = ["far"]\nseeds = [0, 1]\npack_seeds = true\n'
        f'run_dir = "{tmp_path / "runs"}"\n[overrides]\ntotal_frames = 256\n"env.episodic_life" = false\n'
    )
    cmd = ["--command", " ".join(__import__("shlex").quote(c) for c in FAKE), "--gpus", "none"]
    assert sweep_cmd.main([str(spec), *cmd]) == 1  # Breakout fails
    out = capsys.readouterr().out
    assert "1 failed, 1 ok" in out and "Breakout_far_s0-1: exit 3" in out
    args = json.loads((tmp_path / "runs" / "Pong_far_s0-1" / "calls.jsonl").read_text())
    assert "--env.no-episodic-life" in args and args[args.index("--num-seeds") + 1] == "2"
    assert sweep_cmd.main([str(spec), *cmd, "--only", "Pong"]) == 0
    assert "1 skipped" in capsys.readouterr().out
    assert sweep_cmd.main([str(tmp_path / "missing.toml")]) == 2


def test_slurm_job_array_submission(tmp_path, monkeypatch):
    """The slurm path up to sbatch: one array with the spec's time limit, GPUs and requeue signal."""
    pytest.importorskip("submitit")
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "srun").write_text("#!/bin/sh\nexit 0\n")
    (bin_dir / "sbatch").write_text(f'#!/bin/sh\ncp "$1" {tmp_path}/submitted.sh\necho "Submitted batch job 4242"\n')
    for f in bin_dir.iterdir():
        f.chmod(0o755)
    monkeypatch.setenv("PATH", f"{bin_dir}:{__import__('os').environ['PATH']}")
    spec = small_spec(tmp_path, slurm={"time_min": 90, "gpus_per_job": 1, "partition": "gpu", "array_parallelism": 2})
    results = run_submitit(spec.runs, FAKE, spec=spec, cluster="slurm", wait=False, echo=lambda *_: None)
    assert [r.status for r in results] == ["submitted"] * 4
    assert results[0].where == "job 4242_0"
    script = (tmp_path / "submitted.sh").read_text()
    for line in ("--array=0-3%2", "--time=90", "--gpus-per-node=1", "--partition=gpu", "--signal=USR2@120", "--job-name=farc-t"):
        assert line in script, line


def test_a_hanging_run_is_stopped_at_the_time_limit(tmp_path):
    spec = small_spec(tmp_path, games=["Pong"], methods=["rnd", "far"])
    hang = [sys.executable, "-c", "import sys, time\nif 'far' in sys.argv[sys.argv.index('--method') + 1]: time.sleep(60)"]
    results = run_local(spec.runs, hang, gpus=[], jobs=2, timeout_min=1.5 / 60, echo=lambda *_: None)
    status = {r.name: (r.status, r.returncode) for r in results}
    assert status == {"Pong_rnd_s0": ("ok", 0), "Pong_far_s0": ("failed", sweep.TIMEOUT_STATUS)}
    far = next(r for r in results if r.name == "Pong_far_s0")
    assert far.seconds < 30 and "time limit" in Path(far.log).read_text()


# A stand-in for `farc train` whose first launch writes a checkpoint and exits as the hang watchdog
# does; the resumed launch finishes. A run whose name has "always" hangs every time.
HANG_TRAIN = RECORD_CALL + """
if '--resume' not in a or 'always' in d.name:
    (d / 'checkpoints' / '2').mkdir(parents=True, exist_ok=True)
    raise SystemExit(75)
(d / 'done.json').write_text('{}')
"""


def test_a_hang_exit_is_resumed_at_once(tmp_path):
    from farc_jax import run as run_lib

    assert sweep.HANG_STATUS == run_lib.HANG_EXIT
    spec = small_spec(tmp_path, games=["Pong"], methods=["rnd"])
    always = expand({"name": "t", "preset": "test", "games": ["Pong"], "methods": ["far"], "seeds": [0],
                     "overrides": {"total_frames": 256}, "tag": "always"}, run_dir=str(tmp_path / "runs")).runs
    lines: list[str] = []
    results = run_local(spec.runs + always, [sys.executable, "-c", HANG_TRAIN], gpus=[], jobs=1, echo=lines.append)
    status = {r.name: (r.status, r.returncode) for r in results}
    first, stuck = spec.runs[0], always[0]
    assert status[first.name] == ("ok", 0) and status[stuck.name] == ("failed", sweep.HANG_STATUS)
    calls = [json.loads(l) for l in (first.path / "calls.jsonl").read_text().splitlines()]
    assert len(calls) == 2 and calls[1][-2:] == ["--resume", str(first.path)]
    assert len((stuck.path / "calls.jsonl").read_text().splitlines()) == 1 + sweep.MAX_HANG_RESUMES
    assert sum("[hang]" in line for line in lines) == 1 + sweep.MAX_HANG_RESUMES


def test_sigterm_stops_the_sweep_and_its_trainings(tmp_path):
    import os
    import signal
    import subprocess
    import time

    spec = tmp_path / "s.toml"
    spec.write_text(f'preset = "test"\ngames = ["Pong"]\nmethods = ["ppo", "rnd"]\nseeds = [0]\nrun_dir = "{tmp_path / "runs"}"\n')
    pidfile = tmp_path / "child.pid"
    child = f"import os, time; open({str(pidfile)!r}, 'w').write(str(os.getpid())); time.sleep(120)"
    cmd = [sys.executable, "-m", "farc_jax.cli", "sweep", str(spec), "--gpus", "none", "--command", f"{sys.executable} -c {__import__('shlex').quote(child)}"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        for _ in range(200):
            if pidfile.exists() and pidfile.read_text():
                break
            time.sleep(0.1)
        child_pid = int(pidfile.read_text())
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130 and "interrupted" in err
    time.sleep(0.2)
    with pytest.raises(ProcessLookupError):
        os.kill(child_pid, 0)
    log = (tmp_path / "runs" / "_sweep" / "logs" / "Pong_ppo_s0.log").read_text()
    assert "# exit status -15" in log
    assert not (tmp_path / "runs" / "_sweep" / "logs" / "Pong_rnd_s0.log").exists()  # the queue stopped


@pytest.mark.parametrize(
    "overrides, message",
    [
        ({"far.rh": 5}, r"FARConfig has no field 'rh' \(did you mean 'rho'\?\)"),
        ({"far.rho": "five"}, "rho must be a float, got 'five'"),
        ({"env.num-envs": 5}, "num_envs=5 is not divisible by num_minibatches"),
        ({"ppo": 1}, "ppo is a group of fields"),
    ],
)
def test_a_bad_override_stops_the_expansion_naming_the_run(overrides, message):
    """`farc sweep --dry-run` expands the spec, so a misspelt key fails there, not when a run starts."""
    spec = {"games": ["Pong"], "methods": ["far"], "seeds": [0], "preset": "test", "overrides": overrides}
    with pytest.raises(SpecError, match="run Pong_far_s0: " + message):
        expand(spec)


def test_a_run_another_process_writes_is_skipped_as_in_use(tmp_path):
    import subprocess

    spec = small_spec(tmp_path, games=["Pong"])
    by = {r.name: r for r in spec.runs}
    busy = by["Pong_far_s0"]
    hold = ("import sys, time; from farc_jax.lock import RunLock; RunLock(sys.argv[1]).acquire(); "
            "print('held', flush=True); time.sleep(60)")
    p = subprocess.Popen([sys.executable, "-c", hold, str(busy.path)], stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "held"
        assert any("[in use]" in line for line in sweep.plan(spec, spec.runs, FAKE, "local", [{}]))
        echoed: list[str] = []
        results = {r.name: r for r in run_local(spec.runs, FAKE, gpus=[], jobs=1, echo=echoed.append)}
    finally:
        p.kill()
        p.wait()
    assert results["Pong_far_s0"].status == "in use" and f"pid {p.pid}" in results["Pong_far_s0"].where
    assert results["Pong_rnd_s0"].status == "ok"
    assert not (busy.path / "calls.jsonl").exists()  # not launched beside its writer
    assert any(line.startswith("[in use] Pong_far_s0") for line in echoed)


def test_usr2_is_a_time_limit_only_near_the_limit():
    """SLURM sends USR2 `signal_delay_s` before the limit (up to 60 s earlier); any earlier USR2 is
    a preemption, also for limits far below submitit's own ~50-minute cut-off."""
    assert not sweep.timed_out(60, timeout_min=30, signal_delay_s=120)
    assert sweep.timed_out(30 * 60 - 120 - 50, timeout_min=30, signal_delay_s=120)
    assert not sweep.timed_out(30 * 60 - 120 - 70, timeout_min=30, signal_delay_s=120)
    assert sweep.timed_out(24 * 3600, timeout_min=48 * 60, signal_delay_s=120) is False
    assert sweep.timed_out(0, timeout_min=2, signal_delay_s=60)  # a 2-minute job: every USR2 is its limit


class _Paths:
    def __init__(self, folder: Path, job_id: str):
        self.result_pickle = folder / f"{job_id}_result.pkl"
        self.stdout = folder / f"{job_id}_log.out"
        self.stderr = folder / f"{job_id}_log.err"


class _Job:
    """What `collect` uses of a submitit job: its id, result file and `result()`."""

    def __init__(self, folder: Path, job_id: str, outcome=None):
        self.job_id, self.paths, self.outcome = job_id, _Paths(folder, job_id), outcome

    def result(self):
        if isinstance(self.outcome, Exception):
            raise self.outcome
        return self.outcome

    def done(self):
        return True


def test_collect_reads_the_queue_and_never_waits_on_a_job_without_a_result(tmp_path, monkeypatch):
    """A job that writes its result is ok; one that the queue shows requeued is echoed and waited
    for; one that left the queue (or ended there) without a result is failed after the grace time,
    with sacct's end state where there is accounting and squeue's otherwise; one whose run wrote
    done.json before its job died counts as ok."""
    from farc_jax.sweep import queue as q

    spec = small_spec(tmp_path)
    runs = list(spec.runs)
    jobs = [_Job(tmp_path, f"7_{i}") for i in range(4)]
    runs[3].path.mkdir(parents=True)
    (runs[3].path / "done.json").write_text("{}")
    polls = {"n": 0}

    def squeue(ids):
        polls["n"] += 1
        n = polls["n"]
        if n == 2:  # job 0 finishes with a result
            jobs[0].outcome = {"status": "ok", "returncode": 0, "seconds": 1.0}
            jobs[0].paths.result_pickle.write_text("x")
        if n == 3:  # the controller does not answer for one poll
            return None
        out = {"7_0": q.QueueEntry("7_0", "RUNNING", 0, "None"),
               "7_1": q.QueueEntry("7_1", "RUNNING" if n < 3 else "PENDING", 0 if n < 3 else 1, "BeginTime"),
               "7_3": q.QueueEntry("7_3", "NODE_FAIL", 0, "None")}
        if n >= 6:  # job 1 ran again and finished
            jobs[1].outcome = {"status": "ok", "returncode": 0}
            jobs[1].paths.result_pickle.write_text("x")
        return out  # 7_2 is never in the queue: it left without a result

    monkeypatch.setattr(q, "squeue", squeue)
    monkeypatch.setattr(q, "sacct", lambda ids: {"7_2": "CANCELLED"})
    echoed: list[str] = []
    results = sweep.collect(runs, jobs, slurm=True, echo=echoed.append, poll_s=0.01, grace_s=0.03)
    by = {r.name: r for r in results}
    assert [r.name for r in results] == [r.name for r in runs]
    assert by[runs[0].name].status == "ok" and by[runs[1].name].status == "ok"
    assert by[runs[2].name].status == "failed" and "7_2: CANCELLED without a result" in by[runs[2].name].where
    assert by[runs[3].name].status == "ok" and "NODE_FAIL, no result file; the run finished" in by[runs[3].name].where
    assert any(line.startswith(f"[requeued] {runs[1].name} (job 7_1, restart 1)") for line in echoed)

    # without accounting, squeue's end state; a controller that never answers ends the wait too
    monkeypatch.setattr(q, "sacct", lambda ids: None)
    monkeypatch.setattr(q, "squeue", lambda ids: {"8_0": q.QueueEntry("8_0", "CANCELLED", 0, "None")})
    lone = [_Job(tmp_path, "8_0")]
    (r,) = sweep.collect(runs[2:3], lone, slurm=True, echo=lambda *_: None, poll_s=0.01, grace_s=0.02)
    assert r.status == "failed" and "8_0: CANCELLED without a result" in r.where
    monkeypatch.setattr(q, "squeue", lambda ids: None)
    (r,) = sweep.collect(runs[2:3], [_Job(tmp_path, "9_0")], slurm=True, echo=lambda *_: None, poll_s=0.01,
                         grace_s=0.02, unreachable_s=0.05)
    assert r.status == "failed" and "could not reach the controller" in r.where


def test_a_failed_job_is_summed_up_in_one_line():
    from farc_jax.sweep.slurm import _failure_reason

    trace = ("Job (task=0) failed during processing with trace:\n----------------------\nTraceback (most recent call last):\n"
             '  File "x.py", line 1, in <module>\nsubmitit.core.utils.UncompletedJobError: Job not requeued because: '
             "timed-out too many times.\n----------------------\nYou can check full logs with 'job.stderr(0)'")
    assert _failure_reason(RuntimeError(trace)) == "Job not requeued because: timed-out too many times."
    assert _failure_reason(RuntimeError("run x exited with status 2; log: y")) == "run x exited with status 2; log: y"


def test_status_reads_the_run_directories_and_the_queue(tmp_path, monkeypatch, capsys):
    from farc_jax.sweep import queue as q
    from farc_jax.sweep.slurm import record_jobs

    spec = small_spec(tmp_path)
    a, b, c, d = spec.runs
    for r in (a, b, c):
        (r.path / "checkpoints" / "3").mkdir(parents=True)
        (r.path / "metrics.jsonl").write_text(json.dumps({"iteration": 3, "frames": 384}) + "\n")
    (a.path / "done.json").write_text(json.dumps({"frames": 1024}))
    record_jobs(spec, {a.name: "5_0", b.name: "5_1", c.name: "5_2", d.name: "5_3"}, "slurm")
    entries = {"5_1": q.QueueEntry("5_1", "PENDING", 1, "BeginTime"), "5_2": q.QueueEntry("5_2", "RUNNING", 0, "None"),
               "5_3": q.QueueEntry("5_3", "PENDING", 0, "Priority")}
    monkeypatch.setattr(q, "squeue", lambda ids: entries)
    monkeypatch.setattr(q, "sacct", lambda ids: None)
    states = {s.name: s for s in sweep.status.run_states(spec, spec.runs)[0]}
    assert {k: v.state for k, v in states.items()} == {a.name: "done", b.name: "requeued", c.name: "running", d.name: "queued"}
    assert "iteration 3" in states[c.name].detail and "restart 1" in states[b.name].detail
    # the queue forgot the jobs: the last summary's failure and the checkpoints speak
    monkeypatch.setattr(q, "squeue", lambda ids: {})
    summarize([sweep.Result(b.name, "failed", 3, "b.log", where="job 5_1")], spec, echo=lambda *_: None)
    states = {s.name: s.state for s in sweep.status.run_states(spec, spec.runs)[0]}
    assert states == {a.name: "done", b.name: "failed", c.name: "stopped", d.name: "new"}
    monkeypatch.setattr(q, "squeue", lambda ids: None)
    spec_file = tmp_path / "s.toml"
    spec_file.write_text(f'name = "t"\npreset = "test"\ngames = ["Pong", "Breakout"]\nmethods = ["rnd", "far"]\n'
                         f'seeds = [0]\nrun_dir = "{tmp_path / "runs"}"\n[overrides]\ntotal_frames = 256\n')
    assert sweep_cmd.main([str(spec_file), "--status"]) == 0
    out = capsys.readouterr().out
    assert "sweep t: 1 done, 1 failed, 1 new, 1 stopped (4 runs)" in out and "could not be read" in out


def test_unknown_slurm_keys_are_refused():
    with pytest.raises(SpecError, match=r"\[slurm\] has no key 'time_limit'"):
        expand({"games": ["Pong"], "methods": ["far"], "seeds": [0], "slurm": {"time_limit": 5}})


def test_slurm_durations_parse():
    from farc_jax.sweep.queue import seconds

    assert [seconds(t) for t in ("45", "1:30", "30:00", "2:03:04", "1-02:00:00", "UNLIMITED", "")] == \
        [45.0, 90.0, 1800.0, 7384.0, 93600.0, None, None]
