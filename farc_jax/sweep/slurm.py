"""The submitit backend: one job array on SLURM (`cluster="slurm"`) or submitit's local executor
(`"local"`), with the spec's `[slurm]` settings.

A run survives the ways a cluster stops a job:
- the time limit or a preemption with the user signal: SLURM sends USR2 (`--signal`), submitit
  calls `TrainJob.checkpoint`, which stops the training process (it checkpoints its last call and
  exits, `run.StopRequest`) and requeues the job; the requeued job resumes the run;
- SIGTERM (`scontrol requeue`, a preemption without the user signal, `scancel`): the training
  process checkpoints and exits, and the job ends without a result, so SLURM's requeue (if any)
  resumes the run instead of starting it again, and a job finished meanwhile is skipped;
- a job that ends without a result (cancelled, its node lost): the launcher's wait (`collect`)
  reads the queue, not only submitit's result files, and reports the run failed within a bounded
  time, with or without accounting.
"""

from __future__ import annotations

import json
import os
import re
import signal
import sys
import time
from pathlib import Path
from typing import Any, Sequence

from ..lock import held_by
from . import queue
from .launch import Result, _CHILDREN, _launch, _stop_children, detect_gpus, log_path
from .spec import Run, SWEEP_DIR, Spec

STOPPED_STATUSES = frozenset(128 + s for s in (signal.SIGTERM, signal.SIGUSR2, signal.SIGINT))
"""Exit statuses of a `farc train` that stopped on a signal after checkpointing (`run.RunInterrupted`)."""

SIGNAL_EARLY_S = 60
"""SLURM may send `--signal` up to this much earlier than asked (its event resolution)."""


def timed_out(elapsed_s: float, timeout_min: float, signal_delay_s: float) -> bool:
    """Whether USR2 after `elapsed_s` seconds of a job is SLURM's time-limit warning; otherwise it is a
    preemption. The warning comes `signal_delay_s` before the limit, up to `SIGNAL_EARLY_S` earlier.

    submitit's own rule (at least min(0.8 T, T - 10 min) elapsed) calls every signal of a job shorter
    than about 50 minutes a timeout, so that preemptions use up `max_requeue`.
    """
    return elapsed_s >= timeout_min * 60 - signal_delay_s - SIGNAL_EARLY_S


