"""What the experiment commands (`farc minigrid`, `farc minigrid-far`, `farc shift`) share:

* `parse_set`: their `--set key=value` trainer overrides;
* `train_or_reuse`: one configuration's run, trained, reused when finished or resumed when cut;
* the PPO / RND / FAR comparison's runs: `label`, `configurations` and the table `ordered`;
* reading results: `series` (a curve over seeds), `tail_returns` (a run's final return per seed),
  `write_curves` (curves.csv).
"""

from __future__ import annotations

import csv
import json
import math
import shutil
import time
import warnings
from pathlib import Path

import numpy as np

from .config import ConfigError, TrainConfig

COMPARED = ("ppo", "rnd", "far")
"""The methods of a comparison (`configurations`)."""


def parse_set(items: tuple[str, ...]) -> list[tuple[str, object]]:
    """key=value pairs; a value is read as JSON (numbers, true / false, lists), else kept as text."""
    pairs = []
    for item in items:
        key, eq, value = item.partition("=")
        if not eq or not key.strip():
            raise ConfigError(f"--set takes key=value, got {item!r}.")
        try:
            parsed = json.loads(value.strip())
        except json.JSONDecodeError:
            parsed = value.strip()
        pairs.append((key.strip(), parsed))
    return pairs


def train_or_reuse(cfg: TrainConfig, tag: str, restart: bool, progress: bool, what: str, log=print,
                   preset_name: str = "minigrid") -> Path:
    """Train `cfg` into its run directory, or reuse a finished run of it, or resume an interrupted
    one; returns the directory. A directory with another config is refused (`run.config_change`);
    one that stopped before its first checkpoint starts again. `tag` names the run in the log;
    `preset_name` is the preset config.json records."""
    from . import run

    run_dir = run.run_path(cfg)
    if restart and run_dir.exists():
        shutil.rmtree(run_dir)
    if (run_dir / "config.json").exists():
        if run.config_change(run.saved_config(run_dir)[0], cfg):
            raise ConfigError(
                f"{run_dir} holds a run with other settings; pass --restart to replace it or --out for another folder."
            )
        done = run_dir / "done.json"
        if done.exists() and json.loads(done.read_text())["frames"] >= cfg.total_frames:
            log(f"{tag}: already done ({run_dir}).")
            return run_dir
        done.unlink(missing_ok=True)  # a finished run asked for more steps continues from its last checkpoint
        if run.status(run_dir) == "resume":
            log(f"{tag}: resuming {run_dir}.")
            return run.train(cfg, preset_name, resume=True, progress=progress, log=log, heartbeat_s=60.0)
        shutil.rmtree(run_dir)
    log(f"{tag}: training {what} -> {run_dir}")
    t0 = time.time()
    out = run.train(cfg, preset_name, progress=progress, log=log, heartbeat_s=60.0)
    log(f"{tag}: {time.time() - t0:.0f} s")
    return out


def label(method: str, rho: float | None = None) -> str:
    """Run folder name: ppo, rnd, far (preset rho) or far_rho<rho>."""
    return method if rho is None else f"far_rho{rho:g}"


def configurations(methods: tuple[str, ...], rhos: tuple[float, ...]) -> list[tuple[str, str, float | None]]:
    """(label, method, rho or None) of every run of a comparison: each of `methods` at its preset's
    thresholds, then FAR at each of `rhos` (one not already named), in run order."""
    bad = [m for m in methods if m not in COMPARED]
    if bad:
        raise ConfigError(f"--methods takes {', '.join(COMPARED)}; got {', '.join(bad)}.")
    out = [(label(m), m, None) for m in methods]
    out += [(label("far", r), "far", float(r)) for r in rhos if label("far", r) not in {c[0] for c in out}]
    return out


def ordered(labels) -> list[str]:
    """Run labels in table order: ppo, rnd, far, then the others (far_rho<r>) by name."""
    rank = {"ppo": 0, "rnd": 1, "far": 2}
    return sorted(labels, key=lambda s: (rank.get(s, 3), s))


def write_curves(path: Path, rows: list[dict], fields: tuple[str, ...]) -> None:
    """`rows` as a CSV of `fields` (None written empty), replaced in one step."""
    tmp = path.with_suffix(".csv.tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        for r in rows:
            w.writerow({k: "" if r[k] is None else r[k] for k in fields})
    tmp.replace(path)


def series(rows: list[dict], value: str, key: str, smooth: int, by: str = "gamma", scale_by_mean: bool = False):
    """(steps, mean, lo, hi) over seeds of a trailing `smooth`-line moving average of `key`, over the
    rows whose column `by` is `value`. `scale_by_mean`: each seed's curve divided by its mean over
    training first (the paper's normalization of the first-observation reward, Figs. 1 and 5).

    Lines without a value (no episode ended in that interval) are skipped by the average."""
    by_seed: dict[int, list[tuple[int, float]]] = {}
    for r in rows:
        if r[by] == value:
            by_seed.setdefault(r["seed"], []).append((r["step"], np.nan if r.get(key) in (None, "") else float(r[key])))
    curves, steps = [], None
    for pts in by_seed.values():
        pts.sort()
        v = np.asarray([p[1] for p in pts], np.float64)
        if scale_by_mean:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                v = v / np.nanmean(v)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            curves.append(np.array([np.nanmean(v[max(0, i - smooth + 1): i + 1]) for i in range(len(v))]))
        s = np.asarray([p[0] for p in pts])
        steps = s if steps is None or len(s) < len(steps) else steps
    n = min(len(c) for c in curves)
    c = np.stack([c[:n] for c in curves])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return steps[:n], np.nanmean(c, 0), np.nanmin(c, 0), np.nanmax(c, 0)


def tail_returns(rows: list[dict], tail: float) -> tuple[list[float], list[float]]:
    """Per seed (in seed order) of a run's metric lines: the episodic return averaged over the
    episodes that ended in the last `tail` of the steps (NaN when none did), and every episode's
    return summed."""
    top = max(r["step"] for r in rows)
    tail_ret, total = [], []
    for sd in sorted({r["seed"] for r in rows}):
        mine = [r for r in rows if r["seed"] == sd and r["episodes"]]
        late = [r for r in mine if r["step"] > (1 - tail) * top]
        n = sum(r["episodes"] for r in late)
        tail_ret.append(sum(r["episodic_return"] * r["episodes"] for r in late) / n if n else math.nan)
        total.append(sum(r["episodic_return"] * r["episodes"] for r in mine))
    return tail_ret, total


__all__ = ["COMPARED", "configurations", "label", "ordered", "parse_set", "series", "tail_returns", "train_or_reuse", "write_curves"]
