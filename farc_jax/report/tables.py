"""The report's numbers and its markdown: `compute` turns loaded runs into a `Report` (final scores,
rliable's aggregates of the human-normalized scores with CIs, performance profiles, P(FAR > RND)
and P(FAR > PPO), relative improvements, heterogeneity, modules, the sensitivity grid, probes),
`write_markdown` writes report.md beside the paper's numbers, `write_scores_csv` one row per run
and seed."""

from __future__ import annotations

import csv
import datetime as _dt
import json
import math
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from ..analysis import probe_ratios
from .reference import (
    DEFAULT_PSI, DEFAULT_RHO, GameRef, METHODS, METHOD_LABEL, PAPER_IQM, PAPER_SENSITIVITY_BASE,
    PAPER_SENSITIVITY_GAME, PAPER_SENSITIVITY_PSI, PAPER_SENSITIVITY_RHO,
)
from .runs import (
    PROBE_FILE, SeedRun, TRAJECTORY_FILE, episodes_per_line, final_score, last_value, main_runs,
    trajectory_heterogeneity,
)
from .stats import (
    AGGREGATES, AGGREGATE_LABEL, Estimate, aggregates, human_normalized, mean_se, performance_profiles,
    probability_of_improvement, relative_improvement, signs_differ,
)

PROFILE_POINTS = 101
"""Thresholds tau of the performance profiles, evenly spaced over the normalized scores' range."""


def _f(x: float, digits: int = 1) -> str:
    return "–" if x is None or not math.isfinite(x) else f"{x:.{digits}f}"


def _pm(mean: float, se: float, digits: int = 1) -> str:
    if not math.isfinite(mean):
        return "–"
    return f"{mean:.{digits}f} ± {se:.{digits}f}"


def _frames(x: float) -> str:
    if not math.isfinite(x):
        return "–"
    return f"{x / 1e6:.1f}M" if x >= 1e5 else f"{int(x)}"


def _est(e: Estimate, digits: int = 3) -> str:
    """`point [low, high]`, or `point [n/a]` without a CI."""
    if not math.isfinite(e.point):
        return "–"
    return f"{e.point:.{digits}f} " + (f"[{e.low:.{digits}f}, {e.high:.{digits}f}]" if e.has_ci else "[n/a]")


