"""`farc minigrid`: count-based exploration with decaying counts on MiniGrid MultiRoom (paper Fig. 3).

One configuration is one `farc train` run of the `minigrid` preset with its seeds packed in one process,
on the JAX MultiRoom with MiniGrid's level generator (`--backend jax`, the default) or on envpool's
MultiRoom (`--backend envpool`, whose generator makes many unsolvable levels, docs/minigrid.md):
PPO with the intrinsic reward 1/sqrt(N(o)) of decaying visit counts (`--gamma 0.999 | 0.9995 | 1`) or
plain PPO (`--gamma ppo`). `--fig3` runs all four. Runs live in `<out>/runs/<label>/` (metrics.jsonl,
config.json, checkpoints); a finished run is reused, an interrupted one resumes. After every command
the results of all runs found under `<out>/runs/` are gathered into

* `<out>/curves.csv`: gamma,seed,step,episodic_return,first_obs_intrinsic (one row per metric line);
* `<out>/fig3.png`: intrinsic reward of the first observation of each episode, and the extrinsic
  return, over training (mean over seeds, the band spans the seeds), with the shortest-path return
  of the backend's levels as the ceiling any policy can reach;
* `<out>/config.json`: the experiment's settings, the ceiling, and every run's wall time.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import tyro

from ..config import ConfigError, TrainConfig, override, replace, to_dict
from ..presets import preset
from ..experiment import parse_set, series, tail_returns, train_or_reuse, write_curves
from ..log import read_jsonl, save_config

FIG3_GAMMAS = ("0.999", "0.9995", "1.0", "ppo")
"""The paper's configurations, in plot order."""
RUN_ORDER = ("1.0", "0.999", "0.9995", "ppo")
"""`--fig3` trains them in this order (no forgetting first, then the strongest decay)."""


def label(gamma: str) -> str:
    """Run folder name of a configuration."""
    return "ppo" if gamma == "ppo" else f"count_g{gamma}"


def parse_gamma(text: str) -> str:
    """'ppo' or a decay in (0, 1], normalized ('1' -> '1.0')."""
    if text.lower() == "ppo":
        return "ppo"
    try:
        g = float(text)
    except ValueError:
        raise ConfigError(f"--gamma must be a number in (0, 1] or 'ppo', got {text!r}.") from None
    if not 0.0 < g <= 1.0:
        raise ConfigError(f"--gamma must be in (0, 1] or 'ppo', got {text}.")
    return repr(g)


def run_config(args: MinigridArgs, gamma: str) -> TrainConfig:
    """The trainer config of one configuration (`--set` applied last)."""
    cfg = preset(args.preset)
    cfg = replace(
        cfg,
        method="ppo" if gamma == "ppo" else "count",
        env=replace(cfg.env, game=args.env_id, num_envs=args.num_envs or cfg.env.num_envs,
                    minigrid_backend=args.backend, num_levels=args.levels),
        count=cfg.count if gamma == "ppo" else replace(cfg.count, gamma=float(gamma)),
        num_seeds=args.seeds,
        seed=args.seed,
        total_frames=args.steps,
        run_dir=str(Path(args.out) / "runs"),
        name=label(gamma),
    )
    for key, value in parse_set(args.set):
        cfg = override(cfg, key, value)
    return cfg.validate()


def run_one(args: MinigridArgs, gamma: str, log=print) -> Path:
    """Train one configuration (or reuse / resume it); returns its run directory."""
    return train_or_reuse(run_config(args, gamma), label(gamma), args.restart, args.progress,
                          f"{args.seeds} seeds x {args.steps:,} steps on {args.env_id}", log)


# ----------------------------------------------------------------------------------------------
# Gathering results
# ----------------------------------------------------------------------------------------------

CURVE_FIELDS = ("gamma", "seed", "step", "episodic_return", "first_obs_intrinsic")


