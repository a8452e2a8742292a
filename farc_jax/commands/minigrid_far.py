"""`farc minigrid-far`: PPO vs RND vs FARCuriosity on MiniGrid MultiRoom (the paper's comparison).

Every configuration is one `farc train` run of the `minigrid` preset with its seeds packed in one
process, on the JAX MultiRoom with MiniGrid's level generator. RND and FAR see the one-hot view
through dense target and predictor nets (docs/minigrid.md, "RND and FARCuriosity"); FAR's keys are
the shared target's features. `--rhos` adds FAR runs at other fragmentation thresholds (the
sensitivity check); `--set key=value` changes any trainer setting of every run (e.g.
`--set ppo.ent_coef=0.001 env.num_levels=100`); `--room-colours` paints each room's floor in its own
colour (the heterogeneous MultiRoom, `env.room_colours`). Runs live in `<out>/runs/<label>/`; a finished run is
reused, an interrupted one resumes. After every command the results of all runs found are gathered
into

* `<out>/curves.csv`: label,method,rho,seed,step,episodic_return,first_obs_intrinsic,n_modules,
  fragmentations,recalls and FAR's test gates frag_tested,frag_fired,frag_cos_blocked,frag_stat_max
  (one row per metric line and seed; the gates are empty for runs logged before they existed);
* `<out>/minigrid_far.png`, in the form of the paper's Fig. 5: the first observation's intrinsic
  reward divided by its mean over training (the forgetting signal: it rises when the curiosity
  forgets the start of an episode), the extrinsic return, and FAR's live modules and recalls;
* `<out>/summary.csv` and `<out>/summary.md`: per configuration the final return (the mean over the
  last 10% of the steps, per seed), its IQM over seeds with a 95% bootstrap CI, the return
  averaged over the run's steps (the area under the curve: how soon it learned), the first
  observation's normalized reward over the last quarter, FAR's fragmentations and recalls, FAR's
  relative improvement over RND, and P(FAR > RND), P(FAR > PPO) over seeds of the final return with
  95% CIs (rliable's probability of improvement; summary.md's opening lines);
* `<out>/gates.csv` (FAR runs that log them): FAR's fragmentation test per window of training
  (`--gate-edges`), summed over seeds: samples tested, fired, held by the cosine gate, events;
* `<out>/config.json`: the experiment's settings, every run's trainer config and wall time.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import tyro

from ..config import ConfigError, TrainConfig, override, replace
from ..presets import preset
from ..log import save_config
from .. import experiment
from ..comparison import (CURVE_FIELDS, GATE_FIELDS, LATE, TAIL, collect, gate_windows, improvement_lines, plot,  # noqa: F401
                          summarize, write_summary)
from ..experiment import COMPARED, configurations, label


@dataclass(frozen=True)
class MinigridFarArgs:
    methods: tuple[str, ...] = COMPARED
    """Methods to run (ppo, rnd, far); FAR at the preset's rho (10, the paper's)."""
    rhos: tuple[float, ...] = ()
    """More FAR runs at these fragmentation thresholds (the sensitivity check, e.g. 5 20)."""
    steps: int = 10_000_000
    """Env steps per seed."""
    seeds: int = 5
    """Seeds packed in one process."""
    seed: int = 0
    """Base seed."""
    env_id: str = "MiniGrid-MultiRoom-N4-S5-v0"
    """MiniGrid MultiRoom id (N2-S4, N4-S5 or N6). N4-S5 by default: on N6's 20,000 levels not even
    the count agent learns within 10M steps (docs/minigrid.md, "Search")."""
    room_colours: bool = False
    """Paint each room's floor its own colour (env.room_colours: the heterogeneous MultiRoom, where
    rooms look different to the curiosity; docs/minigrid.md)."""
    int_adv_coef: float = 1.0
    """Weight of the intrinsic advantage (RND's 1; the `minigrid` preset's 0.2 is tuned for counts,
    whose bonus starts at 1, while RND's normalized reward is about 0.02 here)."""
    levels: int = 20_000
    """Levels in the JAX MultiRoom's bank."""
    num_envs: int = 0
    """Envs per seed (0: the preset's 16)."""
    set: tuple[str, ...] = ()
    """Trainer settings for every run, as key=value (dotted keys of `farc train`, e.g. ppo.ent_coef=0.001)."""
    out: str = "results/minigrid_far"
    """Output folder."""
    restart: bool = False
    """Discard existing runs of the chosen configurations."""
    gather_only: bool = False
    """Only rewrite curves.csv, the figure, summary.* and config.json."""
    gate_edges: tuple[int, ...] = (100_000, 500_000)
    """Step edges of the windows of gates.csv (FAR's fragmentation test per window of training)."""
    progress: bool = False
    """Draw a progress bar (set on a terminal)."""


def env_name(args: MinigridFarArgs) -> str:
    """The env as titles and logs name it: the id, and the painted rooms if asked."""
    return args.env_id + (", coloured rooms" if args.room_colours else "")


def run_config(args: MinigridFarArgs, method: str, rho: float | None) -> TrainConfig:
    """The trainer config of one configuration."""
    cfg = preset("minigrid")
    cfg = replace(
        cfg,
        method=method,
        env=replace(cfg.env, game=args.env_id, num_envs=args.num_envs or cfg.env.num_envs, minigrid_backend="jax",
                    num_levels=args.levels, room_colours=args.room_colours),
        ppo=replace(cfg.ppo, int_adv_coef=args.int_adv_coef),
        num_seeds=args.seeds,
        seed=args.seed,
        total_frames=args.steps,
        run_dir=str(Path(args.out) / "runs"),
        name=label(method, rho),
    )
    for key, value in experiment.parse_set(args.set):
        cfg = override(cfg, key, value)
    if rho is not None:
        cfg = replace(cfg, far=replace(cfg.far, rho=rho))
    return cfg.validate()


def gather(args: MinigridFarArgs, log=print) -> list[dict]:
    """Write curves.csv, the figure, summary.* and config.json from every run under `args.out`;
    returns the summary rows."""
    out = Path(args.out)
    rows, runs = collect(out)
    if not rows:
        log(f"no runs under {out / 'runs'} yet.")
        return []
    experiment.write_curves(out / "curves.csv", rows, CURVE_FIELDS)
    plot(out / "minigrid_far.png", rows, env_name(args))
    summary = summarize(runs)
    md = write_summary(out, summary, env_name(args), gate_windows(runs, args.gate_edges))
    save_config(out, {
        "experiment": "PPO vs RND vs FARCuriosity on MiniGrid MultiRoom (docs/minigrid.md)",
        "arguments": dataclasses.asdict(args),
        "runs": {k: {kk: v for kk, v in info.items() if kk != "metrics"}
                 | {"trainer_config": json.loads((Path(info["run_dir"]) / "config.json").read_text())}
                 for k, info in runs.items()},
    })
    log(f"wrote {out / 'curves.csv'}, {out / 'minigrid_far.png'}, {md}, {out / 'config.json'}")
    log(md.read_text())
    return summary


def main(argv: list[str] | None = None) -> int:
    from .. import envs

    argv = sys.argv[1:] if argv is None else list(argv)
    args = tyro.cli(MinigridFarArgs, args=argv, prog="farc minigrid-far", description=__doc__.split("\n\n")[0])
    if sys.stdout.isatty():
        args = dataclasses.replace(args, progress=True)
    try:
        todo = configurations(args.methods, args.rhos)
        cfgs = [(name, run_config(args, m, rho)) for name, m, rho in todo]  # every config checked before the first run
        envs.check(cfgs[0][1].env)
        if not args.gather_only:
            for name, cfg in cfgs:
                experiment.train_or_reuse(cfg, name, args.restart, args.progress,
                                        f"{args.seeds} seeds x {args.steps:,} steps on {env_name(args)}")
        gather(args)
    except ConfigError as e:
        print(f"farc minigrid-far: {e}", file=sys.stderr)
        return 2
    return 0


__all__ = ["MinigridFarArgs", "collect", "env_name", "gate_windows", "gather", "improvement_lines", "main", "run_config",
           "summarize"]
