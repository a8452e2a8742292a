"""`farc heterogeneity` / `make heterogeneity`: the paper's heterogeneity of Atari games,
`mean_{h,w} std_t(I[t, h, w])` over the grayscale frames of a trajectory (`analysis.heterogeneity`),
under a uniform random policy or the policy of run directories' checkpoints, beside the paper's value.

Writes `heterogeneity.csv` (game, policy, source, frames, resolution, heterogeneity,
paper_heterogeneity), `heterogeneity.json` (the same with the Spearman rank correlation with the
paper's column and the seconds taken), `heterogeneity.png` and `config.json` into `--out-dir`.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import tyro

from ..config import ConfigError


def _paper_games() -> tuple[str, ...]:
    from ..report.reference import load_reference

    return tuple(load_reference())


@dataclass(frozen=True)
class HeterogeneityArgs:
    games: tuple[str, ...] = ()
    """Games of the random policy (default: the paper's 16)."""
    runs: tuple[str, ...] = ()
    """Run directories: each run's checkpoint policy (newest checkpoint) plays its own game instead
    of the random policy; frames are then the agent's 84 x 84 view."""
    steps: int = 2000
    """Frames per game (agent steps; each is the max of the last two of 4 emulator frames)."""
    resolution: Literal["raw", "84"] = "raw"
    """Random policy's frames: the emulator's 210 x 160 grayscale screen or the agent's 84 x 84."""
    seed: int = 0
    """Seed of the random policy and its env."""
    out_dir: str = "results/heterogeneity"
    """Where the files are written."""

    def validate(self) -> "HeterogeneityArgs":
        if self.steps < 2:
            raise ConfigError(f"steps must be at least 2, got {self.steps}.")
        if self.seed < 0:
            raise ConfigError(f"seed must be at least 0, got {self.seed}.")
        for r in self.runs:
            if not (Path(r) / "config.json").exists():
                raise ConfigError(f"{r} is not a run directory (no config.json).")
        return self


def spearman(a, b) -> float:
    """Spearman's rank correlation (average ranks for ties); NaN with fewer than 3 pairs."""
    from scipy.stats import spearmanr

    if len(a) < 3:
        return float("nan")
    return float(spearmanr(a, b).statistic)


def measure(a: HeterogeneityArgs) -> list[dict]:
    from .. import analysis
    from ..run import saved_config
    from ..report.reference import load_reference

    refs = load_reference()
    rows = []
    jobs = [("random", g, None) for g in (a.games or (() if a.runs else _paper_games()))]
    jobs += [("checkpoint", saved_config(Path(r))[0].env.game, r) for r in a.runs]
    for i, (policy, game, run_dir) in enumerate(jobs):
        t0 = time.perf_counter()
        if policy == "random":
            frames, resolution, source = analysis.random_frames(game, a.steps, a.resolution, a.seed), a.resolution, "uniform random"
        else:
            with analysis.RunCheckpoints(run_dir) as ckpts:
                frames = ckpts.trajectory(ckpts.state(), a.steps)[:, -1]
            resolution, source = "84", str(run_dir)
        h = analysis.heterogeneity(frames)
        ref = refs.get(game)
        rows.append({"game": game, "policy": policy, "source": source, "frames": len(frames), "resolution": resolution,
                     "heterogeneity": round(h, 4), "paper_heterogeneity": ref.paper_heterogeneity if ref else None,
                     "seconds": round(time.perf_counter() - t0, 1)})
        print(f"[{i + 1}/{len(jobs)}] {game} ({policy}): {h:.2f} (paper {rows[-1]['paper_heterogeneity']}), "
              f"{rows[-1]['seconds']:.1f} s", flush=True)
    return rows


def plot(rows: list[dict], path: Path, rho: float) -> None:
    from ..report.figures import pyplot

    plt = pyplot()
    rows = sorted(rows, key=lambda r: -(r["paper_heterogeneity"] or 0))
    x = np.arange(len(rows))
    fig, ax = plt.subplots(figsize=(max(6, 0.55 * len(rows)), 3.6))
    ax.bar(x - 0.2, [r["heterogeneity"] for r in rows], 0.4, label="measured")
    ax.bar(x + 0.2, [r["paper_heterogeneity"] or 0 for r in rows], 0.4, label="paper")
    ax.set_xticks(x, [f"{r['game']}\n({r['policy']})" if r["policy"] != "random" else r["game"] for r in rows],
                  rotation=60, ha="right", fontsize=8)
    ax.set_ylabel("mean per-pixel std (0-255)")
    ax.set_title(f"heterogeneity; Spearman rank correlation with the paper {rho:.2f}", fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    a = tyro.cli(HeterogeneityArgs, args=argv, prog="farc heterogeneity", description=__doc__.split("\n\n")[0]).validate()
    out = Path(a.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(dataclasses.asdict(a), indent=2) + "\n")
    t0 = time.perf_counter()
    rows = measure(a)
    pairs = [(r["heterogeneity"], r["paper_heterogeneity"]) for r in rows if r["paper_heterogeneity"] is not None]
    rho = spearman([p[0] for p in pairs], [p[1] for p in pairs])
    fields = ["game", "policy", "source", "frames", "resolution", "heterogeneity", "paper_heterogeneity"]
    with open(out / "heterogeneity.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    seconds = time.perf_counter() - t0
    (out / "heterogeneity.json").write_text(json.dumps(
        {"command": "farc heterogeneity " + " ".join(argv), "spearman_with_paper": rho, "pairs": len(pairs),
         "seconds": round(seconds, 1), "rows": rows}, indent=2) + "\n")
    plot(rows, out / "heterogeneity.png", rho)
    print(f"Spearman rank correlation with the paper's column: {rho:.3f} over {len(pairs)} games; {seconds:.0f} s; "
          f"wrote {out / 'heterogeneity.csv'}, heterogeneity.json, heterogeneity.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
