"""What both backends share: a run's training process (`_launch`: its command, log file, exit
status, the resumes after a hang), where it may run (GPU or CPU slots), the `Result` of each run,
the dry-run `plan` and the end `summarize` (failures with their logs, `_sweep/summary.json`)."""

from __future__ import annotations

import dataclasses
import json
import os
import shlex
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

from ..lock import held_by
from .spec import Run, SWEEP_DIR, Spec



@dataclass
class Result:
    """Outcome of one run of a sweep."""

    name: str
    """Run name."""
    status: str
    """ok, failed, skipped (already finished), in use (another process writes the run) or submitted."""
    returncode: int | None
    """Exit status of the training process (None when it did not run here)."""
    log: str
    """Path of the run's launcher log (stdout and stderr of the process)."""
    seconds: float = 0.0
    """Wall time of the process."""
    where: str = ""
    """Where it ran: gpu slot, cpu slot or SLURM job id."""


def log_path(run: Run) -> Path:
    return Path(run.run_dir) / SWEEP_DIR / "logs" / f"{run.name}.log"


def default_prefix() -> list[str]:
    """`farc train` through this Python interpreter."""
    return [sys.executable, "-m", "farc_jax.cli", "train"]


def detect_gpus() -> list[str]:
    """GPU ids this process may use: CUDA_VISIBLE_DEVICES if set, else `nvidia-smi -L`, else none."""
    env = os.environ.get("CUDA_VISIBLE_DEVICES")
    if env is not None:
        return [g.strip() for g in env.split(",") if g.strip() and g.strip() != "-1"]
    if shutil.which("nvidia-smi") is None:
        return []
    try:
        out = subprocess.run(["nvidia-smi", "-L"], capture_output=True, text=True, timeout=20).stdout
    except (OSError, subprocess.SubprocessError):
        return []
    return [str(i) for i, line in enumerate(out.splitlines()) if line.startswith("GPU ")]


def local_slots(gpus: list[str], runs_per_gpu: int, jobs: int) -> list[dict[str, str]]:
    """Environment additions of each worker slot of the local queue."""
    if gpus:
        slots = []
        for _ in range(max(1, runs_per_gpu)):
            for g in gpus:
                env = {"CUDA_VISIBLE_DEVICES": g}
                if runs_per_gpu > 1:
                    env["XLA_PYTHON_CLIENT_PREALLOCATE"] = "false"
                slots.append(env)
        return slots
    return [{"CUDA_VISIBLE_DEVICES": "", "JAX_PLATFORMS": "cpu"} for _ in range(max(1, jobs))]


def _slot_label(env: dict[str, str], i: int) -> str:
    gpu = env.get("CUDA_VISIBLE_DEVICES", "")
    return f"gpu {gpu}" if gpu else f"cpu slot {i}"


TIMEOUT_STATUS = 124
"""Exit status recorded for a run that the sweep stopped at its time limit (as `timeout` does)."""


HANG_STATUS = 75
"""Exit status of a run that `farc train`'s hang watchdog ended (`run.HANG_EXIT`; this module does
not import the trainer). The sweep resumes such a run at once, up to `MAX_HANG_RESUMES` times."""


MAX_HANG_RESUMES = 3


_CHILDREN: set[subprocess.Popen] = set()
"""The training processes this process started and that still run (stopped on Ctrl-C or preemption)."""


def _launch(run: "Run", prefix: Sequence[str], extra_env: dict[str, str], where: str, timeout_s: float | None = None,
            echo=print, stop=lambda: False) -> tuple[int, float]:
    """Start (or resume) `run` and resume it after each hang exit; returns (last exit status, seconds).
    Once `stop()` is true (the job was told to stop) nothing more starts: status 143 if nothing ran."""
    total, hangs, rc = 0.0, 0, 128 + signal.SIGTERM
    while True:
        if stop():
            return rc, total
        stale = run.prepare()
        if stale is not None:
            echo(f"[restart] {run.name}: it stopped before its first checkpoint; old directory moved to {stale}")
        rc, secs = _run_process(run.command(prefix), log_path(run), extra_env, where, timeout_s)
        total += secs
        if rc != HANG_STATUS or hangs >= MAX_HANG_RESUMES:
            return rc, total
        hangs += 1
        echo(f"[hang] {run.name}: the watchdog ended a wedged call; resuming ({hangs}/{MAX_HANG_RESUMES})")


