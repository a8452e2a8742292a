"""Orbax save/restore of the whole train state (params, optimizer states, LTM, normalizers, RNG,
counters) beside a small JSON record of the host loop (call and iteration counters).

Checkpoints are numbered by the jitted call after which they were taken; the newest two are kept.
A save is written to a temporary folder and renamed when complete (orbax's atomic commit), so a crash
during a save leaves the previous checkpoint intact; the unfinished folder is removed when the
directory is next opened by its writer (`Checkpointer.removed` names them). A save that fails (a full disk, a
failing filesystem) raises `CheckpointWriteError`, an `OSError` with one sentence, at the next
`save`, `wait` or `close`: saves run in orbax's background threads.
"""

from __future__ import annotations

import os
import re
import shutil
import time
import warnings
from pathlib import Path
from typing import Any, Callable

import jax
import numpy as np
import orbax.checkpoint as ocp


def quiet_unawaited_reads() -> None:
    """A read that fails inside orbax leaves some of its read coroutines un-awaited; Python says so
    when the garbage collector meets them, at any later line, as three lines of stderr after the
    command's one sentence. The failure itself is reported as `CheckpointDamaged`, and farc has no
    coroutines of its own, so that warning is silenced (on import)."""
    warnings.filterwarnings("ignore", message=r"coroutine '.*' was never awaited", category=RuntimeWarning)


quiet_unawaited_reads()


class Checkpointer:
    def __init__(self, directory: str | os.PathLike, max_to_keep: int | None = 2, writer: bool = False):
        """`max_to_keep` None keeps every checkpoint. The run's `writer` (it holds the run's lock)
        first removes the folders of saves that did not complete (`removed` names them); a reader
        leaves them, since they may be a live run's save in flight."""
        self.directory = Path(directory).absolute()
        self.removed = remove_unfinished(self.directory) if writer else []
        self._saving: int | None = None
        self.manager = ocp.CheckpointManager(
            self.directory,
            options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True),
        )

    def steps(self) -> list[int]:
        """Numbers of the complete checkpoints, oldest first."""
        return sorted(self.manager.all_steps())

    def latest(self) -> int | None:
        """Number of the newest complete checkpoint, or None."""
        return self.manager.latest_step()

    def save(self, call: int, state: Any, meta: dict) -> None:
        """Save `state` (any pytree of arrays) and `meta` (JSON) as checkpoint `call`."""
        try:
            self.manager.save(
                call,
                args=ocp.args.Composite(state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta)),
            )  # waits for the previous save first: its error surfaces here
        except Exception as e:  # noqa: BLE001 - orbax wraps the OS error in many types
            raise self._write_error(self._saving if self._saving is not None else call, e) from e
        self._saving = call

    def wait(self) -> None:
        """Wait for the save in flight; raises `CheckpointWriteError` if it failed."""
        try:
            self.manager.wait_until_finished()
        except Exception as e:  # noqa: BLE001
            raise self._write_error(self._saving, e) from e
        self._saving = None

    def _write_error(self, call: int | None, e: BaseException) -> "CheckpointWriteError":
        which = f"checkpoint {call}" if call is not None else "a checkpoint"
        return CheckpointWriteError(f"{which} could not be written to {self.directory}: {os_reason(e)}")

    def _saved_shapes(self, call: int) -> list[tuple[int, ...]] | None:
        """The leaf shapes checkpoint `call` says it holds (its metadata; None if unreadable)."""
        try:
            meta = self.manager.item_metadata(call)["state"]
            shapes = [tuple(m.shape) for m in jax.tree.leaves(meta, is_leaf=lambda x: hasattr(x, "shape"))]
        except Exception:  # noqa: BLE001 - damaged or missing metadata
            return None
        # A manager that has not saved yet may not know the item's handler: no shapes, no verdict.
        return shapes or None

    def restore(self, template: Any, call: int | None = None) -> tuple[int, Any, dict]:
        """Restore checkpoint `call` (default: the newest) into the structure of `template`.

        Returns (call, state, meta). Raises `CheckpointMismatch` when the checkpoint holds another
        tree or other shapes (another config: its metadata says so), and `CheckpointDamaged` when
        its data cannot be read (a truncated or missing file), each with one sentence.
        """
        call = self.latest() if call is None else call
        if call is None:
            raise CheckpointDamaged(f"no checkpoint in {self.directory}.")
        # The metadata's tree orders its leaves by key, the template by field: compare the shapes as sets.
        want = sorted(tuple(np.shape(x)) for x in jax.tree.leaves(template))
        saved = self._saved_shapes(call)
        saved = None if saved is None else sorted(saved)
        if saved is not None and saved != want:
            raise CheckpointMismatch(f"checkpoint {call} in {self.directory} does not match this config's train state "
                                     f"({len(saved)} arrays of other shapes than this config's {len(want)}).")
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, template)
        try:
            out = self.manager.restore(
                call, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore())
            )
        except Exception as e:  # noqa: BLE001 - orbax raises many types on unreadable data
            why = str(e).strip().splitlines()[0][:300] if str(e).strip() else type(e).__name__
            raise CheckpointDamaged(f"checkpoint {call} in {self.directory} cannot be read ({type(e).__name__}: {why}).") from e
        state = out["state"]
        for a, b in zip(jax.tree.leaves(state), jax.tree.leaves(template)):
            if np.shape(a) != np.shape(b):
                raise CheckpointMismatch(f"checkpoint {call} in {self.directory} does not match this config's train state (shapes).")
        return call, state, dict(out["meta"])

    def restore_intact(self, template: Any) -> tuple[int, Any, dict, list[tuple[int, str]]]:
        """The newest checkpoint that restores: (call, state, meta, [(call, why) of the newer ones
        that did not]). A checkpoint of another config stops at once (`CheckpointMismatch`); when
        none can be read, `CheckpointDamaged` names them all."""
        skipped: list[tuple[int, str]] = []
        for call in reversed(self.steps()):
            try:
                c, state, meta = self.restore(template, call)
                return c, state, meta, skipped
            except CheckpointDamaged as e:
                skipped.append((call, str(e)))
        found = ", ".join(str(c) for c, _ in skipped) or "none"
        raise CheckpointDamaged(f"no checkpoint in {self.directory} can be read (found: {found}; the newest: "
                                f"{skipped[0][1] if skipped else 'none'})")

    def set_aside(self, call: int, folder: Path) -> Path:
        """Move checkpoint `call` out of the manager's folder (into `folder`), so that new
        checkpoints may take its number; returns where it went."""
        folder.mkdir(parents=True, exist_ok=True)
        dest = folder / f"{call}.{int(time.time())}"
        self.manager.wait_until_finished()
        os.replace(self.directory / str(call), dest)
        self.manager.reload()
        return dest

    def close(self) -> None:
        """Wait for the save in flight and let orbax's threads go; raises `CheckpointWriteError`
        (after closing) if that save failed."""
        try:
            self.wait()
        finally:
            try:
                self.manager.close()
            except Exception:  # noqa: BLE001 - a failed save raises again here; `wait` said it once
                pass