class TrainJob:
    """A submitit job body: run one sweep run as a subprocess, resumed on preemption or time limit.

    `__call__` starts (or resumes) the run. On USR2 submitit calls `checkpoint`: it stops the training
    process, waits for its checkpoint and asks for the same job again, which resumes the run (or
    skips it when it finished meanwhile). On SIGTERM the job forwards the signal, waits, and ends
    without a result (`os._exit`), leaving the requeue or the end to SLURM.
    """

    def __init__(self, run: Run, prefix: Sequence[str], env: dict[str, str] | None = None,
                 timeout_min: float = 60 * 24, signal_delay_s: float = 120):
        self.run = run
        self.prefix = list(prefix)
        self.env = dict(env or {})
        self.timeout_min = timeout_min
        self.signal_delay_s = signal_delay_s
        self._signalled: int | None = None
        self._start = time.time()

    def __call__(self) -> dict:
        run = self.run
        self._signalled, self._start = None, time.time()
        self._take_signals()
        if run.status() == "done":
            return {"name": run.name, "status": "skipped", "returncode": None, "log": str(log_path(run))}
        if "SLURM_JOB_ID" in os.environ:
            where = f"slurm job {_own_job_id()}"
            restarts = os.environ.get("SLURM_RESTART_COUNT")
            if restarts and restarts != "0":
                where += f" (restart {restarts})"
        else:
            where = f"submitit local job {os.environ.get('SUBMITIT_LOCAL_JOB_ID', '?')}"
        rc, secs = _launch(run, self.prefix, self.env, where, stop=lambda: self._signalled is not None)
        if self._signalled is not None and (rc in STOPPED_STATUSES or rc < 0 or run.status() != "done"):
            # SLURM stopped this job: no result, so that its requeue (or its end) decides what follows.
            print(f"farc sweep: {run.name} stopped by {signal.Signals(self._signalled).name} (exit {rc}); "
                  "the job ends without a result.", flush=True)
            sys.stderr.flush()
            os._exit(128 + self._signalled)
        if rc != 0:
            raise RuntimeError(f"run {run.name} exited with status {rc}; log: {log_path(run)}")
        return {"name": run.name, "status": "ok", "returncode": rc, "log": str(log_path(run)), "seconds": secs}

    def _take_signals(self) -> None:
        """SIGTERM: forward to the training process (submitit's own handler ignores it). USR2: keep
        submitit's handler, with `timed_out`'s rule in place of its own."""
        def on_term(signum, frame):
            print(f"farc sweep: {signal.Signals(signum).name}: stopping the training process", flush=True)
            self._signalled = signum
            _stop_children(signal.SIGTERM)

        signal.signal(signal.SIGTERM, on_term)
        handler = signal.getsignal(signal.SIGUSR2)
        owner = getattr(handler, "__self__", None)
        if owner is not None and hasattr(owner, "has_timed_out"):
            owner.has_timed_out = self._has_timed_out

    def _has_timed_out(self) -> bool:
        """`timed_out` on the limit and run time the controller has now (a limit changed since the
        submission counts), else on the spec's limit and this job's own clock."""
        now = queue.time_limit(_own_job_id()) if "SLURM_JOB_ID" in os.environ else None
        limit_s, elapsed = now if now is not None else (self.timeout_min * 60, time.time() - self._start)
        out = timed_out(elapsed, limit_s / 60, self.signal_delay_s)
        print(f"farc sweep: USR2 after {elapsed:.0f} s of a {limit_s / 60:g} min limit "
              f"(signal {self.signal_delay_s:g} s before it): {'time limit' if out else 'preemption'}", flush=True)
        return out

    def checkpoint(self, *args: Any, **kwargs: Any):
        """submitit's hook on USR2: stop the training process, let it checkpoint, requeue this job."""
        import submitit

        self._signalled = signal.SIGUSR2
        _stop_children(signal.SIGTERM)
        deadline = time.time() + max(5.0, self.signal_delay_s - 15)
        for proc in list(_CHILDREN):
            try:
                proc.wait(timeout=max(0.1, deadline - time.time()))
            except Exception:  # noqa: BLE001 - SLURM's kill follows; the last complete checkpoint stands
                pass
        return submitit.helpers.DelayedSubmission(TrainJob(self.run, self.prefix, self.env, self.timeout_min,
                                                           self.signal_delay_s))


def _own_job_id() -> str:
    """This job's id as squeue takes it: `<array job>_<task>` for an array task (its own numeric
    id also matches the array's other tasks)."""
    env = os.environ
    if "SLURM_ARRAY_TASK_ID" in env:
        return f"{env['SLURM_ARRAY_JOB_ID']}_{env['SLURM_ARRAY_TASK_ID']}"
    return env["SLURM_JOB_ID"]


def slurm_settings(slurm: dict) -> tuple[float, int]:
    """(time limit in minutes, seconds between USR2 and the limit) of a spec's `[slurm]` table."""
    return float(slurm.get("time_min", 60 * 24)), int(slurm.get("signal_delay_s", 120))


def make_executor(folder: Path, cluster: str | None, slurm: dict, job_name: str):
    """A submitit AutoExecutor with the spec's `[slurm]` settings."""
    import submitit

    ex = submitit.AutoExecutor(folder=str(folder), cluster=cluster, slurm_max_num_timeout=int(slurm.get("max_requeue", 10)))
    time_min, delay = slurm_settings(slurm)
    params: dict[str, Any] = {
        "name": job_name,
        "timeout_min": int(time_min),
        "gpus_per_node": int(slurm.get("gpus_per_job", 1)),
        "cpus_per_task": int(slurm.get("cpus_per_task", 8)),
        "nodes": 1,
        "tasks_per_node": 1,
    }
    if "mem_gb" in slurm:
        params["mem_gb"] = float(slurm["mem_gb"])
    if ex.cluster == "slurm":
        for key in ("partition", "account", "qos", "constraint", "exclude"):
            if key in slurm:
                params[f"slurm_{key}"] = str(slurm[key])
        params["slurm_array_parallelism"] = int(slurm.get("array_parallelism", 64))
        params["slurm_signal_delay_s"] = delay
        if "setup" in slurm:
            params["slurm_setup"] = list(slurm["setup"])
        if "additional_parameters" in slurm:
            params["slurm_additional_parameters"] = dict(slurm["additional_parameters"])
    else:
        params["gpus_per_node"] = 0 if not detect_gpus() else params["gpus_per_node"]
    ex.update_parameters(**params)
    return ex


