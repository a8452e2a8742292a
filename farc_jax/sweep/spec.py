"""A sweep spec and its runs: a TOML file names games, methods, seeds and `farc train` overrides;
`[[groups]]` blocks add more sets of runs that inherit the top-level keys, and `grid` tables
multiply a group by every combination of the listed values. `expand` turns it into a `Spec` of
`Run`s, each with a stable name (`<game>_<method>[_<grid tag>]_s<seed>`), its own run directory
`<run_dir>/<name>/` and its `farc train` command; bad specs raise `SpecError` (one sentence)."""

from __future__ import annotations

import itertools
import os
import re
import shutil
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

from ..config import METHODS



SWEEP_DIR = "_sweep"
"""Folder under a sweep's run_dir that holds its logs, summary and submitit files."""


_GROUP_KEYS = {"games", "methods", "seeds", "preset", "overrides", "grid", "tag", "pack_seeds"}


_TOP_KEYS = _GROUP_KEYS | {"name", "run_dir", "description", "groups", "local", "slurm"}


LOCAL_KEYS = ("jobs", "gpus", "runs_per_gpu", "timeout_min")
"""Keys of a spec's `[local]` table (docs/sweep.md)."""

SLURM_KEYS = ("partition", "account", "qos", "constraint", "exclude", "time_min", "gpus_per_job", "cpus_per_task",
              "mem_gb", "array_parallelism", "signal_delay_s", "max_requeue", "setup", "additional_parameters",
              "result_grace_s")
"""Keys of a spec's `[slurm]` table (docs/sweep.md)."""


class SpecError(ValueError):
    """A sweep spec that cannot be expanded; the message is one sentence for the user."""


@dataclass(frozen=True)
class Run:
    """One training process of a sweep (one or several packed seeds)."""

    name: str
    """Stable run name; also the run directory's name."""
    game: str
    """Atari game."""
    method: str
    """ppo, rnd or far."""
    seeds: tuple[int, ...]
    """Seeds this process trains (contiguous; several when packed with --num-seeds)."""
    preset: str
    """`farc train --preset` value."""
    overrides: tuple[tuple[str, Any], ...]
    """TrainConfig overrides as (dotted field, value), sorted by field."""
    run_dir: str
    """Parent folder of the run directory."""

    @property
    def path(self) -> Path:
        return Path(self.run_dir) / self.name

    def train_args(self) -> list[str]:
        """The `farc train` arguments of this run (without --resume)."""
        args = ["--preset", self.preset, "--method", self.method, "--env.game", self.game]
        args += ["--seed", str(self.seeds[0]), "--num-seeds", str(len(self.seeds))]
        for key, value in self.overrides:
            args += _flag(key, value)
        args += ["--run-dir", self.run_dir, "--name", self.name]
        return args

    def status(self) -> str:
        """The run directory's state.

        `done`: done.json present. `resume`: a complete checkpoint (a numbered folder in
        checkpoints/). `restart`: the directory holds a run that stopped before its first
        checkpoint (it cannot be resumed; it is moved aside and the run starts again). `new`.
        """
        from .. import run

        return run.status(self.path)

    def prepare(self) -> Path | None:
        """Before a launch: move a run directory in the `restart` state to `<run_dir>/_sweep/stale/`."""
        if self.status() != "restart":
            return None
        dest = Path(self.run_dir) / SWEEP_DIR / "stale" / f"{self.name}.{time.strftime('%Y%m%d-%H%M%S')}"
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.move(str(self.path), str(dest))
        return dest

    def command(self, prefix: Sequence[str]) -> list[str]:
        """Full command line for this run now: resumes from its checkpoints when it has some."""
        cmd = list(prefix) + self.train_args()
        if self.status() == "resume":
            cmd += ["--resume", str(self.path)]
        return cmd


@dataclass(frozen=True)
class Spec:
    """A parsed sweep spec: the expanded runs plus launcher settings."""

    name: str
    """Sweep name (spec file stem unless `name` is given)."""
    run_dir: str
    """Parent folder of all run directories of the sweep."""
    runs: tuple[Run, ...]
    """Expanded runs in spec order, duplicates removed."""
    local: dict = field(default_factory=dict)
    """`[local]` table: jobs, gpus, runs_per_gpu."""
    slurm: dict = field(default_factory=dict)
    """`[slurm]` table: partition, time_min, gpus_per_job, cpus_per_task, mem_gb, ..."""
    duplicates: tuple[tuple[str, str], ...] = ()
    """(dropped name, kept name) for runs that two groups expanded to the same configuration."""