def collect(out: Path) -> tuple[list[dict], dict]:
    """Rows of curves.csv and per-run info from every run under `out/runs/` (known labels only)."""
    rows, runs = [], {}
    for gamma in FIG3_GAMMAS + tuple(_other_gammas(out)):
        run_dir = out / "runs" / label(gamma)
        if not (run_dir / "metrics.jsonl").exists() or gamma in runs:
            continue
        done = run_dir / "done.json"
        info = json.loads(done.read_text()) if done.exists() else {}
        runs[gamma] = {"run_dir": str(run_dir), "finished": done.exists(), "wall_s": info.get("wall_s"),
                       "steps": info.get("step")}
        for r in read_jsonl(run_dir / "metrics.jsonl"):
            rows.append({"gamma": gamma, "seed": r["seed"], "step": r["step"], "episodic_return": r["episodic_return"],
                         "first_obs_intrinsic": r["first_obs_intrinsic"]})
    return rows, runs


def _other_gammas(out: Path) -> list[str]:
    """Decays run besides the paper's (folders count_g<gamma>)."""
    found = []
    for p in sorted((out / "runs").glob("count_g*")):
        g = p.name[len("count_g"):]
        if g not in FIG3_GAMMAS:
            found.append(g)
    return found


def plot_fig3(path: Path, rows: list[dict], ceiling: float | None, env_id: str, smooth: int = 5) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    gammas = [g for g in FIG3_GAMMAS if any(r["gamma"] == g for r in rows)]
    gammas += sorted({r["gamma"] for r in rows} - set(gammas))
    colors = {"0.999": "tab:red", "0.9995": "tab:orange", "1.0": "tab:blue", "ppo": "tab:gray"}
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for g in gammas:
        name = "PPO (no counts)" if g == "ppo" else f"counts, gamma = {g}"
        c = colors.get(g)
        for ax, key in zip(axes, ("first_obs_intrinsic", "episodic_return")):
            if key == "first_obs_intrinsic" and g == "ppo":
                continue
            x, m, lo, hi = series(rows, g, key, smooth)
            ax.plot(x, m, color=c, label=name)
            ax.fill_between(x, lo, hi, color=c, alpha=0.2, linewidth=0)
    axes[0].set_title("intrinsic reward of the first observation")
    axes[0].set_ylabel("1 / sqrt(N(o_0))")
    axes[0].set_yscale("log")
    axes[1].set_title(f"extrinsic return, {env_id}")
    axes[1].set_ylabel("episodic return")
    if ceiling is not None:
        axes[1].axhline(ceiling, color="k", linestyle=":", label=f"shortest-path return ({ceiling:.2f})")
    for ax in axes:
        ax.set_xlabel("env steps per seed")
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=8)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def ceiling(args: MinigridArgs, num_levels: int = 500) -> float:
    """Mean shortest-path return over `num_levels` levels of the chosen backend: the best any policy
    can average (envpool's unsolvable levels count 0)."""
    if args.backend == "jax":
        from ..envs import multiroom

        bank = multiroom.make_bank(args.env_id, min(num_levels, args.levels), args.seed)
        return multiroom.oracle_return(bank, num_levels)
    from ..envs import envpool_minigrid as mg

    return mg.oracle_return(args.env_id, num_levels=num_levels, seed=args.seed)


def gather(args: MinigridArgs, log=print) -> None:
    """Write curves.csv, fig3.png and config.json from every run under `args.out`."""
    out = Path(args.out)
    rows, runs = collect(out)
    if not rows:
        log(f"no runs under {out / 'runs'} yet.")
        return
    write_curves(out / "curves.csv", rows, CURVE_FIELDS)
    top = ceiling(args) if args.ceiling else None
    example = run_config(args, "1.0")
    where = f"{args.backend}, {example.env.num_levels:,} levels" if args.backend == "jax" else args.backend
    plot_fig3(out / "fig3.png", rows, top, f"{args.env_id} ({where})")
    save_config(out, {
        "experiment": "paper Sec. 3.4 / Fig. 3: decaying visit counts on MiniGrid MultiRoom",
        "env_id": args.env_id, "backend": args.backend, "num_levels": args.levels if args.backend == "jax" else None,
        "steps_per_seed": args.steps, "seeds": args.seeds, "base_seed": args.seed,
        "preset": args.preset, "set": list(args.set), "num_envs": example.env.num_envs, "gamma_unit": "one training iteration (rollout + PPO update)",
        "shortest_path_return": top, "trainer_config_gamma_1": to_dict(example), "runs": runs,
    })
    log(f"wrote {out / 'curves.csv'}, {out / 'fig3.png'}, {out / 'config.json'}")
    for g, info in runs.items():
        last = _last_quarter(rows, g)
        wall = f"{info['wall_s']:.0f} s" if info["wall_s"] else "unfinished"
        log(f"  {label(g):<16} {wall:>10}  return over the last quarter {last['ret']:.3f}  "
            f"first-obs intrinsic {last['first']:.4f}")


