"""`farc sweep --backend slurm` against a live SLURM cluster (`make slurm-test` brings up the local
one of experiments/slurm/cluster.sh): real sbatch, slurmctld, preemption, time limits, requeues and
cancelled jobs, with the real trainer (`--preset test`).

One module fixture launches three sweeps at once and disturbs them as a cluster would:
- A (partition batch, preemptible): Pong and Breakout x PPO and RND, plus a run that fails (an
  unknown game); once a run is under way, a job on partition `high` asks for one CPU more than is
  free, which SLURM frees by preempting a running A job;
- C (partition steady, never preempted): Pong gets `scontrol requeue` (SIGTERM) mid-run, then, in
  its next job, its time limit cut (`scontrol update TimeLimit`) to expire within the minute; the
  limit is restored once that job was requeued. Breakout's job is `scancel`led;
- D (steady), launched with a client config whose accounting is off, so that the launcher's sacct
  fails as on a cluster without accounting: its one job is `scancel`led;
- E (steady): a JAX MultiRoom run (`--preset minigrid-test`, whose envs' state a checkpoint holds)
  gets `scontrol requeue` mid-run; its metrics lines must equal an uncut run's.
The tests then read what each case left behind.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from farc_jax.sweep import load_spec, queue, status as sweep_status

pytestmark = [pytest.mark.slow, pytest.mark.slurm]

ROOT = Path(__file__).resolve().parents[1]
CLUSTER = ROOT / "experiments" / "slurm" / "cluster.sh"


def _why_no_cluster() -> str | None:
    if shutil.which("sbatch") is None:
        return "no SLURM here (sbatch missing): `make slurm-test` installs and starts a local cluster"
    conf = os.environ.get("SLURM_CONF", "")
    try:
        first = Path(conf).read_text().splitlines()[0] if conf else ""
    except OSError:
        first = ""
    if "experiments/slurm/cluster.sh" not in first:
        return "SLURM_CONF is not the local test cluster's (these tests submit to its partitions): run `make slurm-test`"
    if subprocess.run(["scontrol", "ping"], capture_output=True, text=True).returncode != 0:
        return "the local SLURM cluster does not answer: run `make slurm-test` (it brings it up)"
    return None


if _why_no_cluster():
    pytest.skip(_why_no_cluster(), allow_module_level=True)

CPUS = int(subprocess.run(["sinfo", "-h", "-o", "%c"], capture_output=True, text=True).stdout.split()[0])
"""The node's CPUs: job slots of one CPU each."""


def _spec(path: Path, runs_dir: Path, body: str) -> Path:
    path.write_text(f'run_dir = "{runs_dir}"\npreset = "test"\nseeds = [0]\n' + body)
    return path


SPEC_A = """
name = "a"
games = ["Pong", "Breakout"]
methods = ["ppo", "rnd"]
[overrides]
total_frames = 15360         # 120 calls of 4 envs x 8 steps x frame skip 4: with a warm compile
                             # cache a run of 40 calls ended in 6 s, as the preemption at 8 lines landed
log_every = 1
checkpoint_every = 16        # a stopped run writes its own checkpoint of its last call
[[groups]]                   # the four above
[[groups]]
games = ["NoSuchGame"]
methods = ["ppo"]
[slurm]
partition = "batch"
time_min = 30
signal_delay_s = 30
gpus_per_job = 0
cpus_per_task = 1
result_grace_s = 5
"""

STEADY = """
[slurm]
partition = "steady"
time_min = 30
signal_delay_s = 30
gpus_per_job = 0
cpus_per_task = 1
result_grace_s = 5
"""
"""The sweeps on the never-preempted partition (C and E)."""

SPEC_C = """
name = "c"
games = ["Pong", "Breakout"]
methods = ["ppo"]
[overrides]
total_frames = 61440         # 480 calls: with a warm compile cache a resumed run makes about 4
                             # calls a second, and the cut at call 16 must land before it ends
log_every = 1
checkpoint_every = 16
""" + STEADY


