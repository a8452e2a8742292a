"""The reference numbers a report compares with: the methods' names and colours, the packaged
Atari human/random scores with the paper's per-game scores (`load_reference`, a copy of the
project's reference data in farc_jax/data/atari_scores.csv), and the paper's IQM and
sensitivity numbers."""

from __future__ import annotations

import csv
import importlib.resources
import os
from dataclasses import dataclass
from pathlib import Path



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


__all__ = ['DEFAULT_RHO', 'GameRef', 'METHODS', 'METHOD_COLOR', 'METHOD_LABEL', 'PAPER_IQM', 'PAPER_SENSITIVITY_BASE', 'PAPER_SENSITIVITY_GAME', 'PAPER_SENSITIVITY_PSI', 'PAPER_SENSITIVITY_RHO', 'load_reference']
