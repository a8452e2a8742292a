"""A run directory and its lifecycle: `runs/<name>/` holding `config.json`, `metrics.jsonl`, `tb/`,
`checkpoints/`, `events.log` and, once finished, `done.json`.

* `train(cfg, ...)`: the checks before a start (the config, the env, what the sinks need, one
  writer: `lock.py`), then the host loop around a `trainer.Trainer`: a short loop over the jitted
  calls that asks its parts what to do after each one (`loop.py`: `Resume`, `Checkpoints`,
  `Stops`; `sinks.py`: `MetricLines`; `trainers.py`: the run's trainers, `PlainRun` or
  `shift.Phases`, the one part that builds a trainer).
  A start that stops with nothing to continue from is taken back (`FreshStart`).
* The run directory's state (`status`, `next_step`, `config_change`, `check_resumable`:
  `rundir.py`), the saved config (`saved_config`: `log.py`), the stop signals and errors
  (`StopRequest`, `RunStopped`, `RunInterrupted`, `HANG_EXIT`, `Watchdog`: `loop.py`) and the
  metric lines (`MetricAccumulator`: `sinks.py`) are re-exported here, where callers find them.

Library code raises (`ConfigError` for bad input, `RunStopped` for a run that stopped on a
non-finite loss, `RunWriteError` for a write under the run directory that failed: a full disk,
`faults.py`); only the commands turn errors into exit codes.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from . import envs
from .config import TrainConfig
from .faults import LibraryNoise, check_writable, is_write_error, warn_low_space, write_failure
from .log import ABSENT_MEANS, saved_config
from .loop import (HANG_EXIT, STOP_SIGNALS, Checkpoints, Resume, RunInterrupted, RunStopped, StopRequest,
                   Stops, Watchdog, close_all)
from .rundir import (RESUMABLE_CHANGES, UNUSED_GROUPS, FreshStart, check_resumable, check_start, config_change, next_step,
                     run_name, run_path, status)
from .sinks import LOSS_KEYS, MetricAccumulator, MetricLines
from .trainers import trainers_for


class RunWriteError(RuntimeError):
    """A write under the run directory failed (a full disk, a read-only or failing filesystem). The
    message is one sentence; the traceback went to events.log where the disk allowed it. What was
    written before is kept: the metrics lines, the complete checkpoints."""


def train(cfg: TrainConfig, preset_name: str = "custom", resume: bool = False, stop_after_calls: int | None = None,
          progress: bool = True, log=print, heartbeat_s: float | None = None, stop: StopRequest | None = None) -> Path:
    """Run (or continue) a training run into `cfg.run_dir/<name>`; returns the run directory.

    `progress` draws a progress bar; without it, `heartbeat_s` logs a one-line status at most that
    often (for logs and batch jobs). `stop_after_calls` ends the host loop early without writing
    done.json (an interruption, for tests). A set `stop` (a signal, `StopRequest`) ends it after the
    current call with that call's metrics line and checkpoint and raises `RunInterrupted`. Raises
    `ConfigError` before anything compiles when the directory holds another run, cannot be resumed with `cfg` or is in use by another process
    (`lock.RunInUse`, a ConfigError), `RunStopped` when a loss turned non-finite (the last good
    checkpoint is kept; `resume=True` continues from it), and `RunWriteError` when a write under the
    run directory failed (a full disk: one sentence, what was written before kept). A jitted
    call past the hang watchdog's limit (`cfg.hang_*`) ends the whole process with exit status
    `HANG_EXIT`, since a wedged XLA call cannot be interrupted: set `hang_factor` 0 to turn it off.
    """
    from .lock import RunLock

    cfg.validate()
    envs.check(cfg.env)
    run_dir = run_path(cfg)
    check_writable(run_dir)  # what the sinks need, before the run directory is written
    if cfg.wandb:
        from .wandb_sink import check_ready

        check_ready(cfg)
    start = FreshStart(run_dir, resume)
    lock = RunLock(run_dir)
    took_over = lock.acquire()  # one writer per run directory, before anything reads or compiles (lock.py)
    try:
        try:
            with LibraryNoise(run_dir):
                return _train(cfg, run_dir, took_over, preset_name, resume, stop_after_calls, progress, log, heartbeat_s,
                              stop if stop is not None else StopRequest(), start)
        except OSError as e:  # checkpoint.CheckpointWriteError is one
            if not is_write_error(e, run_dir):
                raise
            raise RunWriteError(write_failure(run_dir, e)) from e
    except BaseException:
        start.undo()  # stopped with nothing to continue from: the directory is startable again
        raise
    finally:
        lock.release()
        start.tidy()


def _train(cfg: TrainConfig, run_dir: Path, took_over: str | None, preset_name: str, resume: bool,
           stop_after_calls: int | None, progress: bool, log, heartbeat_s: float | None, stop: StopRequest,
           fresh: FreshStart | None = None) -> Path:
    """`train` once its run directory is locked: the loop over the jitted calls and its parts."""
    check_start(run_dir, cfg, resume)
    trainers = trainers_for(cfg, run_dir, log)  # builds nothing yet
    ckpts = Checkpoints(cfg, run_dir, resume)
    parts = [ckpts, trainers]  # closed in this order, the stops and the lines first
    try:
        begin = Resume(cfg, run_dir, resume, log)
        trainer, state = begin.start(ckpts, trainers, preset_name, took_over)
        steps_per_iter, start_call = trainer.T * trainer.N, begin.start_call
        warn_low_space(run_dir, trainer.checkpoint_tree(state), ckpts.copies,
                       cfg.num_seeds * ((trainer.num_calls - start_call) // cfg.log_every + 1), log)
        stops = Stops(cfg, run_dir, stop, stop_after_calls, start_call, ckpts, fresh, log)
        parts.insert(0, stops)
        lines = MetricLines(cfg, run_dir, trainer.num_calls, start_call, steps_per_iter, begin.time_before, progress,
                            heartbeat_s, log)
        parts.insert(1, lines)
        for call in range(start_call, trainer.num_calls):
            if stops.before_call(call, settled=not lines.pending):
                return run_dir
            state, metrics = stops.call(trainer, state, call)
            lines.add(metrics)
            done = call + 1
            phase_end = trainers.is_end(done)
            if phase_end:  # the probe set first, so that the phase's last line scores it too
                trainers.freeze_probe(trainer, state, done)
            stopping = stops.stopping(done, trainer.num_calls)
            force = done == trainer.num_calls or phase_end or stopping
            if lines.due(done, force):
                lines.write(state, done, trainers.row_fields(trainer, state, done))
            ckpts.after_call(trainer.checkpoint_tree(state), done, steps_per_iter, force, trainers.env_resets())
            if not stopping and stops.stopping(done, trainer.num_calls):
                # asked for while the line or the checkpoint was written: the stop's own ones now
                stopping = True
                if lines.pending:  # no line yet for this call
                    lines.write(state, done, trainers.row_fields(trainer, state, done))
                ckpts.after_call(trainer.checkpoint_tree(state), done, steps_per_iter, True, trainers.env_resets())
            if stopping:
                stops.interrupt(done)
            if phase_end:
                trainer, state = trainers.switch(state, done)
                stops.compile_next()
        ckpts.wait()
        final = {"iteration": int(state.iteration), "step": int(state.iteration) * steps_per_iter,
                 "frames": int(state.iteration) * steps_per_iter * cfg.env.frames_per_step,
                 "wall_s": time.time() - lines.t0, "calls": trainer.num_calls}
        (run_dir / "done.json").write_text(json.dumps(final, indent=2) + "\n")
        return run_dir
    finally:
        close_all(parts)


__all__ = ["ABSENT_MEANS", "HANG_EXIT", "LOSS_KEYS", "RESUMABLE_CHANGES", "STOP_SIGNALS", "UNUSED_GROUPS", "FreshStart",
           "MetricAccumulator", "RunInterrupted", "RunStopped", "RunWriteError", "StopRequest", "Watchdog",
           "check_resumable", "config_change", "next_step", "run_name", "run_path", "saved_config", "status", "train"]
