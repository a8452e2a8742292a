"""farc's learning beside CleanRL's at equal agent steps (docs/learning.md): returns and dynamics.

    python experiments/learning/compare.py --farc runs/learning/breakout_farc_ppo \\
        --cleanrl runs/learning/cleanrl_ppo --name breakout_ppo --out docs/learning

Reads farc's run directory or its metrics file, plain or gzipped (`metrics.jsonl`: one line per seed every `log_every` calls, the mean
return of the games finished since the line before and their count) and CleanRL's per-seed files
(`experiments/learning/cleanrl_learning.py`: every finished game's return; each iteration's losses).
A game's return is its whole score (all lives, unclipped) on both sides.

Per seed, the return at step s is the mean over the games that ended in the window (s - window, s]
(farc's lines weighted by their game counts); across seeds the IQM with a stratified-bootstrap 95%
CI (rliable, `farc_jax.report.stats.aggregates`). Writes, under `--out`:

* `<name>_returns.csv`: side, seed, step (the window's end), return, games: every `--bin` steps;
* `<name>_dynamics.csv`: side, seed, step, and per iteration (farc: per line) entropy, approx_kl,
  clip_frac, value_loss, policy_loss (CleanRL's are its iteration's last minibatch, farc's the mean
  over every minibatch of the line's iterations);
* `<name>.md`: the table of IQMs [95% CI] every `--every` steps and over the last window, and
  the seeds each side has;
* `<name>.png`: the return curves (each seed thin, the IQM thick) and the dynamics side by side.
"""

from __future__ import annotations

import argparse
import csv
import gzip
import json
import math
from pathlib import Path

import numpy as np

from farc_jax.report import stats

DYNAMICS = ("entropy", "approx_kl", "clip_frac", "value_loss", "policy_loss")
FARC_KEYS = {"entropy": "entropy", "approx_kl": "approx_kl", "clip_frac": "clip_frac", "value_loss": "value_loss_ext",
             "policy_loss": "policy_loss"}
CLEANRL_KEYS = {"entropy": "entropy", "approx_kl": "approx_kl", "clip_frac": "clipfrac", "value_loss": "value_loss",
                "policy_loss": "policy_loss"}


def farc_games(run: Path) -> tuple[dict[int, list[tuple[int, float, int]]], dict[int, list[dict]]]:
    """Per seed: (step, mean return, games) of each line with games, and each line's dynamics. `run` is
    a run directory or its metrics file (docs/learning keeps it gzipped: `*_metrics.jsonl.gz`)."""
    games, dyn = {}, {}
    path = run / "metrics.jsonl" if run.is_dir() else run
    text = gzip.decompress(path.read_bytes()).decode() if path.suffix == ".gz" else path.read_text()
    for line in text.splitlines():
        if not line.strip():
            continue
        x = json.loads(line)
        s = int(x["seed"])
        n = int(x.get("episodes") or 0)
        if n and x.get("episodic_return") is not None:
            games.setdefault(s, []).append((int(x["step"]), float(x["episodic_return"]), n))
        dyn.setdefault(s, []).append({"step": int(x["step"]), **{k: x.get(v) for k, v in FARC_KEYS.items()}})
    return games, dyn


def cleanrl_games(out: Path) -> tuple[dict[int, list[tuple[int, float, int]]], dict[int, list[dict]]]:
    """Per finished seed (its done_s<seed>.json): (step, return, 1) of every game, each iteration's dynamics."""
    games, dyn = {}, {}
    for done in sorted(out.glob("done_s*.json")):
        s = int(json.loads(done.read_text())["seed"])
        with open(out / f"returns_s{s}.csv") as f:
            games[s] = [(int(r["global_step"]), float(r["episodic_return"]), 1) for r in csv.DictReader(f)]
        with open(out / f"iterations_s{s}.csv") as f:
            dyn[s] = [{"step": int(r["global_step"]), **{k: float(r[v]) for k, v in CLEANRL_KEYS.items()}}
                      for r in csv.DictReader(f)]
    return games, dyn


def window_return(games: list[tuple[int, float, int]], end: int, window: int, last: int) -> tuple[float, int]:
    """The game-weighted mean return of the games that ended in (end - window, end], and their count;
    NaN past `last`, the seed's last step logged (a run still going has no figure there yet)."""
    if end > last:
        return math.nan, 0
    sel = [(r, n) for st, r, n in games if end - window < st <= end]
    total = sum(n for _, n in sel)
    return (sum(r * n for r, n in sel) / total if total else math.nan), total


def iqm(values: list[float], reps: int = 2000) -> stats.Estimate:
    vals = [v for v in values if not math.isnan(v)]
    if not vals:
        return stats.NO_ESTIMATE
    return stats.aggregates({"game": vals}, ("iqm",), reps=reps)["iqm"]


