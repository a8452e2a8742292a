"""The phase-shift benchmark's library side (`farc shift` is its command): each suite's defaults and
the trainer config of each configuration (`ShiftArgs`, `resolved`, `run_config`), and the analysis
of its runs (`gather`): the runs found under an output folder (`collect`), their curves, the
per-seed summaries (forgetting, reward on return, spike, regain, FAR's events and routing, the
exploration frontier) with IQMs, bootstrap CIs and P(FAR's forgetting < RND's) (`summarize`,
`write_summary`), and the figure (`plot`). What the numbers mean: docs/shift.md.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from . import experiment, shift
from .config import TrainConfig, from_dict, override, replace
from .presets import preset
from .experiment import configurations, label, ordered  # the same runs as farc minigrid-far: ppo, rnd, far, far_rho<r>
from .log import read_jsonl, save_config
from .report.stats import aggregates, probability_of_improvement

SUITE_DEFAULTS = {
    "minigrid": {"game": "MiniGrid-MultiRoom-N4-S5-v0", "phases": ("A:1M", "B:500k", "A:500k"), "b": ("floor_colour=blue",),
                 "methods": ("ppo", "rnd", "far"), "rhos": (5.0,), "seeds": 5, "probe_size": 2048, "probe_every": 1, "window": 100_000},
    "atari": {"game": "Riverraid", "phases": ("A:150k", "B:150k", "A:150k"), "b": ("game=Jamesbond",),
              "methods": ("rnd", "far"), "rhos": (), "seeds": 1, "probe_size": 1024, "probe_every": 8, "window": 8_192},
    "minatar": {"game": "Breakout-MinAtar", "phases": ("A:1M", "B:1M", "A:1M"), "b": ("game=SpaceInvaders-MinAtar",),
                "methods": ("rnd", "far"), "rhos": (5.0,), "seeds": 5, "probe_size": 2048, "probe_every": 1,
                "window": 100_000},
}
"""What an empty argument means, per suite (docs/shift.md says why)."""
TAIL = 0.1
"""A phase's final return: the mean over its last 10% of metric lines."""


@dataclass(frozen=True)
class ShiftArgs:
    suite: Literal["minigrid", "atari", "minatar"] = "minigrid"
    """MiniGrid MultiRoom (the main result), Atari (two games alternating) or MinAtar (two games
    alternating, where the policy learns on a CPU)."""
    phases: tuple[str, ...] = ()
    """Schedule, NAME:LENGTH in frames per seed (MiniGrid, MinAtar: steps); empty: A:1M B:500k A:500k
    (MiniGrid), A:150k B:150k A:150k (Atari), A:1M B:1M A:1M (MinAtar)."""
    b: tuple[str, ...] = ()
    """Phase B as env changes FIELD=VALUE; empty: floor_colour=blue (MiniGrid), game=Jamesbond (Atari),
    game=SpaceInvaders-MinAtar (MinAtar)."""
    game: str = ""
    """Phase A's env: empty: MiniGrid-MultiRoom-N4-S5-v0 (MiniGrid), Riverraid (Atari), Breakout-MinAtar
    (MinAtar)."""
    methods: tuple[str, ...] = ()
    """ppo, rnd, far (FAR at the preset's rho 10); empty: ppo rnd far (MiniGrid), rnd far (Atari, MinAtar)."""
    rhos: tuple[float, ...] = (-1.0,)
    """More FAR runs at these thresholds; the default -1 means the suite's (MiniGrid, MinAtar: 5; Atari: none)."""
    seeds: int = 0
    """Seeds packed in one process; 0: 5 (MiniGrid, MinAtar), 1 (Atari)."""
    seed: int = 0
    """Base seed."""
    probe_size: int = 0
    """Observations per probe set and seed; 0: 2048 (MiniGrid, MinAtar), 1024 (Atari)."""
    probe_every: int = 0
    """Metric lines between probe evaluations (a phase's last line always has one); 0: 1 (MiniGrid,
    MinAtar), 8 (Atari, whose conv predictors make an evaluation cost about an iteration)."""
    window: int = 0
    """Steps after a switch in which FAR's fragmentations and recalls are counted (and the rollouts'
    intrinsic reward compared); 0: 100k (MiniGrid, MinAtar), 8,192 (Atari: 4 metric lines; its phases
    are 37,500 steps)."""
    levels: int = 20_000
    """MiniGrid: levels in the JAX MultiRoom's bank."""
    set: tuple[str, ...] = ()
    """Trainer settings for every run, key=value (dotted keys of `farc train`, e.g. ppo.ent_coef=0.001)."""
    out: str = ""
    """Output folder; empty: results/shift/<suite>."""
    restart: bool = False
    """Discard existing runs of the chosen configurations."""
    gather_only: bool = False
    """Only rewrite curves.csv, the figure, summary.* and config.json."""
    progress: bool = False
    """Draw a progress bar (set on a terminal)."""