def _last_quarter(rows: list[dict], gamma: str) -> dict:
    mine = [r for r in rows if r["gamma"] == gamma]
    top = max(r["step"] for r in mine)
    late = [r for r in mine if r["step"] > 0.75 * top]

    def mean(key):
        v = [r[key] for r in late if r[key] is not None]
        return float(np.mean(v)) if v else math.nan

    return {"ret": mean("episodic_return"), "first": mean("first_obs_intrinsic")}


# ----------------------------------------------------------------------------------------------
# A search over configurations (experiments/sweeps/minigrid_search.toml)
# ----------------------------------------------------------------------------------------------

SEARCH_KNOBS = ("method", "ppo.policy", "ppo.hidden", "env.num_envs", "env.num_levels", "rollout_len", "ppo.lr",
                "ppo.clip_eps", "ppo.ent_coef", "ppo.vf_coef", "ppo.max_grad_norm", "ppo.ext_adv_coef",
                "ppo.int_adv_coef", "ppo.int_episodic", "count.gamma")
"""The settings a search varies, shown per configuration in search.csv / search.md."""
SEARCH_TAIL = 0.1
"""The score of a configuration: mean episodic return over the last 10% of its steps."""


def _knob(cfg: dict, dotted: str):
    for part in dotted.split("."):
        cfg = cfg[part]
    return cfg


def search_row(run_dir: Path, tail: float = SEARCH_TAIL) -> dict | None:
    """One configuration's settings and returns (per seed and mean) from its run directory (None
    before its first metric line).

    `return_tail`: episodic return averaged over the episodes that ended in the last `tail` of the
    steps, per seed, then over seeds. `goal_return_sum`: every episode's return summed (about the
    number of goals reached, each worth 0.1-1)."""
    cfg = json.loads((run_dir / "config.json").read_text())
    rows = read_jsonl(run_dir / "metrics.jsonl")
    if not rows:
        return None  # started, no metric line yet
    top = max(r["step"] for r in rows)
    seeds = sorted({r["seed"] for r in rows})
    tail_ret, total = tail_returns(rows, tail)
    done = run_dir / "done.json"
    row = {"name": run_dir.name}
    row.update({k: _knob(cfg, k) for k in SEARCH_KNOBS})
    row.update({
        "steps_per_seed": top, "seeds": len(seeds), "finished": done.exists(),
        "wall_s": round(json.loads(done.read_text())["wall_s"]) if done.exists() else None,
        "return_tail": float(np.mean(tail_ret)),
        "return_tail_per_seed": " ".join(f"{v:.4f}" for v in tail_ret),
        "goal_return_sum_per_seed": " ".join(f"{v:.1f}" for v in total),
    })
    return row


