"""The report's figures (and the other commands' plots that share them): matplotlib without a
display (`plt`), smoothing and mean curves over seeds, the per-game curve grids, the probe panel,
the performance profiles (`plot_profiles`, drawn by rliable) and `make_figures`, which writes every
PNG of a report."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Sequence

import numpy as np

from ..analysis import probe_ratios
from .tables import Report, _frames
from .reference import GameRef, METHODS, METHOD_COLOR, METHOD_LABEL, PAPER_IQM
from .runs import SeedRun, main_runs, series
from .tables import _game_order


def pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_probe(ax, probe: dict) -> None:
    """One probe's ratios to the earliest checkpoint, one line per checkpoint, log scale."""
    plt = pyplot()
    ratio = probe_ratios(probe)
    cmap = plt.get_cmap("viridis")
    for i, (f, y) in enumerate(sorted(ratio.items())):
        ax.plot(np.arange(y.size), y, color=cmap(i / max(1, len(ratio) - 1)), lw=0.8,
                label=f"checkpoint {_frames(float(f))} (mean {float(np.nanmean(y)):.2f})")
    ax.axhline(1.0, color="grey", lw=0.5)
    ax.set_title(f"{probe.get('game', '?')} {METHOD_LABEL.get(probe.get('method', ''), '')} s{probe.get('seed', '')}: "
                 f"trajectory of {_frames(float(probe.get('trajectory_frames', math.nan)))}", fontsize=10)
    ax.set_xlabel("trajectory step")
    ax.set_ylabel("intrinsic reward / earliest checkpoint's")
    ax.set_yscale("log")
    ax.legend(fontsize=7)


def smooth(y: np.ndarray, window: int) -> np.ndarray:
    """Trailing moving average (shorter at the start)."""
    if window <= 1 or y.size == 0:
        return y
    c = np.cumsum(np.insert(y, 0, 0.0))
    idx = np.arange(1, y.size + 1)
    lo = np.maximum(0, idx - window)
    return (c[idx] - c[lo]) / (idx - lo)