def resolved(args: ShiftArgs) -> ShiftArgs:
    """The arguments with every empty one replaced by its suite's default."""
    d = SUITE_DEFAULTS[args.suite]
    return dataclasses.replace(
        args, phases=args.phases or d["phases"], b=args.b or d["b"], game=args.game or d["game"],
        methods=args.methods or d["methods"], rhos=d["rhos"] if args.rhos == (-1.0,) else args.rhos,
        seeds=args.seeds or d["seeds"], out=args.out or f"results/shift/{args.suite}",
        probe_size=args.probe_size or d["probe_size"], probe_every=args.probe_every or d["probe_every"],
        window=args.window or d["window"])


def minatar_config(args: ShiftArgs) -> TrainConfig:
    """The MinAtar suite's base config: the `minatar` preset on phase A's game with all 6 of MinAtar's
    actions (two games' minimal sets differ), every game of the schedule padded with zero channels
    to the largest one's channel count (Breakout 4 and SpaceInvaders 6: 6, Breakout's last two
    channels zero; `env.minatar_channels`), and a constant learning rate: the preset anneals it to 0
    over its run, which would give A2 a smaller step than A1 had and confound what forgetting costs
    with the schedule (docs/minatar.md)."""
    from .envs.minatar import check_game, game_channels

    games = [args.game] + [v for k, _, v in (item.partition("=") for item in args.b) if k.removeprefix("env.") == "game"]
    for g in games:
        check_game(g)
    cfg = preset("minatar")
    channels = max(game_channels(g) for g in games) if len(set(games)) > 1 else 0
    return replace(cfg, env=replace(cfg.env, game=args.game, full_action_space=True, minatar_channels=channels),
                   ppo=replace(cfg.ppo, lr_anneal_frames=0))


def run_config(args: ShiftArgs, method: str, rho: float | None) -> TrainConfig:
    """The trainer config of one configuration (args resolved)."""
    if args.suite == "minigrid":
        cfg = preset("minigrid")
        cfg = replace(cfg, env=replace(cfg.env, game=args.game, minigrid_backend="jax", num_levels=args.levels),
                      ppo=replace(cfg.ppo, int_adv_coef=1.0))
    elif args.suite == "minatar":
        cfg = minatar_config(args)
    else:
        cfg = preset("small")
        cfg = replace(cfg, env=replace(cfg.env, game=args.game, full_action_space=True), checkpoint_every=25)
    cfg = replace(cfg, method=method, num_seeds=args.seeds, seed=args.seed, run_dir=str(Path(args.out) / "runs"),
                  name=label(method, rho),
                  shift=replace(cfg.shift, phases=tuple(args.phases), b=tuple(args.b), probe_size=args.probe_size,
                                      probe_every=args.probe_every))
    for key, value in experiment.parse_set(args.set):
        cfg = override(cfg, key, value)
    if rho is not None:
        cfg = replace(cfg, far=replace(cfg.far, rho=rho))
    shift.parse_phases(cfg.shift.phases)  # the schedule's own errors before the frame count's
    cfg = replace(cfg, total_frames=shift.schedule_frames(cfg))
    return cfg.validate()


# ----------------------------------------------------------------------------------------------
# Gathering results
# ----------------------------------------------------------------------------------------------

BASE_FIELDS = ("label", "method", "rho", "seed", "step", "phase", "episodic_return", "intrinsic_reward",
               "fragmentations", "recalls", "n_modules", "joins", "frag_tested", "frag_fired", "frag_cos_blocked",
               "frag_stat_max", "rooms_reached", "cells_visited")


def collect(out: Path) -> dict:
    """Per run folder under `out/runs/`: its method, rho, config, schedule, wall time and metric lines."""
    runs = {}
    folder = out / "runs"
    if not folder.is_dir():
        return runs
    for run_dir in sorted(folder.iterdir()):
        if not (run_dir / "metrics.jsonl").exists() or not (run_dir / "config.json").exists():
            continue
        raw = json.loads((run_dir / "config.json").read_text())
        raw.pop("preset", None)
        cfg = from_dict(TrainConfig, raw)
        metrics = read_jsonl(run_dir / "metrics.jsonl")
        if not metrics or not cfg.shift.phases:
            continue
        done = run_dir / "done.json"
        info = json.loads(done.read_text()) if done.exists() else {}
        runs[run_dir.name] = {"run_dir": str(run_dir), "method": cfg.method,
                              "rho": cfg.far.rho if cfg.method == "far" else None, "finished": done.exists(),
                              "wall_s": info.get("wall_s"), "phases": shift.schedule(cfg), "metrics": metrics}
    return runs


