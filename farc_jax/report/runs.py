"""Run directories as a report reads them: every folder below a root with `config.json` and
`metrics.jsonl` (docs/CONTRACTS.md) becomes one `SeedRun` per packed seed; a seed's final score is
the mean return of its last episodes; and the analysis files a run may hold beside them
(`trajectory.npz`, `probe.json`)."""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ..analysis import heterogeneity
from ..log import read_jsonl
from .reference import DEFAULT_PSI, DEFAULT_RHO


TRAJECTORY_FILE = "trajectory.npz"


PROBE_FILE = "probe.json"


def trajectory_heterogeneity(path: str | os.PathLike) -> float:
    """Heterogeneity of the `frames` array of a trajectory.npz file."""
    with np.load(path) as data:
        if "frames" not in data:
            raise ValueError(f"{path} has no `frames` array.")
        return heterogeneity(data["frames"])


def save_trajectory(run_dir: str | os.PathLike, frames: Any, **extra: Any) -> Path:
    """Write `trajectory.npz` (frames [T, H, W] as uint8, plus scalar `extra` fields) into a run dir."""
    x = np.asarray(frames)
    if x.ndim < 3 or x.shape[0] < 2:
        raise ValueError(f"frames must be [T, H, W] with T >= 2, got shape {x.shape}.")
    path = Path(run_dir) / TRAJECTORY_FILE
    np.savez_compressed(path, frames=np.clip(x, 0, 255).astype(np.uint8), **{k: np.asarray(v) for k, v in extra.items()})
    return path


def save_probe(run_dir: str | os.PathLike, game: str, method: str, seed: int, trajectory_frames: int,
               checkpoints: dict[int, Sequence[float]], name: str = PROBE_FILE) -> Path:
    """Write a checkpoint probe (`probe.json`): checkpoint frames -> intrinsic reward per trajectory step."""
    lengths = {len(v) for v in checkpoints.values()}
    if len(lengths) > 1:
        raise ValueError(f"every checkpoint must score the same trajectory; got lengths {sorted(lengths)}.")
    data = {
        "game": game, "method": method, "seed": int(seed), "trajectory_frames": int(trajectory_frames),
        "checkpoints": [{"frames": int(f), "intrinsic_reward": [float(x) for x in v]} for f, v in sorted(checkpoints.items())],
    }
    path = Path(run_dir) / name
    path.write_text(json.dumps(data) + "\n")
    return path


def _get(cfg: dict, dotted: str, default: Any = None) -> Any:
    node: Any = cfg
    for part in dotted.split("."):
        if not isinstance(node, dict) or part not in node:
            return default
        node = node[part]
    return node


def episodes_per_line(rows: Sequence[dict]) -> list[float]:
    """Episodes finished in each metric line (`episodes`: the count since the previous line).

    Lines without the field count one episode when they have a return.
    """
    out = []
    for r in rows:
        e = r.get("episodes")
        if e is None:
            out.append(1.0 if r.get("episodic_return") is not None else 0.0)
        else:
            out.append(float(e))
    return out


def final_score(rows: Sequence[dict], last_episodes: int = 100) -> float:
    """Mean game score of the last `last_episodes` episodes (see the module docstring)."""
    counts = episodes_per_line(rows)
    total_w, total = 0.0, 0.0
    for row, n in zip(reversed(rows), reversed(counts)):
        r = row.get("episodic_return")
        if r is None or not math.isfinite(r) or n <= 0:
            continue
        total += r * n
        total_w += n
        if total_w >= last_episodes:
            break
    return total / total_w if total_w > 0 else math.nan


def last_value(rows: Sequence[dict], key: str) -> float:
    for row in reversed(rows):
        v = row.get(key)
        if v is not None:
            return float(v)
    return math.nan


def series(rows: Sequence[dict], key: str) -> tuple[np.ndarray, np.ndarray]:
    """(frames, values) of the lines where `key` is a finite number."""
    xs, ys = [], []
    for i, row in enumerate(rows):
        v = row.get(key)
        if v is None or not isinstance(v, (int, float)) or not math.isfinite(v):
            continue
        xs.append(float(row.get("frames", row.get("step", i))))
        ys.append(float(v))
    return np.asarray(xs), np.asarray(ys)


@dataclass
class SeedRun:
    """One seed of one run directory."""

    run: str
    """Run directory name."""
    path: Path
    """Run directory."""
    game: str
    """Game."""
    method: str
    """ppo, rnd or far."""
    seed: int
    """Seed (the `seed` field of its metric lines)."""
    rho: float
    """FAR fragmentation threshold."""
    psi: float
    """FAR recall threshold."""
    total_frames: int
    """Frames per seed the run was configured for."""
    done: bool
    """The run directory has done.json."""
    rows: list = field(default_factory=list)
    """Its metric lines, in order."""

    @property
    def variant(self) -> tuple[float, float] | None:
        return (self.rho, self.psi) if self.method == "far" else None

    @property
    def is_default(self) -> bool:
        return self.method != "far" or (math.isclose(self.rho, DEFAULT_RHO) and math.isclose(self.psi, DEFAULT_PSI))

    @property
    def frames(self) -> float:
        return last_value(self.rows, "frames")


def find_run_dirs(root: str | os.PathLike) -> list[Path]:
    """Folders below `root` (itself included) that hold config.json and metrics.jsonl."""
    root = Path(root)
    found = []
    for cfg in sorted(root.rglob("config.json")):
        d = cfg.parent
        if any(p.startswith("_") for p in d.relative_to(root).parts):
            continue
        if (d / "metrics.jsonl").exists():
            found.append(d)
    return found


def load_runs(root: str | os.PathLike) -> list[SeedRun]:
    """Every (run directory, seed) below `root`."""
    out = []
    for d in find_run_dirs(root):
        cfg = json.loads((d / "config.json").read_text())
        rows = read_jsonl(d / "metrics.jsonl")
        base_seed = int(_get(cfg, "seed", 0))
        by_seed: dict[int, list] = {}
        for row in rows:
            by_seed.setdefault(int(row.get("seed", base_seed)), []).append(row)
        if not by_seed:  # no metric line yet: listed, with no scores
            by_seed = {base_seed + i: [] for i in range(int(_get(cfg, "num_seeds", 1)))}
        for seed, srows in sorted(by_seed.items()):
            out.append(
                SeedRun(
                    run=d.name,
                    path=d,
                    game=str(_get(cfg, "env.game", "?")),
                    method=str(_get(cfg, "method", "?")),
                    seed=seed,
                    rho=float(_get(cfg, "far.rho", DEFAULT_RHO)),
                    psi=float(_get(cfg, "far.psi", DEFAULT_PSI)),
                    total_frames=int(_get(cfg, "total_frames", 0)),
                    done=(d / "done.json").exists(),
                    rows=srows,
                )
            )
    return out


def main_runs(runs: Sequence[SeedRun]) -> dict[tuple[str, str], list[SeedRun]]:
    """The main-table seeds per (game, method): default FAR thresholds, the largest frame budget."""
    groups: dict[tuple[str, str], list[SeedRun]] = {}
    for r in runs:
        if r.is_default:
            groups.setdefault((r.game, r.method), []).append(r)
    for key, rs in groups.items():
        top = max(r.total_frames for r in rs)
        groups[key] = [r for r in rs if r.total_frames == top]
    return groups


__all__ = ['PROBE_FILE', 'SeedRun', 'TRAJECTORY_FILE', 'episodes_per_line', 'final_score', 'find_run_dirs', 'last_value', 'load_runs', 'main_runs', 'save_probe', 'save_trajectory', 'series', 'trajectory_heterogeneity']