def mean_curve(curves: Sequence[tuple[np.ndarray, np.ndarray]], points: int = 100) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Mean and s.e. over seeds of curves interpolated onto a common frame grid (up to the shortest)."""
    curves = [(x, y) for x, y in curves if x.size >= 1]
    if not curves:
        return None
    if any(x.size == 1 for x, _ in curves):
        xs = np.array([float(np.mean([x[-1] for x, _ in curves]))])
        ys = np.array([[y[-1]] for _, y in curves])
    else:
        hi = min(x[-1] for x, _ in curves)
        lo = max(x[0] for x, _ in curves)
        if hi <= lo:
            hi = lo
        xs = np.linspace(lo, hi, points)
        ys = np.stack([np.interp(xs, x, y) for x, y in curves])
    m = ys.mean(axis=0)
    se = ys.std(axis=0, ddof=1) / math.sqrt(ys.shape[0]) if ys.shape[0] > 1 else np.zeros_like(m)
    return xs, m, se


def normalized_by_mean(y: np.ndarray) -> np.ndarray:
    """A seed's curve divided by its average over training (the paper's Figs. 1 and 5)."""
    m = float(np.mean(y)) if y.size else math.nan
    return y / m if math.isfinite(m) and m != 0 else np.full_like(y, math.nan)


def _curve_grid(runs: Sequence[SeedRun], refs, key: str, methods: Sequence[str], window: int, ylabel: str, path: Path,
                normalize: bool = False) -> bool:
    groups = main_runs(runs)
    games = _game_order({g for (g, m) in groups if m in methods}, refs)
    panels = []
    for g in games:
        lines = []
        for m in methods:
            curves = [series(r.rows, key) for r in groups.get((g, m), [])]
            if normalize:
                curves = [(x, normalized_by_mean(y)) for x, y in curves]
            curves = [(x, smooth(y, window)) for x, y in curves if x.size]
            mc = mean_curve(curves)
            if mc is not None:
                lines.append((m, mc, len(curves)))
        if lines:
            panels.append((g, lines))
    if not panels:
        return False
    plt = pyplot()
    ncol = min(4, len(panels))
    nrow = math.ceil(len(panels) / ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(4 * ncol, 3 * nrow), squeeze=False)
    for ax in axes.flat[len(panels):]:
        ax.axis("off")
    for ax, (g, lines) in zip(axes.flat, panels):
        for m, (xs, mu, se), n in lines:
            ax.plot(xs / 1e6, mu, color=METHOD_COLOR[m], label=f"{METHOD_LABEL[m]} (n={n})", marker="o" if xs.size == 1 else None)
            ax.fill_between(xs / 1e6, mu - se, mu + se, color=METHOD_COLOR[m], alpha=0.2)
        ax.set_title(g)
        ax.set_xlabel("frames (M)")
        ax.set_ylabel(ylabel)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return True


def _save(fig, out: Path, name: str, rep: "Report") -> None:
    """Write a figure of the report into `out` and list it in `rep.figures`."""
    plt = pyplot()
    fig.tight_layout()
    fig.savefig(out / name, dpi=100)
    plt.close(fig)
    rep.figures.append(name)


def plot_profiles(profiles: dict, taus: np.ndarray):
    """The performance profiles of `stats.performance_profiles` (method -> (profile, CI band or
    None)) drawn by `rliable.plot_utils.plot_performance_profiles`, in the report's colours and
    method order; returns the figure."""
    plt = pyplot()
    from rliable import plot_utils

    ms = [m for m in METHODS if m in profiles]
    fig, ax = plt.subplots(figsize=(6, 4))
    plot_utils.plot_performance_profiles(
        {METHOD_LABEL[m]: profiles[m][0] for m in ms}, taus,
        performance_profile_cis={METHOD_LABEL[m]: profiles[m][1] for m in ms if profiles[m][1] is not None},
        colors={METHOD_LABEL[m]: METHOD_COLOR[m] for m in ms}, ax=ax, xlabel=r"human-normalized score $\tau$",
        ylabel=r"fraction of runs with score $> \tau$", labelsize="medium", ticklabelsize="medium")
    ax.legend(fontsize=8)
    return fig


def make_figures(rep: Report, runs: Sequence[SeedRun], refs: dict[str, GameRef], out: Path, window: int) -> None:
    plt = pyplot()
    if _curve_grid(runs, refs, "episodic_return", METHODS, window, "episodic return", out / "learning_curves.png"):
        rep.figures.append("learning_curves.png")
    if _curve_grid(runs, refs, "first_obs_intrinsic", ("rnd", "far"), window, "first-obs intrinsic reward", out / "first_obs_intrinsic.png"):
        rep.figures.append("first_obs_intrinsic.png")
    if _curve_grid(runs, refs, "first_obs_intrinsic", ("rnd", "far"), window, "first-obs intrinsic / its mean over training",
                   out / "first_obs_intrinsic_normalized.png", normalize=True):
        rep.figures.append("first_obs_intrinsic_normalized.png")
    for name, xlabel, xs in (("relative_vs_heterogeneity.png", "heterogeneity", {g: h for g, (h, _) in rep.heterogeneity.items()}),
                             ("relative_vs_fragments.png", "fragmentations (mean over FAR seeds)",
                              {g: f[2] for g, f in rep.fragments.items()})):
        pts = [(g, xs[g], r) for g, r in rep.relative.items() if g in xs and math.isfinite(xs[g]) and math.isfinite(r)]
        if not pts:
            continue
        fig, ax = plt.subplots(figsize=(5, 4))
        x, y = np.array([p[1] for p in pts]), np.array([p[2] for p in pts])
        ax.scatter(x, y)
        for g, xi, yi in pts:
            ax.annotate(g, (xi, yi), fontsize=7)
        if len(pts) >= 2 and np.ptp(x) > 0:
            slope, icept = np.polyfit(x, y, 1)
            grid = np.linspace(x.min(), x.max(), 20)
            ax.plot(grid, slope * grid + icept, color="grey", lw=1, label=f"least squares: slope {slope:.3g}")
            ax.legend(fontsize=8)
        ax.axhline(0.0, color="black", lw=0.5)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("relative improvement FAR vs RND")
        _save(fig, out, name, rep)
    if rep.aggregates:
        fig, ax = plt.subplots(figsize=(5, 3))
        ms = [m for m in METHODS if m in rep.aggregates]
        for i, m in enumerate(ms):
            e = rep.aggregates[m]["iqm"]
            err = [[e.point - e.low], [e.high - e.point]] if e.has_ci else None
            ax.errorbar([e.point], [i], xerr=err, fmt="o", color=METHOD_COLOR[m], capsize=4, label="ours" if i == 0 else None)
            ax.plot([PAPER_IQM[m]], [i], marker="x", color="k", linestyle="none", label="paper" if i == 0 else None)
        ax.set_yticks(range(len(ms)), [METHOD_LABEL[m] for m in ms])
        ax.set_xlabel("IQM human-normalized score (95% CI)")
        ax.legend(fontsize=8)
        _save(fig, out, "iqm.png", rep)
    if rep.profiles:
        _save(plot_profiles(rep.profiles, rep.profile_taus), out, "performance_profiles.png", rep)
    pts = []
    for g, (n_mean, n_se, _, _) in rep.fragments.items():
        if g in rep.heterogeneity:
            pts.append((g, rep.heterogeneity[g][0], n_mean, "ours"))
        elif g in refs:
            pts.append((g, refs[g].paper_heterogeneity, n_mean, "paper"))
    pts = [p for p in pts if math.isfinite(p[2])]
    if pts:
        fig, ax = plt.subplots(figsize=(5, 4))
        for src, marker in (("ours", "o"), ("paper", "s")):
            sel = [p for p in pts if p[3] == src]
            if sel:
                ax.scatter([p[1] for p in sel], [p[2] for p in sel], marker=marker, label=f"heterogeneity: {src}")
                for p in sel:
                    ax.annotate(p[0], (p[1], p[2]), fontsize=7)
        ax.set_xlabel("heterogeneity")
        ax.set_ylabel("FAR modules at the end (n_modules)")
        ax.legend(fontsize=8)
        _save(fig, out, "fragments_vs_heterogeneity.png", rep)
    if rep.probes:
        n = len(rep.probes)
        fig, axes = plt.subplots(1, n, figsize=(5 * n, 3.5), squeeze=False)
        for ax, p in zip(axes.flat, rep.probes):
            plot_probe(ax, p)
        _save(fig, out, "checkpoint_probe.png", rep)


__all__ = ['make_figures', 'mean_curve', 'normalized_by_mean', 'plot_probe', 'plot_profiles', 'smooth']