def restore_any(read: Callable[[Any], tuple], layouts: list[Any]) -> tuple:
    """`read(layout)` (a `Checkpointer.restore` or `restore_intact`) with the first of `layouts`
    (templates of the trees a checkpoint may hold, newest first) that the checkpoint matches; a
    `CheckpointMismatch` falls through to the next layout, the last layout's is raised."""
    for layout in layouts[:-1]:
        try:
            return read(layout)
        except CheckpointMismatch:
            continue
    return read(layouts[-1])


def os_reason(e: BaseException) -> str:
    """The operating system's words for an error (orbax and tensorstore carry the errno in their
    text as `os_error_code='28'`), else the error's type and first line."""
    for err in (e, e.__cause__, e.__context__):
        if isinstance(err, OSError) and err.errno:
            return os.strerror(err.errno)
    m = re.search(r"os_error_code='?(\d+)", str(e))
    if m:
        return os.strerror(int(m.group(1)))
    text = str(e).strip().splitlines()[0][:200] if str(e).strip() else ""
    return f"{type(e).__name__}: {text}" if text else type(e).__name__


def remove_unfinished(directory: Path) -> list[str]:
    """Remove the temporary folders of saves that did not complete (a crash or a full disk during a
    save); returns their names."""
    if not directory.is_dir():
        return []
    gone = []
    for p in sorted(directory.glob("*.orbax-checkpoint-tmp*")):
        shutil.rmtree(p, ignore_errors=True)
        gone.append(p.name)
    return gone


class CheckpointDamaged(ValueError):
    """A checkpoint's data cannot be read (a truncated or missing file)."""


class CheckpointMismatch(ValueError):
    """A checkpoint holds another train state (another preset, capacity or method)."""


class CheckpointWriteError(OSError):
    """A checkpoint could not be written (a full disk, a read-only or failing filesystem)."""


__all__ = ["CheckpointDamaged", "CheckpointMismatch", "CheckpointWriteError", "Checkpointer", "os_reason",
           "remove_unfinished", "restore_any"]