def _mean(values) -> float:
    v = [float(x) for x in values if x is not None and math.isfinite(float(x))]
    return float(np.mean(v)) if v else math.nan


def _at(rows: list[dict], step: int, key: str):
    """`key` of the row logged at `step` (None if absent)."""
    return next((r.get(key) for r in rows if r["step"] == step), None)


def _ratio(a, b) -> float:
    return float(a) / float(b) if a is not None and b not in (None, 0) else math.nan


def return_phase(phases: list[shift.Phase]) -> tuple[shift.Phase, shift.Phase, shift.Phase] | None:
    """(the first phase that repeats an earlier one's name, that earlier phase, the phase before the
    return): A2, A1, B1 in A -> B -> A; None without a return."""
    for i, p in enumerate(phases):
        for q in phases[:i]:
            if q.name == p.name:
                return p, q, phases[i - 1]
    return None


def regain_steps(rows: list[dict], phase: shift.Phase, target: float, smooth: int = 3,
                 field: str = "episodic_return") -> float:
    """Steps into `phase` until the mean `field` (the return, or a frontier measure) of the last
    `smooth` lines with episodes reaches `target` (NaN if it never does; 0 when `target` is not
    positive: nothing to regain)."""
    if not math.isfinite(target):
        return math.nan
    if target <= 0:
        return 0.0
    seen = []
    for r in sorted((r for r in rows if phase.start_step < r["step"] <= phase.end_step), key=lambda r: r["step"]):
        if r.get(field) is None:
            continue
        seen.append(r[field])
        if np.mean(seen[-smooth:]) >= target:
            return float(r["step"] - phase.start_step)
    return math.nan


def seed_summary(rows: list[dict], phases: list[shift.Phase], method: str, window: int) -> dict:
    """The benchmark's numbers for one seed's metric lines (`rows`) of a run with `phases`."""
    out: dict = {}
    for p in phases:
        rs = [r for r in rows if p.start_step < r["step"] <= p.end_step and r.get("episodic_return") is not None]
        out[f"return_{p.label}"] = _mean(r["episodic_return"] for r in rs)
        tail = rs[-max(1, math.ceil(TAIL * len(rs))):] if rs else []
        out[f"final_return_{p.label}"] = _mean(r["episodic_return"] for r in tail)
        for k in FRONTIER:  # the same over the lines with a frontier (episodes ended)
            fs = [r[k] for r in rows if p.start_step < r["step"] <= p.end_step and r.get(k) is not None]
            if fs:
                out[f"{k}_{p.label}"] = _mean(fs)
                out[f"final_{k}_{p.label}"] = _mean(fs[-max(1, math.ceil(TAIL * len(fs))):])
    ret = return_phase(phases)
    if ret is None:
        return out
    back, first, between = ret
    out["regain_steps"] = regain_steps(rows, back, out[f"final_return_{first.label}"])
    for k in (k for k in FRONTIER if f"final_{k}_{first.label}" in out):
        out[f"{k}_regain_steps"] = regain_steps(rows, back, out[f"final_{k}_{first.label}"], field=k)
    before = [r for r in rows if first.end_step - window < r["step"] <= first.end_step]
    after = [r for r in rows if back.start_step < r["step"] <= back.start_step + window]
    out["spike"] = _ratio(_mean(r.get("intrinsic_reward") for r in after) or None,
                          _mean(r.get("intrinsic_reward") for r in before) or None)
    if method not in ("rnd", "far"):
        return out
    key = f"probe_{first.label}_"
    out["forgetting"] = _ratio(_at(rows, between.end_step, key + "error"), _at(rows, first.end_step, key + "error"))
    out["reward_on_return"] = _ratio(_at(rows, between.end_step, key + "reward"), _at(rows, first.end_step, key + "reward"))
    if method == "far":
        out["forgetting_saved"] = _ratio(_at(rows, between.end_step, key + "error_saved"),
                                         _at(rows, first.end_step, key + "error_saved"))
        for p in phases[1:]:
            win = [r for r in rows if p.start_step < r["step"] <= p.start_step + window]
            out[f"frags_after_{p.label}"] = sum(r.get("fragmentations") or 0 for r in win)
            # The fragmentation test's gates in that window: why it did or did not fragment.
            for k in ("frag_tested", "frag_fired", "frag_cos_blocked"):
                out[f"{k[5:]}_after_{p.label}"] = sum(r.get(k) or 0 for r in win)
            stats = [r["frag_stat_max"] for r in win if r.get("frag_stat_max") is not None]
            out[f"stat_max_after_{p.label}"] = max(stats) if stats else None
        out["recalls_early"] = sum(r.get("recalls") or 0 for r in rows if back.start_step < r["step"] <= back.start_step + window)
        out["recalls_return"] = sum(r.get("recalls") or 0 for r in rows if back.start_step < r["step"] <= back.end_step)
        out["active_saved_end_between"] = _at(rows, between.end_step, key + "active_saved")
        # The last line with a probe score in each window (every `probe_every`-th line has one).
        scored = [r for r in rows if r.get(key + "active_saved") is not None]
        early = [r for r in scored if back.start_step < r["step"] <= back.start_step + window]
        out["active_saved_early"] = early[-1][key + "active_saved"] if early else None
        late = [r for r in scored if back.start_step < r["step"] <= back.end_step]
        out["active_saved_end"] = late[-1][key + "active_saved"] if late else None
        out["modules_end"] = rows[-1].get("n_modules")
        out.update(routing_summary(rows, phases, window))
    return out


