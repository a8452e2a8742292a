"""`farc report RUNS_DIR`: the paper's tables and figures from run directories (`farc_jax.report`).

Reads every run directory below RUNS_DIR (a folder with `config.json` and `metrics.jsonl`, see
docs/CONTRACTS.md), plus the optional `trajectory.npz` and `probe.json` files, and writes
`report.md`, `scores.csv` and PNG figures. Beside each of our numbers stands the paper's number.
The definitions of every statistic are in `farc_jax/report/__init__.py` (ALGORITHM.md section 4).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal, Sequence

import tyro

from .. import report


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
    """Stratified bootstrap replicates (rliable) for the CIs of the aggregates, P(FAR > RND / PPO) and
    the performance profiles; P(FAR > X) costs about 1-2 ms per game and replicate."""
    seed: int = 0
    """Seed of the bootstrap."""
    smooth: int = 10
    """Metric lines in the moving average of the curves."""
    heterogeneity: str = ""
    """`farc heterogeneity`'s table (e.g. results/heterogeneity/heterogeneity.csv; `make report` passes
    it when it exists): its values fill the heterogeneity column of games without a trajectory.npz (a
    checkpoint policy's row before a random policy's)."""
    wandb: bool = False
    """Also put report.md, scores.csv and the PNGs in a Weights & Biases run named `report`."""
    wandb_project: str = "farc_jax"
    """W&B project."""
    wandb_entity: str = ""
    """W&B entity (empty: your default)."""
    wandb_mode: Literal["online", "offline"] = "online"
    """online, or offline (under the report folder's wandb/)."""
    wandb_group: str = ""
    """W&B group, e.g. the sweep's name (what `farc sweep` gives its runs)."""


def main(argv: Sequence[str] | None = None) -> int:
    args = tyro.cli(ReportArgs, args=list(sys.argv[1:] if argv is None else argv), prog="farc report", config=(tyro.conf.PositionalRequiredArgs,))
    root = Path(args.runs_dir)
    if not root.is_dir():
        print(f"farc report: {root} is not a folder.", file=sys.stderr)
        return 2
    if not report.find_run_dirs(root):
        print(f"farc report: no run directories (config.json + metrics.jsonl) below {root}.", file=sys.stderr)
        return 2
    rep = report.build(root, args.out or None, args.last_episodes, args.bootstrap, args.seed, args.smooth,
                       args.heterogeneity or None)
    out = Path(args.out) if args.out else root / "report"
    print(f"wrote {out / 'report.md'}, {out / 'scores.csv'} and {len(rep.figures)} figures ({', '.join(rep.figures)})")
    if args.wandb:
        from ..wandb_sink import log_report

        files = [out / "report.md", out / "scores.csv"] + [out / f for f in rep.figures]
        print(f"W&B: {log_report(out, files, args.wandb_project, args.wandb_entity, args.wandb_mode, args.wandb_group)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
