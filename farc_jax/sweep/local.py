"""The local backend: a bounded queue of training processes on this machine, one per GPU slot
(CUDA_VISIBLE_DEVICES) or N CPU runs at a time; finished runs skipped, runs another process holds
listed as in use, a failing run not stopping the others, Ctrl-C stopping every child."""

from __future__ import annotations

import signal
import threading
import time
from typing import Any, Sequence

from ..lock import held_by
from .launch import Result, _launch, _slot_label, _stop_children, local_slots, log_path
from .spec import Run



def run_local(
    runs: Sequence[Run],
    prefix: Sequence[str],
    *,
    gpus: list[str],
    jobs: int = 1,
    runs_per_gpu: int = 1,
    timeout_min: float = 0,
    echo=print,
) -> list[Result]:
    """Run `runs` on a bounded pool of worker slots; a failure never stops the other runs.

    `timeout_min` > 0 stops a run that takes longer (it counts as failed, exit status 124).
    """
    results: list[Result | None] = [None] * len(runs)
    todo: list[int] = []
    for i, run in enumerate(runs):
        if run.status() == "done":
            results[i] = Result(run.name, "skipped", None, str(log_path(run)))
        elif held_by(run.path):
            results[i] = Result(run.name, "in use", None, str(log_path(run)), where=held_by(run.path) or "")
            echo(f"[in use] {run.name}: {results[i].where}")
        else:
            todo.append(i)
    slots = local_slots(gpus, runs_per_gpu, jobs)
    lock = threading.Lock()
    queue = list(todo)

    finished = [threading.Event() for _ in slots]

    def worker(slot_i: int, slot_env: dict[str, str]) -> None:
        try:
            work(slot_i, slot_env)
        finally:
            finished[slot_i].set()

    def work(slot_i: int, slot_env: dict[str, str]) -> None:
        where = _slot_label(slot_env, slot_i)
        while True:
            with lock:
                if not queue:
                    return
                i = queue.pop(0)
            run = runs[i]
            echo(f"[start] {run.name} on {where}")
            rc, secs = _launch(run, prefix, slot_env, where, timeout_min * 60 if timeout_min > 0 else None, echo)
            ok = rc == 0
            res = Result(run.name, "ok" if ok else "failed", rc, str(log_path(run)), secs, where)
            results[i] = res
            echo(f"[{'done' if ok else 'FAIL'}] {run.name} (exit {rc}, {secs:.0f} s) log: {res.log}")

    threads = [threading.Thread(target=worker, args=(i, env), daemon=True) for i, env in enumerate(slots)]
    previous = {}
    if threading.current_thread() is threading.main_thread():
        # SIGTERM / SIGHUP end the sweep like Ctrl-C: the training processes (in their own sessions)
        # are stopped too, and a later sweep resumes them from their checkpoints.
        for sig in (signal.SIGTERM, signal.SIGHUP):
            previous[sig] = signal.signal(sig, _interrupt)
    for t in threads:
        t.start()
    # Wait with sleep, not Thread.join: a signal that interrupts join can leave the thread marked
    # as stopped while it still runs.
    try:
        while not all(e.is_set() for e in finished):
            time.sleep(0.2)
    except KeyboardInterrupt:
        with lock:
            queue.clear()
        _stop_children()
        for e in finished:
            e.wait(60)
        raise
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return [r for r in results if r is not None]


def _interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


__all__ = ['run_local']