SPEC_D = """
name = "d"
games = ["Pong"]
methods = ["ppo"]
[slurm]
partition = "steady"
time_min = 30
gpus_per_job = 0
cpus_per_task = 1
result_grace_s = 5
"""


SPEC_E = """
name = "e"
[[groups]]
preset = "minigrid-test"
games = ["MiniGrid-MultiRoom-N2-S4-v0"]
methods = ["rnd"]
seeds = [0, 1]
pack_seeds = 2               # both seeds in one run (one pool, one process)
[groups.overrides]
total_frames = 3840          # 120 calls of 4 envs x 8 steps
log_every = 1
checkpoint_every = 40
"env.num_levels" = 16
""" + STEADY


def _without_accounting(conf: Path) -> Path:
    """A copy of the cluster's client config with accounting off: sacct then fails for whoever
    uses it, as on a cluster without slurmdbd."""
    lines = [l for l in Path(os.environ["SLURM_CONF"]).read_text().splitlines() if not l.startswith(("Accounting", "JobComp"))]
    conf.write_text("\n".join(lines + ["AccountingStorageType=accounting_storage/none"]) + "\n")
    return conf


@dataclass
class Sweep:
    """One `farc sweep --backend slurm --wait` subprocess and its timestamped output."""

    spec: Path
    proc: subprocess.Popen
    lines: list[tuple[float, str]] = field(default_factory=list)

    @classmethod
    def start(cls, spec: Path, env: dict[str, str] | None = None) -> "Sweep":
        proc = subprocess.Popen([sys.executable, "-m", "farc_jax.cli", "sweep", str(spec), "--backend", "slurm", "--wait"],
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT,
                                env={**os.environ, **(env or {})})
        sweep = cls(spec, proc)
        threading.Thread(target=sweep._read, daemon=True).start()
        return sweep

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append((time.time(), line.rstrip("\n")))

    @property
    def text(self) -> str:
        return "\n".join(line for _, line in self.lines)

    def jobs(self) -> dict[str, str]:
        path = load_spec(self.spec).run_dir + "/_sweep/jobs.json"
        try:
            return {k: v["job_id"] for k, v in json.loads(Path(path).read_text()).items()}
        except (OSError, ValueError):
            return {}


def _lines(run_dir: Path) -> list[int]:
    path = run_dir / "metrics.jsonl"
    if not path.exists():
        return []
    return [json.loads(l)["iteration"] for l in path.read_text().splitlines() if l.strip()]


def _entry(job_id: str) -> queue.QueueEntry | None:
    return (queue.squeue([job_id]) or {}).get(job_id) if job_id else None


def _state(job_id: str) -> str:
    entry = _entry(job_id)
    return entry.state if entry else ""


@dataclass
class Launched:
    a: Sweep
    c: Sweep
    d: Sweep
    e: Sweep
    runs: Path
    noacct: Path
    events: dict
    states: list[dict[str, str]]
    seconds: float


def _used_s(job_id: str) -> float:
    return queue.time_limit(job_id)[1]


def _restarts(job_id: str) -> int:
    entry = _entry(job_id)
    return entry.restarts if entry is not None else -1


