"""The walk of a run through the package (`experiments/walk.py`, docs/structure.md): the counting
rule on a hand-made walk, the import graph it reads, and a phase-shift run's walk as the code
stands, which a change that makes the run climb back more often than today fails."""

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))
import walk  # noqa: E402


def test_the_count_of_a_hand_made_walk():
    """A imports B imports C. The walk A, B, C, B, A, C: six stays in three rooms, three returns,
    and two climbs (C -> B and B -> A); A -> C steps down, and a stay of two functions is one stay."""
    under = walk.below({"A": {"B"}, "B": {"C"}, "C": set()})
    assert under == {"A": {"B", "C"}, "B": {"C"}, "C": set()}
    order = [("A", "f", "-"), ("B", "g", "A"), ("C", "h", "B"), ("C", "h2", "C"), ("B", "i", "A"), ("A", "j", "-"),
             ("C", "k", "A")]
    c = walk.count(order, under)
    assert (c["functions"], c["stays"], c["rooms"], c["returns"], c["climbs"]) == (7, 6, 3, 3, 2)
    assert c["climbs_from_to"] == ["C -> B", "B -> A"] and c["entered"] == {"B": 2, "C": 2, "A": 2}
    assert c["calls_up"] == []
    up = order + [("B", "back", "C")]  # C calls B: a call against the imports
    assert walk.count(up, under)["calls_up"] == ["C -> B:back"]


def test_the_import_graph_skips_what_never_runs():
    """Imports inside functions count, names under `if TYPE_CHECKING:` do not: the loop's parts
    name the trainer for their annotations only, so they sit beside it, not above it."""
    under = walk.below(walk.imports())
    assert {"farc_jax.trainer", "farc_jax.shift", "farc_jax.loop"} <= under["farc_jax.run"]
    assert {"farc_jax.trainer", "farc_jax.shift"} <= under["farc_jax.trainers"]
    assert "farc_jax.trainer" not in under["farc_jax.loop"] and "farc_jax.trainer" not in under["farc_jax.sinks"]
    assert "farc_jax.trainer" in under["farc_jax.shift"]  # a lazy import inside a method


@pytest.mark.slow
def test_a_phase_shift_run_s_walk_climbs_back_at_most_eleven_times(tmp_path):
    """The issue's measure as it stands (docs/structure.md: 18 before, 11 now on MiniGrid): a tiny
    phase-shift run, followed from `run.train`. The one call against the imports is the schedule's
    check asking the env config for its frame skip."""
    cfgs = walk.configs("minigrid", str(tmp_path))
    c = walk.count(walk.walk(cfgs["shift"]), walk.below(walk.imports()))
    assert c["walk"][0].startswith("farc_jax.run:train")
    assert {"farc_jax.shift", "farc_jax.trainers", "farc_jax.trainer", "farc_jax.far"} <= set(c["entered"])
    assert c["climbs"] <= 11, c["climbs_from_to"]
    assert c["calls_up"] == ["farc_jax.schedule -> farc_jax.config:EnvConfig.frames_per_step"]
