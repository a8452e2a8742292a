"""What a run does when the disk or the filesystem fails it (`run.train` uses it):

* `event(run_dir, text)`: a timestamped line in the run's events.log;
* `is_write_error` / `write_failure`: a failed write under the run directory (a full disk, a
  read-only or failing filesystem, a checkpoint orbax could not save) told apart from other
  errors, and the one sentence it ends the run with (what failed, where, the free space, what is
  kept), after the failed save's folder is removed and the traceback written to events.log;
* `LibraryNoise`: while a run trains, orbax's logged errors and its threads' closed-loop
  tracebacks go to events.log instead of the terminal (`StderrFilter`);
* `check_writable`: before a run directory is written, one sentence when it cannot be (a file
  in the way, a read-only place, a full disk);
* `warn_low_space`: a warning at the start when the disk has less room than the run may need.
"""

from __future__ import annotations

import errno
import os
import shutil
import sys
import threading
import time
import traceback
from pathlib import Path

import jax
import numpy as np

from .fields import ConfigError

WRITE_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EIO, errno.EFBIG}
"""OS errors that mean a write failed, wherever they are raised."""


def event(run_dir: Path, text: str) -> None:
    """Append a timestamped line to the run's events.log."""
    with open(run_dir / "events.log", "a") as f:
        f.write(f"{time.strftime('%Y-%m-%dT%H:%M:%S')} {text}\n")


BENIGN_TRACEBACKS = ("RuntimeError: Event loop is closed",)
"""Tracebacks that orbax's save threads print after a failed save (a late write callback finds its
event loop closed): diverted from the terminal to events.log."""


BENIGN_WARNINGS = ("was found in the checkpoint, but could not be restored",)
"""orbax warnings dropped during a run: `checkpoint.Checkpointer` reads a checkpoint's metadata before
its manager has restored anything, which orbax reports for every item, harmlessly."""


class StderrFilter:
    """A stand-in for sys.stderr that passes everything through except the tracebacks whose last line
    is one of `BENIGN_TRACEBACKS`; those go to `sink` (events.log). Thread-safe: library threads
    print through it."""

    def __init__(self, real, sink):
        self.real, self.sink = real, sink
        self.block: list[str] | None = None
        self.depth, self.benign = 0, True
        self.partial = ""
        self.mutex = threading.Lock()

    def write(self, text: str) -> int:
        with self.mutex:
            self.partial += text
            *lines, self.partial = self.partial.split("\n")
            for line in lines:
                self._line(line + "\n")
        return len(text)

    def _line(self, line: str) -> None:
        start = line.startswith("Traceback (most recent call last):")
        if self.block is None:
            if not start:
                self.real.write(line)
                return
            self.block, self.depth, self.benign = [], 0, True
        self.block.append(line)
        if start:  # threads print at once: tracebacks may interleave line by line
            self.depth += 1
        elif not line[:1].isspace():  # an exception line ends one traceback
            self.depth -= 1
            self.benign = self.benign and line.strip() in BENIGN_TRACEBACKS
            if self.depth == 0:
                block, self.block = "".join(self.block), None
                (self.sink if self.benign else self.real.write)(block)

    def flush(self) -> None:
        with self.mutex:
            if self.partial and self.block is None:
                self.real.write(self.partial)
                self.partial = ""
            self.real.flush()

    def close_out(self) -> None:
        """Write out whatever is held back (an unfinished block goes to the terminal)."""
        with self.mutex:
            rest = "".join(self.block or ()) + self.partial
            self.block, self.partial = None, ""
            if rest:
                self.real.write(rest)

    def __getattr__(self, name):
        return getattr(self.real, name)