JOBS_FILE = "jobs.json"
"""`_sweep/jobs.json`: each run's newest job id (read by `farc sweep --status`)."""


def record_jobs(spec: Spec, jobs: dict[str, str], backend: str) -> Path:
    """Merge `run name -> job id` into the sweep's jobs.json."""
    path = Path(spec.run_dir) / SWEEP_DIR / JOBS_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    known = json.loads(path.read_text()) if path.exists() else {}
    now = time.strftime("%Y-%m-%d %H:%M:%S")
    for name, job_id in jobs.items():
        known[name] = {"job_id": str(job_id), "backend": backend, "submitted": now}
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(known, indent=2, sort_keys=True) + "\n")
    tmp.replace(path)
    return path


def run_submitit(
    runs: Sequence[Run],
    prefix: Sequence[str],
    *,
    spec: Spec,
    cluster: str | None,
    wait: bool,
    echo=print,
    poll_s: float = 5.0,
    grace_s: float = 60.0,
    unreachable_s: float = 600.0,
) -> list[Result]:
    """Submit the unfinished runs as one submitit job array; with `wait`, collect their outcomes
    (`collect`: bounded by `grace_s` after a job left the queue without a result, `unreachable_s`
    while the controller cannot be reached)."""
    results: list[Result] = []
    todo = []
    for run in runs:
        if run.status() == "done":
            results.append(Result(run.name, "skipped", None, str(log_path(run))))
        elif held_by(run.path):
            results.append(Result(run.name, "in use", None, str(log_path(run)), where=held_by(run.path) or ""))
            echo(f"[in use] {run.name}: {results[-1].where}")
        else:
            todo.append(run)
    if not todo:
        return results
    folder = Path(spec.run_dir) / SWEEP_DIR / "submitit"
    ex = make_executor(folder, cluster, spec.slurm, f"farc-{spec.name}")
    env = {} if ex.cluster == "slurm" else {"JAX_PLATFORMS": "cpu"} if not detect_gpus() else {}
    time_min, delay = slurm_settings(spec.slurm)
    jobs = []
    with ex.batch():
        for run in todo:
            jobs.append(ex.submit(TrainJob(run, prefix, env, time_min, delay)))
    record_jobs(spec, {run.name: job.job_id for run, job in zip(todo, jobs)}, ex.cluster)
    for run, job in zip(todo, jobs):
        echo(f"[submitted] {run.name} as job {job.job_id} (submitit log: {job.paths.stdout})")
    if not wait:
        return results + [Result(r.name, "submitted", None, str(log_path(r)), where=f"job {j.job_id}") for r, j in zip(todo, jobs)]
    return results + collect(todo, jobs, slurm=ex.cluster == "slurm", echo=echo, poll_s=poll_s, grace_s=grace_s,
                             unreachable_s=unreachable_s)


def _outcome(run: Run, job) -> Result:
    """The Result of a job that wrote its result file."""
    try:
        out = job.result()
    except Exception as e:  # noqa: BLE001 - any job failure is recorded, the others go on
        reason = _failure_reason(e)
        rc = re.search(r"exited with status (-?\d+)", reason)
        return Result(run.name, "failed", int(rc.group(1)) if rc else None, str(log_path(run)),
                      where=f"job {job.job_id} ({job.paths.stderr}): {reason.strip()}")
    status = "ok" if out.get("status") in ("ok", "skipped") else "failed"
    return Result(run.name, status, out.get("returncode"), str(log_path(run)), out.get("seconds", 0.0), f"job {job.job_id}")