def _flag(key: str, value: Any) -> list[str]:
    """A TrainConfig override as tyro flags: `far.rho=5` -> `--far.rho 5`; bools -> `--x`/`--no-x`."""
    parts = key.replace("_", "-").split(".")
    name = ".".join(parts)
    if isinstance(value, bool):
        if value:
            return [f"--{name}"]
        return ["--" + ".".join(parts[:-1] + ["no-" + parts[-1]])]
    if isinstance(value, (list, tuple)):
        return [f"--{name}", *[_fmt(v) for v in value]]
    return [f"--{name}", _fmt(value)]


def _fmt(value: Any) -> str:
    """Compact text of a number or string (10.0 -> '10', 0.975 -> '0.975', 5e7 -> '50000000')."""
    if isinstance(value, float) and value.is_integer() and abs(value) < 1e15:
        return str(int(value))
    return str(value)


def _canon(value: Any) -> Any:
    """Value used to compare configurations (10 and 10.0 are the same run)."""
    if isinstance(value, float) and value.is_integer():
        return int(value)
    if isinstance(value, list):
        return tuple(_canon(v) for v in value)
    return value


def _safe(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "-", text).strip("-")


def _tag(grid_point: dict[str, Any]) -> str:
    """Name part of one grid point: {'far.rho': 5, 'far.psi': 0.975} -> 'rho5_psi0.975'."""
    parts = []
    for key, value in grid_point.items():
        leaf = key.split(".")[-1].replace("_", "-")
        text = "-".join(_fmt(v) for v in value) if isinstance(value, (list, tuple)) else _fmt(value)
        parts.append(_safe(f"{leaf}{text}"))
    return "_".join(parts)


def _seed_chunks(seeds: Sequence[int], pack: bool | int) -> list[tuple[int, ...]]:
    """Split seeds into processes: one each, or contiguous runs (at most `pack` long when an int)."""
    seeds = sorted(dict.fromkeys(int(s) for s in seeds))
    if pack is False or (not isinstance(pack, bool) and int(pack) <= 1):
        return [(s,) for s in seeds]
    limit = len(seeds) if pack is True else int(pack)
    chunks: list[list[int]] = []
    for s in seeds:
        if chunks and s == chunks[-1][-1] + 1 and len(chunks[-1]) < limit:
            chunks[-1].append(s)
        else:
            chunks.append([s])
    return [tuple(c) for c in chunks]


def _as_list(value: Any, what: str) -> list:
    if isinstance(value, (str, int, float)):
        return [value]
    if not isinstance(value, list) or not value:
        raise SpecError(f"`{what}` must be a non-empty list, got {value!r}.")
    return value


def _check_run(run: Run) -> None:
    """The run's `farc train` config must exist and validate: a misspelt override or an impossible
    value stops the expansion (and so `--dry-run`), naming the run, not when the run starts."""
    from ..config import ConfigError, TrainConfig, override, replace
    from ..presets import preset

    try:
        base: TrainConfig = preset(run.preset)
        cfg = replace(base, method=run.method, env=replace(base.env, game=run.game), seed=run.seeds[0],
                      num_seeds=len(run.seeds))
        for key, value in run.overrides:
            cfg = override(cfg, key, value)
        cfg.validate()
    except ConfigError as e:
        raise SpecError(f"run {run.name}: {e}") from e