def routing_summary(rows: list[dict], phases: list[shift.Phase], window: int) -> dict:
    """FAR's routing of the probe sets for one seed: the routing accuracy of A1's set (`route_saved`:
    the share routed to the module active at its save), the purity and NMI of the routed modules
    against the sets, and the drift of A1's keys, at the end of B1, at the last probe score of A2's
    first window and at the end of A2; the confusion rows (`routes`) of every set there; the joins
    in each switch's window and in all."""
    back, first, between = return_phase(phases)
    key = f"probe_{first.label}_"
    scored = [r for r in rows if r.get(key + "route_saved") is not None]
    early = [r for r in scored if back.start_step < r["step"] <= back.start_step + window]
    late = [r for r in scored if back.start_step < r["step"] <= back.end_step]
    at = {"end_between": next((r for r in scored if r["step"] == between.end_step), None),
          "early": early[-1] if early else None, "end": late[-1] if late else None}
    out: dict = {}
    for when, r in at.items():
        r = r or {}
        out[f"route_acc_{when}"] = r.get(key + "route_saved")
        out[f"route_key_{when}"] = r.get(key + "route_key")
        out[f"purity_{when}"] = r.get("probe_route_purity")
        out[f"nmi_{when}"] = r.get("probe_route_nmi")
        out[f"key_drift_{when}"] = r.get(key + "key_drift")
        for p in phases[:-1]:
            out[f"routes_{p.label}_{when}"] = r.get(f"probe_{p.label}_routes")
    for p in phases[1:]:
        out[f"joins_after_{p.label}"] = sum(r.get("joins") or 0 for r in rows if p.start_step < r["step"] <= p.start_step + window)
    out["joins"] = sum(r.get("joins") or 0 for r in rows)
    return out


ROUTING_FIELDS = tuple(f"{k}_{when}" for k in ("route_acc", "route_key", "purity", "nmi", "key_drift")
                       for when in ("end_between", "early", "end")) + ("joins",)
"""The per-seed routing numbers `summarize` carries for FAR rows (besides the confusion rows)."""


SUMMARY_STATS = ("forgetting", "reward_on_return", "spike", "regain_steps")
"""The per-seed numbers summarized as IQM with a bootstrap CI."""

FRONTIER = ("rooms_reached", "cells_visited")
"""The exploration frontier of a metrics line (the JAX MultiRoom's episodes: rooms reached,
distinct cells visited), summarized like the return when the runs have it."""


def frontier_stats(phases: list[shift.Phase]) -> tuple[str, ...]:
    """The per-seed frontier numbers `summarize` gives an IQM and CI: per phase, the mean and the
    final level (last 10% of lines), and the steps A2 needs to regain A1's final level."""
    return tuple(f"{pre}{k}_{p.label}" for k in FRONTIER for pre in ("", "final_") for p in phases) + tuple(
        f"{k}_regain_steps" for k in FRONTIER)


