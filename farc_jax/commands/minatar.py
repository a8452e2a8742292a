"""`farc minatar`: PPO vs RND vs FARCuriosity on MinAtar's games (gymnax), where policies learn on a CPU.

Every configuration of every game is one `farc train` run of the `minatar` preset with its seeds
packed in one process, its learning rate annealed over the run's `--steps` as PureJaxRL's is over
its own. Runs live in `<out>/<game>/runs/<label>/`; a finished run is reused, an interrupted one
resumes. After every command the results of all runs found are gathered:

* per game, in `<out>/<game>/`, what `farc minigrid-far` writes for its env (`comparison`): curves.csv, summary.csv
  and summary.md (final return per seed over the last 10% of the steps, its IQM with a 95% bootstrap
  CI, the return over training, FAR's events, P(FAR > RND) and P(FAR > PPO) over seeds), gates.csv
  and the figure `minatar.png`;
* `<out>/summary.csv`, `<out>/summary.md`: one row per game and configuration (final return IQM
  [95% CI], per seed, over training, wall time), then P(FAR > RND) and P(FAR > PPO) pooled over the
  games (rliable's probability of improvement averaged over games, seeds resampled per game);
* `<out>/minatar.png`: the return curves, one panel per game (IQM over seeds, band: the seeds' range);
* `<out>/config.json`: the arguments and every run's trainer config and wall time.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import tyro

from .. import comparison, experiment
from ..config import ConfigError, TrainConfig, override, replace
from ..experiment import COMPARED, configurations, label, ordered
from ..log import save_config
from ..presets import preset
from ..report.stats import probability_of_improvement

GAMES = ("Breakout-MinAtar", "SpaceInvaders-MinAtar")
"""The games run when `--games` is not given: the two the learning tables hold (docs/minatar.md)."""


@dataclass(frozen=True)
class MinatarArgs:
    games: tuple[str, ...] = GAMES
    """MinAtar games (gymnax ids): Asterix-MinAtar, Breakout-MinAtar, Freeway-MinAtar, SpaceInvaders-MinAtar."""
    methods: tuple[str, ...] = COMPARED
    """Methods to run (ppo, rnd, far); FAR at the preset's rho (10, the paper's)."""
    rhos: tuple[float, ...] = ()
    """More FAR runs at these fragmentation thresholds (e.g. 5)."""
    steps: int = 3_000_000
    """Env steps per seed (the learning rate anneals to 0 over them)."""
    seeds: int = 5
    """Seeds packed in one process."""
    seed: int = 0
    """Base seed."""
    set: tuple[str, ...] = ()
    """Trainer settings for every run, key=value (dotted keys of `farc train`, e.g. ppo.policy=minatar-mlp)."""
    out: str = "results/minatar"
    """Output folder."""
    restart: bool = False
    """Discard existing runs of the chosen configurations."""
    gather_only: bool = False
    """Only rewrite the curves, figures, summaries and config.json."""
    progress: bool = False
    """Draw a progress bar (set on a terminal)."""


def run_config(args: MinatarArgs, game: str, method: str, rho: float | None) -> TrainConfig:
    """The trainer config of one configuration on one game."""
    cfg = preset("minatar")
    cfg = replace(cfg, method=method, env=replace(cfg.env, game=game), ppo=replace(cfg.ppo, lr_anneal_frames=args.steps),
                  num_seeds=args.seeds, seed=args.seed, total_frames=args.steps,
                  run_dir=str(Path(args.out) / game / "runs"), name=label(method, rho))
    for key, value in experiment.parse_set(args.set):
        cfg = override(cfg, key, value)
    if rho is not None:
        cfg = replace(cfg, far=replace(cfg.far, rho=rho))
    return cfg.validate()


def pooled(per_game: dict[str, list[dict]], reps: int = 2000) -> list[dict]:
    """P(FAR configuration > other) over the games where both ran: rliable's probability of
    improvement on each game's seeds, averaged over the games, with a 95% CI (every game's seeds
    of both resampled)."""
    finals: dict[str, dict[str, list[float]]] = {}
    for game, rows in per_game.items():
        for r in rows:
            vals = [float(v) for v in r["final_return_per_seed"].split()]
            finals.setdefault(r["label"], {})[game] = [v for v in vals if math.isfinite(v)]
    out = []
    for lb in ordered(finals):
        if not lb.startswith("far"):
            continue
        for other in ("rnd", "ppo"):
            if other not in finals:
                continue
            p, games = probability_of_improvement(finals[lb], finals[other], reps=reps)
            if games:
                out.append({"label": lb, "other": other, "games": " ".join(games), "p": p.point, "low": p.low,
                            "high": p.high})
    return out


def write_overview(out: Path, per_game: dict[str, list[dict]], pools: list[dict]) -> Path:
    rows = [{"game": g, **{k: r[k] for k in ("label", "method", "rho", "seeds", "steps_per_seed", "finished",
                                              "final_return_iqm", "iqm_ci_low", "iqm_ci_high", "final_return_per_seed",
                                              "return_over_training", "p_above_rnd", "p_above_rnd_low", "p_above_rnd_high",
                                              "wall_s")}}
            for g, rs in per_game.items() for r in rs]
    with open(out / "summary.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)

    def num(v, d=2):
        return "–" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.{d}f}"

    lines = ["# PPO vs RND vs FARCuriosity on MinAtar", ""]
    for p in pools:
        ci = f"95% CI [{p['low']:.2f}, {p['high']:.2f}]" if math.isfinite(p["low"]) else "CI n/a: one seed"
        lines.append(f"- P({p['label']} > {p['other']}) pooled over {p['games']}: **{p['p']:.2f}** ({ci})")
    lines += ["", f"Final return: mean episodic return over the last {comparison.TAIL:.0%} of the steps, per seed; IQM "
              "over seeds with a 95% bootstrap CI. Over training: the return averaged over the run's metric lines "
              "(how soon it learned). P(FAR > RND): rliable's probability of improvement over seeds on that game "
              "(ties count one half). Each game's own summary.md has FAR's events and gates.", "",
              "| game | run | seeds x steps | final return IQM [95% CI] | per seed | over training | P(> RND) | wall s |",
              "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        p = r["p_above_rnd"]
        pc = "–" if not math.isfinite(p) else f"{p:.2f} [{num(r['p_above_rnd_low'])}, {num(r['p_above_rnd_high'])}]"
        per = " ".join(f"{float(v):.1f}" for v in r["final_return_per_seed"].split())
        lines.append(f"| {r['game']} | {r['label']} | {r['seeds']} x {r['steps_per_seed']:,} | {num(r['final_return_iqm'])} "
                     f"[{num(r['iqm_ci_low'])}, {num(r['iqm_ci_high'])}] | {per} | {num(r['return_over_training'])} | {pc} | "
                     f"{'' if r['wall_s'] is None else r['wall_s']} |")
    md = out / "summary.md"
    md.write_text("\n".join(lines) + "\n")
    return md


def plot(path: Path, curves: dict[str, list[dict]], smooth: int = 3) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = {"ppo": "tab:gray", "rnd": "tab:red", "far": "tab:blue"}
    others = iter(["tab:green", "tab:purple", "tab:olive", "tab:cyan"])
    fig, axes = plt.subplots(1, len(curves), figsize=(5 * len(curves), 4), squeeze=False)
    for ax, (game, rows) in zip(axes[0], curves.items()):
        for lb in ordered({r["label"] for r in rows}):
            colours.setdefault(lb, next(others, "k"))
            x, m, lo, hi = experiment.series(rows, lb, "episodic_return", smooth, by="label")
            ax.plot(x, m, color=colours[lb], label=lb)
            ax.fill_between(x, lo, hi, color=colours[lb], alpha=0.2, linewidth=0)
        ax.set(title=game, xlabel="env steps per seed", ylabel="episodic return")
        ax.grid(alpha=0.3)
        if ax.lines:
            ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def gather(args: MinatarArgs, log=print) -> dict[str, list[dict]]:
    """Every game's own outputs, then the overview, from every run under `args.out`; returns each
    game's summary rows."""
    out = Path(args.out)
    per_game, curves, info = {}, {}, {}
    for game in sorted(p.name for p in out.iterdir() if (p / "runs").is_dir()) if out.is_dir() else []:
        rows, runs = comparison.collect(out / game)
        if not rows:
            continue
        experiment.write_curves(out / game / "curves.csv", rows, comparison.CURVE_FIELDS)
        comparison.plot(out / game / "minatar.png", rows, game)
        per_game[game] = comparison.summarize(runs)
        comparison.write_summary(out / game, per_game[game], game, comparison.gate_windows(runs, (1_000_000,)))
        curves[game] = rows
        info[game] = {k: {kk: v for kk, v in r.items() if kk != "metrics"}
                      | {"trainer_config": json.loads((Path(r["run_dir"]) / "config.json").read_text())}
                      for k, r in runs.items()}
    if not per_game:
        log(f"no runs under {out}/<game>/runs yet.")
        return {}
    md = write_overview(out, per_game, pooled(per_game))
    plot(out / "minatar.png", curves)
    save_config(out, {"experiment": "PPO vs RND vs FARCuriosity on MinAtar (docs/minatar.md)",
                      "arguments": dataclasses.asdict(args), "runs": info})
    log(f"wrote {md}, {out / 'summary.csv'}, {out / 'minatar.png'}, {out / 'config.json'} and each game's folder")
    log(md.read_text())
    return per_game


def main(argv: list[str] | None = None) -> int:
    from .. import envs

    argv = sys.argv[1:] if argv is None else list(argv)
    args = tyro.cli(MinatarArgs, args=argv, prog="farc minatar", description=__doc__.split("\n\n")[0])
    if sys.stdout.isatty():
        args = dataclasses.replace(args, progress=True)
    try:
        if not args.games:
            raise ConfigError("--games needs at least one MinAtar game.")
        todo = configurations(args.methods, args.rhos)
        cfgs = [(game, name, run_config(args, game, m, rho)) for game in args.games for name, m, rho in todo]
        for game in args.games:  # every game and config checked before the first run
            envs.check(next(c for g, _, c in cfgs if g == game).env)
        if not args.gather_only:
            for game, name, cfg in cfgs:
                experiment.train_or_reuse(cfg, f"{game} {name}", args.restart, args.progress,
                                          f"{args.seeds} seeds x {args.steps:,} steps on {game}", preset_name="minatar")
        gather(args)
    except ConfigError as e:
        print(f"farc minatar: {e}", file=sys.stderr)
        return 2
    return 0


__all__ = ["GAMES", "MinatarArgs", "gather", "main", "pooled", "run_config"]