def expand(data: dict, *, default_name: str = "sweep", run_dir: str | None = None) -> Spec:
    """Expand a spec dict (as parsed from TOML) into runs with stable names."""
    unknown = set(data) - _TOP_KEYS
    if unknown:
        raise SpecError(f"unknown spec key(s) {', '.join(sorted(unknown))}; known: {', '.join(sorted(_TOP_KEYS))}.")
    name = str(data.get("name", default_name))
    root = run_dir or str(data.get("run_dir", f"runs/{name}"))
    base = {k: data[k] for k in _GROUP_KEYS if k in data}
    groups = data.get("groups") or [{}]
    if not isinstance(groups, list):
        raise SpecError("`groups` must be an array of tables ([[groups]]).")

    runs: list[Run] = []
    seen_names: dict[str, Run] = {}
    seen_cfg: dict[tuple, str] = {}
    duplicates: list[tuple[str, str]] = []
    for gi, group in enumerate(groups):
        bad = set(group) - _GROUP_KEYS
        if bad:
            raise SpecError(f"group {gi} has unknown key(s) {', '.join(sorted(bad))}; known: {', '.join(sorted(_GROUP_KEYS))}.")
        g = {**base, **group}
        g["overrides"] = {**base.get("overrides", {}), **group.get("overrides", {})}
        for key in ("games", "methods", "seeds"):
            if key not in g:
                raise SpecError(f"group {gi} has no `{key}` (set it at the top level or in the group).")
        games = [str(x) for x in _as_list(g["games"], "games")]
        methods = [str(x) for x in _as_list(g["methods"], "methods")]
        for m in methods:
            if m not in METHODS:
                raise SpecError(f"unknown method {m!r}; choose from {', '.join(METHODS)}.")
        seeds = _as_list(g["seeds"], "seeds")
        if not all(isinstance(s, int) and not isinstance(s, bool) for s in seeds):
            raise SpecError(f"`seeds` must be integers, got {seeds!r}.")
        preset = str(g.get("preset", "paper"))
        grid = g.get("grid", {})
        if not isinstance(grid, dict):
            raise SpecError("`grid` must be a table of field = [values].")
        grid_keys = list(grid)
        grid_values = [_as_list(grid[k], f"grid.{k}") for k in grid_keys]
        tag = _safe(str(g.get("tag", "")))
        for key in ("method", "env.game", "seed", "num_seeds", "num-seeds", "run_dir", "run-dir", "name", "resume"):
            if key in g["overrides"] or key in grid:
                raise SpecError(f"`{key}` is set by the sweep itself; use games/methods/seeds/run_dir instead.")
        for game in games:
            for method in methods:
                for point in itertools.product(*grid_values) if grid_keys else [()]:
                    gp = dict(zip(grid_keys, point))
                    ov = {**g["overrides"], **gp}
                    if ov.get("wandb") and "wandb_group" not in ov:
                        ov["wandb_group"] = name  # one W&B group per sweep
                    parts = [_safe(game), method] + [p for p in (tag, _tag(gp)) if p]
                    for chunk in _seed_chunks(seeds, g.get("pack_seeds", False)):
                        seed_part = f"s{chunk[0]}" if len(chunk) == 1 else f"s{chunk[0]}-{chunk[-1]}"
                        rname = "_".join(parts + [seed_part])
                        run = Run(
                            name=rname,
                            game=game,
                            method=method,
                            seeds=chunk,
                            preset=preset,
                            overrides=tuple(sorted(ov.items())),
                            run_dir=root,
                        )
                        _check_run(run)
                        key = (game, method, chunk, preset, tuple((k, _canon(v)) for k, v in run.overrides))
                        if key in seen_cfg:
                            duplicates.append((rname, seen_cfg[key]))
                            continue
                        if rname in seen_names:
                            raise SpecError(
                                f"two different runs are both named {rname!r}; give one of the groups a `tag`."
                            )
                        seen_cfg[key] = rname
                        seen_names[rname] = run
                        runs.append(run)
    for table, known in (("local", LOCAL_KEYS), ("slurm", SLURM_KEYS)):
        unknown = sorted(set(data.get(table, {})) - set(known))
        if unknown:
            raise SpecError(f"[{table}] has no key {unknown[0]!r} (it knows {', '.join(sorted(known))}).")
    return Spec(
        name=name,
        run_dir=root,
        runs=tuple(runs),
        local=dict(data.get("local", {})),
        slurm=dict(data.get("slurm", {})),
        duplicates=tuple(duplicates),
    )


def load_spec(path: str | os.PathLike, run_dir: str | None = None) -> Spec:
    """Read a TOML spec file and expand it."""
    path = Path(path)
    if not path.exists():
        raise SpecError(f"spec file {path} does not exist.")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise SpecError(f"spec file {path} is not valid TOML: {e}.") from e
    return expand(data, default_name=path.stem, run_dir=run_dir)


__all__ = ['Run', 'SWEEP_DIR', 'Spec', 'SpecError', 'expand', 'load_spec']