def write_search_table(folder: Path) -> Path:
    """search.csv and search.md for every run directory under `folder`; returns the .md path."""
    dirs = sorted(p for p in folder.iterdir() if (p / "metrics.jsonl").exists() and (p / "config.json").exists())
    if not dirs:
        raise ConfigError(f"no run directories with metrics.jsonl under {folder}.")
    rows = [r for r in map(search_row, dirs) if r is not None]
    if not rows:
        raise ConfigError(f"no run under {folder} has written a metric line yet.")
    rows.sort(key=lambda r: -r["return_tail"] if math.isfinite(r["return_tail"]) else math.inf)
    fields = list(rows[0])
    with open(folder / "search.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        w.writerows(rows)
    cols = ["name"] + [k for k in SEARCH_KNOBS if len({str(r[k]) for r in rows}) > 1] + [
        "steps_per_seed", "seeds", "finished", "wall_s", "return_tail", "return_tail_per_seed", "goal_return_sum_per_seed"]
    same = {k: rows[0][k] for k in SEARCH_KNOBS if len({str(r[k]) for r in rows}) == 1}
    lines = [f"# Search: {folder}", "",
             f"Score: mean episodic return over the last {SEARCH_TAIL:.0%} of each run's steps, per seed, then over seeds.",
             "Settings every configuration shares: " + ", ".join(f"{k} = {v}" for k, v in same.items()), "",
             "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        cells = [f"{r[c]:.4f}" if c == "return_tail" else ("" if r[c] is None else str(r[c])) for c in cols]
        lines.append("| " + " | ".join(cells) + " |")
    md = folder / "search.md"
    md.write_text("\n".join(lines) + "\n")
    return md


# ----------------------------------------------------------------------------------------------
# Command line
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MinigridArgs:
    gamma: str = "0.9995"
    """Count decay per iteration in (0, 1], or 'ppo' for plain PPO."""
    fig3: bool = False
    """Run gamma 1.0, 0.999, 0.9995 and plain PPO (the paper's Fig. 3)."""
    steps: int = 10_000_000
    """Env steps per seed."""
    seeds: int = 3
    """Seeds packed in one process."""
    seed: int = 0
    """Base seed."""
    preset: Literal["minigrid", "minigrid-paper"] = "minigrid"
    """Trainer preset: `minigrid` (MLP policy, tuned PPO) or `minigrid-paper` (the main experiments'
    PPO settings with a conv + LSTM policy, 32 envs; docs/minigrid.md)."""
    num_envs: int = 0
    """Envs per seed (0: the preset's, 16 for minigrid and 32 for minigrid-paper)."""
    env_id: str = "MiniGrid-MultiRoom-N6-v0"
    """MiniGrid MultiRoom id."""
    backend: Literal["jax", "envpool"] = "jax"
    """jax: MultiRoom in JAX on MiniGrid's own levels; envpool: envpool's MultiRoom."""
    levels: int = 20_000
    """jax backend: levels in the bank."""
    out: str = "results/minigrid"
    """Output folder."""
    restart: bool = False
    """Discard existing runs of the chosen configurations."""
    gather_only: bool = False
    """Only rewrite curves.csv, fig3.png and config.json."""
    ceiling: bool = True
    """Compute and draw the shortest-path return of the backend's levels."""
    progress: bool = False
    """Draw a progress bar (set on a terminal)."""
    set: tuple[str, ...] = ()
    """Trainer settings for every configuration, as key=value, applied last (dotted keys of `farc
    train`, e.g. ppo.ent_coef=0.001)."""
    search_table: str = ""
    """Train nothing: summarize the run directories under this folder (a search, e.g.
    runs/minigrid_search) into its search.csv and search.md."""


def main(argv: list[str] | None = None) -> int:
    from .. import envs

    argv = sys.argv[1:] if argv is None else list(argv)
    args = tyro.cli(MinigridArgs, args=argv, prog="farc minigrid", description=__doc__.split("\n\n")[0])
    if sys.stdout.isatty():
        args = dataclasses.replace(args, progress=True)
    try:
        if args.search_table:
            table = write_search_table(Path(args.search_table))
            print(table.read_text())
            return 0
        envs.check(run_config(args, "ppo").env)
        gammas = list(RUN_ORDER) if args.fig3 else [parse_gamma(args.gamma)]
        for g in gammas:
            run_config(args, g)  # every config is checked before the first run starts
        if not args.gather_only:
            for g in gammas:
                run_one(args, g)
        gather(args)
    except ConfigError as e:
        print(f"farc minigrid: {e}", file=sys.stderr)
        return 2
    return 0


__all__ = ["FIG3_GAMMAS", "MinigridArgs", "collect", "gather", "label", "main", "parse_gamma", "plot_fig3", "run_config",
           "run_one", "search_row", "write_search_table"]
