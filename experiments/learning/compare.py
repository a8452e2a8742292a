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
* `<name>_dynamics.csv`: side, seed, step, and per iteration (farc: per line) the dynamics of
  `--kind` (`KINDS`): ppo's entropy, approx_kl, clip_frac, value_loss, policy_loss; rnd's raw
  prediction error, normalized intrinsic reward, predictor loss, both value losses, entropy,
  approx_kl and clip_frac (CleanRL's losses are its iteration's last minibatch, farc's the mean over
  every minibatch of the line's iterations);
* `<name>.md`: the table of IQMs [95% CI] every `--every` steps, the seeds each side has, and each
  dynamic's mean over seeds with the seeds' range at the same steps;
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

KINDS = {
    # kind: {dynamic: (farc's metrics key, CleanRL's iterations_s*.csv column)}
    "ppo": {"entropy": ("entropy", "entropy"), "approx_kl": ("approx_kl", "approx_kl"),
            "clip_frac": ("clip_frac", "clipfrac"), "value_loss": ("value_loss_ext", "value_loss"),
            "policy_loss": ("policy_loss", "policy_loss")},
    "rnd": {"intrinsic_error": ("intrinsic_error", "intrinsic_error"),
            "intrinsic_reward": ("intrinsic_reward", "intrinsic_reward"),
            "predictor_loss": ("predictor_loss", "predictor_loss"),
            "value_loss_ext": ("value_loss_ext", "value_loss_ext"), "value_loss_int": ("value_loss_int", "value_loss_int"),
            "entropy": ("entropy", "entropy"), "approx_kl": ("approx_kl", "approx_kl"),
            "clip_frac": ("clip_frac", "clipfrac")},
}
"""The dynamics compared, per kind of run (`--kind`): ppo_atari_envpool.py's or ppo_rnd_envpool.py's."""


def farc_games(run: Path, kind: str = "ppo") -> tuple[dict[int, list[tuple[int, float, int]]], dict[int, list[dict]]]:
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
        dyn.setdefault(s, []).append({"step": int(x["step"]), **{k: x.get(v) for k, (v, _) in KINDS[kind].items()}})
    return games, dyn


def cleanrl_games(out: Path, kind: str = "ppo") -> tuple[dict[int, list[tuple[int, float, int]]], dict[int, list[dict]]]:
    """Per finished seed (its done_s<seed>.json): (step, return, 1) of every game, each iteration's dynamics."""
    games, dyn = {}, {}
    for done in sorted(out.glob("done_s*.json")):
        s = int(json.loads(done.read_text())["seed"])
        with open(out / f"returns_s{s}.csv") as f:
            games[s] = [(int(r["global_step"]), float(r["episodic_return"]), 1) for r in csv.DictReader(f)]
        with open(out / f"iterations_s{s}.csv") as f:
            dyn[s] = [{"step": int(r["global_step"]), **{k: float(r[v]) for k, (_, v) in KINDS[kind].items()}}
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
    ap.add_argument("--kind", choices=sorted(KINDS), default="ppo",
                    help="the dynamics compared: PPO's (ppo_atari_envpool.py) or RND's too (ppo_rnd_envpool.py)")
    ap.add_argument("--out", type=Path, default=Path("docs/learning"))
    ap.add_argument("--steps", type=int, default=500_000, help="agent steps per seed compared")
    ap.add_argument("--every", type=int, default=100_000, help="table rows every this many steps")
    ap.add_argument("--window", type=int, default=50_000, help="a row's return: games ending in its last this many steps")
    ap.add_argument("--bin", type=int, default=10_000, help="the curves' CSV and figure: one point per this many steps")
    ap.add_argument("--reference", type=Path, help="an earlier <name>_returns.csv whose sides are added to the table "
                    "as 'reference <side>' rows (`make learning`: the docs' runs)")
    a = ap.parse_args(argv)
    sides = {"farc": farc_games(a.farc, a.kind), "CleanRL": cleanrl_games(a.cleanrl, a.kind)}
    dynamics = tuple(KINDS[a.kind])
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
        w.writerow(["side", "seed", "step", *dynamics])
        for side, (_, dyn) in sides.items():
            for s, rows in sorted(dyn.items()):
                for r in rows:
                    if r["step"] <= a.steps:
                        w.writerow([side, s, r["step"], *(r[k] for k in dynamics)])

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
    lines += ["", f"Dynamics: per seed, the mean of its values logged in the {a.window:,} steps up to the row's step; "
              "the mean over seeds, [lowest seed, highest seed].", "",
              "| dynamic | side | " + " | ".join(f"{e // 1000}k" for e in ends) + " |",
              "|---|---|" + "---|" * len(ends)]
    for key in dynamics:
        for side, (_, dyn) in sides.items():
            cells = [dynamics_cell([window_mean(rows, key, e, a.window) for rows in dyn.values()]) for e in ends]
            lines.append(f"| {key} | {side} | " + " | ".join(cells) + " |")
    (a.out / f"{a.name}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    plot(a, sides, last, dynamics)
    return 0


def window_mean(rows: list[dict], key: str, end: int, window: int) -> float:
    """The mean of a seed's `key` over its lines in (end - window, end]; NaN where it has none."""
    vals = [r[key] for r in rows if end - window < r["step"] <= end and r[key] is not None]
    return sum(vals) / len(vals) if vals else math.nan


def dynamics_cell(per_seed: list[float]) -> str:
    """'mean [lowest, highest]' over the seeds with a value, 3 significant digits."""
    vals = [v for v in per_seed if not math.isnan(v)]
    if not vals:
        return "-"
    return f"{np.mean(vals):.3g} [{min(vals):.3g}, {max(vals):.3g}]"


def plot(a, sides, last, dynamics) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = {"farc": "tab:blue", "CleanRL": "tab:orange"}
    nrows = math.ceil((1 + len(dynamics)) / 3)
    fig, axes = plt.subplots(nrows, 3, figsize=(15, 4 * nrows))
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
    for ax, key in zip(axes.flat[1:], dynamics):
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