def summarize(runs: dict, window: int, reps: int = 2000, seed: int = 0) -> tuple[list[dict], list[dict]]:
    """(one row per configuration, one row per configuration and seed)."""
    per_seed, rows = [], []
    for name in ordered(runs):
        info = runs[name]
        phases = info["phases"]
        seeds = sorted({r["seed"] for r in info["metrics"]})
        got = []
        for sd in seeds:
            rs = sorted((r for r in info["metrics"] if r["seed"] == sd), key=lambda r: r["step"])
            s = {"label": name, "method": info["method"], "rho": info["rho"], "seed": sd,
                 **seed_summary(rs, phases, info["method"], window)}
            got.append(s)
            per_seed.append(s)
        row = {"label": name, "method": info["method"], "rho": info["rho"], "seeds": len(seeds), "seed_ids": seeds,
               "phases": " ".join(f"{p.label}:{p.end_step - p.start_step}" for p in phases),
               "finished": info["finished"], "wall_s": None if info["wall_s"] is None else round(info["wall_s"])}
        frontier = frontier_stats(phases)
        frontier = frontier if any(k in g for g in got for k in frontier) else ()
        for k in (SUMMARY_STATS + tuple(f"return_{p.label}" for p in phases) + tuple(f"final_return_{p.label}" for p in phases)
                  + frontier):
            vals = [g.get(k) for g in got]
            finite = [float(v) for v in vals if v is not None and math.isfinite(float(v))]
            est = aggregates({"env": finite}, ("iqm",), reps=reps, seed=seed)["iqm"]
            row[k] = est.point
            row[k + "_ci"] = (est.low, est.high)
            row[k + "_per_seed"] = vals
        for k in ("forgetting_saved", "recalls_early", "recalls_return", "active_saved_end_between",
                  "active_saved_early", "active_saved_end", "modules_end") + ROUTING_FIELDS + tuple(
                      f"{k}_after_{p.label}" for p in phases[1:]
                      for k in ("frags", "tested", "fired", "cos_blocked", "stat_max", "joins")) + tuple(
                      f"routes_{p.label}_{when}" for p in phases[:-1] for when in ("end_between", "early", "end")):
            if info["method"] == "far":
                row[k + "_per_seed"] = [g.get(k) for g in got]
        rows.append(row)
    forgetting_below_rnd(rows, reps, seed)
    return rows, per_seed


def forgetting_below_rnd(rows: list[dict], reps: int = 2000, seed: int = 0) -> None:
    """Set `p_forgetting_below_rnd` (and its `_ci`) of every FAR row: the probability that a random
    seed of it forgets less than a random seed of the `rnd` row (its forgetting ratio below RND's;
    ties count one half), i.e. rliable's probability of improvement P(RND's > FAR's), with a
    bootstrap CI over both runs' seeds (NaN without an RND row, NaN bounds with one seed)."""
    rnd = next((r for r in rows if r["label"] == "rnd"), None)
    for r in rows:
        if r["method"] != "far":
            continue
        est, _ = (probability_of_improvement({"env": rnd["forgetting_per_seed"]}, {"env": r["forgetting_per_seed"]},
                                             reps=reps, seed=seed) if rnd else (None, []))
        r["p_forgetting_below_rnd"] = est.point if est else math.nan
        r["p_forgetting_below_rnd_ci"] = (est.low, est.high) if est else (math.nan, math.nan)


def forgetting_line(rows: list[dict]) -> str:
    """summary.md's opening line: P(FAR's forgetting < RND's) of every FAR configuration."""
    parts = []
    for r in rows:
        p, (lo, hi) = r.get("p_forgetting_below_rnd", math.nan), r.get("p_forgetting_below_rnd_ci", (math.nan, math.nan))
        if r["method"] == "far" and math.isfinite(p):
            ci = f"95% CI [{lo:.2f}, {hi:.2f}]" if math.isfinite(lo) else "CI n/a: a run has one seed"
            parts.append(f"{r['label']}: **{p:.2f}** ({ci})")
    if not parts:
        return "P(FAR's forgetting < RND's): needs an rnd and a far run with forgetting ratios."
    return ("P(FAR's forgetting < RND's) over seeds, the probability that a FAR seed's forgetting ratio is below an RND "
            "seed's (rliable's probability of improvement; 0.5: no difference): " + "; ".join(parts) + ".")


def _num(v, d: int = 3) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    return f"{v:,.0f}" if d == 0 else f"{v:.{d}f}"


def _seeds(vals, d: int = 3) -> str:
    return " ".join(_num(None if v is None else float(v), d) for v in vals)


def _with_ci(value, ci, d: int = 3) -> str:
    """`value [low, high]`, `value [n/a]` without a CI (one seed), – without a value."""
    if value is None or not math.isfinite(value):
        return "–"
    lo, hi = ci
    if lo is None or not math.isfinite(lo):
        return f"{_num(value, d)} [n/a]"
    return f"{_num(value, d)} [{_num(lo, d)}, {_num(hi, d)}]"


