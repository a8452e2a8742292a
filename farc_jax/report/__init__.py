"""The paper's evaluation as a library: what `farc report` (and the other commands' summaries) are
made of.

* `reference`: the methods' names and colours, the Atari human/random scores and the paper's
  numbers (`load_reference`);
* `stats`: the evaluation statistics (human-normalized score, relative improvement, mean and
  standard error; from rliable: the median, IQM, mean and optimality gap with stratified bootstrap
  CIs, the probability of improvement, performance profiles);
* `runs`: run directories as a report reads them (`load_runs` -> `SeedRun`s, `final_score`) and the
  analysis files beside them (trajectory.npz, probe.json);
* `tables`: `compute` -> `Report`, report.md (`write_markdown`) and scores.csv;
* `figures`: every PNG (`make_figures`), the probe panel and the plotting helpers others share;
* `build(...)`: all of it for one folder of runs (`farc report`'s body).

Definitions (ALGORITHM.md section 4):
- final score of one seed: the mean unclipped game score of the last `last_episodes` (100) episodes
  it finished, taken from the last metric lines that together hold at least that many episodes
  (each line's `episodic_return` weighted by its number of episodes);
- human-normalized score: (score - random) / (human - random);
- aggregates (rliable): IQM, the 25% trimmed mean of all (seed, game) human-normalized scores
  pooled; median and mean of the games' mean scores; optimality gap, 1 - the mean of the scores
  clipped at 1; 95% CIs by a stratified bootstrap (seeds resampled with replacement within each
  game), not available where a game has one seed;
- P(FAR > X): the probability that a FAR seed's final score beats a seed of X on the same game
  (Mann-Whitney U / (n_FAR n_X)), averaged over the games both have, with a bootstrap CI;
- performance profile: the fraction of a method's (seed, game) normalized scores above tau;
- relative improvement: (R_FAR - R_RND) / R_RND, times -1 when both are negative;
- heterogeneity: mean over pixels of the per-pixel std over the frames of a trajectory.
"""

from __future__ import annotations

import os
from pathlib import Path

from .figures import make_figures
from .reference import load_reference
from .runs import find_run_dirs, load_runs
from .tables import Report, compute, write_markdown, write_scores_csv


def build(runs_dir: str | os.PathLike, out: str | os.PathLike | None = None, last_episodes: int = 100,
          reps: int = 2000, seed: int = 0, smooth: int = 10, heterogeneity_csv: str | None = None) -> Report:
    """report.md, scores.csv and the PNGs of every run below `runs_dir`, into `out` (default
    `runs_dir/report`); returns the `Report`."""
    root = Path(runs_dir)
    out = Path(out) if out else root / "report"
    out.mkdir(parents=True, exist_ok=True)
    refs = load_reference()
    runs = load_runs(root)
    rep = compute(runs, refs, last_episodes=last_episodes, reps=reps, seed=seed, heterogeneity_csv=heterogeneity_csv)
    make_figures(rep, runs, refs, out, smooth)
    rep.lines = write_markdown(rep, runs, refs, root, last_episodes, reps)
    (out / "report.md").write_text("\n".join(rep.lines) + "\n")
    write_scores_csv(runs, refs, out / "scores.csv", last_episodes)
    return rep


__all__ = ["Report", "build", "find_run_dirs", "load_reference", "load_runs"]
