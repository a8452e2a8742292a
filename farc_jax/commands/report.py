"""`farc report RUNS_DIR`: the paper's tables and figures from run directories.

Reads every run directory below RUNS_DIR (a folder with `config.json` and `metrics.jsonl`, see
docs/CONTRACTS.md), plus the optional `trajectory.npz` and `probe.json` files, and writes
`report.md` and PNG figures. Beside each of our numbers stands the paper's number
(farc_jax/data/atari_scores.csv, a copy of the project's reference data).

Definitions (ALGORITHM.md section 4):
- final score of one seed: the mean unclipped game score of the last `last_episodes` (100) episodes
  it finished, taken from the last metric lines that together hold at least that many episodes
  (each line's `episodic_return` weighted by its number of episodes);
- human-normalized score: (score - random) / (human - random);
- IQM: the 25% trimmed mean of all (seed, game) human-normalized scores pooled; 95% CIs by a
  stratified bootstrap (seeds resampled with replacement within each game);
- relative improvement: (R_FAR - R_RND) / R_RND, times -1 when both are negative;
- heterogeneity: mean over pixels of the per-pixel std over the frames of a trajectory.
"""

from __future__ import annotations

import csv
import datetime as _dt
import importlib.resources
import json
import math
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Iterable, Sequence

import numpy as np
import tyro

from ..analysis import heterogeneity
from ..log import read_jsonl

METHODS = ("ppo", "rnd", "far")
METHOD_LABEL = {"ppo": "PPO", "rnd": "RND", "far": "FARCuriosity"}
METHOD_COLOR = {"ppo": "tab:gray", "rnd": "tab:blue", "far": "tab:red"}
DEFAULT_RHO, DEFAULT_PSI = 10.0, 0.99
"""FARConfig defaults: FAR runs with these thresholds make the main table."""

PAPER_IQM = {"ppo": 0.69, "rnd": 0.68, "far": 0.91}
"""Human-normalized IQM the paper reports (100M frames, 3 seeds)."""
PAPER_SENSITIVITY_GAME = "Jamesbond"
PAPER_SENSITIVITY_BASE = {"ppo": 2022.9, "rnd": 1925.6}
PAPER_SENSITIVITY_RHO = {5.0: 5339.8, 10.0: 11917.5, 15.0: 10407.8}
"""The paper's FARCuriosity Jamesbond score at 50M frames per rho (psi 0.99)."""
PAPER_SENSITIVITY_PSI = {0.95: 12719.5, 0.975: 11917.5, 0.99: 10407.8}
"""The paper's FARCuriosity Jamesbond score at 50M frames per psi (rho 10)."""

TRAJECTORY_FILE = "trajectory.npz"
PROBE_FILE = "probe.json"


# --------------------------------------------------------------------------------------------
# Reference data and the statistics of ALGORITHM.md section 4
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class GameRef:
    """Reference numbers of one game."""

    game: str
    """Game name."""
    random: float
    """Random-policy score."""
    human: float
    """Human score."""
    paper_heterogeneity: float
    """Heterogeneity the paper reports."""
    paper: dict
    """The paper's score per method (ppo, rnd, far)."""


def load_reference(path: str | os.PathLike | None = None) -> dict[str, GameRef]:
    """Reference scores per game (the packaged atari_scores.csv unless `path` is given)."""
    if path is None:
        text = (importlib.resources.files("farc_jax") / "data" / "atari_scores.csv").read_text()
    else:
        text = Path(path).read_text()
    refs = {}
    for row in csv.DictReader(text.splitlines()):
        refs[row["game"]] = GameRef(
            game=row["game"],
            random=float(row["random"]),
            human=float(row["human"]),
            paper_heterogeneity=float(row["paper_heterogeneity"]),
            paper={"ppo": float(row["paper_ppo"]), "rnd": float(row["paper_rnd"]), "far": float(row["paper_farcuriosity"])},
        )
    return refs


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


def mean_se(values: Sequence[float]) -> tuple[float, float]:
    """Mean and standard error (sample std / sqrt(n); 0 for one value)."""
    x = np.asarray([v for v in values if v is not None and math.isfinite(v)], dtype=np.float64)
    if x.size == 0:
        return math.nan, math.nan
    se = float(x.std(ddof=1) / math.sqrt(x.size)) if x.size > 1 else 0.0
    return float(x.mean()), se


# --------------------------------------------------------------------------------------------
# Run directories
# --------------------------------------------------------------------------------------------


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