def _run_process(cmd: list[str], log: Path, extra_env: dict[str, str], where: str, timeout_s: float | None = None) -> tuple[int, float]:
    """Run one training process with its output in `log`; returns (exit status, seconds).

    With `timeout_s`, a process still running then is stopped (SIGTERM, SIGKILL 30 s later) and
    reported with status 124.
    """
    log.parent.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, **extra_env}
    t0 = time.time()
    with open(log, "a") as f:
        f.write(f"# {time.strftime('%Y-%m-%d %H:%M:%S')} on {where}: {shlex.join(cmd)}\n")
        f.flush()
        try:
            proc = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, env=env, start_new_session=True)
        except OSError as e:
            f.write(f"# could not start: {e}\n")
            return 127, time.time() - t0
        _CHILDREN.add(proc)
        try:
            try:
                rc = _poll(proc, timeout_s)
            except subprocess.TimeoutExpired:
                _kill_group(proc, signal.SIGTERM)
                try:
                    proc.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    _kill_group(proc, signal.SIGKILL)
                    proc.wait()
                f.write(f"# stopped by the sweep at its time limit of {timeout_s:g} s\n")
                rc = TIMEOUT_STATUS
        except BaseException:  # the launcher itself stops (Ctrl-C, a job's requeue exit)
            f.write(f"# the launcher stopped after {time.time() - t0:.1f} s; training process exit status {proc.poll()}\n")
            raise
        finally:
            _CHILDREN.discard(proc)
        f.write(f"# exit status {rc} after {time.time() - t0:.1f} s\n")
    return rc, time.time() - t0


def _poll(proc: subprocess.Popen, timeout_s: float | None, every_s: float = 0.25) -> int:
    """`proc.wait(timeout_s)` by polling: a blocking wait holds the process's wait lock, and a signal
    handler of this process (a job told to stop) must be able to wait for the child itself."""
    t0 = time.monotonic()
    while (rc := proc.poll()) is None:
        if timeout_s is not None and time.monotonic() - t0 >= timeout_s:
            raise subprocess.TimeoutExpired(proc.args, timeout_s)
        time.sleep(every_s)
    return rc


def _kill_group(proc: subprocess.Popen, sig: int) -> None:
    try:
        os.killpg(proc.pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def _stop_children(sig: int = signal.SIGTERM) -> None:
    for proc in list(_CHILDREN):
        _kill_group(proc, sig)


def summarize(results: Sequence[Result], spec: Spec, echo=print) -> Path:
    """Print the end summary (failures with their logs) and write `_sweep/summary.json`."""
    counts: dict[str, int] = {}
    for r in results:
        counts[r.status] = counts.get(r.status, 0) + 1
    echo("")
    echo(f"sweep {spec.name}: " + ", ".join(f"{v} {k}" for k, v in sorted(counts.items())) + f" ({len(results)} runs)")
    failed = [r for r in results if r.status == "failed"]
    if failed:
        echo("failures:")
        for r in failed:
            echo(f"  {r.name}: exit {r.returncode}, log {r.log}" + (f" [{r.where}]" if r.where else ""))
    path = Path(spec.run_dir) / SWEEP_DIR / "summary.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"sweep": spec.name, "counts": counts, "runs": [dataclasses.asdict(r) for r in results]}, indent=2) + "\n")
    return path


def plan(spec: Spec, runs: Sequence[Run], prefix: Sequence[str], backend: str, slots: list[dict[str, str]]) -> list[str]:
    """Dry-run lines: one per run with its status, where it would go and its command."""
    lines = [f"sweep {spec.name}: {len(runs)} runs under {spec.run_dir} ({backend})"]
    for dropped, kept in spec.duplicates:
        lines.append(f"  (same configuration as {kept}, not repeated: {dropped})")
    active = 0
    for run in runs:
        st = run.status()
        if st == "done":
            where = "skip (finished)"
        elif held_by(run.path):
            st, where = "in use", "skip (another process writes it)"
        elif backend == "local":
            where = f"{_slot_label(slots[active % len(slots)], active % len(slots))} queue"
            active += 1
        else:
            where = f"{backend} array task {active}"
            active += 1
        lines.append(f"{run.name}\t[{st}]\t-> {where}\t{shlex.join(run.command(prefix))}")
    return lines


__all__ = ['HANG_STATUS', 'MAX_HANG_RESUMES', 'Result', 'TIMEOUT_STATUS', 'default_prefix', 'detect_gpus', 'local_slots', 'log_path', 'plan', 'summarize']
