"""The evaluation statistics of ALGORITHM.md section 4.

Computed here: the human-normalized score, FAR's relative improvement over RND (the paper's
formula) and a mean with its standard error.

Taken from rliable (Agarwal et al., NeurIPS 2021, the field's convention; `rliable.metrics`,
`rliable.library`): the aggregates of normalized scores (median, IQM, mean, optimality gap), their
stratified bootstrap CIs, the probability of improvement P(X > Y) with its CI, and performance
profiles with CI bands. Scores come as {game: per-seed values}; each game is one stratum, its seeds
resampled with replacement and independently of the other games (rliable's
`StratifiedIndependentBootstrap`, so games may have different numbers of seeds). A CI needs at least
two seeds in every game: with one, the bootstrap cannot vary that game and its CI would be too
narrow, so the CI is NaN (not available). rliable draws from NumPy's global random state; each call
here seeds it with `seed` and restores it afterwards.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np

AGGREGATES = ("median", "iqm", "mean", "optimality_gap")
"""rliable's four aggregates, in the order of its figures."""
AGGREGATE_LABEL = {"median": "median", "iqm": "IQM", "mean": "mean", "optimality_gap": "optimality gap"}


def human_normalized(score: Any, random: float, human: float) -> Any:
    """(score - random) / (human - random)."""
    return (np.asarray(score, dtype=np.float64) - random) / (human - random)


@dataclass(frozen=True)
class Estimate:
    """A point estimate and its bootstrap CI (NaN bounds: not available)."""

    point: float
    low: float = math.nan
    high: float = math.nan

    @property
    def has_ci(self) -> bool:
        return math.isfinite(self.low) and math.isfinite(self.high)


NO_ESTIMATE = Estimate(math.nan)


@contextlib.contextmanager
def _seeded(seed: int):
    """NumPy's global random state seeded for rliable's draws, then put back as it was."""
    saved = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(saved)


def _strata(scores_by_game: Mapping[str, Sequence[float]], games: Sequence[str] | None = None) -> list[np.ndarray]:
    """Each game's finite scores as an rliable score matrix [seeds, 1] (games without one left out)."""
    keys = list(scores_by_game) if games is None else list(games)
    out = []
    for g in keys:
        x = np.asarray([v for v in scores_by_game.get(g, ()) if v is not None and math.isfinite(v)], np.float64)
        if x.size:
            out.append(x[:, None])
    return out


def _interval(strata: list[np.ndarray], func, reps: int, confidence: float, seed: int) -> tuple[np.ndarray, np.ndarray | None]:
    """(point [K], CI [2, K] or None): `func(*strata)` and its percentile stratified bootstrap
    CI from `rliable.library.get_interval_estimates`; None where some stratum has one seed, or
    with `reps` 0 (the point alone)."""
    from rliable import library

    point = np.atleast_1d(np.asarray(func(*strata), np.float64))
    if reps <= 0 or min(s.shape[0] for s in strata) < 2:
        return point, None
    with _seeded(seed):
        _, ci = library.get_interval_estimates({"x": strata}, func, method="percentile", reps=reps,
                                               confidence_interval_size=confidence)
    return point, np.asarray(ci["x"], np.float64).reshape(2, -1)


def _aggregate_values(metrics: Sequence[str]):
    """func(*strata) -> [len(metrics)]: rliable's aggregates of the strata's scores. The IQM and the
    optimality gap pool every (seed, game) score; the median and the mean are over the games' mean
    scores (rliable's definitions; with equal seeds per game they are the [seeds, games] matrix's)."""
    from rliable import metrics as rly

    def values(*strata):
        pooled = np.concatenate(strata, axis=0)  # [all scores, 1]
        per_game = np.concatenate([s.mean(axis=0) for s in strata])[None, :]  # [1, games]
        fn = {"iqm": lambda: rly.aggregate_iqm(pooled), "optimality_gap": lambda: rly.aggregate_optimality_gap(pooled),
              "median": lambda: rly.aggregate_median(per_game), "mean": lambda: rly.aggregate_mean(per_game)}
        return np.array([fn[m]() for m in metrics], np.float64)

    return values


def aggregates(scores_by_game: Mapping[str, Sequence[float]], metrics: Sequence[str] = AGGREGATES, reps: int = 2000,
               confidence: float = 0.95, seed: int = 0) -> dict[str, Estimate]:
    """metric -> Estimate of rliable's aggregates (`AGGREGATES`) of {game: per-seed scores}, with
    stratified bootstrap CIs (`reps` replicates; NaN bounds where a game has one seed or `reps` is 0)."""
    unknown = [m for m in metrics if m not in AGGREGATES]
    if unknown:
        raise ValueError(f"unknown aggregate {unknown[0]!r}; the aggregates are {', '.join(AGGREGATES)}.")
    strata = _strata(scores_by_game)
    if not strata:
        return {m: NO_ESTIMATE for m in metrics}
    point, ci = _interval(strata, _aggregate_values(metrics), reps, confidence, seed)
    return {m: Estimate(float(point[i]), *((float(ci[0, i]), float(ci[1, i])) if ci is not None else ()))
            for i, m in enumerate(metrics)}


def probability_of_improvement(x_by_game: Mapping[str, Sequence[float]], y_by_game: Mapping[str, Sequence[float]],
                               reps: int = 2000, confidence: float = 0.95, seed: int = 0) -> tuple[Estimate, list[str]]:
    """(P(X > Y) with its CI, the games it averages): on each game both have, the probability that
    a random seed of X scores above a random seed of Y (ties count one half; Mann-Whitney U, as
    `rliable.metrics.probability_of_improvement` computes it), averaged over those games. The CI
    resamples every game's seeds of X and of Y independently. Per game it depends only on the order
    of the scores, so raw and normalized scores give the same number."""
    from rliable import metrics as rly

    games = [g for g in x_by_game if g in y_by_game and _strata(x_by_game, [g]) and _strata(y_by_game, [g])]
    if not games:
        return NO_ESTIMATE, []
    xs, ys = _strata(x_by_game, games), _strata(y_by_game, games)
    k = len(games)

    def prob(*strata):
        return np.array([np.mean([rly.probability_of_improvement(strata[i], strata[k + i]) for i in range(k)])])

    point, ci = _interval(xs + ys, prob, reps, confidence, seed)
    return Estimate(float(point[0]), *((float(ci[0, 0]), float(ci[1, 0])) if ci is not None else ())), games


def performance_profiles(scores: Mapping[str, Mapping[str, Sequence[float]]], taus: Sequence[float], reps: int = 2000,
                         confidence: float = 0.95, seed: int = 0) -> dict[str, tuple[np.ndarray, np.ndarray | None]]:
    """method -> (profile [len(taus)], CI band [2, len(taus)] or None): the fraction of a method's
    (seed, game) scores above each threshold tau (`rliable.library.score_distributions`, the run
    score distribution of rliable's performance profiles), from {method: {game: per-seed scores}}."""
    from rliable import library

    taus = np.asarray(taus, np.float64)

    def profile(*strata):
        return library.score_distributions(np.concatenate(strata, axis=0), taus)

    out = {}
    for method, by_game in scores.items():
        strata = _strata(by_game)
        if strata:
            out[method] = _interval(strata, profile, reps, confidence, seed)
    return out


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


__all__ = ['AGGREGATES', 'AGGREGATE_LABEL', 'Estimate', 'NO_ESTIMATE', 'aggregates', 'human_normalized', 'mean_se',
           'performance_profiles', 'probability_of_improvement', 'relative_improvement', 'signs_differ']