@pytest.fixture(scope="module")
def launched(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("slurm")
    runs = tmp / "runs"
    specs = {k: _spec(tmp / f"{k}.toml", runs / k, body)
             for k, body in (("a", SPEC_A), ("c", SPEC_C), ("d", SPEC_D), ("e", SPEC_E))}
    noacct = _without_accounting(tmp / "noacct.conf")
    t0 = time.time()
    c = Sweep.start(specs["c"])  # the steady ones first: their jobs start at once
    d = Sweep.start(specs["d"], {"SLURM_CONF": str(noacct)})
    e = Sweep.start(specs["e"])
    time.sleep(3)
    a = Sweep.start(specs["a"])
    sweeps = (a, c, d, e)
    (minigrid,) = load_spec(specs["e"]).runs
    spec_a = load_spec(specs["a"])
    pong = runs / "c" / "Pong_ppo_s0"
    events: dict = {}
    states: list[dict[str, str]] = []
    try:
        while any(s.proc.poll() is None for s in sweeps):
            if time.time() - t0 > 600:
                pytest.fail("the sweeps did not end within 10 minutes:\n" + "\n".join(s.text for s in sweeps))
            jobs_a, jobs_c, jobs_d = a.jobs(), c.jobs(), d.jobs()
            # C and D: cancel a job as soon as it runs
            for name, jobs, key in (("Breakout_ppo_s0", jobs_c, "scancel"), ("Pong_ppo_s0", jobs_d, "scancel_noacct")):
                if key not in events and _state(jobs.get(name, "")) == "RUNNING":
                    time.sleep(2)
                    subprocess.run(["scancel", jobs[name]], check=True)
                    events[key] = time.time()
            # C, Pong: `scontrol requeue` at 8 lines; in the next job, at 16 lines, a time limit that
            # ends 15-55 s later (limits are whole minutes; USR2 is due 30 s before the end, up to
            # 30 s earlier); the old limit again once that job was requeued
            job = jobs_c.get("Pong_ppo_s0", "")
            if "requeue" not in events and len(_lines(pong)) >= 8:
                subprocess.run(["scontrol", "requeue", job], check=True)
                events["requeue"] = time.time()
            if "requeue" in events and "cut" not in events and len(_lines(pong)) >= 16 and _state(job) == "RUNNING":
                used = _used_s(job)
                minutes = math.ceil((used + 15) / 60)  # at least 15 s to stop, checkpoint and requeue
                events.setdefault("cut_tries", []).append(used)
                if minutes * 60 - used <= 30 + 25:
                    subprocess.run(["scontrol", "update", f"JobId={job}", f"TimeLimit={minutes}"], check=True)
                    events["cut"] = time.time()
            # E: `scontrol requeue` (SIGTERM) once the MultiRoom run has 4 lines
            if "requeue_e" not in events and len(_lines(minigrid.path)) >= 4:
                subprocess.run(["scontrol", "requeue", e.jobs()[minigrid.name]], check=True)
                events["requeue_e"] = time.time()
            if "cut" in events and "restore" not in events and _restarts(job) >= 2:
                subprocess.run(["scontrol", "update", f"JobId={job}", "TimeLimit=30"], check=True)
                events["restore"] = time.time()
            # A: once one of its runs has 8 lines, a `high` job asks for one CPU more than is free,
            # which only preempting a batch job gives
            if "preempt" not in events and any(len(_lines(r.path)) >= 8 for r in spec_a.runs):
                busy = subprocess.run(["squeue", "-h", "-t", "R", "-o", "%C"], capture_output=True, text=True).stdout.split()
                cpus = CPUS - sum(int(x) for x in busy) + 1
                subprocess.run(["sbatch", "-p", "high", "-c", str(cpus), "-J", "preemptor", "-o", str(tmp / "preemptor.out"),
                                "--wrap", "sleep 3"], check=True, capture_output=True)
                events["preempt"] = time.time()
            if jobs_a:
                states.append({s.name: s.state for s in sweep_status.run_states(spec_a, spec_a.runs)[0]})
            time.sleep(1)
    finally:
        for s in sweeps:
            if s.proc.poll() is None:
                s.proc.kill()
        ids = [j for s in sweeps for j in s.jobs().values()]
        if ids:
            subprocess.run(["scancel", *{j.split("_")[0] for j in ids}], capture_output=True)
    time.sleep(0.5)  # the reader threads take the last lines
    return Launched(a, c, d, e, runs, noacct, events, states, time.time() - t0)


def _resumed_where_stopped(run_dir: Path, signal_name: str) -> list[int]:
    """The calls at which the run stopped on `signal_name`; each stop is followed by a resume from
    the checkpoint of that very call (no work lost, none done twice)."""
    lines = (run_dir / "events.log").read_text().splitlines()
    stops = []
    for i, line in enumerate(lines):
        m = re.search(rf"stopped by {signal_name} after call (\d+); the newest checkpoint is (\d+)", line)
        if m:
            assert m.group(1) == m.group(2), line
            resumed = next(l for l in lines[i + 1:] if "resumed at iteration" in l)
            assert f"resumed at iteration {m.group(1)}:" in resumed, (line, resumed)
            stops.append(int(m.group(1)))
    return stops


def _assert_complete(run_dir: Path) -> list[int]:
    """done.json, and metrics lines 1..N: none missing, none repeated."""
    assert (run_dir / "done.json").exists(), f"{run_dir} did not finish"
    iterations = _lines(run_dir)
    total = json.loads((run_dir / "done.json").read_text())["iteration"]
    assert iterations == list(range(1, total + 1))
    return iterations


def test_the_job_array_trains_the_runs_the_local_backend_would(launched):
    """Every run of spec A that can train finished, with the config `farc train` makes of the
    local backend's command for it."""
    from farc_jax.commands import train as train_cmd
    from farc_jax.config import to_dict

    spec = load_spec(launched.a.spec)
    good = [r for r in spec.runs if "NoSuchGame" not in r.name]
    assert len(good) == 4
    finished = {p.parent.name for p in (launched.runs / "a").glob("*/done.json")}
    assert finished == {r.name for r in good}
    for run in good:
        _assert_complete(run.path)
        saved = json.loads((run.path / "config.json").read_text())
        saved.pop("preset")
        cfg, _, _ = train_cmd.parse_args(run.train_args())
        assert saved == to_dict(cfg)
    print(f"\narray: {len(good)} runs done; all sweeps ended after {launched.seconds:.0f} s")


def test_a_preempted_run_checkpoints_is_requeued_and_resumes(launched):
    spec = load_spec(launched.a.spec)
    preempted = [r for r in spec.runs if (r.path / "events.log").exists()
                 and "stopped by SIGUSR2" in (r.path / "events.log").read_text()]
    assert preempted, launched.a.text
    for run in preempted:
        lines = _assert_complete(run.path)
        (stop,) = _resumed_where_stopped(run.path, "SIGUSR2")
        assert 0 < stop < len(lines)
    assert "[requeued]" in launched.a.text
    logs = "\n".join(p.read_text() for p in (launched.runs / "a" / "_sweep" / "submitit").glob("*_log.out"))
    assert "this job is preempted" in logs and "this job is timed-out" not in logs
    assert "(10 remaining timeouts)" in logs  # a preemption uses none of max_requeue (10)
    print(f"\npreempted: {[r.name for r in preempted]} (stopped at call {stop}), "
          f"{launched.a.text.count('[requeued]')} requeue lines")


def test_sigterm_requeue_resumes_from_the_checkpoint_instead_of_starting_over(launched):
    run = launched.runs / "c" / "Pong_ppo_s0"
    _assert_complete(run)
    assert len(_resumed_where_stopped(run, "SIGTERM")) == 1
    starts = [l for l in (launched.runs / "c" / "_sweep" / "logs" / "Pong_ppo_s0.log").read_text().splitlines()
              if l.startswith("# ") and " on slurm job " in l]
    assert len(starts) == 3 and "--resume" not in starts[0] and all("--resume" in s for s in starts[1:])
    print(f"\nSIGTERM: {len(starts)} starts, the later ones resuming")


def test_a_requeued_minigrid_run_equals_an_uncut_run(launched, tmp_path):
    """The JAX MultiRoom run requeued mid-run (SIGTERM, then a new job that resumes) has the metrics
    lines of the same run made in one go here, every field but the wall-clock ones."""
    from farc_jax import run as run_lib
    from farc_jax.commands import train as train_cmd
    from farc_jax.config import replace

    (r,) = load_spec(launched.e.spec).runs
    assert (r.path / "done.json").exists(), f"{r.path} did not finish"
    assert _lines(r.path) == [i for i in range(1, 121) for _ in range(2)]  # two packed seeds: a line each, none repeated
    assert len(_resumed_where_stopped(r.path, "SIGTERM")) == 1, (r.path / "events.log").read_text()
    assert "(exact)" in (r.path / "events.log").read_text()
    cfg, _, _ = train_cmd.parse_args(r.train_args())
    uncut = run_lib.train(replace(cfg, run_dir=str(tmp_path), name="uncut"), "test", progress=False)

    def rows(d):
        return [{k: v for k, v in json.loads(l).items() if k not in ("time", "sps")}
                for l in (d / "metrics.jsonl").read_text().splitlines() if l.strip()]

    assert rows(r.path) == rows(uncut) and len(rows(uncut)) == 120 * cfg.num_seeds
    print(f"\nrequeued MiniGrid run: {len(rows(uncut)) // cfg.num_seeds} lines equal to the uncut run's")


def test_a_run_past_its_time_limit_is_requeued_and_resumes(launched):
    run = launched.runs / "c" / "Pong_ppo_s0"
    _assert_complete(run)
    assert "cut" in launched.events, f"the limit was never cut (run times seen: {launched.events.get('cut_tries')})"
    (stop,) = _resumed_where_stopped(run, "SIGUSR2")
    job = launched.c.jobs()["Pong_ppo_s0"]
    log = (launched.runs / "c" / "_sweep" / "submitit" / f"{job}_0_log.out").read_text()
    assert "this job is timed-out" in log and "(9 remaining timeouts)" in log and "preempted" not in log
    print(f"\ntime limit: stopped at call {stop}; {launched.events['restore'] - launched.events['cut']:.0f} s from the "
          "cut to the requeued job")


def test_a_failing_run_fails_alone_and_the_summary_names_its_log(launched):
    assert launched.a.proc.returncode == 1
    summary = json.loads((launched.runs / "a" / "_sweep" / "summary.json").read_text())
    by = {r["name"]: r for r in summary["runs"]}
    assert by["NoSuchGame_ppo_s0"]["status"] == "failed" and by["NoSuchGame_ppo_s0"]["returncode"] == 2
    assert sum(r["status"] == "ok" for r in summary["runs"]) == 4
    log = by["NoSuchGame_ppo_s0"]["log"]
    assert "unknown Atari game" in Path(log).read_text()
    assert re.search(r"NoSuchGame_ppo_s0: exit 2, log " + re.escape(log), launched.a.text)


def test_a_cancelled_job_is_reported_failed_within_a_bounded_time(launched):
    assert launched.c.proc.returncode == 1
    fail = [(t, l) for t, l in launched.c.lines if l.startswith("[FAIL] Breakout_ppo_s0")]
    assert fail and "CANCELLED without a result" in fail[0][1]
    waited = fail[0][0] - launched.events["scancel"]
    assert waited < 5 + 2 * 5 + 15  # result_grace_s + two polls + slack
    print(f"\ncancelled job reported after {waited:.0f} s")


def test_status_shows_queued_running_requeued_done_and_failed(launched):
    seen = {state for snapshot in launched.states for state in snapshot.values()}
    assert {"queued", "running", "requeued"} <= seen, seen
    out = subprocess.run([sys.executable, "-m", "farc_jax.cli", "sweep", str(launched.a.spec), "--status"],
                         capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    rows = {l.split()[0]: l.split()[1] for l in out.stdout.splitlines()[1:-1]}
    assert rows == {"Pong_ppo_s0": "done", "Pong_rnd_s0": "done", "Breakout_ppo_s0": "done", "Breakout_rnd_s0": "done",
                    "NoSuchGame_ppo_s0": "failed"}, out.stdout


def test_without_accounting_a_cancelled_job_still_ends_the_wait(launched):
    assert subprocess.run(["sacct", "-j", "1"], capture_output=True, env={**os.environ, "SLURM_CONF": str(launched.noacct)}
                          ).returncode != 0  # as without slurmdbd
    assert launched.d.proc.returncode == 1
    fail = [(t, l) for t, l in launched.d.lines if l.startswith("[FAIL] Pong_ppo_s0")]
    assert fail and "CANCELLED without a result" in fail[0][1], launched.d.text
    waited = fail[0][0] - launched.events["scancel_noacct"]
    assert waited < 5 + 2 * 5 + 15
    print(f"\nno accounting: cancelled job reported after {waited:.0f} s")
