"""The run's trainers: the one part of the run loop (`run.train`) that builds a `Trainer` and says
which trainer runs a call. `trainers_for` picks it: `PlainRun` (one trainer) for a plain run, or
`shift.Phases` (one trainer per phase, the probe sets, the switch of env) for a phase-shift run.
Both answer the same questions, so the loop asks one owner whatever the run.

The other parts of the loop (`loop.py`: `Resume`, `Checkpoints`, `Stops`; `sinks.py`) are handed
the trainer this part built and never import it.
"""

from __future__ import annotations

from pathlib import Path

from .config import TrainConfig
from .shift import Phases
from .trainer import Trainer


class PlainRun:
    """A plain run's trainers, a part of the run loop: one `Trainer`, built on first use. It answers
    what `shift.Phases` answers for a phase-shift run (`trainers_for`), so the loop asks one owner:
    which trainer runs a call (`start`), whether a phase ends (never), the fields a line adds (none),
    and what a checkpoint records of the pool (`env_resets`)."""

    def __init__(self, cfg: TrainConfig):
        self.cfg = cfg
        self.trainer: Trainer | None = None

    def start(self, call: int) -> Trainer:
        """The trainer (the same for every call)."""
        if self.trainer is None:
            self.trainer = Trainer(self.cfg)
        return self.trainer

    def is_end(self, done_calls: int) -> bool:
        return False

    def row_fields(self, trainer, state, done_calls: int) -> None:
        return None

    def lines_kept(self, lines: int) -> None:
        """A plain run has no probe schedule."""

    def env_resets(self) -> dict:
        """What a checkpoint's meta records of the pool: its reset count, for a pool that draws its
        resets from one (the JAX MultiRoom; key "" for the one phase)."""
        resets = getattr(self.trainer.pool, "resets", None) if self.trainer is not None else None
        return {"env_resets": {"": resets}} if resets is not None else {}

    def set_env_resets(self, counts: dict | None) -> None:
        """Give the pool the reset count a checkpoint recorded (`env_resets`)."""
        if counts and "" in counts and self.trainer is not None and hasattr(self.trainer.pool, "resets"):
            self.trainer.pool.resets = counts[""]

    def close(self) -> None:
        if self.trainer is not None:
            self.trainer.close()


def trainers_for(cfg: TrainConfig, run_dir: Path, log=print) -> "PlainRun | Phases":
    """The run's trainers, a part of the run loop: `shift.Phases` (one trainer per phase, the probe
    sets, the switch) for a phase-shift run (`cfg.shift.phases`), else `PlainRun`. At a phase's
    last call the loop asks it to freeze the phase's probe set (`freeze_probe`, before the line, so
    that the phase's last line scores it), for the probe scores of every line (`row_fields`) and
    for the next phase's trainer and state (`switch`)."""
    return Phases(cfg, run_dir, log) if cfg.shift.phases else PlainRun(cfg)


__all__ = ["PlainRun", "trainers_for"]