# --------------------------------------------------------------------------------------------
# Tables
# --------------------------------------------------------------------------------------------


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
    iqm: dict = field(default_factory=dict)
    """method -> (IQM, CI low, CI high, number of (seed, game) scores)."""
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


def probe_ratios(probe: dict) -> dict[int, np.ndarray]:
    """checkpoint frames -> per-step score / the earliest checkpoint's (`ratio_to_first` when the
    file has it, else computed from the raw scores)."""
    from .probe import ratios

    cks = probe.get("checkpoints", [])
    if all("ratio_to_first" in c for c in cks):
        return {int(c["frames"]): np.asarray(c["ratio_to_first"], np.float64) for c in cks}
    return ratios({int(c["frames"]): np.asarray(c["intrinsic_reward"], np.float64) for c in cks}) if cks else {}


def plot_probe(ax, probe: dict) -> None:
    """One probe's ratios to the earliest checkpoint, one line per checkpoint, log scale."""
    plt = _plt()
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
    for method in METHODS:
        by_game = {g: [v for v in vals if math.isfinite(v)] for (g, m), vals in rep.normalized.items() if m == method}
        by_game = {g: v for g, v in by_game.items() if v}
        if by_game:
            point, lo, hi = stratified_bootstrap_ci(by_game, reps=reps, seed=seed)
            rep.iqm[method] = (point, lo, hi, sum(len(v) for v in by_game.values()))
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


def write_markdown(rep: Report, runs: Sequence[SeedRun], refs: dict[str, GameRef], root: Path, last_episodes: int, reps: int) -> list[str]:
    L: list[str] = []
    n_dirs = len({r.path for r in runs})
    L += [f"# FARCuriosity report: {root}", ""]
    L += [f"Made by `farc report` on {_dt.datetime.now(_dt.timezone.utc):%Y-%m-%d %H:%M UTC} from {n_dirs} run directories ({len(runs)} seeds).", ""]
    L += ["## Definitions", ""]
    L += [
        f"- **Final score** of a seed: the mean unclipped game score of its last {last_episodes} finished episodes "
        f"(the last metric lines that together hold at least {last_episodes} episodes; each line's `episodic_return` "
        "weighted by its episode count; all episodes when a seed finished fewer). Tables give mean ± standard error over seeds.",
        "- **Human-normalized score**: (score − random) / (human − random), reference scores from `farc_jax/data/atari_scores.csv`.",
        f"- **IQM**: the 25% trimmed mean of all (seed, game) human-normalized final scores pooled; 95% CI from a stratified "
        f"bootstrap ({reps} replicates, seeds resampled with replacement within each game).",
        "- **Relative improvement** of FAR over RND: (R_FAR − R_RND) / R_RND from the mean final scores, times −1 when both are "
        "negative (the paper's rule). ⚠ marks games where the two scores have different signs, where that formula's sign is not meaningful.",
        f"- **Heterogeneity**: mean over pixels of the per-pixel standard deviation across the frames of a trajectory (`{TRAJECTORY_FILE}`), in 0–255 pixel units.",
        f"- Main-table runs: FAR with rho = {DEFAULT_RHO:g}, psi = {DEFAULT_PSI:g}; for each game and method the runs with the largest frame budget.",
        "- Paper numbers: FARCuriosity paper, 100M frames, 3 seeds, LSTM policies. Compare only when the frames column says 100M.",
        "",
    ]
    # Runs.
    L += ["## Runs", ""]
    rows = []
    for r in sorted(runs, key=lambda r: (r.run, r.seed)):
        var = "" if r.method != "far" else f"rho={r.rho:g} psi={r.psi:g}"
        eps = sum(episodes_per_line(r.rows))
        rows.append([r.run, r.seed, r.game, METHOD_LABEL.get(r.method, r.method), var, f"{_frames(r.frames)} / {_frames(r.total_frames)}", int(eps), "yes" if r.done else "no"])
    L += _table(["run", "seed", "game", "method", "thresholds", "frames / budget", "episodes", "done"], rows) + [""]

    games = _game_order([g for g, _ in rep.scores], refs)
    methods = [m for m in METHODS if any(mm == m for _, mm in rep.scores)]
    # Scores.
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
        L += [f"Games without reference scores (left out of normalization and IQM): {', '.join(missing)}.", ""]
    # IQM.
    L += ["## IQM of human-normalized scores", ""]
    rows = []
    for m in methods:
        if m in rep.iqm:
            point, lo, hi, n = rep.iqm[m]
            rows.append([METHOD_LABEL[m], _f(point, 3), f"[{_f(lo, 3)}, {_f(hi, 3)}]", n, _f(PAPER_IQM[m], 2)])
    L += _table(["method", "IQM", "95% CI", "scores pooled", "paper IQM"], rows) + [""]
    game_sets = {m: sorted({g for (g, mm), v in rep.normalized.items() if mm == m and any(math.isfinite(x) for x in v)}) for m in rep.iqm}
    if len({tuple(v) for v in game_sets.values()}) > 1:
        L += ["The methods' IQMs pool different games, so they are not comparable: "
              + "; ".join(f"{METHOD_LABEL[m]}: {', '.join(v)}" for m, v in game_sets.items()) + ".", ""]
    if rep.iqm:
        L += ["![IQM](iqm.png)", ""]
    # Relative improvement.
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
    # Heterogeneity and fragments.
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
    # Sensitivity.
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
    # Figures.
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