def write_summary(out: Path, rows: list[dict], per_seed: list[dict], title: str) -> Path:
    fields = sorted({k for r in per_seed for k in r}, key=lambda k: (k not in ("label", "method", "rho", "seed"), k))
    with open(out / "summary.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        w.writerows(per_seed)
    phases = rows[0]["phases"].split() if rows else []
    labels = [p.split(":")[0] for p in phases]
    lines = [f"# Phase shift: {title}", "", forgetting_line(rows), "",
             "Forgetting: the probe-A1 error at the end of the phase before the return (B1) over its value at the end of "
             "A1, under the observation statistics frozen when the set was saved (RND: its predictor; FAR: the module the "
             "rule routes to). Reward on return: the normalized intrinsic reward the policy would get on A1's probe at the "
             "end of B1 over at the end of A1. Spike: the rollouts' mean intrinsic reward in the first window of A2 over "
             "the last window of A1. Regain: steps of A2 until the return (3-line mean) reaches A1's final return (0: A1's "
             "final return was 0; – : never). Each: IQM over seeds [95% bootstrap CI; n/a with one seed], then per seed.", "",
             "Returns: the mean episodic return over the phase, IQM over seeds (per seed); A1's final return is the mean "
             f"over its last {TAIL:.0%} of lines, the level A2 must regain.", "",
             "| run | seeds | forgetting | per seed | reward on return | per seed | spike | regain steps | per seed | "
             + " | ".join(f"return {lb}" for lb in labels) + f" | final return {labels[0] if labels else ''} | wall s |",
             "|---|---|---|---|---|---|---|---|---|" + "---|" * len(labels) + "---|---|"]
    for r in rows:
        ci = lambda k, d=3: _with_ci(r[k], r[k + "_ci"], d)  # noqa: E731
        lines.append(f"| {r['label']} | {r['seeds']} | {ci('forgetting')} | {_seeds(r['forgetting_per_seed'], 2)} | "
                     f"{ci('reward_on_return')} | {_seeds(r['reward_on_return_per_seed'], 2)} | {ci('spike', 2)} | "
                     f"{ci('regain_steps', 0)} | {_seeds(r['regain_steps_per_seed'], 0)} | "
                     + " | ".join(f"{_num(r['return_' + lb])} ({_seeds(r['return_' + lb + '_per_seed'])})" for lb in labels)
                     + (f" | {_num(r['final_return_' + labels[0]])} ({_seeds(r['final_return_' + labels[0] + '_per_seed'])})"
                        if labels else " | ")
                     + f" | {'' if r['wall_s'] is None else r['wall_s']} |")
    far_rows = [r for r in rows if r["method"] == "far"]
    if far_rows:
        after = [lb for lb in labels[1:]]
        lines += ["", "FARCuriosity, per seed: fragmentations in the first window of each phase after a switch; "
                  "recalls in the first window of A2 and in all of it; the forgetting of the module that was active when "
                  "A1's probe set was saved; and the share of envs whose active module is that one (A's module) at the "
                  "end of B1, at the last probe score in A2's first window and in A2.", "",
                  "| run | " + " | ".join(f"fragmentations, start of {lb}" for lb in after)
                  + " | recalls, start of A2 | recalls, A2 | forgetting of A's module | A's module active: end of B1 / "
                  "early A2 / end of A2 | modules at the end |",
                  "|---|" + "---|" * len(after) + "---|---|---|---|---|"]
        for r in far_rows:
            act = " / ".join(_seeds(r[k + "_per_seed"], 2) for k in ("active_saved_end_between", "active_saved_early",
                                                                       "active_saved_end"))
            lines.append(f"| {r['label']} | " + " | ".join(_seeds(r[f'frags_after_{lb}_per_seed'], 0) for lb in after)
                         + f" | {_seeds(r['recalls_early_per_seed'], 0)} | {_seeds(r['recalls_return_per_seed'], 0)} | "
                         f"{_seeds(r['forgetting_saved_per_seed'], 2)} | {act} | {_seeds(r['modules_end_per_seed'], 0)} |")
        lines += ["", "FAR's fragmentation test in the first window after each switch, per seed: samples tested, fired "
                  "(statistic >= rho), of those held by the cosine gate (a stored key within cos_skip), and the largest "
                  "statistic.", "",
                  "| run | phase | tested | fired | held by cosine gate | largest statistic | fragmentations |",
                  "|---|---|---|---|---|---|---|"]
        for r in far_rows:
            for lb in after:
                lines.append(f"| {r['label']} | {lb} | {_seeds(r[f'tested_after_{lb}_per_seed'], 0)} | "
                             f"{_seeds(r[f'fired_after_{lb}_per_seed'], 0)} | {_seeds(r[f'cos_blocked_after_{lb}_per_seed'], 0)} | "
                             f"{_seeds(r[f'stat_max_after_{lb}_per_seed'], 1)} | {_seeds(r[f'frags_after_{lb}_per_seed'], 0)} |")
        lines += routing_lines(far_rows, labels)
    lines += frontier_lines(rows, labels)
    md = out / "summary.md"
    md.write_text("\n".join(lines) + "\n")
    return md


def frontier_lines(rows: list[dict], labels: list[str]) -> list[str]:
    """summary.md's frontier section (runs on the JAX MultiRoom): rooms reached and cells visited per
    episode in each phase, A1's final level, and the steps A2 needs to regain it."""
    rows = [r for r in rows if r.get("rooms_reached_regain_steps_per_seed") is not None]
    if not rows or len(labels) < 3:
        return []
    first = labels[0]
    lines = ["", "Exploration frontier, per episode: rooms reached (rooms whose inside the agent stood in, the start "
             "room included) and distinct cells visited, the mean over each phase, and A1's final level (its last "
             f"{TAIL:.0%} of lines); regain: steps of A2 until the 3-line mean reaches {first}'s final level (– : "
             "never). IQM over seeds [95% bootstrap CI], then per seed.", "",
             "| run | " + " | ".join(f"rooms {lb}" for lb in labels) + f" | final rooms {first} | rooms regain steps | "
             "per seed | " + " | ".join(f"cells {lb}" for lb in labels) + f" | final cells {first} | cells regain steps | "
             "per seed |", "|---|" + "---|" * (2 * len(labels) + 6)]
    for r in rows:
        ci = lambda k, d=2: _with_ci(r[k], r[k + "_ci"], d)  # noqa: E731
        parts = [r["label"]]
        for k in FRONTIER:
            parts += [ci(f"{k}_{lb}") for lb in labels] + [ci(f"final_{k}_{first}"), ci(f"{k}_regain_steps", 0),
                                                           _seeds(r[f"{k}_regain_steps_per_seed"], 0)]
        lines.append("| " + " | ".join(parts) + " |")
    return lines


def routing_lines(far_rows: list[dict], labels: list[str]) -> list[str]:
    """summary.md's routing section: accuracy, purity/NMI, key drift and joins per seed, then the
    phase-by-module confusion rows early in A2."""
    if len(labels) < 3:
        return []
    first, between = labels[0], labels[-2]
    when = (("end_between", f"end of {between}"), ("early", "early A2"), ("end", "end of A2"))
    trio = lambda r, k, d=2: " / ".join(_seeds(r[f"{k}_{w}_per_seed"], d) for w, _ in when)  # noqa: E731
    lines = ["", f"FAR's routing of the probe sets, per seed, at the end of {between} / the last probe score in A2's "
             f"first window / the end of A2: routing accuracy (the share of {first}'s set routed to the module "
             "active when it was saved), the share routed by a stored key (the rest falls back to the env's active "
             f"module), purity and NMI of the routed modules against the sets, and the drift of {first}'s keys (the "
             "mean cosine between an observation's key features when the set was saved and now; 1: keys stay "
             "comparable). Joins: fired tests held by the cosine gate that moved the env (far.held_fire join), in "
             "the first window after each switch and in all.", "",
             f"| run | routing accuracy ({first}) | routed by key ({first}) | purity | NMI | key drift ({first}) | "
             + " | ".join(f"joins, start of {lb}" for lb in labels[1:]) + " | joins |",
             "|---|---|---|---|---|---|" + "---|" * len(labels[1:]) + "---|"]
    for r in far_rows:
        lines.append(f"| {r['label']} | {trio(r, 'route_acc')} | {trio(r, 'route_key')} | {trio(r, 'purity')} | "
                     f"{trio(r, 'nmi')} | {trio(r, 'key_drift', 3)} | "
                     + " | ".join(_seeds(r.get(f"joins_after_{lb}_per_seed", []), 0) for lb in labels[1:])
                     + f" | {_seeds(r['joins_per_seed'], 0)} |")
    lines += ["", "Phase-by-module confusion early in A2 (the last probe score in its first window), per seed: the "
              "share of each probe set routed to each module (slot:share, largest first).", "",
              "| run | seed | " + " | ".join(labels[:-1]) + " |", "|---|---|" + "---|" * len(labels[:-1])]
    for r in far_rows:
        for i, sd in enumerate(r["seed_ids"]):
            cells = [r[f"routes_{lb}_early_per_seed"][i] or "–" for lb in labels[:-1]]
            lines.append(f"| {r['label']} | {sd} | " + " | ".join(cells) + " |")
    return lines


def curve_rows(runs: dict) -> tuple[list[dict], tuple[str, ...]]:
    probe_keys = sorted({k for info in runs.values() for r in info["metrics"] for k in r if k.startswith("probe_")})
    rows = []
    for name, info in runs.items():
        for r in info["metrics"]:
            rows.append({"label": name, "method": info["method"], "rho": info["rho"],
                         **{k: r.get(k) for k in BASE_FIELDS[3:] + tuple(probe_keys)}})
    return rows, BASE_FIELDS + tuple(probe_keys)


def plot(path: Path, runs: dict, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = ordered(runs)
    frontier = any(r.get("rooms_reached") is not None for info in runs.values() for r in info["metrics"])
    nrows = 3 if frontier else 2
    fig, axes = plt.subplots(nrows, len(labels), figsize=(4.2 * len(labels), 3.5 * nrows), squeeze=False, sharex="col")
    shade = {"A": "tab:blue", "B": "tab:orange"}
    colours = iter(["tab:red", "tab:green", "tab:purple", "tab:brown", "tab:cyan"])
    probe_colour: dict[str, str] = {}
    for j, name in enumerate(labels):
        info = runs[name]
        rows, phases = info["metrics"], info["phases"]
        for ax in axes[:, j]:
            for p in phases:
                ax.axvspan(p.start_step, p.end_step, color=shade.get(p.name, "grey"), alpha=0.08, linewidth=0)
            ax.grid(alpha=0.3)
        seeds = sorted({r["seed"] for r in rows})
        for p in phases[:-1]:
            key = f"probe_{p.label}_error"
            curves = []
            for sd in seeds:
                rs = sorted((r for r in rows if r["seed"] == sd and r.get(key) is not None), key=lambda r: r["step"])
                base = _at(rs, p.end_step, key)
                if rs and base:
                    curves.append(([r["step"] for r in rs], [r[key] / base for r in rs]))
            if not curves:
                continue
            c = probe_colour.setdefault(p.label, next(colours, "k"))
            n = min(len(v) for _, v in curves)
            v = np.asarray([cv[1][:n] for cv in curves])
            x = curves[0][0][:n]
            axes[0, j].plot(x, v.mean(0), color=c, label=f"probe {p.label}")
            axes[0, j].fill_between(x, v.min(0), v.max(0), color=c, alpha=0.2, linewidth=0)
            if info["method"] == "far":
                ks = f"probe_{p.label}_error_saved"
                vs = [[r[ks] / _at(rows_sd, p.end_step, ks) for r in rows_sd]
                      for rows_sd in (sorted((r for r in rows if r["seed"] == sd and r.get(ks) is not None), key=lambda r: r["step"])
                                      for sd in seeds) if rows_sd and _at(rows_sd, p.end_step, ks)]
                if vs:
                    m = min(len(a) for a in vs)
                    axes[0, j].plot(x[:m], np.mean([a[:m] for a in vs], 0), color=c, linestyle="--",
                                    label=f"probe {p.label}, module active at save")
        x, m, lo, hi = experiment.series([{**r, "label": name} for r in rows], name, "episodic_return", 5, by="label")
        axes[1, j].plot(x, m, color="k")
        axes[1, j].fill_between(x, lo, hi, color="k", alpha=0.15, linewidth=0)
        axes[0, j].set_title(f"{name}: probe error / its value when saved")
        axes[1, j].set_title(f"{name}: episodic return")
        if frontier:
            x, m, lo, hi = experiment.series([{**r, "label": name} for r in rows], name, "rooms_reached", 5, by="label")
            axes[2, j].plot(x, m, color="tab:olive")
            axes[2, j].fill_between(x, lo, hi, color="tab:olive", alpha=0.15, linewidth=0)
            axes[2, j].set_title(f"{name}: rooms reached per episode")
        axes[-1, j].set_xlabel("steps per seed (A blue, B orange)")
        if axes[0, j].lines:
            axes[0, j].set_yscale("log")
            axes[0, j].axhline(1.0, color="k", linewidth=0.5)
            axes[0, j].legend(fontsize=7)
    import textwrap

    fig.suptitle("\n".join(textwrap.wrap(title, 60 * len(labels))), fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def title_of(args: ShiftArgs) -> str:
    return f"{args.game}: {' '.join(args.phases)}; B = {', '.join(args.b)}"


def gather(args: ShiftArgs, log=print) -> list[dict]:
    """Write curves.csv, summary.*, the figure and config.json from every run under `args.out`."""
    out = Path(args.out)
    runs = collect(out)
    if not runs:
        log(f"no runs under {out / 'runs'} yet.")
        return []
    rows, fields = curve_rows(runs)
    experiment.write_curves(out / "curves.csv", rows, fields)
    summary, per_seed = summarize(runs, args.window)
    md = write_summary(out, summary, per_seed, title_of(args))
    plot(out / "shift.png", runs, title_of(args))
    save_config(out, {
        "experiment": "phase-shift benchmark (docs/shift.md)",
        "arguments": dataclasses.asdict(args),
        "runs": {k: {"run_dir": v["run_dir"], "method": v["method"], "rho": v["rho"], "finished": v["finished"],
                     "wall_s": v["wall_s"],
                     "trainer_config": json.loads((Path(v["run_dir"]) / "config.json").read_text())}
                 for k, v in runs.items()},
    })
    log(f"wrote {out / 'curves.csv'}, {out / 'shift.png'}, {md}, {out / 'config.json'}")
    log(md.read_text())
    return summary


__all__ = ["SUITE_DEFAULTS", "ShiftArgs", "collect", "configurations", "curve_rows", "forgetting_below_rnd",
           "forgetting_line", "gather", "plot", "regain_steps", "resolved", "return_phase", "routing_summary",
           "run_config", "seed_summary", "summarize", "title_of", "write_summary"]
