"""A resumed run is the run it continues, on the JAX MultiRoom, whose envs' state is a pytree that a
checkpoint holds: a run cut after call k (a stop signal, a signal that lands while a call's line or
checkpoint is written, or a process that died between two checkpoints, as the hang watchdog's exit
does) and resumed equals the uncut run bit for bit: every field of every metrics line but the
wall-clock ones, and every leaf of the final train state, for ppo, rnd, far and count with packed
seeds. The phase-shift resumes are in tests/test_resume_shift.py, envpool's Atari resume in
tests/test_resume_atari.py, the same command's same bits in tests/test_same_bits.py."""

import pytest

from farc_jax import run
from farc_jax.config import METHODS, replace
from resume_runs import (assert_cut_run_is_the_uncut_run, assert_same_state, cut_and_resume, final_state, lines,
                         minigrid_cfg, request_during, uncut_run)

pytestmark = pytest.mark.slow  # trainers and runs: not in `make test-fast`


@pytest.fixture(scope="module")
def uncut_rnd(tmp_path_factory):
    """The uncut rnd run that three tests below hold their cut runs to: their configs are
    `minigrid_cfg("rnd")` but for the run directory, so one uncut run serves them all."""
    return uncut_run(minigrid_cfg("rnd", run_dir=str(tmp_path_factory.mktemp("uncut_rnd"))))


@pytest.mark.parametrize("method", METHODS)
def test_a_cut_minigrid_run_resumed_is_the_uncut_run_bit_for_bit(method, tmp_path, monkeypatch, request):
    uncut = request.getfixturevalue("uncut_rnd") if method == "rnd" else None
    assert_cut_run_is_the_uncut_run(minigrid_cfg(method, run_dir=str(tmp_path)), monkeypatch, uncut=uncut)


@pytest.mark.parametrize("where", ["line", "checkpoint"])
def test_a_stop_that_lands_after_the_loop_s_check_still_checkpoints_that_call(where, tmp_path, monkeypatch, uncut_rnd):
    """SLURM's USR2 can land while a call's line or checkpoint is being written, after the loop
    asked whether to stop. The run still stops after that call with its checkpoint (no periodic
    one is due: checkpoint_every 100), and the resumed run is the uncut run."""
    cfg = minigrid_cfg("rnd", run_dir=str(tmp_path))
    uncut = uncut_rnd
    cut_cfg = replace(cfg, name="cut")
    with pytest.raises(run.RunInterrupted):
        run.train(cut_cfg, "test", progress=False, stop=request_during(monkeypatch, where, 2))
    monkeypatch.undo()
    cut = run.run_path(cut_cfg)
    assert "stopped by SIGUSR2 after call 2; the newest checkpoint is 2." in (cut / "events.log").read_text()
    run.train(cut_cfg, "test", resume=True, progress=False)
    assert lines(cut) == lines(uncut)
    assert_same_state(final_state(uncut, cfg)[1], final_state(cut, cfg)[1])


def test_a_stop_that_lands_during_a_save_writes_the_line_the_stop_needs(tmp_path, monkeypatch):
    """With lines every 2 calls, a stop that lands during call 3's save (no line was due) writes
    call 3's line as well as its checkpoint (a periodic one there: checkpoint_every 3)."""
    cfg = replace(minigrid_cfg("rnd", run_dir=str(tmp_path)), name="r", log_every=2, checkpoint_every=3)
    with pytest.raises(run.RunInterrupted):
        run.train(cfg, "test", progress=False, stop=request_during(monkeypatch, "checkpoint", 3))
    d = run.run_path(cfg)
    assert [r["iteration"] for r in lines(d)] == [2, 2, 3, 3]  # two packed seeds
    assert "stopped by SIGUSR2 after call 3; the newest checkpoint is 3." in (d / "events.log").read_text()


def test_a_run_that_died_between_checkpoints_resumes_as_the_uncut_run(tmp_path):
    """Lines written after the newest checkpoint (call 2) belong to the lost interval: dropped and
    made again, equal to the uncut run's."""
    cfg = minigrid_cfg("far", checkpoint_every=2, run_dir=str(tmp_path))
    uncut = run.train(replace(cfg, name="uncut"), "test", progress=False)
    cut = cut_and_resume(cfg, "cut", None, k=3, how="died")
    assert lines(cut) == lines(uncut)
    assert_same_state(final_state(uncut, cfg)[1], final_state(cut, cfg)[1])