def _table(header: Sequence[str], rows: Iterable[Sequence[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return lines


def _game_order(games: Iterable[str], refs: dict[str, GameRef]) -> list[str]:
    order = {g: i for i, g in enumerate(refs)}
    return sorted(set(games), key=lambda g: (order.get(g, len(order)), g))


@dataclass
class Report:
    """Everything `farc report` computed, for the markdown writer and the tests."""

    scores: dict = field(default_factory=dict)
    """(game, method) -> list of per-seed final scores (main-table runs)."""
    normalized: dict = field(default_factory=dict)
    """(game, method) -> list of per-seed human-normalized final scores."""
    aggregates: dict = field(default_factory=dict)
    """method -> {aggregate (`stats.AGGREGATES`): Estimate} of its human-normalized scores (rliable)."""
    pooled: dict = field(default_factory=dict)
    """method -> (number of (seed, game) scores, the games) behind its aggregates."""
    profile_taus: Any = None
    """The thresholds of the performance profiles (None without normalized scores)."""
    profiles: dict = field(default_factory=dict)
    """method -> (fraction of its runs above each tau, CI band [2, taus] or None)."""
    improvement: dict = field(default_factory=dict)
    """other method -> (Estimate of P(FAR > other), the games it averages) from the final scores."""
    relative: dict = field(default_factory=dict)
    """game -> relative improvement of FAR over RND (means over seeds)."""
    heterogeneity: dict = field(default_factory=dict)
    """game -> (mean heterogeneity of its trajectories, number of trajectories)."""
    fragments: dict = field(default_factory=dict)
    """game -> (mean final n_modules of FAR seeds, s.e., mean fragmentations, mean recalls)."""
    sensitivity: dict = field(default_factory=dict)
    """game -> {label: list of final scores} for FAR threshold variants and the baselines."""
    probes: list = field(default_factory=list)
    """Loaded probe.json files (dicts with their `path`)."""
    lines: list = field(default_factory=list)
    """report.md, line by line."""
    figures: list = field(default_factory=list)
    """Names of the PNG files written."""


def read_heterogeneity_csv(path: str | os.PathLike) -> dict[str, tuple[float, str]]:
    """game -> (heterogeneity, policy) from `farc heterogeneity`'s CSV, a checkpoint policy's row
    preferred over a random policy's; {} when the file is absent."""
    path = Path(path)
    if not path.exists():
        return {}
    out: dict[str, tuple[float, str]] = {}
    with open(path, newline="") as f:
        for row in csv.DictReader(f):
            g, pol = row["game"], row["policy"]
            if g not in out or (pol == "checkpoint" and out[g][1] != "checkpoint"):
                out[g] = (float(row["heterogeneity"]), pol)
    return out


def _probe_modules(probes: list) -> list[str]:
    """The FAR probes' routing and per-module table (`routing` and `modules` of probe.json), or nothing."""
    rows = []
    for p in probes:
        for c in p.get("checkpoints", []):
            if "modules" not in c:
                continue
            r = c.get("routing", {})
            each = ", ".join(f"{m['slot']}: {_f(m['mean_ratio_to_first'], 3)}" for m in c["modules"])
            rows.append([p.get("game", "?"), p.get("seed", "–"), _frames(float(c.get("frames", math.nan))),
                         _f(100 * r.get("by_key", math.nan), 1) + "%", r.get("active_slot", "–"), each])
    if not rows:
        return []
    return ["FARCuriosity's routing under the probe's rule and every live module's score of the same trajectory, "
            "as a mean ratio to the earliest checkpoint's score: a module whose ratio stays at or below 1 has not "
            "forgotten these states, whichever module the rule picks.", ""] + _table(
        ["game", "seed", "checkpoint frames", "steps matching a key", "env 0's active slot",
         "mean ratio by module (slot: ratio)"], rows) + [""]


def compute(runs: Sequence[SeedRun], refs: dict[str, GameRef], last_episodes: int = 100, reps: int = 2000, seed: int = 0,
            heterogeneity_csv: str | os.PathLike | None = None) -> Report:
    rep = Report()
    groups = main_runs(runs)
    for (game, method), rs in groups.items():
        vals = [final_score(r.rows, last_episodes) for r in rs]
        rep.scores[(game, method)] = vals
        if game in refs:
            ref = refs[game]
            rep.normalized[(game, method)] = [float(human_normalized(v, ref.random, ref.human)) for v in vals]
    normalized = {}
    for method in METHODS:
        by_game = {g: [v for v in vals if math.isfinite(v)] for (g, m), vals in rep.normalized.items() if m == method}
        by_game = {g: v for g, v in by_game.items() if v}
        if by_game:
            normalized[method] = by_game
            rep.aggregates[method] = aggregates(by_game, reps=reps, seed=seed)
            rep.pooled[method] = (sum(len(v) for v in by_game.values()), sorted(by_game))
    if normalized:
        every = [v for by_game in normalized.values() for vals in by_game.values() for v in vals]
        rep.profile_taus = np.linspace(min(0.0, min(every)), max(1.0, max(every)), PROFILE_POINTS)
        rep.profiles = performance_profiles(normalized, rep.profile_taus, reps=reps, seed=seed)
    order = _game_order([g for g, _ in rep.scores], refs)
    finals = {m: {g: rep.scores[(g, m)] for g in order if (g, m) in rep.scores} for m in METHODS}
    for other in ("rnd", "ppo"):
        est, games = probability_of_improvement(finals["far"], finals[other], reps=reps, seed=seed)
        if games:
            rep.improvement[other] = (est, games)
    for game in {g for g, _ in rep.scores}:
        if (game, "far") in rep.scores and (game, "rnd") in rep.scores:
            f, _ = mean_se(rep.scores[(game, "far")])
            r, _ = mean_se(rep.scores[(game, "rnd")])
            rep.relative[game] = relative_improvement(f, r)
    # Heterogeneity from saved trajectories (one per run directory).
    het: dict[str, list[float]] = {}
    seen_dirs: set[Path] = set()
    for r in runs:
        if r.path in seen_dirs:
            continue
        seen_dirs.add(r.path)
        tp = r.path / TRAJECTORY_FILE
        if tp.exists():
            try:
                het.setdefault(r.game, []).append(trajectory_heterogeneity(tp))
            except (ValueError, OSError) as e:
                print(f"farc report: skipping {tp}: {e}", file=sys.stderr)
    rep.heterogeneity = {g: (float(np.mean(v)), len(v)) for g, v in het.items()}
    if heterogeneity_csv is not None:
        for g, (h, policy) in read_heterogeneity_csv(heterogeneity_csv).items():
            rep.heterogeneity.setdefault(g, (h, 1))
    for game in {g for g, m in groups if m == "far"}:
        rs = groups[(game, "far")]
        n = [last_value(r.rows, "n_modules") for r in rs]
        n_mean, n_se = mean_se(n)
        frag = mean_se([sum(x.get("fragmentations") or 0 for x in r.rows) if r.rows else math.nan for r in rs])[0]
        rec = mean_se([sum(x.get("recalls") or 0 for x in r.rows) if r.rows else math.nan for r in rs])[0]
        rep.fragments[game] = (n_mean, n_se, frag, rec)
    # Sensitivity: games whose FAR runs use more than one (rho, psi).
    for game in {r.game for r in runs}:
        far = [r for r in runs if r.game == game and r.method == "far"]
        variants = sorted({r.variant for r in far})
        if len(variants) < 2:
            continue
        frames = max(r.total_frames for r in far)
        table: dict[Any, list[float]] = {}
        for r in runs:
            if r.game != game or r.total_frames != frames:
                continue
            key = r.method if r.method != "far" else r.variant
            table.setdefault(key, []).append(final_score(r.rows, last_episodes))
        rep.sensitivity[game] = {"frames": frames, "table": table}
    # Checkpoint probes.
    for d in sorted({r.path for r in runs}):
        for p in sorted(d.glob("probe*.json")):
            try:
                data = json.loads(p.read_text())
                data["path"] = str(p)
                rep.probes.append(data)
            except (json.JSONDecodeError, OSError) as e:
                print(f"farc report: skipping {p}: {e}", file=sys.stderr)
    return rep


def _paper_rel(ref: GameRef) -> float:
    return relative_improvement(ref.paper["far"], ref.paper["rnd"])


def _improvement_lines(rep: Report) -> list[str]:
    """The report's opening lines: P(FAR > RND) and P(FAR > PPO) with their CIs."""
    if not rep.improvement:
        return ["P(FAR > RND), P(FAR > PPO): no game has FAR and RND or PPO main-table runs."]
    parts = []
    for other in ("rnd", "ppo"):
        if other in rep.improvement:
            est, games = rep.improvement[other]
            ci = f"95% CI [{est.low:.2f}, {est.high:.2f}]" if est.has_ci else "CI n/a: a game has a single seed"
            parts.append(f"**P(FAR > {METHOD_LABEL[other]}) = {est.point:.2f}** ({ci}; {len(games)} game{'s' * (len(games) != 1)})")
    return ["; ".join(parts) + ": the probability that a FARCuriosity seed's final score beats the other method's on the "
            "same game, averaged over the games (rliable's probability of improvement; 0.5 is a tie)."]


def _md_head(rep: Report, runs: Sequence[SeedRun], root: Path, last_episodes: int, reps: int) -> list[str]:
    """The title, P(FAR > X) and the definitions."""
    L: list[str] = []
    n_dirs = len({r.path for r in runs})
    L += [f"# FARCuriosity report: {root}", ""]
    L += [f"Made by `farc report` on {_dt.datetime.now(_dt.timezone.utc):%Y-%m-%d %H:%M UTC} from {n_dirs} run directories ({len(runs)} seeds).", ""]
    L += _improvement_lines(rep) + [""]
    L += ["## Definitions", ""]
    L += [
        f"- **Final score** of a seed: the mean unclipped game score of its last {last_episodes} finished episodes "
        f"(the last metric lines that together hold at least {last_episodes} episodes; each line's `episodic_return` "
        "weighted by its episode count; all episodes when a seed finished fewer). Tables give mean ± standard error over seeds.",
        "- **Human-normalized score**: (score − random) / (human − random), reference scores from `farc_jax/data/atari_scores.csv`.",
        "- **Aggregates** (rliable, Agarwal et al. 2021) of the human-normalized final scores: the **IQM** (25% trimmed mean of "
        "all (seed, game) scores pooled), the **median** and the **mean** of the games' mean scores, and the **optimality gap** "
        "(1 − the mean of all scores clipped at 1: how far below human level; lower is better). 95% CIs from rliable's stratified "
        f"bootstrap ({reps} replicates, each game's seeds resampled with replacement, independently per game); n/a where a game "
        "has only one seed, which the bootstrap cannot vary.",
        "- **P(FAR > X)**: the probability that a random FAR seed's final score is above a random seed of X on the same game "
        "(ties count one half), averaged over the games both have (rliable's probability of improvement, from the raw final "
        "scores: it depends only on their order within a game, so games without reference scores count too); its CI resamples "
        "each game's seeds of both methods independently.",
        "- **Performance profile**: the fraction of a method's (seed, game) normalized scores above each threshold tau, "
        "with 95% stratified bootstrap bands (rliable's run score distribution).",
        "- **Relative improvement** of FAR over RND: (R_FAR − R_RND) / R_RND from the mean final scores, times −1 when both are "
        "negative (the paper's rule). ⚠ marks games where the two scores have different signs, where that formula's sign is not meaningful.",
        f"- **Heterogeneity**: mean over pixels of the per-pixel standard deviation across the frames of a trajectory (`{TRAJECTORY_FILE}`), in 0–255 pixel units.",
        f"- Main-table runs: FAR with rho = {DEFAULT_RHO:g}, psi = {DEFAULT_PSI:g}; for each game and method the runs with the largest frame budget.",
        "- Paper numbers: FARCuriosity paper, 100M frames, 3 seeds, LSTM policies. Compare only when the frames column says 100M.",
        "",
    ]
    return L


def _md_runs(runs: Sequence[SeedRun]) -> list[str]:
    """One row per run directory and seed."""
    L: list[str] = []
    L += ["## Runs", ""]
    rows = []
    for r in sorted(runs, key=lambda r: (r.run, r.seed)):
        var = "" if r.method != "far" else f"rho={r.rho:g} psi={r.psi:g}"
        eps = sum(episodes_per_line(r.rows))
        rows.append([r.run, r.seed, r.game, METHOD_LABEL.get(r.method, r.method), var, f"{_frames(r.frames)} / {_frames(r.total_frames)}", int(eps), "yes" if r.done else "no"])
    L += _table(["run", "seed", "game", "method", "thresholds", "frames / budget", "episodes", "done"], rows) + [""]

    return L


def _md_scores(rep: Report, runs: Sequence[SeedRun], refs: dict[str, GameRef], games: list[str], methods: list[str]) -> list[str]:
    """Final and human-normalized scores per game, beside the paper's."""
    L: list[str] = []
    L += ["## Final scores", ""]
    header = ["game", "frames"]
    for m in methods:
        header += [METHOD_LABEL[m], "paper"]
    rows = []
    for g in games:
        frames = [r.frames for (gg, m), rs in main_runs(runs).items() if gg == g for r in rs]
        frames = [x for x in frames if math.isfinite(x)]
        row = [g, _frames(float(np.mean(frames))) if frames else "–"]
        for m in methods:
            row += [_pm(*mean_se(rep.scores.get((g, m), []))), _f(refs[g].paper[m]) if g in refs else "–"]
        rows.append(row)
    L += _table(header, rows) + [""]
    # Human-normalized.
    L += ["## Human-normalized scores", ""]
    rows = []
    for g in games:
        if g not in refs:
            continue
        ref = refs[g]
        row = [g]
        for m in methods:
            row += [_pm(*mean_se(rep.normalized.get((g, m), [])), digits=3), _f(float(human_normalized(ref.paper[m], ref.random, ref.human)), 3)]
        rows.append(row)
    header = ["game"]
    for m in methods:
        header += [METHOD_LABEL[m], "paper"]
    L += _table(header, rows) + [""]
    missing = [g for g in games if g not in refs]
    if missing:
        L += [f"Games without reference scores (left out of normalization, aggregates and profiles; P(FAR > X) counts them): {', '.join(missing)}.", ""]
    return L


def _md_aggregates(rep: Report, methods: list[str]) -> list[str]:
    """rliable's aggregates with CIs, and the profiles."""
    L: list[str] = []
    L += ["## Aggregates of human-normalized scores", ""]
    rows = []
    for m in methods:
        if m in rep.aggregates:
            rows.append([METHOD_LABEL[m]] + [_est(rep.aggregates[m][a]) for a in AGGREGATES]
                        + [rep.pooled[m][0], _f(PAPER_IQM[m], 2)])
    L += _table(["method"] + [f"{AGGREGATE_LABEL[a]} [95% CI]" for a in AGGREGATES] + ["scores pooled", "paper IQM"], rows) + [""]
    if any(not e.has_ci for a in rep.aggregates.values() for e in a.values()):
        L += ["[n/a]: no CI, because a game has a single seed.", ""]
    game_sets = {m: games for m, (_, games) in rep.pooled.items()}
    if len({tuple(v) for v in game_sets.values()}) > 1:
        L += ["The methods' aggregates and profiles pool different games, so they are not comparable: "
              + "; ".join(f"{METHOD_LABEL[m]}: {', '.join(v)}" for m, v in game_sets.items()) + ".", ""]
    if "iqm.png" in rep.figures:
        L += ["![IQM](iqm.png)", ""]
    if "performance_profiles.png" in rep.figures:
        L += ["Performance profiles: the fraction of runs (seed, game) whose human-normalized score is above tau, with 95% "
              "stratified bootstrap bands.", "", "![performance profiles](performance_profiles.png)", ""]
    return L


def _md_relative(rep: Report, refs: dict[str, GameRef]) -> list[str]:
    """FAR over RND per game."""
    L: list[str] = []
    L += ["## Relative improvement of FARCuriosity over RND", ""]
    rows = []
    for g in _game_order(rep.relative, refs):
        f, _ = mean_se(rep.scores[(g, "far")])
        r, _ = mean_se(rep.scores[(g, "rnd")])
        flag = " ⚠" if signs_differ(f, r) else ""
        paper = _f(_paper_rel(refs[g]) * 100, 1) + "%" if g in refs and math.isfinite(_paper_rel(refs[g])) else "–"
        rows.append([g, _f(r), _f(f), _f(rep.relative[g] * 100, 1) + "%" + flag if math.isfinite(rep.relative[g]) else "–", paper])
    if rows:
        L += _table(["game", "RND", "FAR", "relative improvement", "paper"], rows) + [""]
        vals = [v for v in rep.relative.values() if math.isfinite(v)]
        if vals:
            L += [f"FAR above RND on {sum(v > 0 for v in vals)} of {len(vals)} games; median relative improvement {np.median(vals) * 100:.1f}%.", ""]
    else:
        L += ["No game has both RND and FAR main-table runs.", ""]
    return L


def _md_heterogeneity(rep: Report, refs: dict[str, GameRef]) -> list[str]:
    """Heterogeneity and FAR's fragments per game, and their trend figures."""
    L: list[str] = []
    L += ["## Heterogeneity and fragments", ""]
    het_games = _game_order(set(rep.heterogeneity) | set(rep.fragments), refs)
    rows = []
    for g in het_games:
        h = rep.heterogeneity.get(g)
        fr = rep.fragments.get(g)
        rows.append([
            g,
            f"{_f(h[0])} (n={h[1]})" if h else "–",
            _f(refs[g].paper_heterogeneity) if g in refs else "–",
            _pm(fr[0], fr[1]) if fr else "–",
            _f(fr[2]) if fr else "–",
            _f(fr[3]) if fr else "–",
        ])
    if rows:
        L += _table(["game", "heterogeneity", "paper heterogeneity", "FAR modules (n_modules)", "fragmentations", "recalls"], rows) + [""]
        L += [f"Heterogeneity comes from `{TRAJECTORY_FILE}` in the run directories (n = trajectories); games without one show –.", ""]
    else:
        L += ["No trajectories and no FAR runs found.", ""]
    if "fragments_vs_heterogeneity.png" in rep.figures:
        L += ["![fragments vs heterogeneity](fragments_vs_heterogeneity.png)", ""]
    for png, what in (("relative_vs_heterogeneity.png", "heterogeneity"), ("relative_vs_fragments.png", "fragmentations")):
        if png in rep.figures:
            L += [f"Relative improvement of FAR over RND against {what} (the paper's trend figure), with a least-squares line:", "",
                  f"![relative improvement vs {what}]({png})", ""]
    return L


def _md_sensitivity(rep: Report) -> list[str]:
    """FAR at several rho and psi, beside the paper's tables."""
    L: list[str] = []
    L += ["## Sensitivity to rho and psi", ""]
    if not rep.sensitivity:
        L += ["No sensitivity runs (FAR runs of one game with more than one rho/psi).", ""]
    for g, sens in sorted(rep.sensitivity.items()):
        table = sens["table"]
        paper_ok = g == PAPER_SENSITIVITY_GAME
        L += [f"{g}, {_frames(sens['frames'])} frames per seed (paper: Jamesbond, 50M frames).", ""]
        rows = []
        for m in ("ppo", "rnd"):
            if m in table:
                rows.append([METHOD_LABEL[m], "", "", _pm(*mean_se(table[m])), len(table[m]), _f(PAPER_SENSITIVITY_BASE[m]) if paper_ok else "–"])
        variants = sorted(k for k in table if isinstance(k, tuple))
        for rho, psi in variants:
            paper = []
            if paper_ok and math.isclose(psi, 0.99):
                for k, v in PAPER_SENSITIVITY_RHO.items():
                    if math.isclose(rho, k):
                        paper.append(f"{v:.1f} (rho table)")
            if paper_ok and math.isclose(rho, 10.0):
                for k, v in PAPER_SENSITIVITY_PSI.items():
                    if math.isclose(psi, k):
                        paper.append(f"{v:.1f} (psi table)")
            rows.append(["FARCuriosity", f"{rho:g}", f"{psi:g}", _pm(*mean_se(table[(rho, psi)])), len(table[(rho, psi)]), "; ".join(paper) or "–"])
        L += _table(["method", "rho", "psi", "final score", "seeds", "paper"], rows) + [""]
    if rep.sensitivity and any(g == PAPER_SENSITIVITY_GAME for g in rep.sensitivity):
        L += ["The paper's rho table (psi 0.99) gives 11917.5 at rho 10 and its psi table (rho 10) gives 10407.8 at psi 0.99: the same setting, two numbers; both are shown.", ""]
    return L


def _md_curves(rep: Report) -> list[str]:
    """Learning curves and the first observation's intrinsic reward."""
    L: list[str] = []
    L += ["## Learning curves", ""]
    L += ["![learning curves](learning_curves.png)" if "learning_curves.png" in rep.figures else "No episodes finished yet.", ""]
    L += ["## Intrinsic reward of the first observation", ""]
    if "first_obs_intrinsic.png" in rep.figures:
        L += ["Mean intrinsic reward of the first observation of the episodes started since the previous metric line (`first_obs_intrinsic`). "
              "The paper: it rises over training for RND and stays flat for FARCuriosity (Jamesbond).", "", "![first observation](first_obs_intrinsic.png)", ""]
        if "first_obs_intrinsic_normalized.png" in rep.figures:
            L += ["The same, each seed divided by its own average over training (the paper's Figs. 1 and 5):", "",
                  "![first observation, normalized](first_obs_intrinsic_normalized.png)", ""]
    else:
        L += ["No `first_obs_intrinsic` values in the metrics.", ""]
    return L


def _md_probe(rep: Report) -> list[str]:
    """The checkpoint probe (paper Fig. 4)."""
    L: list[str] = []
    L += ["## Checkpoint probe", ""]
    if rep.probes:
        rows = []
        for p in rep.probes:
            ratio = probe_ratios(p)
            for c in p.get("checkpoints", []):
                rr = np.asarray(c.get("intrinsic_reward", []), dtype=np.float64)
                q = ratio.get(int(c.get("frames", -1)), np.array([]))
                rows.append([p.get("game", "?"), METHOD_LABEL.get(p.get("method", ""), p.get("method", "?")), p.get("seed", "–"),
                             _frames(float(p.get("trajectory_frames", math.nan))), _frames(float(c.get("frames", math.nan))),
                             _f(float(rr.mean()) if rr.size else math.nan, 4),
                             _f(float(np.nanmean(q)) if np.isfinite(q).any() else math.nan, 3)])
        L += ["A fixed trajectory generated by the checkpoint at `trajectory frames`, scored by the intrinsic reward of each checkpoint "
              "(`probe.json`, `farc probe`); the ratio is each step's score divided by the earliest checkpoint's (the paper's Fig. 4), "
              "averaged over the steps.", ""]
        L += _table(["game", "method", "seed", "trajectory frames", "checkpoint frames", "mean intrinsic reward",
                     "mean ratio to the earliest"], rows) + [""]
        L += ["![checkpoint probe](checkpoint_probe.png)", ""]
        L += _probe_modules(rep.probes)
    else:
        L += [f"No `{PROBE_FILE}` files found.", ""]
    return L


def write_markdown(rep: Report, runs: Sequence[SeedRun], refs: dict[str, GameRef], root: Path, last_episodes: int, reps: int) -> list[str]:
    """report.md's lines, section by section."""
    games = _game_order([g for g, _ in rep.scores], refs)
    methods = [m for m in METHODS if any(mm == m for _, mm in rep.scores)]
    return (_md_head(rep, runs, root, last_episodes, reps) + _md_runs(runs) + _md_scores(rep, runs, refs, games, methods)
            + _md_aggregates(rep, methods) + _md_relative(rep, refs) + _md_heterogeneity(rep, refs) + _md_sensitivity(rep)
            + _md_curves(rep) + _md_probe(rep))


def write_scores_csv(runs: Sequence[SeedRun], refs: dict[str, GameRef], path: Path, last_episodes: int = 100) -> Path:
    """One row per (run directory, seed): its settings, final score and human-normalized score."""
    fields = ["run", "seed", "game", "method", "rho", "psi", "total_frames", "frames", "done", "episodes",
              "final_score", "human_normalized", "n_modules"]
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        for r in sorted(runs, key=lambda r: (r.run, r.seed)):
            score = final_score(r.rows, last_episodes)
            ref = refs.get(r.game)
            norm = float(human_normalized(score, ref.random, ref.human)) if ref else math.nan
            w.writerow({
                "run": r.run, "seed": r.seed, "game": r.game, "method": r.method,
                "rho": r.rho if r.method == "far" else "", "psi": r.psi if r.method == "far" else "",
                "total_frames": r.total_frames, "frames": "" if not math.isfinite(r.frames) else int(r.frames),
                "done": int(r.done), "episodes": int(sum(episodes_per_line(r.rows))),
                "final_score": "" if not math.isfinite(score) else f"{score:.6g}",
                "human_normalized": "" if not math.isfinite(norm) else f"{norm:.6g}",
                "n_modules": "" if r.method != "far" or not math.isfinite(last_value(r.rows, "n_modules")) else int(last_value(r.rows, "n_modules")),
            })
    return path


__all__ = ['Report', 'compute', 'read_heterogeneity_csv', 'write_markdown', 'write_scores_csv']
