"""Orbax save/restore of the whole train state (params, optimizer states, LTM, normalizers, RNG,
counters) beside a small JSON record of the host loop (call and iteration counters).

Checkpoints are numbered by the jitted call after which they were taken; the newest two are kept.
A save is written to a temporary folder and renamed when complete (orbax's atomic commit), so a crash
during a save leaves the previous checkpoint intact.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp


class Checkpointer:
    def __init__(self, directory: str | os.PathLike, max_to_keep: int | None = 2):
        """`max_to_keep` None keeps every checkpoint."""
        self.directory = Path(directory).absolute()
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
        self.manager.save(
            call,
            args=ocp.args.Composite(state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta)),
        )

    def wait(self) -> None:
        self.manager.wait_until_finished()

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
        self.manager.wait_until_finished()
        self.manager.close()


class CheckpointDamaged(ValueError):
    """A checkpoint's data cannot be read (a truncated or missing file)."""


class CheckpointMismatch(ValueError):
    """A checkpoint holds another train state (another preset, capacity or method)."""


__all__ = ["CheckpointDamaged", "CheckpointMismatch", "Checkpointer"]
