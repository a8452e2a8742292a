"""What a SLURM cluster says about a sweep's jobs: `squeue` (always there, no accounting needed:
pending, running and recently ended jobs) and `sacct` (only with accounting; the exact end state of
any job). Each query returns None when the command is missing or the controller cannot be reached,
so that callers tell "not known" from "not in the queue"."""

from __future__ import annotations

import shutil
import subprocess
from dataclasses import dataclass
from typing import Iterable

ACTIVE_STATES = frozenset({
    "PENDING", "RUNNING", "REQUEUED", "REQUEUE_FED", "REQUEUE_HOLD", "RESIZING", "SUSPENDED", "COMPLETING",
    "CONFIGURING", "PREEMPTED", "SIGNALING", "STAGE_OUT", "STOPPED", "RESV_DEL_HOLD", "SPECIAL_EXIT",
})
"""Job states after which the job may still run (a preempted or requeued job comes back as PENDING)."""


@dataclass(frozen=True)
class QueueEntry:
    """One job (or array task) as squeue shows it."""

    job_id: str
    """`<array job>_<task>` for an array task, else the job id."""
    state: str
    """SLURM's state name (PENDING, RUNNING, COMPLETED, CANCELLED, ...)."""
    restarts: int
    """How often the job was requeued (SLURM's restart count)."""
    reason: str
    """Why it waits (Resources, Priority, BeginTime, ...) or None."""

    @property
    def active(self) -> bool:
        return self.state in ACTIVE_STATES


def _run(cmd: list[str], timeout_s: float) -> subprocess.CompletedProcess | None:
    """Run a SLURM client; None when it is missing or does not answer in time."""
    if shutil.which(cmd[0]) is None:
        return None
    try:
        return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s)
    except (OSError, subprocess.SubprocessError):
        return None


def _main_ids(job_ids: Iterable[str]) -> list[str]:
    return sorted({str(j).split("_")[0] for j in job_ids})


def squeue(job_ids: Iterable[str], timeout_s: float = 30) -> dict[str, QueueEntry] | None:
    """The queue's entries of `job_ids` (array tasks one by one), ended jobs included while SLURM
    keeps them (MinJobAge). A job missing from the result has left the queue. None when squeue is
    missing or fails (the controller is down)."""
    ids = _main_ids(job_ids)
    if not ids:
        return {}
    out = _run(["squeue", "-h", "-r", "-t", "all", "-j", ",".join(ids), "-O", "JobArrayID:40,State:24,RestartCnt:8,Reason:80"],
               timeout_s)
    if out is None:
        return None
    if out.returncode != 0:
        if "Invalid job id" in out.stderr:  # every id has left the queue
            return {}
        return None
    entries = {}
    for line in out.stdout.splitlines():
        parts = line.split(None, 3)
        if len(parts) < 3:
            continue
        job, state, restarts = parts[0], parts[1], parts[2]
        entries[job] = QueueEntry(job, state.split()[0].rstrip("+"), int(restarts) if restarts.isdigit() else 0,
                                  parts[3].strip() if len(parts) > 3 else "")
    return entries


def seconds(text: str) -> float | None:
    """SLURM's `[days-][[hours:]minutes:]seconds` in seconds (None for UNLIMITED or junk)."""
    days, _, clock = text.strip().rpartition("-")
    try:
        parts = [int(p) for p in clock.split(":")]
        total = int(days) * 86400 if days else 0
    except ValueError:
        return None
    if not 1 <= len(parts) <= 3:
        return None
    for i, p in enumerate(reversed(parts)):
        total += p * 60**i
    return float(total)


def time_limit(job_id: str, timeout_s: float = 20) -> tuple[float, float] | None:
    """(time limit, time used) of a job in seconds, as the controller has them now (a limit changed
    with `scontrol update` included); None when unknown."""
    out = _run(["squeue", "-h", "-j", str(job_id), "-O", "TimeLimit:24,TimeUsed:24"], timeout_s)
    lines = out.stdout.strip().splitlines() if out is not None else []
    parts = lines[0].split() if len(lines) == 1 else []
    if out is None or out.returncode != 0 or len(parts) != 2:
        return None
    limit, used = seconds(parts[0]), seconds(parts[1])
    return (limit, used) if limit is not None and used is not None else None


def sacct(job_ids: Iterable[str], timeout_s: float = 30) -> dict[str, str] | None:
    """Each job's state from accounting (`<array job>_<task>` -> state), or None where the cluster
    has no accounting (sacct fails) or sacct is missing."""
    ids = _main_ids(job_ids)
    out = _run(["sacct", "-n", "-X", "-P", "-o", "JobID,State", "-j", ",".join(ids)], timeout_s) if ids else None
    if out is None or out.returncode != 0:
        return None
    states = {}
    for line in out.stdout.splitlines():
        if "|" in line:
            job, state = line.split("|", 1)
            states[job.strip()] = state.split()[0] if state.strip() else "UNKNOWN"
    return states


__all__ = ["ACTIVE_STATES", "QueueEntry", "sacct", "seconds", "squeue", "time_limit"]
