"""A run directory and its lifecycle: `runs/<name>/` holding `config.json`, `metrics.jsonl`, `tb/`,
`checkpoints/`, `events.log` and, once finished, `done.json`.

* `status(path)`: new / resume / restart / done, the one reading of a run directory (`farc train`,
  `farc minigrid` and `farc sweep` all use it);
* `config_change(saved, new)`: the one config-comparison rule (a resumed run may change only
  `RESUMABLE_CHANGES`);
* `train(cfg, ...)`: the host loop around a `trainer.Trainer`: metric lines to its sinks (JSONL,
  TensorBoard, a progress bar or heartbeat lines), checkpoints, resume, the non-finite guard, and
  a phase-shift run's switches and probe sets (`shift.Phases`).

Library code raises (`ConfigError` for bad input, `RunStopped` for a run that stopped on a
non-finite loss, `RunWriteError` for a write under the run directory that failed: a full disk,
`faults.py`); only the commands turn errors into exit codes.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import sys
import threading
import time
from pathlib import Path

import jax
import numpy as np

from . import envs
from .faults import LibraryNoise, check_writable, event, is_write_error, warn_low_space, write_failure
from .config import ConfigError, TrainConfig, to_dict
from .log import ABSENT_MEANS, saved_config
from .shift import Phases
from .trainer import Metrics, Trainer, checkpoint_tree

RESUMABLE_CHANGES = ("total_frames", "log_every", "checkpoint_every", "checkpoint_keep_at", "hang_factor", "hang_floor_s",
                     "hang_first_s", "wandb", "wandb_project", "wandb_entity", "wandb_mode", "wandb_group")
"""Fields a resumed run may change; any other difference from the saved config is refused."""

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


class RunWriteError(RuntimeError):
    """A write under the run directory failed (a full disk, a read-only or failing filesystem). The
    message is one sentence; the traceback went to events.log where the disk allowed it. What was
    written before is kept: the metrics lines, the complete checkpoints."""


def run_name(cfg: TrainConfig) -> str:
    return cfg.name or f"{cfg.env.game}_{cfg.method}_s{cfg.seed}"


def run_path(cfg: TrainConfig) -> Path:
    return Path(cfg.run_dir) / run_name(cfg)


def status(path: Path) -> str:
    """The state of a run directory.

    `done`: done.json present. `resume`: a complete checkpoint (a numbered folder in checkpoints/).
    `restart`: the directory holds a run that stopped before its first checkpoint (it cannot be
    resumed; it must be moved aside or removed before the run starts again). `new`: nothing yet.
    """
    path = Path(path)
    if (path / "done.json").exists():
        return "done"
    ckpt = path / "checkpoints"
    if ckpt.is_dir() and any(c.is_dir() and c.name.isdigit() for c in ckpt.iterdir()):
        return "resume"
    if (path / "metrics.jsonl").exists() or ckpt.exists():
        return "restart"
    return "new"


def _has_lines(path: Path) -> bool:
    m = Path(path) / "metrics.jsonl"
    return m.is_file() and m.stat().st_size > 0


def next_step(path: Path) -> str:
    """The last words of a stopped run's sentence: how to go on from what its directory holds."""
    if status(path) == "resume":
        return f"Continue with --resume {path}."
    if _has_lines(path):
        return f"It has no checkpoint to resume: remove {path} (or move it aside) to start it again."
    return "Nothing of it was kept: start it again with the same command."


class FreshStart:
    """What a new start adds to its run directory, so that a run which stops with nothing to
    continue from (no checkpoint, no metrics line) takes it back and leaves the directory
    startable again: `undo` removes what the start created (config.json, metrics.jsonl, tb/,
    checkpoints/, kept/, wandb/), keeping events.log, which says what happened, and what was there
    before. A resumed start (`resume=True`) is never undone."""

    def __init__(self, run_dir: Path, resume: bool):
        self.run_dir, self.resume = Path(run_dir), resume
        self.before = set(os.listdir(self.run_dir)) if self.run_dir.is_dir() else None
        self.undone = False

    def undo(self) -> bool:
        """Take the start back (the caller still holds the run's lock); True when it did."""
        if self.resume or self.undone or not self.run_dir.is_dir():
            return False
        if status(self.run_dir) in ("resume", "done") or _has_lines(self.run_dir):
            return False
        for name in sorted(set(os.listdir(self.run_dir)) - (self.before or set()) - {"events.log", "lock"}):
            p = self.run_dir / name
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink(missing_ok=True)
        if self.before is None and set(os.listdir(self.run_dir)) == {"lock"}:
            (self.run_dir / "lock").unlink()  # held until released: a start beside it makes its own
        self.undone = True
        return True

    def tidy(self) -> None:
        """After the lock is released: remove the run directory if this start made it and it is empty."""
        if self.undone and self.before is None:
            try:
                self.run_dir.rmdir()
            except OSError:
                pass


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


