"""A phase-shift run on the JAX MultiRoom cut inside phase B or at a phase's end and resumed equals
the uncut run bit for bit (lines, probe sets, final state); a stop during a phase end's save
writes one line."""

import numpy as np
import pytest

from farc_jax import run
from farc_jax.config import replace
from resume_runs import assert_same_state, cut_and_resume, final_state, lines, minigrid_cfg, request_during

pytestmark = pytest.mark.slow  # trainers and runs: not in `make test-fast`


def shift_cfg(method: str, tmp_path):
    cfg = minigrid_cfg(method, calls=6, seeds=2, run_dir=str(tmp_path))
    return replace(cfg, shift=replace(cfg.shift, phases=("A:64", "B:64", "A:64"), b=("floor_colour=blue",),
                                      probe_size=40, probe_every=2))


@pytest.fixture(scope="module")
def uncut_shift_run(tmp_path_factory):
    """The uncut phase-shift run both cuts below are held to (one run: the two cuts' configs differ
    only in the run directory)."""
    cfg = shift_cfg("far", tmp_path_factory.mktemp("uncut"))
    return run.train(replace(cfg, name="uncut"), "test", progress=False)


@pytest.mark.parametrize("k", [3, 2])
def test_a_phase_shift_run_cut_in_b_or_at_a_switch_resumes_as_the_uncut_run(k, tmp_path, monkeypatch, uncut_shift_run):
    """A:2 calls, B:2, A:2, cut after call 3 (inside B: the resumed run builds A's trainer only at
    the return, and its pool must draw the levels the uncut run's drew) or after call 2 (the switch:
    the uncut run restarted the envs on B's pool there). The probe sets and every line match."""
    cfg = shift_cfg("far", tmp_path)
    uncut = uncut_shift_run
    cut = cut_and_resume(cfg, "cut", monkeypatch, k=k)
    assert lines(cut) == lines(uncut)
    assert [r["phase"] for r in lines(uncut)][:: cfg.num_seeds] == ["A1", "A1", "B1", "B1", "A2", "A2"]
    for label in ("A1", "B1"):
        a, b = (np.load(d / "probes" / f"{label}.npz") for d in (uncut, cut))
        assert all(np.array_equal(a[f], b[f]) for f in a.files)
    assert_same_state(final_state(uncut, cfg)[1], final_state(cut, cfg)[1])


def test_a_stop_that_lands_during_a_phase_end_s_save_writes_one_line(tmp_path, monkeypatch):
    """A phase's end (call 2 of A:2 B:2 A:2) forces its line and checkpoint though lines come every 3
    calls; a stop that lands during that save stops there without a second line for the call."""
    cfg = replace(shift_cfg("far", tmp_path), name="r", log_every=3)
    with pytest.raises(run.RunInterrupted):
        run.train(cfg, "test", progress=False, stop=request_during(monkeypatch, "checkpoint", 2))
    d = run.run_path(cfg)
    assert [r["iteration"] for r in lines(d)] == [2, 2]
    assert "stopped by SIGUSR2 after call 2; the newest checkpoint is 2." in (d / "events.log").read_text()