# --------------------------------------------------------------------------------------------
# Figures
# --------------------------------------------------------------------------------------------


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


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
    plt = _plt()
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
    plt = _plt()
    fig.tight_layout()
    fig.savefig(out / name, dpi=100)
    plt.close(fig)
    rep.figures.append(name)


def make_figures(rep: Report, runs: Sequence[SeedRun], refs: dict[str, GameRef], out: Path, window: int) -> None:
    plt = _plt()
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
    if rep.iqm:
        fig, ax = plt.subplots(figsize=(5, 3))
        ms = [m for m in METHODS if m in rep.iqm]
        for i, m in enumerate(ms):
            point, lo, hi, _ = rep.iqm[m]
            ax.errorbar([point], [i], xerr=[[point - lo], [hi - point]], fmt="o", color=METHOD_COLOR[m], capsize=4, label="ours" if i == 0 else None)
            ax.plot([PAPER_IQM[m]], [i], marker="x", color="k", linestyle="none", label="paper" if i == 0 else None)
        ax.set_yticks(range(len(ms)), [METHOD_LABEL[m] for m in ms])
        ax.set_xlabel("IQM human-normalized score (95% CI)")
        ax.legend(fontsize=8)
        _save(fig, out, "iqm.png", rep)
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


# --------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ReportArgs:
    """`farc report RUNS_DIR`: report.md and PNGs from the run directories below RUNS_DIR."""

    runs_dir: Annotated[str, tyro.conf.arg(metavar="RUNS_DIR")]
    """Folder searched (recursively) for run directories."""
    out: str = ""
    """Output folder for report.md and the PNGs (default: RUNS_DIR/report)."""
    last_episodes: int = 100
    """Episodes averaged into each seed's final score."""
    bootstrap: int = 2000
    """Stratified bootstrap replicates for the IQM confidence intervals."""
    seed: int = 0
    """Seed of the bootstrap."""
    smooth: int = 10
    """Metric lines in the moving average of the curves."""
    heterogeneity: str = ""
    """`farc heterogeneity`'s table (e.g. results/heterogeneity/heterogeneity.csv; `make report` passes
    it when it exists): its values fill the heterogeneity column of games without a trajectory.npz (a
    checkpoint policy's row before a random policy's)."""


def build(args: ReportArgs) -> Report:
    root = Path(args.runs_dir)
    out = Path(args.out) if args.out else root / "report"
    out.mkdir(parents=True, exist_ok=True)
    refs = load_reference()
    runs = load_runs(root)
    rep = compute(runs, refs, last_episodes=args.last_episodes, reps=args.bootstrap, seed=args.seed,
                  heterogeneity_csv=args.heterogeneity or None)
    make_figures(rep, runs, refs, out, args.smooth)
    rep.lines = write_markdown(rep, runs, refs, root, args.last_episodes, args.bootstrap)
    (out / "report.md").write_text("\n".join(rep.lines) + "\n")
    write_scores_csv(runs, refs, out / "scores.csv", args.last_episodes)
    return rep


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


def main(argv: Sequence[str] | None = None) -> int:
    args = tyro.cli(ReportArgs, args=list(sys.argv[1:] if argv is None else argv), prog="farc report", config=(tyro.conf.PositionalRequiredArgs,))
    root = Path(args.runs_dir)
    if not root.is_dir():
        print(f"farc report: {root} is not a folder.", file=sys.stderr)
        return 2
    if not find_run_dirs(root):
        print(f"farc report: no run directories (config.json + metrics.jsonl) below {root}.", file=sys.stderr)
        return 2
    rep = build(args)
    out = Path(args.out) if args.out else root / "report"
    print(f"wrote {out / 'report.md'}, {out / 'scores.csv'} and {len(rep.figures)} figures ({', '.join(rep.figures)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