UNUSED_GROUPS = {"ppo": ("rnd", "far", "count"), "count": ("rnd", "far"), "rnd": ("far", "count"), "far": ("count",)}
"""Config groups a method never reads: they may differ between a run and its continuation (a
preset that gains RND settings for MiniGrid leaves its count runs resumable)."""


def config_change(saved: TrainConfig, new: TrainConfig) -> str | None:
    """None if a run saved with `saved` may continue with `new`; else a sentence naming the first
    field that differs (`run_dir` and `name`, where the run lives, are not compared, nor the groups
    the run's method does not use, `UNUSED_GROUPS`)."""
    a, b = _flatten(to_dict(saved)), _flatten(to_dict(new))
    skip = RESUMABLE_CHANGES + ("run_dir", "name")
    unused = UNUSED_GROUPS.get(saved.method, ()) if saved.method == new.method else ()
    changed = [k for k in a if a[k] != b.get(k) and k not in skip and k.split(".")[0] not in unused]
    if not changed:
        return None
    k = changed[0]
    return f"{k} was {a[k]!r} and is now {b[k]!r} (only {', '.join(RESUMABLE_CHANGES)} may change)"


def check_resumable(path: Path, cfg: TrainConfig) -> None:
    """Raise `ConfigError` unless the run in `path` may continue with `cfg` (`config_change`)."""
    change = config_change(saved_config(path)[0], cfg)
    if change:
        raise ConfigError(f"cannot resume {path} with a different config: {change}.")


# --------------------------------------------------------------------------------------------
# Metric lines
# --------------------------------------------------------------------------------------------

LOSS_KEYS = ("policy_loss", "value_loss_ext", "value_loss_int", "predictor_loss", "entropy", "approx_kl", "clip_frac")


