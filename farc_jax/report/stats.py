"""The evaluation statistics of ALGORITHM.md section 4: the human-normalized score, the IQM (25%
trimmed mean), the stratified bootstrap CI (seeds resampled within each game), FAR's relative
improvement over RND, a mean with its standard error, and a probe's ratios to its earliest
checkpoint."""

from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np


def human_normalized(score: Any, random: float, human: float) -> Any:
    """(score - random) / (human - random)."""
    return (np.asarray(score, dtype=np.float64) - random) / (human - random)


def iqm(values: Any, axis: int | None = None) -> Any:
    """Interquartile mean: drop int(0.25 n) values at each end of the sorted sample, average the rest.

    Equal to `scipy.stats.trim_mean(values, 0.25, axis)`; with `axis=None` all values are pooled.
    """
    x = np.asarray(values, dtype=np.float64)
    if axis is None:
        x = x.reshape(-1)
        axis = 0
    x = np.sort(np.moveaxis(x, axis, -1), axis=-1)
    n = x.shape[-1]
    if n == 0:
        return np.nan
    cut = int(0.25 * n)
    return x[..., cut : n - cut].mean(axis=-1)


def stratified_bootstrap_ci(
    scores_by_game: dict[str, Sequence[float]],
    statistic=iqm,
    reps: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
) -> tuple[float, float, float]:
    """(point, low, high): the statistic of all scores pooled and its percentile bootstrap CI.

    Each bootstrap replicate resamples the seeds of every game with replacement, separately per
    game (the stratum), pools them and applies `statistic` along the last axis.
    """
    games = [np.asarray(v, dtype=np.float64) for v in scores_by_game.values() if len(v)]
    if not games:
        return (math.nan, math.nan, math.nan)
    point = float(statistic(np.concatenate(games), axis=-1))
    rng = np.random.default_rng(seed)
    draws = [g[rng.integers(0, len(g), size=(reps, len(g)))] for g in games]
    stats = statistic(np.concatenate(draws, axis=1), axis=-1)
    a = (1.0 - confidence) / 2.0
    low, high = np.quantile(stats, [a, 1.0 - a])
    return point, float(low), float(high)


def relative_improvement(r_far: float, r_rnd: float) -> float:
    """The paper's `(R_FAR - R_RND) / R_RND`, times -1 when both are negative (NaN when R_RND is 0).

    When the two scores have different signs the formula is used as written; `signs_differ`
    tells the report to flag such games.
    """
    if r_rnd == 0 or not (math.isfinite(r_far) and math.isfinite(r_rnd)):
        return math.nan
    rel = (r_far - r_rnd) / r_rnd
    if r_far < 0 and r_rnd < 0:
        rel = -rel
    return rel


def signs_differ(a: float, b: float) -> bool:
    return (a < 0 < b) or (b < 0 < a)


def mean_se(values: Sequence[float]) -> tuple[float, float]:
    """Mean and standard error (sample std / sqrt(n); 0 for one value)."""
    x = np.asarray([v for v in values if v is not None and math.isfinite(v)], dtype=np.float64)
    if x.size == 0:
        return math.nan, math.nan
    se = float(x.std(ddof=1) / math.sqrt(x.size)) if x.size > 1 else 0.0
    return float(x.mean()), se


__all__ = ['human_normalized', 'iqm', 'mean_se', 'relative_improvement', 'signs_differ', 'stratified_bootstrap_ci']
