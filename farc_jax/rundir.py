"""A run directory's state, below the run loop and everything that reads run directories.

* `status(path)`: new / resume / restart / done, the one reading of a run directory (`farc train`,
  `farc minigrid` and `farc sweep` all use it), and `next_step(path)`: how to go on from it;
* `config_change(saved, new)`: the one config-comparison rule (a resumed run may change only
  `RESUMABLE_CHANGES`), `check_resumable` and `check_start` (may a start go on in a directory?);
* `FreshStart`: what a new start adds to its directory, taken back when the run stops with nothing
  to continue from.

`run.py` re-exports every name here.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from .config import ConfigError, TrainConfig, to_dict
from .log import saved_config

RESUMABLE_CHANGES = ("total_frames", "log_every", "checkpoint_every", "checkpoint_keep_at", "hang_factor", "hang_floor_s",
                     "hang_first_s", "wandb", "wandb_project", "wandb_entity", "wandb_mode", "wandb_group")
"""Fields a resumed run may change; any other difference from the saved config is refused."""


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


def check_start(run_dir: Path, cfg: TrainConfig, resume: bool) -> None:
    """Raise `ConfigError` unless a start may go on in `run_dir`: a new run needs a directory that
    holds no run (one that stopped before its first checkpoint is named, with how to start it
    again), a resumed one a run that may continue with `cfg`."""
    if not resume and status(run_dir) == "restart":
        raise ConfigError(f"run directory {run_dir} holds a run that stopped before its first checkpoint, so it cannot be "
                          f"resumed: remove {run_dir} (or move it aside) to start it again, or pick another --name.")
    if not resume and status(run_dir) != "new":
        raise ConfigError(f"run directory {run_dir} already holds a run; pass --resume {run_dir} or pick --name.")
    if resume:
        check_resumable(run_dir, cfg)


__all__ = ["RESUMABLE_CHANGES", "UNUSED_GROUPS", "FreshStart", "check_resumable", "check_start", "config_change",
           "next_step", "run_name", "run_path", "status"]