def fmt(e: stats.Estimate) -> str:
    if math.isnan(e.point):
        return "-"
    return f"{e.point:.1f}" + (f" [{e.low:.1f}, {e.high:.1f}]" if e.has_ci else "")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--farc", type=Path, required=True, help="farc's run directory (seeds packed), or its metrics.jsonl[.gz]")
    ap.add_argument("--cleanrl", type=Path, required=True, help="cleanrl_learning.py's --out")
    ap.add_argument("--name", default="breakout_ppo")
    ap.add_argument("--out", type=Path, default=Path("docs/learning"))
    ap.add_argument("--steps", type=int, default=500_000, help="agent steps per seed compared")
    ap.add_argument("--every", type=int, default=100_000, help="table rows every this many steps")
    ap.add_argument("--window", type=int, default=50_000, help="a row's return: games ending in its last this many steps")
    ap.add_argument("--bin", type=int, default=10_000, help="the curves' CSV and figure: one point per this many steps")
    ap.add_argument("--reference", type=Path, help="an earlier <name>_returns.csv whose sides are added to the table "
                    "as 'reference <side>' rows (`make learning`: the docs' runs)")
    a = ap.parse_args(argv)
    sides = {"farc": farc_games(a.farc), "CleanRL": cleanrl_games(a.cleanrl)}
    last = {side: {s: max(r["step"] for r in rows) for s, rows in dyn.items()} for side, (_, dyn) in sides.items()}
    a.out.mkdir(parents=True, exist_ok=True)

    with open(a.out / f"{a.name}_returns.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["side", "seed", "step", "return", "games"])
        for side, (games, _) in sides.items():
            for s, g in sorted(games.items()):
                for end in range(a.bin, a.steps + 1, a.bin):
                    r, n = window_return(g, end, a.window, last[side][s])
                    w.writerow([side, s, end, "" if math.isnan(r) else round(r, 3), n])
    with open(a.out / f"{a.name}_dynamics.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["side", "seed", "step", *DYNAMICS])
        for side, (_, dyn) in sides.items():
            for s, rows in sorted(dyn.items()):
                for r in rows:
                    if r["step"] <= a.steps:
                        w.writerow([side, s, r["step"], *(r[k] for k in DYNAMICS)])

    ends = list(range(a.every, a.steps + 1, a.every))
    lines = [f"# {a.name}: farc against CleanRL at equal agent steps", "",
             f"Return: per seed, the mean of the games (all lives, unclipped) that ended in the {a.window:,} steps up to "
             "the row's step; then the IQM over seeds with a stratified-bootstrap 95% CI (rliable).", "",
             "| side | seeds | " + " | ".join(f"{e // 1000}k" for e in ends) + " |",
             "|---|---|" + "---|" * len(ends)]
    for side, (games, _) in sides.items():
        cells = [fmt(iqm([window_return(g, e, a.window, last[side][s])[0] for s, g in games.items()])) for e in ends]
        lines.append(f"| {side} | {', '.join(map(str, sorted(games))) or 'none yet'} | " + " | ".join(cells) + " |")
    if a.reference:
        ref: dict[str, dict[int, dict[int, float]]] = {}
        with open(a.reference) as f:
            for r in csv.DictReader(f):
                if r["return"] != "":
                    ref.setdefault(r["side"], {}).setdefault(int(r["seed"]), {})[int(r["step"])] = float(r["return"])
        for side, seeds in ref.items():
            cells = [fmt(iqm([by_step.get(e, math.nan) for by_step in seeds.values()])) for e in ends]
            lines.append(f"| reference {side} | {', '.join(map(str, sorted(seeds)))} | " + " | ".join(cells) + " |")
    (a.out / f"{a.name}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    plot(a, sides, last)
    return 0


def plot(a, sides, last) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = {"farc": "tab:blue", "CleanRL": "tab:orange"}
    fig, axes = plt.subplots(2, 3, figsize=(15, 8))
    ax = axes[0, 0]
    ends = np.arange(a.bin, a.steps + 1, a.bin)
    for side, (games, _) in sides.items():
        per_seed = []
        for s, g in sorted(games.items()):
            ys = [window_return(g, e, a.window, last[side][s])[0] for e in ends]
            per_seed.append(ys)
            ax.plot(ends, ys, color=colours[side], alpha=0.3, lw=0.8)
        if per_seed:
            mid = [iqm([ps[i] for ps in per_seed], reps=0).point for i in range(len(ends))]
            ax.plot(ends, mid, color=colours[side], lw=2, label=f"{side} ({len(per_seed)} seeds, IQM)")
    ax.set(title=f"return (games ending in the last {a.window // 1000}k steps)", xlabel="agent steps per seed")
    ax.legend()
    for ax, key in zip(axes.flat[1:], DYNAMICS):
        for side, (_, dyn) in sides.items():
            for s, rows in sorted(dyn.items()):
                xs = [r["step"] for r in rows if r["step"] <= a.steps and r[key] is not None]
                ys = [r[key] for r in rows if r["step"] <= a.steps and r[key] is not None]
                if len(ys) > 20:  # CleanRL's per-iteration values, smoothed over 10 iterations
                    k = 10
                    ys = np.convolve(ys, np.ones(k) / k, mode="valid")
                    xs = xs[k - 1:]
                ax.plot(xs, ys, color=colours[side], alpha=0.6, lw=0.8)
        ax.set(title=key, xlabel="agent steps per seed")
    fig.tight_layout()
    fig.savefig(a.out / f"{a.name}.png", dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
