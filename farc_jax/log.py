"""Result files: a JSONL metrics writer, the `config.json` saved beside every result, and a run
directory's config read back from it (`saved_config`, for `run`, `wandb_sink` and the commands)."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

from .config import ConfigError, TrainConfig, from_dict, to_dict


def _clean(value: Any) -> Any:
    """JSON-safe scalars: numpy/jax scalars to Python, NaN/inf to null."""
    if hasattr(value, "item") and getattr(value, "ndim", 0) == 0:
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    return value


def save_config(directory: str | os.PathLike, cfg: Any, extra: dict | None = None) -> Path:
    """Write `config.json` (every value of the config dataclass, plus `extra`) into `directory`."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    data = to_dict(cfg) if not isinstance(cfg, dict) else dict(cfg)
    if extra:
        data.update(extra)
    path = directory / "config.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(_clean(data), indent=2, sort_keys=True) + "\n")
    tmp.replace(path)
    return path


class JsonlWriter:
    """Append one JSON object per line and flush it at once, so a crash loses nothing written."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "a", buffering=1)

    def write(self, record: dict) -> None:
        self._f.write(json.dumps(_clean(record)) + "\n")
        self._f.flush()

    def close(self) -> None:
        self._f.close()

    def __enter__(self) -> "JsonlWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def read_jsonl(path: str | os.PathLike) -> list[dict]:
    """Read a metrics file back (a torn last line from a crash is skipped)."""
    rows = []
    with open(path) as f:
        for line in f:
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:
                continue
    return rows


ABSENT_MEANS = {"ppo.bootstrap_truncation": False, "far.rescore_after_event": False}
"""Fields added after run directories were written: the value a config.json without the field
trained with (a run resumes with the behaviour it started with)."""


def saved_config(path: Path) -> tuple[TrainConfig, str]:
    """The config a run directory was started with (its config.json, with `ABSENT_MEANS` filled
    in), and its preset's name."""
    cfg_path = Path(path) / "config.json"
    if not cfg_path.exists():
        raise ConfigError(f"cannot resume {path}: it has no config.json.")
    saved = json.loads(cfg_path.read_text())
    name = saved.pop("preset", "custom")
    for key, value in ABSENT_MEANS.items():
        *parents, leaf = key.split(".")
        node = saved
        for part in parents:
            node = node.setdefault(part, {})
        node.setdefault(leaf, value)
    return from_dict(TrainConfig, saved), name