def _finite(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def _count(x) -> int | None:
    x = float(x)
    return int(x) if math.isfinite(x) else None


class MetricAccumulator:
    """Per-call metrics between two metric lines (per seed), reduced by `Metrics.reduce`."""

    def __init__(self):
        self.calls: list[Metrics] = []

    def add(self, metrics: Metrics) -> None:
        self.calls.append(jax.tree.map(lambda v: np.asarray(v, np.float64), metrics))

    def rows(self, cfg: TrainConfig, iteration: int, steps_per_iter: int, sps: float, elapsed: float) -> list[dict]:
        """One metrics.jsonl line per seed (the format is documented in docs/atari.md)."""
        m = jax.tree.map(lambda *v: np.stack(v), *self.calls).reduce(axis=0, xp=np)
        self.calls = []
        rows = []
        step = iteration * steps_per_iter
        for s in range(cfg.num_seeds):
            eps, firsts = m["episodes"][s], m["first_count"][s]
            row = {
                "seed": cfg.seed + s,
                "iteration": iteration,
                "step": step,
                "frames": step * cfg.env.frames_per_step,
                "sps": sps,
                "time": elapsed,
                "episodic_return": _finite(m["score_sum"][s] / eps) if eps > 0 else None,
                "episode_length": _finite(m["length"][s] / eps) if eps > 0 else None,
                "episodes": int(eps),
                "intrinsic_reward": _finite(m["intrinsic_reward"][s]),
                "intrinsic_error": _finite(m["intrinsic_error"][s]),
                "first_obs_intrinsic": _finite(m["first_int"][s] / firsts) if firsts > 0 else None,
                "extrinsic_reward": _finite(m["extrinsic_reward"][s]),
                "n_modules": _count(m["n_modules"][s]),
                "fragmentations": _count(m["fragmentations"][s]),
                "recalls": _count(m["recalls"][s]),
            }
            if np.all(np.isfinite(m["table_load"])):
                row["table_load"] = _finite(m["table_load"][s])
            if not np.isnan(m["frag_tested"][s]):  # FAR: the fragmentation test's gates
                for k in ("frag_tested", "frag_fired", "frag_cos_blocked"):
                    row[k] = _count(m[k][s])
                row["frag_stat_max"] = _finite(m["frag_stat_max"][s])
            for k in LOSS_KEYS:
                row[k] = _finite(m[k][s])
            rows.append(row)
        return rows


# --------------------------------------------------------------------------------------------
# The hang watchdog
# --------------------------------------------------------------------------------------------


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


# --------------------------------------------------------------------------------------------
# Sinks of metric lines
# --------------------------------------------------------------------------------------------


class TensorBoardSink:
    """The rows' scalars for TensorBoard in `runs/<name>/tb/`, tagged `seed<k>/<field>` (tensorboardX)."""

    def __init__(self, path: Path):
        from tensorboardX import SummaryWriter

        self.writer = SummaryWriter(str(path))

    def write(self, rows: list[dict]) -> None:
        for r in rows:
            for k, v in r.items():
                if isinstance(v, (int, float)) and k not in ("seed", "step", "iteration"):
                    self.writer.add_scalar(f"seed{r['seed']}/{k}", v, r["step"])

    def close(self) -> None:
        self.writer.close()


class JsonlSink:
    """One metrics.jsonl line per row, flushed at once (nothing lost on a crash)."""

    def __init__(self, path: Path):
        from .log import JsonlWriter

        self.writer = JsonlWriter(path)

    def write(self, rows: list[dict]) -> None:
        for r in rows:
            self.writer.write(r)

    def close(self) -> None:
        self.writer.close()


class Progress:
    """A rich progress bar with ETA on a terminal; else, with `heartbeat_s`, a plain status line at
    most every `heartbeat_s` seconds; else silent (tests)."""

    def __init__(self, total: int, start: int, enabled: bool, heartbeat_s: float | None = None, log=print):
        self.p = None
        self.total, self.start, self.t0 = total, start, time.time()
        self.heartbeat_s, self.log, self.last_beat = heartbeat_s, log, time.time()
        self.done = start
        if not enabled:
            return
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

        self.p = Progress(
            TextColumn("[bold]train"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), TextColumn("eta"),
            TimeRemainingColumn(), TextColumn("{task.fields[info]}"),
        )
        self.task = self.p.add_task("train", total=total, completed=start, info="compiling...")
        self.p.start()

    def write(self, rows: list[dict]) -> None:
        row = rows[0]
        ret = row["episodic_return"]
        info = f"frames {row['frames']:,}  return {ret if ret is None else round(ret, 3)}  sps {row['sps']:.0f}"
        if row.get("n_modules") is not None:
            info += f"  modules {row['n_modules']}"
        if self.p is not None:
            self.p.update(self.task, completed=self.done, info=info)
            return
        now = time.time()
        if self.heartbeat_s is not None and (now - self.last_beat >= self.heartbeat_s or self.done == self.total):
            self.last_beat = now
            rate = (self.done - self.start) / max(now - self.t0, 1e-9)
            eta = (self.total - self.done) / rate if rate > 0 else float("nan")
            self.log(f"[{time.strftime('%H:%M:%S')}] call {self.done}/{self.total}  {info}  eta {eta / 60:.1f} min")

    def close(self) -> None:
        if self.p is not None:
            self.p.stop()


def _tensorboard(path: Path) -> TensorBoardSink | None:
    try:
        return TensorBoardSink(path)
    except ImportError:
        return None


def _wandb(cfg: TrainConfig, run_dir: Path):
    """The Weights & Biases sink when `cfg.wandb` is set (`wandb_sink.py`), else None."""
    if not cfg.wandb:
        return None
    from .wandb_sink import WandbSink

    return WandbSink(cfg, run_dir)


# --------------------------------------------------------------------------------------------
# The run loop
# --------------------------------------------------------------------------------------------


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
           start: FreshStart) -> Path:
    """`train` once its run directory is locked."""
    from . import checkpoint
    from .log import read_jsonl, save_config

    metrics_path = run_dir / "metrics.jsonl"
    if not resume and status(run_dir) == "restart":
        raise ConfigError(f"run directory {run_dir} holds a run that stopped before its first checkpoint, so it cannot be "
                          f"resumed: remove {run_dir} (or move it aside) to start it again, or pick another --name.")
    if not resume and status(run_dir) != "new":
        raise ConfigError(f"run directory {run_dir} already holds a run; pass --resume {run_dir} or pick --name.")
    if resume:
        check_resumable(run_dir, cfg)
    ckpt = checkpoint.Checkpointer(run_dir / "checkpoints", writer=True)
    if resume and ckpt.latest() is None:
        ckpt.close()
        raise ConfigError(f"cannot resume {run_dir}: it has no checkpoint.")
    kept = checkpoint.Checkpointer(run_dir / "kept", max_to_keep=None, writer=True) if cfg.checkpoint_keep_at else None
    save_config(run_dir, cfg, {"preset": preset_name})
    if took_over:
        log(took_over)
        event(run_dir, took_over)
    for c in (ckpt, kept):
        for name in (c.removed if c is not None else ()):
            text = f"removed {c.directory.name}/{name}: a save that did not complete"
            log(text)
            event(run_dir, text)

    # A phase-shift run (`shift.py`) has one trainer per phase; the call it starts at picks it.
    phases = Phases(cfg, run_dir, log) if cfg.shift.phases else None
    ckpt_latest = ckpt.latest() if resume else 0
    trainer = phases.start(ckpt_latest) if phases else Trainer(cfg)
    steps_per_iter = trainer.T * trainer.N
    start_call, time_before = 0, 0.0
    state = trainer.init()
    if resume:
        # The newest checkpoint that can be read; damaged newer ones are set aside (their numbers
        # are reused), another config's checkpoint stops the resume.
        try:
            start_call, saved, meta, skipped = ckpt.restore_intact(checkpoint_tree(state))
        except (checkpoint.CheckpointDamaged, checkpoint.CheckpointMismatch) as e:
            ckpt.close()
            hint = ("move the run directory aside or pick another --name to start again"
                    if isinstance(e, checkpoint.CheckpointDamaged) else "it was written by another config")
            raise ConfigError(f"cannot resume {run_dir}: {str(e).rstrip('.')}; {hint}.") from None
        for call, why in skipped:
            dest = ckpt.set_aside(call, run_dir / "damaged_checkpoints")
            text = f"skipped checkpoint {call}: {why} Moved to {dest}; resuming from checkpoint {start_call}."
            log(text)
            event(run_dir, text)
        if phases is not None and start_call != ckpt_latest:
            trainer = phases.start(start_call)  # an older checkpoint may lie in an earlier phase
        state = trainer.restore(state, saved)
        # Lines written after the checkpoint belong to the lost interval: drop them.
        last_iter = int(meta["iteration"])
        rows = [r for r in read_jsonl(metrics_path) if r.get("iteration", 0) <= last_iter] if metrics_path.exists() else []
        metrics_path.write_text("".join(json.dumps(r) + "\n" for r in rows))
        time_before = max((float(r.get("time", 0.0)) for r in rows), default=0.0)  # `time` runs on across resumes
        log(f"resumed {run_dir} from the checkpoint at iteration {last_iter} (call {start_call}); "
            "envpool state cannot be saved, so the envs restarted from fresh resets.")
        event(run_dir, f"resumed at iteration {last_iter}: envs restarted")
    warn_low_space(run_dir, checkpoint_tree(state), 1 + 2 + (1 if kept is not None else 0),
                    cfg.num_seeds * ((trainer.num_calls - start_call) // cfg.log_every + 1), log)

    def on_hang(message: str) -> None:
        """The watchdog's end of a wedged run: keep the last checkpoint, say so, exit 75."""
        try:
            ckpt.wait()
            if kept is not None:
                kept.wait()
            last = ckpt.latest()
        except Exception:  # noqa: BLE001 - the message and the exit matter more
            last = None
        note = f"the last checkpoint (call {last}) is kept" if last is not None else "no checkpoint was written yet"
        try:
            start.undo()  # the process ends here: nothing else takes a start back
            how = next_step(run_dir)
        except OSError:
            how = f"Continue with --resume {run_dir}." if last is not None else f"Remove {run_dir} to start it again."
        text = f"{message}; {note}. {how}"
        try:
            event(run_dir, text)
        except OSError:
            pass
        log(text)
        print(f"farc train: {text}", file=sys.stderr, flush=True)
        os._exit(HANG_EXIT)

    watchdog = Watchdog(cfg.hang_factor, cfg.hang_floor_s, cfg.hang_first_s, on_hang)
    acc = MetricAccumulator()
    bar = Progress(trainer.num_calls, start_call, enabled=progress, heartbeat_s=None if progress else heartbeat_s, log=log)
    sinks = [s for s in (JsonlSink(metrics_path), _tensorboard(run_dir / "tb"), _wandb(cfg, run_dir), bar) if s is not None]
    t_last, steps_last, t0 = time.time(), None, time.time()
    try:
        for call in range(start_call, trainer.num_calls):
            if stop_after_calls is not None and call - start_call >= stop_after_calls:
                return run_dir
            if stop:  # before the first call: the checkpoint it resumed from (if any) stands
                _interrupted(stop, run_dir, ckpt, call, log)
            watchdog.begin(call)
            state, metrics = trainer.step(state)
            watchdog.end()
            bad = trainer.non_finite(metrics)
            if bad:
                last = ckpt.latest()
                where = f"the last good checkpoint (call {last}) is kept" if last is not None else "no checkpoint was written yet"
                message = f"stopped: non-finite {', '.join(bad)} at iteration {int(state.iteration)}; {where}. {next_step(run_dir)}"
                log(message)
                raise RunStopped(message)
            acc.add(metrics)
            done_calls = call + 1
            phase_end = phases is not None and phases.is_end(done_calls)
            if phase_end:  # the probe set first, so that the phase's last line scores it too
                phases.freeze_probe(trainer, state, done_calls)
            stopping = bool(stop) and done_calls < trainer.num_calls
            if done_calls % cfg.log_every == 0 or done_calls == trainer.num_calls or phase_end or stopping:
                now = time.time()
                iteration = int(state.iteration)
                n_steps = (done_calls - (steps_last if steps_last is not None else start_call)) * cfg.iters_per_call
                sps = n_steps * steps_per_iter * cfg.num_seeds / max(now - t_last, 1e-9)
                rows = acc.rows(cfg, iteration, steps_per_iter, sps, time_before + now - t0)
                if phases is not None:
                    for row, extra in zip(rows, phases.row_fields(trainer, state, done_calls)):
                        row.update(extra)
                bar.done = done_calls
                for sink in sinks:
                    sink.write(rows)
                t_last, steps_last = now, done_calls
            if kept is not None:
                frames = int(state.iteration) * steps_per_iter * cfg.env.frames_per_step
                before = frames - cfg.iters_per_call * steps_per_iter * cfg.env.frames_per_step
                if any(before < f <= frames for f in cfg.checkpoint_keep_at) and frames not in kept.steps():
                    kept.save(frames, checkpoint_tree(state), {"iteration": int(state.iteration), "call": done_calls,
                                                               "frames": frames})
            if done_calls % cfg.checkpoint_every == 0 or done_calls == trainer.num_calls or phase_end or stopping:
                ckpt.save(done_calls, checkpoint_tree(state), {"iteration": int(state.iteration), "call": done_calls})
            if stopping:
                _interrupted(stop, run_dir, ckpt, done_calls, log)
            if phase_end:
                trainer, state = phases.switch(state, done_calls)
                watchdog.compile_next()
        ckpt.wait()
        final = {"iteration": int(state.iteration), "step": int(state.iteration) * steps_per_iter,
                 "frames": int(state.iteration) * steps_per_iter * cfg.env.frames_per_step,
                 "wall_s": time.time() - t0, "calls": trainer.num_calls}
        (run_dir / "done.json").write_text(json.dumps(final, indent=2) + "\n")
        return run_dir
    finally:
        # Close everything even when one close fails (a save that failed raises at its close); the
        # first such error is raised unless another one is already on its way.
        failed: list[BaseException] = []
        for close in (watchdog.close, *(s.close for s in sinks), ckpt.close, *((kept.close,) if kept else ()),
                      phases.close if phases is not None else trainer.close):
            try:
                close()
            except Exception as e:  # noqa: BLE001
                failed.append(e)
        if failed and sys.exc_info()[1] is None:
            raise failed[0]


def _interrupted(stop: StopRequest, run_dir: Path, ckpt, calls: int, log) -> None:
    """End the run loop on a stop request: wait for the checkpoint, say so, raise RunInterrupted."""
    ckpt.wait()
    last = ckpt.latest()
    name = signal.Signals(stop.signum).name
    where = f"the newest checkpoint is {last}" if last is not None else "no checkpoint was written yet"
    text = f"stopped by {name} after call {calls}; {where}. {next_step(run_dir)}"
    event(run_dir, text)
    log(text)
    raise RunInterrupted(text, stop.signum)


__all__ = ["ABSENT_MEANS", "HANG_EXIT", "RESUMABLE_CHANGES", "STOP_SIGNALS", "Watchdog", "MetricAccumulator", "RunInterrupted", "RunStopped", "StopRequest",
           "FreshStart", "RunWriteError", "check_resumable", "config_change", "next_step", "run_name",
           "run_path", "saved_config", "status", "train"]