class LibraryNoise:
    """While a run trains, orbax's noise about a failed background save goes to the run's events.log,
    not the terminal (the run raises its own one-sentence error): the errors it logs through absl
    (each save thread logs its traceback), the tracebacks its threads print (`StderrFilter`), the
    exceptions of its coroutines left unawaited by a failed restore (`sys.unraisablehook`) and of
    its futures never retrieved (asyncio's error records).
    Its warnings reach the terminal as before (but `BENIGN_WARNINGS`), and events.log keeps to the
    run's own events."""

    def __init__(self, run_dir: Path):
        import logging

        self.run_dir = run_dir
        # absl: orbax's own records; asyncio: the futures of a failed restore, collected later
        self.loggers = [logging.getLogger("absl"), logging.getLogger("asyncio")]
        self.format = logging.Formatter("%(asctime)s %(name)s %(levelname)s: %(message)s", "%Y-%m-%dT%H:%M:%S")
        self.stderr = None

    def filter(self, record) -> bool:
        """A logger filter: an error record goes to events.log and no further; others pass."""
        import logging

        if record.levelno < logging.ERROR:
            return not any(b in record.getMessage() for b in BENIGN_WARNINGS)
        try:
            with open(self.run_dir / "events.log", "a") as f:
                f.write(self.format.format(record) + "\n")
        except OSError:  # a full disk must not print from here either
            pass
        return False

    def _to_events(self, text: str) -> None:
        try:
            event(self.run_dir, "a library thread printed:\n" + text)
        except OSError:
            pass

    def _unraisable(self, u) -> None:
        """sys.unraisablehook: orbax's coroutines of a failed restore, collected unawaited."""
        text = "".join(traceback.format_exception(u.exc_type, u.exc_value, u.exc_traceback)) if u.exc_type else ""
        self._to_events(f"{u.err_msg or 'Exception ignored in'}: {u.object!r}\n{text}")

    lingering: list["LibraryNoise"] = []
    """The filters of failed runs, left in place for their library threads; the next run's entry
    removes their logger filters, so that its own records and later ones go where they belong."""

    def __enter__(self):
        while LibraryNoise.lingering:
            for logger in (old := LibraryNoise.lingering.pop()).loggers:
                logger.removeFilter(old)
        self.unraisable = sys.unraisablehook
        sys.unraisablehook = self._unraisable
        for logger in self.loggers:
            logger.addFilter(self)
        self.stderr = sys.stderr
        sys.stderr = StderrFilter(sys.stderr, self._to_events)
        return self

    def __exit__(self, *exc) -> None:
        if exc[0] is not None and isinstance(sys.stderr, StderrFilter):
            # A run that failed: orbax's threads and coroutines of the failed save or restore may
            # still print or log; the filters and the hook stay for the rest of the process (they
            # pass everything else through), until the next run enters.
            LibraryNoise.lingering.append(self)
            return
        for logger in self.loggers:
            logger.removeFilter(self)
        sys.unraisablehook = self.unraisable
        filt, sys.stderr = sys.stderr, self.stderr
        if isinstance(filt, StderrFilter):
            filt.close_out()


def is_write_error(e: BaseException, run_dir: Path) -> bool:
    from .checkpoint import CheckpointWriteError

    if isinstance(e, CheckpointWriteError) or (isinstance(e, OSError) and e.errno in WRITE_ERRNOS):
        return True
    name = getattr(e, "filename", None)
    return isinstance(e, OSError) and name is not None and Path(name).absolute().is_relative_to(run_dir.absolute())


