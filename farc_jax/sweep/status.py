"""`farc sweep SPEC --status`: where each run of a sweep stands, read from the run directories
(done.json, checkpoints, metrics, the run lock), the sweep's own files (`_sweep/jobs.json`,
`_sweep/summary.json`) and, for jobs on SLURM, the queue (`queue.squeue`, and `sacct` for jobs that
left it). Nothing is written.

States: `done`; `running` (a job or local process trains it); `queued` (a job waits to start);
`requeued` (a job waits to start again after a preemption, time limit or requeue); `failed` (its
last launch ended in an error, or its job ended without finishing it); `stopped` (not running, not
finished: it resumes from its checkpoint at the next launch); `new` (never started).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

from ..lock import held_by
from . import queue
from .launch import log_path
from .spec import Run, SWEEP_DIR, Spec

RUNNING_STATES = frozenset({"RUNNING", "COMPLETING", "CONFIGURING", "SIGNALING", "STAGE_OUT", "RESIZING"})


@dataclass(frozen=True)
class RunState:
    """One line of `--status`."""

    name: str
    state: str
    """done, running, queued, requeued, failed, stopped or new."""
    job: str
    """The run's newest job id ('' if it never went through a submitit backend)."""
    detail: str
    """Progress, the queue's reason, the failure and its log."""


def _json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def _progress(run: Run) -> str:
    """'iteration k (frames f)' of the run's last metrics line, '' without one."""
    path = run.path / "metrics.jsonl"
    try:
        with open(path, "rb") as f:
            f.seek(0, 2)
            f.seek(max(0, f.tell() - 4096))
            lines = [l for l in f.read().decode(errors="replace").splitlines() if l.strip()]
        row = json.loads(lines[-1])
        return f"iteration {row['iteration']}, {row['frames']:,} frames"
    except (OSError, ValueError, KeyError, IndexError):
        return ""


def run_states(spec: Spec, runs: Sequence[Run]) -> tuple[list[RunState], str]:
    """Each run's state, and a note on what the queue could tell ('' when it was asked and answered)."""
    jobs = {name: str(v.get("job_id", "")) for name, v in _json(Path(spec.run_dir) / SWEEP_DIR / "jobs.json").items()}
    summary = {r["name"]: r for r in _json(Path(spec.run_dir) / SWEEP_DIR / "summary.json").get("runs", [])}
    ids = [jobs[r.name] for r in runs if jobs.get(r.name)]
    note = ""
    entries = queue.squeue(ids) if ids else {}
    if entries is None:
        note = "the SLURM queue could not be read (no squeue here, or the controller is down): states from the run directories only"
        entries = {}
    ended = [j for j in ids if j not in entries or not entries[j].active]
    acct = (queue.sacct(ended) or {}) if ended and not note else {}
    out = []
    for run in runs:
        job = jobs.get(run.name, "")
        entry = entries.get(job)
        progress = _progress(run)
        last = summary.get(run.name, {})
        status = run.status()
        if status == "done":
            done = _json(run.path / "done.json")
            state, detail = "done", f"{done.get('frames', 0):,} frames" if done else ""
        elif entry is not None and entry.active:
            restarts = f"restart {entry.restarts}" if entry.restarts else ""
            if entry.state in RUNNING_STATES:
                state, detail = "running", ", ".join(x for x in (progress, restarts) if x)
            else:
                again = entry.restarts > 0 or entry.state.startswith("REQUEUE") or status == "resume"
                state = "requeued" if again else "queued"
                detail = ", ".join(x for x in (f"{entry.state.lower()} ({entry.reason})", restarts, progress) if x)
        elif holder := held_by(run.path):
            state, detail = "running", ", ".join(x for x in (progress, holder) if x)
        elif last.get("status") == "failed":
            state, detail = "failed", f"{last.get('where', '')}; log {last.get('log', log_path(run))}".lstrip("; ")
        elif job and (entry is not None or job in acct):
            end = acct.get(job) or (entry.state if entry is not None else "")
            state, detail = "failed", f"job {job} ended {end} without finishing the run; log {log_path(run)}"
        elif status in ("resume", "restart"):
            state = "stopped"
            detail = f"{progress}; resumes from its checkpoint" if status == "resume" else "no checkpoint: starts again"
        else:
            state, detail = "new", ""
        out.append(RunState(run.name, state, job, detail.strip(", ")))
    return out, note


def status_lines(spec: Spec, runs: Sequence[Run]) -> list[str]:
    """The `--status` table: one line per run, then the counts."""
    states, note = run_states(spec, runs)
    width = max([len(s.name) for s in states] + [3])
    lines = [f"{'run':<{width}}  {'state':<8}  {'job':<12}  detail"]
    for s in states:
        lines.append(f"{s.name:<{width}}  {s.state:<8}  {s.job or '-':<12}  {s.detail}")
    counts: dict[str, int] = {}
    for s in states:
        counts[s.state] = counts.get(s.state, 0) + 1
    lines.append(f"sweep {spec.name}: " + ", ".join(f"{v} {k}" for k, v in sorted(counts.items())) + f" ({len(states)} runs)")
    if note:
        lines.append(f"note: {note}")
    return lines


__all__ = ["RunState", "run_states", "status_lines"]
