"""The parts of the run loop (`run.train`): each concern of a run is one object the loop asks what
to do around every jitted call, so that a new feature is a new part, not a branch in the loop.

* `Resume`: where the run starts: a new run's config.json, or a resumed run's newest readable
  checkpoint, damaged ones set aside, the metrics lines of the lost interval dropped;
* `Checkpoints`: the latest checkpoint (periodic, and forced at the run's last call, a phase's end
  and a stop) and the kept ones (`checkpoint_keep_at`);
* `Stops`: when a run ends early: `stop_after_calls`, a stop request (a signal, `StopRequest`), a
  non-finite loss (`RunStopped`) and the hang watchdog (`Watchdog`, exit `HANG_EXIT`);
* the metric lines and their sinks are `sinks.MetricLines`; the run's trainers
  (`trainers.trainers_for`: `PlainRun`, or `shift.Phases` for a phase-shift run) are the one part
  that builds a trainer. The parts in this file and the sinks never import one: they are handed
  the trainer that part built.

Each part has `close()`; the loop closes every part even when one close fails.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .config import ConfigError, TrainConfig
from .faults import event
from .rundir import FreshStart, next_step

if TYPE_CHECKING:  # names for the annotations only: the loop's parts never build a trainer
    from .shift import Phases
    from .trainer import Trainer
    from .trainers import PlainRun

HANG_EXIT = 75
"""Exit status of a run the hang watchdog ended (EX_TEMPFAIL): resume it (`farc sweep` does)."""


class RunStopped(RuntimeError):
    """The run stopped before its end (a non-finite loss); its last good checkpoint is kept."""


class RunInterrupted(RuntimeError):
    """The run stopped on a signal (`StopRequest`) after checkpointing its last call; `--resume`
    continues from there. `signum` is the signal; `farc train` exits with 128 + signum."""

    def __init__(self, message: str, signum: int):
        super().__init__(message)
        self.signum = signum


STOP_SIGNALS = (signal.SIGTERM, signal.SIGUSR2, signal.SIGINT)
"""What `farc train` takes as "checkpoint and stop": SIGTERM (a batch system's kill, `scontrol
requeue`, a preemption's grace), SIGUSR2 (SLURM's `--signal` before the time limit or at a
preemption) and SIGINT (Ctrl-C)."""


class StopRequest:
    """A stop asked for by a signal, read by the run loop between two jitted calls: it writes the
    metrics line and the checkpoint of the last call and raises `RunInterrupted`. A second Ctrl-C
    while the first waits (a call can take long, the first one compiles) stops at once; a repeated
    SIGTERM or SIGUSR2 is ignored (a batch system sends both, and the checkpoint must not be cut;
    its own SIGKILL ends a run that takes too long). Code that runs `train` in a thread of its own
    stops it with `request(signum)`."""

    def __init__(self):
        self.signum: int | None = None
        self._old: dict[int, object] = {}

    def __bool__(self) -> bool:
        return self.signum is not None

    def request(self, signum: int) -> None:
        self.signum = signum

    def _handle(self, signum: int, frame) -> None:
        if self.signum is not None:
            if signum == signal.SIGINT:
                self.restore()
                raise KeyboardInterrupt
            return
        self.signum = signum
        again = " (Ctrl-C again to stop at once)" if signum == signal.SIGINT else ""
        print(f"farc train: {signal.Signals(signum).name}: stopping after the current call with a checkpoint{again}.",
              file=sys.stderr, flush=True)

    def install(self, signals=STOP_SIGNALS) -> "StopRequest":
        """Handle `signals` in this (main) thread until `restore`."""
        for sig in signals:
            self._old[sig] = signal.signal(sig, self._handle)
        return self

    def restore(self) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)
        self._old = {}


class Watchdog:
    """Times every jitted call from a thread of its own. A call that has run longer than
    `max(floor_s, factor x median of the calls before it)` (the first call: `first_s`, it compiles)
    is a hang: `on_hang(message)` runs on the watchdog's thread. A wedged XLA call cannot be
    interrupted from Python, so the default `on_hang` (in `train`) ends the process."""

    def __init__(self, factor: float, floor_s: float, first_s: float, on_hang, poll_s: float = 0.5):
        self.factor, self.floor_s, self.first_s, self.on_hang, self.poll_s = factor, floor_s, first_s, on_hang, poll_s
        self.durations: list[float] = []
        self.started: float | None = None
        self.call = 0
        self.compiles = False
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = None
        if factor > 0:
            self._thread = threading.Thread(target=self._watch, name="farc-hang-watchdog", daemon=True)
            self._thread.start()

    def limit(self) -> float:
        """Seconds the current call may run."""
        if not self.durations or self.compiles:
            return self.first_s
        return max(self.floor_s, self.factor * float(np.median(self.durations)))

    def begin(self, call: int) -> None:
        with self._lock:
            self.call, self.started = call, time.monotonic()

    def end(self) -> None:
        with self._lock:
            if self.started is not None and not self.compiles:
                self.durations.append(time.monotonic() - self.started)
            self.started, self.compiles = None, False

    def compile_next(self) -> None:
        """The next call compiles a new program (a phase switch): it gets the first call's limit and
        does not count in the median."""
        with self._lock:
            self.compiles = True

    def _watch(self) -> None:
        while not self._stop.wait(self.poll_s):
            with self._lock:
                if self.started is None:
                    continue
                elapsed, limit = time.monotonic() - self.started, self.limit()
                median = float(np.median(self.durations)) if self.durations and not self.compiles else None
            if elapsed > limit:
                base = (f"{self.factor:g} x the median call ({median:.2f} s), floor {self.floor_s:g} s"
                        if median is not None else "the limit of a call that compiles")
                self.on_hang(f"hang: jitted call {self.call + 1} has run {elapsed:.0f} s, over {limit:.0f} s ({base})")
                return

    def close(self) -> None:
        self._stop.set()


class Stops:
    """When a run ends before its last call, a part of the run loop. `before_call` ends the loop
    after `stop_after_calls` calls (tests: no done.json) and raises `RunInterrupted` for a stop
    request that came before the call, where stopping there loses nothing; `call` runs one jitted
    call under the hang watchdog and raises `RunStopped` when a loss came back non-finite (the
    last good checkpoint is kept); `stopping` says that a stop request came during the call, and
    `interrupt` ends the run after that call's metrics line and checkpoint. A call past the watchdog's limit ends the process with
    `HANG_EXIT` (a wedged XLA call cannot be interrupted), keeping the last checkpoint."""

    def __init__(self, cfg: TrainConfig, run_dir: Path, request: StopRequest, stop_after_calls: int | None,
                 start_call: int, ckpts: "Checkpoints", fresh: FreshStart | None, log=print):
        self.run_dir, self.request, self.stop_after_calls, self.start_call = Path(run_dir), request, stop_after_calls, start_call
        self.ckpts, self.fresh, self.log = ckpts, fresh, log
        self.watchdog = Watchdog(cfg.hang_factor, cfg.hang_floor_s, cfg.hang_first_s, self.on_hang)

    def before_call(self, call: int, settled: bool = True) -> bool:
        """True when the loop ends here without done.json (`stop_after_calls` reached). A stop
        request ends the run here where nothing is lost: before the process's first call (the
        checkpoint it resumed from, if any, stands), or where the last call's checkpoint is written
        and no metrics wait for a line (`settled`; a request that came during a phase switch).
        One that came after the last call's checks with something unwritten ends the run after
        this call, with this call's line and checkpoint."""
        if self.stop_after_calls is not None and call - self.start_call >= self.stop_after_calls:
            return True
        if self.request:
            self.ckpts.wait()
            if call == self.start_call or (settled and self.ckpts.latest() == call):
                self.interrupt(call)
        return False

    def call(self, trainer, state, call: int):
        """`trainer.step(state)` under the watchdog: (state, metrics), or `RunStopped`."""
        self.watchdog.begin(call)
        state, metrics = trainer.step(state)
        self.watchdog.end()
        bad = trainer.non_finite(metrics)
        if bad:
            last = self.ckpts.latest()
            where = f"the last good checkpoint (call {last}) is kept" if last is not None else "no checkpoint was written yet"
            message = f"stopped: non-finite {', '.join(bad)} at iteration {int(state.iteration)}; {where}. {next_step(self.run_dir)}"
            self.log(message)
            raise RunStopped(message)
        return state, metrics

    def stopping(self, done_calls: int, num_calls: int) -> bool:
        """A stop request came during the call that made `done_calls`, and calls are left."""
        return bool(self.request) and done_calls < num_calls

    def interrupt(self, calls: int) -> None:
        """End the run loop on a stop request: wait for the checkpoint, say so, raise RunInterrupted."""
        self.ckpts.wait()
        last = self.ckpts.latest()
        name = signal.Signals(self.request.signum).name
        where = f"the newest checkpoint is {last}" if last is not None else "no checkpoint was written yet"
        text = f"stopped by {name} after call {calls}; {where}. {next_step(self.run_dir)}"
        event(self.run_dir, text)
        self.log(text)
        raise RunInterrupted(text, self.request.signum)

    def compile_next(self) -> None:
        """The next call compiles a new program (a phase switch): the watchdog gives it the first call's limit."""
        self.watchdog.compile_next()

    def on_hang(self, message: str) -> None:
        """The watchdog's end of a wedged run: keep the last checkpoint, say so, exit 75."""
        try:
            self.ckpts.wait(kept=True)
            last = self.ckpts.latest()
        except Exception:  # noqa: BLE001 - the message and the exit matter more
            last = None
        note = f"the last checkpoint (call {last}) is kept" if last is not None else "no checkpoint was written yet"
        try:
            if self.fresh is not None:
                self.fresh.undo()  # the process ends here: nothing else takes a start back
            how = next_step(self.run_dir)
        except OSError:
            how = f"Continue with --resume {self.run_dir}." if last is not None else f"Remove {self.run_dir} to start it again."
        text = f"{message}; {note}. {how}"
        try:
            event(self.run_dir, text)
        except OSError:
            pass
        self.log(text)
        print(f"farc train: {text}", file=sys.stderr, flush=True)
        os._exit(HANG_EXIT)

    def close(self) -> None:
        self.watchdog.close()


class Checkpoints:
    """The run's checkpoints, a part of the run loop. checkpoints/ holds the latest ones (orbax
    keeps two): `after_call` saves one every `cfg.checkpoint_every` calls and wherever the loop
    forces one (the run's last call, a phase's end, a stop). kept/ holds the ones at the frame
    counts of `cfg.checkpoint_keep_at`, each saved by the first call that reaches its count and
    kept for good. Saves complete in the background; `wait` blocks until they have. A resume
    (`resume=True`) needs a complete checkpoint: without one, one sentence."""

    def __init__(self, cfg: TrainConfig, run_dir: Path, resume: bool = False):
        from . import checkpoint

        self.cfg, self.run_dir = cfg, Path(run_dir)
        self.latest_ckpts = checkpoint.Checkpointer(self.run_dir / "checkpoints", writer=True)
        if resume and self.latest_ckpts.latest() is None:
            self.latest_ckpts.close()
            raise ConfigError(f"cannot resume {run_dir}: it has no checkpoint.")
        self.kept = (checkpoint.Checkpointer(self.run_dir / "kept", max_to_keep=None, writer=True)
                     if cfg.checkpoint_keep_at else None)
        self.saved: int | None = None
        """The call of the latest save this process made: a call is saved once, however often forced."""

    @property
    def copies(self) -> int:
        """Checkpoints the disk must hold at once: the latest two, one being written, and the kept one."""
        return 1 + 2 + (1 if self.kept is not None else 0)

    def removed(self) -> list[str]:
        """The saves that had not completed when the checkpointers opened (removed by them), as `folder/name`."""
        return [f"{c.directory.name}/{name}" for c in (self.latest_ckpts, self.kept) if c is not None for name in c.removed]

    def latest(self) -> int | None:
        return self.latest_ckpts.latest()

    def after_call(self, tree: dict, done_calls: int, steps_per_iter: int, force: bool = False,
                   meta: dict | None = None) -> None:
        """Save `tree` (`Trainer.checkpoint_tree` of the state after call `done_calls`) where one is
        due, with `meta` (JSON: what the host loop must restore, e.g. the pools' reset counts) beside
        the call and iteration. A call already saved is not saved again."""
        cfg = self.cfg
        iteration = int(tree["iteration"])
        extra = dict(meta or {})
        if self.kept is not None:
            frames = iteration * steps_per_iter * cfg.env.frames_per_step
            before = frames - cfg.iters_per_call * steps_per_iter * cfg.env.frames_per_step
            if any(before < f <= frames for f in cfg.checkpoint_keep_at) and frames not in self.kept.steps():
                self.kept.save(frames, tree, {"iteration": iteration, "call": done_calls, "frames": frames, **extra})
        if (done_calls % cfg.checkpoint_every == 0 or force) and done_calls != self.saved:
            self.latest_ckpts.save(done_calls, tree, {"iteration": iteration, "call": done_calls, **extra})
            self.saved = done_calls

    def wait(self, kept: bool = False) -> None:
        """Until the latest checkpoint's save is complete (with `kept`, the kept ones' too)."""
        self.latest_ckpts.wait()
        if kept and self.kept is not None:
            self.kept.wait()

    def close(self) -> None:
        """Close both checkpointers (a save that failed raises here), the second even when the first fails."""
        close_all([c for c in (self.latest_ckpts, self.kept) if c is not None])


class Resume:
    """Where the run starts, a part of the run loop. `start` writes config.json (with the preset's
    name), says in events.log what the start took over (a stale lock, unfinished saves) and builds
    the first trainer and state. A new run starts at call 0. A resumed run restores the newest
    checkpoint that can be read: damaged newer ones are moved to damaged_checkpoints/ (their
    numbers are reused), another config's checkpoint stops the resume with one sentence; the
    metrics lines written after that checkpoint belong to the lost interval and are dropped, and
    `time_before` lets the lines' `time` run on. Where the checkpoint holds the envs' state (the JAX
    MultiRoom) the run goes on exactly; envpool's state cannot be saved, so its envs restart from
    fresh resets, as they do after a checkpoint taken at a phase's end (docs/atari.md, "What a
    resume keeps")."""

    def __init__(self, cfg: TrainConfig, run_dir: Path, resume: bool, log=print):
        self.cfg, self.run_dir, self.resume, self.log = cfg, Path(run_dir), resume, log
        self.start_call, self.time_before = 0, 0.0

    def _say(self, text: str) -> None:
        self.log(text)
        event(self.run_dir, text)

    def start(self, ckpts: Checkpoints, trainers: "PlainRun | Phases", preset_name: str = "custom",
              took_over: str | None = None):
        """(trainer, state) of the call the run starts at (`self.start_call`)."""
        from .log import read_jsonl, save_config

        run_dir = self.run_dir
        save_config(run_dir, self.cfg, {"preset": preset_name})
        if took_over:
            self._say(took_over)
        for name in ckpts.removed():
            self._say(f"removed {name}: a save that did not complete")
        latest = ckpts.latest() if self.resume else 0
        trainer = trainers.start(latest)  # a phase-shift run: the call it starts at picks the trainer
        event(run_dir, f"env step: {trainer.pool.env_step}")
        state = trainer.init()
        if not self.resume:
            return trainer, state
        start_call, saved, meta, skipped = self._read(ckpts, trainer, state)
        for call, why in skipped:
            dest = ckpts.latest_ckpts.set_aside(call, run_dir / "damaged_checkpoints")
            self._say(f"skipped checkpoint {call}: {why} Moved to {dest}; resuming from checkpoint {start_call}.")
        if start_call != latest:
            trainer = trainers.start(start_call)  # an older checkpoint may lie in an earlier phase
        trainers.set_env_resets(meta.get("env_resets"))  # the pools' reset counts as the uncut run had them
        at_switch = trainers.is_end(start_call)  # saved at a phase's end: the uncut run restarted the envs here
        state = trainer.restore(state, saved, fresh_envs=at_switch)
        exact = "handle" in saved and not at_switch
        last_iter = int(meta["iteration"])
        metrics_path = run_dir / "metrics.jsonl"
        rows = [r for r in read_jsonl(metrics_path) if r.get("iteration", 0) <= last_iter] if metrics_path.exists() else []
        metrics_path.write_text("".join(json.dumps(r) + "\n" for r in rows))
        self.start_call = start_call
        self.time_before = max((float(r.get("time", 0.0)) for r in rows), default=0.0)  # `time` runs on across resumes
        trainers.lines_kept(len(rows) // self.cfg.num_seeds)  # a phase-shift run probes every probe_every-th line
        if exact:
            self.log(f"resumed {run_dir} from the checkpoint at iteration {last_iter} (call {start_call}); "
                     "the envs go on from their saved state.")
            event(run_dir, f"resumed at iteration {last_iter}: envs and every RNG restored from the checkpoint (exact)")
        else:
            why = ("the phase switched there" if at_switch else "their state was not saved" if trainer.pool.state_savable
                   else "envpool state cannot be saved")
            self.log(f"resumed {run_dir} from the checkpoint at iteration {last_iter} (call {start_call}); "
                     f"{why}, so the envs restarted from fresh resets and the policy's recurrent state from zeros.")
            event(run_dir, f"resumed at iteration {last_iter}: envs restarted ({why}); agent, optimizers, statistics, "
                           "LTM, counts and RNG restored")
        return trainer, state

    def _read(self, ckpts: "Checkpoints", trainer: Trainer, state):
        """(call, saved tree, meta, skipped) of the newest checkpoint that reads, in the layout this
        trainer writes or the one written before env states were saved."""
        from . import checkpoint

        try:
            return checkpoint.restore_any(ckpts.latest_ckpts.restore_intact, trainer.checkpoint_layouts(state))
        except (checkpoint.CheckpointDamaged, checkpoint.CheckpointMismatch) as e:
            hint = ("move the run directory aside or pick another --name to start again"
                    if isinstance(e, checkpoint.CheckpointDamaged) else "it was written by another config")
            raise ConfigError(f"cannot resume {self.run_dir}: {str(e).rstrip('.')}; {hint}.") from None


def close_all(parts: list) -> None:
    """Close every part, even when one close fails (a save that failed raises at its close); the
    first such error is raised unless another one is already on its way."""
    failed: list[BaseException] = []
    for part in parts:
        try:
            part.close()
        except Exception as e:  # noqa: BLE001
            failed.append(e)
    if failed and sys.exc_info()[1] is None:
        raise failed[0]


__all__ = ["HANG_EXIT", "STOP_SIGNALS", "Checkpoints", "Resume", "RunInterrupted", "RunStopped",
           "StopRequest", "Stops", "Watchdog", "close_all"]