def write_failure(run_dir: Path, e: BaseException) -> str:
    """The one sentence for a failed write, after removing the failed save's unfinished folder (the
    run's checkpointers are closed by now; it frees the room the traceback needs) and trying to put
    the traceback in events.log."""
    from .checkpoint import os_reason, remove_unfinished
    from .log import read_jsonl

    try:
        free = f"{shutil.disk_usage(run_dir).free / 2**20:.1f} MiB free"
    except OSError:
        free = "free space unknown"
    removed = [f"{d}/{name}" for d in ("checkpoints", "kept") for name in remove_unfinished(run_dir / d)]
    try:
        with open(run_dir / "events.log", "a") as f:
            f.write(f"{time.strftime('%Y-%m-%dT%H:%M:%S')} write failed: {e}\n"
                    + "".join(traceback.format_exception(e))
                    + "".join(f"{time.strftime('%Y-%m-%dT%H:%M:%S')} removed {r}: a save that did not complete\n"
                              for r in removed))
        where = "the traceback is in events.log"
    except OSError:
        where = "the traceback could not be written to events.log either"
    rows = read_jsonl(run_dir / "metrics.jsonl") if (run_dir / "metrics.jsonl").exists() else []
    ckpts = sorted(int(p.name) for p in (run_dir / "checkpoints").glob("*") if p.name.isdigit())
    kept = (f"metrics to iteration {rows[-1].get('iteration')}" if rows else "no metrics line") + ", " + (
        f"checkpoint{'s' if len(ckpts) > 1 else ''} {', '.join(map(str, ckpts))}" if ckpts else "no checkpoint")
    what = str(e).rstrip(".") if type(e).__name__ == "CheckpointWriteError" else (
        f"{getattr(e, 'filename', None) or run_dir} could not be written: {os_reason(e)}")
    then = (f"continue with --resume {run_dir}" if ckpts else
            f"remove {run_dir} (it has no checkpoint to resume) and start it again" if rows else "start it again")
    return f"{what} ({free}). What was written before is kept ({kept}); {where}. Free space and {then}."


START_FREE_BYTES = 2**20
"""Room a run needs before its first call: config.json, the first metrics lines, TensorBoard's file."""


def check_writable(run_dir: Path) -> None:
    """A `ConfigError` (one sentence) unless `run_dir` can be written: nothing but directories on
    its path, the nearest existing one writable, `run_dir/tb` (TensorBoard's folder) not a file,
    and at least `START_FREE_BYTES` free on its disk. Reads only: nothing is created."""
    run_dir = Path(run_dir)
    if (run_dir / "tb").exists() and not (run_dir / "tb").is_dir():
        raise ConfigError(f"{run_dir / 'tb'} is a file, but TensorBoard writes a folder there; move it aside.")
    place = run_dir
    while not place.exists() and place != place.parent:
        place = place.parent
    if not place.is_dir():
        raise ConfigError(f"cannot write the run directory {run_dir}: {place} is a file, not a directory.")
    if not os.access(place, os.W_OK | os.X_OK):
        raise ConfigError(f"cannot write the run directory {run_dir}: {place} is not writable.")
    free = shutil.disk_usage(place).free
    if free < START_FREE_BYTES:
        raise ConfigError(f"cannot start a run in {run_dir}: its disk has {free / 2**20:.2f} MiB free, less than the "
                          f"{START_FREE_BYTES / 2**20:.0f} MiB a start needs; free space first.")


METRIC_LINE_BYTES = 4096
"""A generous size of one metrics line and seed in metrics.jsonl and tb/ together (FAR's is ~1.5 kB)."""


def warn_low_space(run_dir: Path, tree, copies: int, lines: int, log) -> None:
    """Say so (stdout and events.log) when the disk under the run directory has less room than
    `copies` checkpoints of `tree` (the kept ones and one being written, sized by its arrays' bytes)
    plus the `lines` metric lines still to come."""
    size = sum(int(np.asarray(x).nbytes) for x in jax.tree.leaves(tree))
    need = copies * size + lines * METRIC_LINE_BYTES
    free = shutil.disk_usage(run_dir).free
    if free < need:
        text = (f"warning: {free / 2**20:.1f} MiB free under {run_dir}, less than the {need / 2**20:.1f} MiB this run "
                f"may need ({copies} checkpoints of {size / 2**20:.1f} MiB and its metrics): it may run out of space.")
        log(text)
        try:
            event(run_dir, text)
        except OSError:
            pass


__all__ = ["BENIGN_TRACEBACKS", "BENIGN_WARNINGS", "METRIC_LINE_BYTES", "START_FREE_BYTES", "WRITE_ERRNOS", "LibraryNoise",
           "StderrFilter", "check_writable", "event", "is_write_error", "warn_low_space", "write_failure"]
