"""The rooms toy at small scale: FARCuriosity forgets earlier rooms less than RND, on every seed."""

import json

import numpy as np

from farc_jax.commands import rooms
import pytest

pytestmark = pytest.mark.slow  # trainers, commands or subprocesses: not in `make test-fast`


def test_purity_nmi_by_hand():
    assert rooms.purity_nmi(np.array([0, 0, 1, 1]), np.array([5, 5, 7, 7])) == (1.0, 1.0)
    purity, nmi = rooms.purity_nmi(np.array([0, 0, 0, 0]), np.array([1, 1, 2, 2]))
    assert purity == 0.5 and nmi == 0.0
    # Splitting each room into two fragments keeps purity 1 and lowers NMI to 2 log2 / (log2 + log4).
    purity, nmi = rooms.purity_nmi(np.array([0, 1, 2, 3]), np.array([1, 1, 2, 2]))
    assert purity == 1.0 and abs(nmi - 2 * np.log(2) / (np.log(2) + np.log(4))) < 1e-12


def test_room_schedule_staggers_envs():
    cfg = rooms.RoomsConfig(rooms=3, rollouts_per_room=2, stagger=1, num_envs=2)
    np.testing.assert_array_equal(rooms.room_schedule(cfg).T, [[0, 0, 1, 1, 2, 2, 2], [0, 0, 0, 1, 1, 2, 2]])
    np.testing.assert_array_equal(rooms.left_rollout(cfg), [2, 4])


def test_far_forgets_less_than_rnd(tmp_path):
    out = tmp_path / "rooms"
    assert rooms.main(["--seeds", "3", "--probe-size", "64", "--out-dir", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    for s in summary["seeds"]:
        assert s["forgetting_rnd"] > 1.0, s  # RND really forgets room 1 (error more than doubles)
        assert s["forgetting_far"] < 0.5 * s["forgetting_rnd"], s
        assert s["n_fragments"] >= 1
    assert summary["purity_far"] > 0.6 and summary["nmi_far"] > 0.6
    for name in ("rooms.csv", "rooms.png", "config.json"):
        assert (out / name).stat().st_size > 0