def _failure_reason(error: BaseException) -> str:
    """The one line that says why a job failed: the last line of the job's traceback (submitit
    frames it between dashed lines), without the exception's module path."""
    lines = [l.strip() for l in str(error).strip().splitlines()]
    rules = [i for i, l in enumerate(lines) if l and set(l) == {"-"}]
    body = lines[rules[0] + 1:rules[1]] if len(rules) >= 2 else lines
    last = next((l for l in reversed(body) if l), repr(error))
    head, sep, rest = last.partition(": ")
    return rest if sep and re.fullmatch(r"[\w.]+(Error|Exception)", head) else last


def collect(runs: Sequence[Run], jobs: Sequence, *, slurm: bool, echo=print, poll_s: float = 5.0,
            grace_s: float = 60.0, unreachable_s: float = 600.0) -> list[Result]:
    """Wait for every job and return the runs' Results, in `runs`' order.

    A job is over when it wrote its result file (submitit's pickle), or when it left the queue (or
    reached an end state there) and no result appeared within `grace_s`: the run is then `ok` if its
    directory holds done.json, else failed, with the end state from sacct where the cluster keeps
    accounting and from squeue otherwise. A requeue is echoed as it is seen. While squeue cannot
    reach the controller for `unreachable_s`, the jobs still open are reported failed (unknown).
    """
    open_jobs = {job.job_id: (run, job) for run, job in zip(runs, jobs)}
    done: dict[str, Result] = {}
    seen: dict[str, tuple[str, int]] = {}
    gone_since: dict[str, float] = {}
    unreachable_since: float | None = None
    while open_jobs:
        entries = queue.squeue(open_jobs) if slurm else {}
        now = time.time()
        if entries is None:
            unreachable_since = unreachable_since or now
        else:
            unreachable_since = None
        for job_id, (run, job) in list(open_jobs.items()):
            if job.paths.result_pickle.exists():
                done[job_id] = _outcome(run, job)
            elif slurm and entries is not None:
                entry = entries.get(job_id)
                if entry is not None:
                    prev = seen.get(job_id)
                    if prev is not None and entry.restarts > prev[1]:
                        echo(f"[requeued] {run.name} (job {job_id}, restart {entry.restarts}): {entry.state}")
                    seen[job_id] = (entry.state, entry.restarts)
                if entry is None or not entry.active:
                    gone_since.setdefault(job_id, now)
                else:
                    gone_since.pop(job_id, None)
            elif not slurm and job.done():
                gone_since.setdefault(job_id, now)
            if job_id not in done and job_id in gone_since and now - gone_since[job_id] >= grace_s:
                state = seen.get(job_id, ("left the queue", 0))[0]
                if slurm:
                    acct = queue.sacct([job_id])
                    if acct and job_id in acct:
                        state = acct[job_id]
                done[job_id] = _lost(run, job, state)
            if job_id in done:
                r = done[job_id]
                echo(f"[done] {run.name} (job {job_id})" if r.status == "ok" else f"[FAIL] {run.name} ({r.where})")
                del open_jobs[job_id]
        if unreachable_since is not None and now - unreachable_since >= unreachable_s:
            for job_id, (run, job) in list(open_jobs.items()):
                done[job_id] = Result(run.name, "failed", None, str(log_path(run)),
                                      where=f"job {job_id}: unknown, squeue could not reach the controller for {now - unreachable_since:.0f} s")
                echo(f"[FAIL] {run.name} ({done[job_id].where})")
                del open_jobs[job_id]
        if open_jobs:
            time.sleep(poll_s)
    return [done[job.job_id] for job in jobs]


def _lost(run: Run, job, state: str) -> Result:
    """The Result of a job that ended without a result file."""
    if (run.path / "done.json").exists():
        return Result(run.name, "ok", None, str(log_path(run)), where=f"job {job.job_id} ({state}, no result file; the run finished)")
    return Result(run.name, "failed", None, str(log_path(run)),
                  where=f"job {job.job_id}: {state} without a result (submitit log {job.paths.stdout})")


__all__ = ["JOBS_FILE", "STOPPED_STATUSES", "TrainJob", "collect", "make_executor", "record_jobs", "run_submitit",
           "slurm_settings", "timed_out"]
