"""Grid-toy forgetting experiment (paper Sec. 3.3, Fig. 2): `farc toy` / `make toy`. The runs are
`toy.py`'s (RND on the random walker's observations, the start observation's error watched, every
schedule x seed in one jitted program); this writes their CSV, figure and config.
"""

from __future__ import annotations

import csv
import dataclasses
import sys
import time
from pathlib import Path

import jax
import numpy as np
import tyro

from ..config import ToyConfig
from ..envs import grid_toy
from ..log import save_config
from ..toy import run_experiment


def write_csv(path: Path, cols: dict[str, np.ndarray]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["schedule", "seed", "step", "start_error"])
        for row in zip(cols["schedule"], cols["seed"], cols["step"], cols["start_error"]):
            w.writerow([row[0], int(row[1]), int(row[2]), f"{float(row[3]):.6g}"])


def binned_curve(steps: np.ndarray, values: np.ndarray, seeds: np.ndarray, n_bins: int, total: int):
    """Per-seed means in equal step bins, then mean and standard error over seeds (NaN-free bins only)."""
    edges = np.linspace(0, total, n_bins + 1)
    uniq = np.unique(seeds)
    per_seed = np.full((len(uniq), n_bins), np.nan)
    for i, s in enumerate(uniq):
        m = seeds == s
        b = np.clip(np.digitize(steps[m], edges) - 1, 0, n_bins - 1)
        for j in range(n_bins):
            sel = values[m][b == j]
            if sel.size:
                per_seed[i, j] = sel.mean()
    centers = 0.5 * (edges[:-1] + edges[1:])
    ok = ~np.isnan(per_seed).any(axis=0)
    mean = per_seed[:, ok].mean(0)
    se = per_seed[:, ok].std(0, ddof=1) / np.sqrt(len(uniq)) if len(uniq) > 1 else np.zeros(ok.sum())
    return centers[ok], mean, se


def plot(path: Path, cols: dict[str, np.ndarray], cfg: ToyConfig, n_bins: int = 50) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    titles = {"reset_free": "reset-free", "fixed": f"fixed length {cfg.fixed_len}", "growing": f"episode n: {cfg.growing_unit}n steps"}
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    for ax, name in zip(axes, grid_toy.SCHEDULES):
        m = cols["schedule"] == name
        x, mean, se = binned_curve(cols["step"][m], cols["start_error"][m], cols["seed"][m], n_bins, cfg.steps)
        ax.plot(x, mean, color="C0")
        ax.fill_between(x, mean - se, mean + se, color="C0", alpha=0.3)
        ax.set_title(titles[name])
        ax.set_xlabel("training step")
        ax.set_yscale("log")
    axes[0].set_ylabel("prediction error of the start observation")
    fig.suptitle(f"RND on the grid toy: mean ± s.e. over {cfg.seeds} seeds")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


@dataclasses.dataclass(frozen=True)
class ToyArgs:
    cfg: tyro.conf.OmitArgPrefixes[ToyConfig] = ToyConfig()
    """Experiment settings."""
    bench: bool = False
    """Also time the run again after compilation and print compile and run seconds."""


def main(argv: list[str] | None = None) -> int:
    args = tyro.cli(ToyArgs, args=argv, description=__doc__.split("\n")[0])
    cfg = args.cfg.validate()
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    print(
        f"grid toy: {cfg.steps:,} steps x {len(grid_toy.SCHEDULES)} schedules x {cfg.seeds} seeds "
        f"on {jax.devices()[0].platform}",
        flush=True,
    )
    t0 = time.perf_counter()
    cols = run_experiment(cfg)
    wall = time.perf_counter() - t0
    print(f"done in {wall:.1f} s (compile included)", flush=True)
    extra = {"wall_seconds": round(wall, 2)}
    if args.bench:
        # second call: the jit cache holds the program, so this is run time alone
        t1 = time.perf_counter()
        run_experiment(cfg)
        run_s = time.perf_counter() - t1
        extra.update(run_seconds=round(run_s, 2), compile_seconds=round(wall - run_s, 2))
        print(f"run {run_s:.1f} s, compile and set-up {wall - run_s:.1f} s", flush=True)
    write_csv(out / "start_error.csv", cols)
    plot(out / "fig2.png", cols, cfg)
    save_config(out, cfg, extra={"jax_version": jax.__version__, "platform": jax.devices()[0].platform, **extra})
    for name in grid_toy.SCHEDULES:
        m = cols["schedule"] == name
        e = cols["start_error"][m]
        print(f"  {name:<10} {m.sum():>6} measurements, first {e[:3].mean():.4g}, min {e.min():.4g}, last {e[-3:].mean():.4g}")
    print(f"wrote {out}/start_error.csv, fig2.png, config.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
