"""Orbax save/restore of the whole train state (params, optimizer states, LTM, normalizers, RNG,
counters) beside a small JSON record of the host loop (call and iteration counters).

Checkpoints are numbered by the jitted call after which they were taken; the newest two are kept.
A save is written to a temporary folder and renamed when complete (orbax's atomic commit), so a crash
during a save leaves the previous checkpoint intact.
"""

from __future__ import annotations

import os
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

    def restore(self, template: Any, call: int | None = None) -> tuple[int, Any, dict]:
        """Restore checkpoint `call` (default: the newest) into the structure of `template`.

        Returns (call, state, meta). A checkpoint whose tree or shapes differ from `template` (another
        config) raises ValueError with one sentence.
        """
        call = self.latest() if call is None else call
        if call is None:
            raise ValueError(f"no checkpoint in {self.directory}.")
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, template)
        try:
            out = self.manager.restore(
                call, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore())
            )
        except Exception as e:  # noqa: BLE001 - orbax raises many types on a mismatch
            raise ValueError(f"checkpoint {call} in {self.directory} does not match this config's train state ({type(e).__name__}).") from e
        state = out["state"]
        for a, b in zip(jax.tree.leaves(state), jax.tree.leaves(template)):
            if np.shape(a) != np.shape(b):
                raise ValueError(f"checkpoint {call} in {self.directory} does not match this config's train state (shapes).")
        return call, state, dict(out["meta"])

    def close(self) -> None:
        self.manager.wait_until_finished()
        self.manager.close()


__all__ = ["Checkpointer"]
