"""The submitit backend: one job array on SLURM (`cluster="slurm"`) or submitit's local executor
(`"local"`), with the spec's `[slurm]` settings; a job preempted or out of time is requeued and its
run resumes from its newest checkpoint (`TrainJob.checkpoint`)."""

from __future__ import annotations

import os
import signal
from pathlib import Path
from typing import Any, Sequence

from ..lock import held_by
from .launch import Result, _launch, _stop_children, detect_gpus, log_path
from .spec import Run, SWEEP_DIR, Spec



class TrainJob:
    """A submitit job body: run one sweep run as a subprocess; requeued (resuming) on preemption.

    submitit calls `checkpoint` when SLURM signals a preemption or the time limit; it stops the
    training process and asks for the same job again. The requeued job recomputes its command, so
    it resumes from the run's newest checkpoint (or does nothing when the run finished meanwhile).
    """

    def __init__(self, run: Run, prefix: Sequence[str], env: dict[str, str] | None = None):
        self.run = run
        self.prefix = list(prefix)
        self.env = dict(env or {})

    def __call__(self) -> dict:
        run = self.run
        if run.status() == "done":
            return {"name": run.name, "status": "skipped", "returncode": None, "log": str(log_path(run))}
        if "SLURM_JOB_ID" in os.environ:
            where = f"slurm job {os.environ.get('SLURM_ARRAY_JOB_ID', os.environ['SLURM_JOB_ID'])}_{os.environ.get('SLURM_ARRAY_TASK_ID', '0')}"
        else:
            where = f"submitit local job {os.environ.get('SUBMITIT_LOCAL_JOB_ID', '?')}"
        rc, secs = _launch(run, self.prefix, self.env, where)
        if rc != 0:
            raise RuntimeError(f"run {run.name} exited with status {rc}; log: {log_path(run)}")
        return {"name": run.name, "status": "ok", "returncode": rc, "log": str(log_path(run)), "seconds": secs}

    def checkpoint(self, *args: Any, **kwargs: Any):
        import submitit

        _stop_children(signal.SIGTERM)
        return submitit.helpers.DelayedSubmission(TrainJob(self.run, self.prefix, self.env))


def make_executor(folder: Path, cluster: str | None, slurm: dict, job_name: str):
    """A submitit AutoExecutor with the spec's `[slurm]` settings."""
    import submitit

    ex = submitit.AutoExecutor(folder=str(folder), cluster=cluster, slurm_max_num_timeout=int(slurm.get("max_requeue", 10)))
    params: dict[str, Any] = {
        "name": job_name,
        "timeout_min": int(slurm.get("time_min", 60 * 24)),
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
        params["slurm_signal_delay_s"] = int(slurm.get("signal_delay_s", 120))
        if "setup" in slurm:
            params["slurm_setup"] = list(slurm["setup"])
        if "additional_parameters" in slurm:
            params["slurm_additional_parameters"] = dict(slurm["additional_parameters"])
    else:
        params["gpus_per_node"] = 0 if not detect_gpus() else params["gpus_per_node"]
    ex.update_parameters(**params)
    return ex


def run_submitit(
    runs: Sequence[Run],
    prefix: Sequence[str],
    *,
    spec: Spec,
    cluster: str | None,
    wait: bool,
    echo=print,
) -> list[Result]:
    """Submit the unfinished runs as one submitit job array; with `wait`, collect their outcomes."""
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
    jobs = []
    with ex.batch():
        for run in todo:
            jobs.append(ex.submit(TrainJob(run, prefix, env)))
    for run, job in zip(todo, jobs):
        echo(f"[submitted] {run.name} as job {job.job_id} (submitit log: {job.paths.stdout})")
    if not wait:
        return results + [Result(r.name, "submitted", None, str(log_path(r)), where=f"job {j.job_id}") for r, j in zip(todo, jobs)]
    for run, job in zip(todo, jobs):
        try:
            out = job.result()
            results.append(Result(run.name, "ok", out.get("returncode"), str(log_path(run)), out.get("seconds", 0.0), f"job {job.job_id}"))
            echo(f"[done] {run.name} (job {job.job_id})")
        except Exception as e:  # noqa: BLE001 - any job failure is recorded, the others go on
            results.append(Result(run.name, "failed", None, str(log_path(run)), where=f"job {job.job_id} ({job.paths.stderr})"))
            echo(f"[FAIL] {run.name} (job {job.job_id}): {str(e).strip().splitlines()[-1] if str(e).strip() else e!r}")
    return results


__all__ = ['TrainJob', 'make_executor', 'run_submitit']
