"""A resumed run is the run it continues. On the JAX MultiRoom, whose envs' state is a pytree that a
checkpoint holds, a run cut after call k (a stop signal, or a process that died between two
checkpoints, as the hang watchdog's exit does) and resumed equals the uncut run bit for bit: every
field of every metrics line but the wall-clock ones, and every leaf of the final train state, for
ppo, rnd, far and count with packed seeds, and for a phase-shift run cut inside phase B and at a
phase's end. On envpool's Atari the envs restart on a resume; there the checkpoint written at a stop
holds the state after the last completed call (compared with an uncut run's state at that call),
and the restored state equals the checkpointed one leaf for leaf but the env and the policy's
recurrent state. Two runs of one config give identical lines, with a cold and a warm compilation
cache."""

import signal

import jax
import numpy as np
import pytest

from farc_jax import experiment, loop, run, sinks, trainer
from farc_jax.checkpoint import Checkpointer
from farc_jax.config import METHODS, override, preset, replace
from farc_jax.log import read_jsonl

pytestmark = pytest.mark.slow  # trainers and runs: not in `make test-fast`

CLOCK = ("time", "sps")
"""The metrics line's wall-clock fields: the only ones a cut may change."""
CALL_STEPS = 32
"""Steps per seed of one call of the `minigrid-test` preset (4 envs x 8 steps x 1 iteration)."""
FAR_SET = ("far.capacity=10", "far.rho=1.0", "far.psi=0.5", "far.cos_skip=1.0", "far.warmup=4")
"""FAR settings that fragment and recall within a few calls, so that the LTM's slots and counters move."""


def minigrid_cfg(method: str, calls: int = 5, seeds: int = 2, **kw):
    cfg = preset("minigrid-test")
    cfg = replace(cfg, method=method, num_seeds=seeds, total_frames=calls * CALL_STEPS,
                  env=replace(cfg.env, num_levels=16), **kw)
    for key, value in experiment.parse_set(FAR_SET):
        cfg = override(cfg, key, value)
    return cfg


def lines(run_dir):
    return [{k: v for k, v in r.items() if k not in CLOCK} for r in read_jsonl(run_dir / "metrics.jsonl")]


def final_state(run_dir, cfg):
    """(leaves, meta) of the run's newest checkpoint, in the layout its trainer writes."""
    tr = trainer.make_train(cfg)
    try:
        template = tr.checkpoint_tree(tr.abstract_state())
    finally:
        tr.close()
    ck = Checkpointer(run_dir / "checkpoints")
    try:
        call, tree, meta = ck.restore(jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), template))
    finally:
        ck.close()
    return call, tree, meta


def assert_same_state(a, b):
    la, lb = jax.tree.leaves_with_path(a), jax.tree.leaves_with_path(b)
    assert [p for p, _ in la] == [p for p, _ in lb]
    for (path, x), (_, y) in zip(la, lb):
        x, y = np.asarray(x), np.asarray(y)
        assert x.dtype == y.dtype and x.shape == y.shape, jax.tree_util.keystr(path)
        assert np.array_equal(x, y, equal_nan=True), jax.tree_util.keystr(path)


def stop_after(monkeypatch, k: int) -> run.StopRequest:
    """A stop request (as SIGTERM makes) raised during the k-th jitted call of the next run."""
    request = run.StopRequest()
    real = trainer.Trainer.step
    calls = {"n": 0}

    def step(self, state):
        out = real(self, state)
        calls["n"] += 1
        if calls["n"] == k:
            request.request(signal.SIGTERM)
        return out

    monkeypatch.setattr(trainer.Trainer, "step", step)
    return request


def cut_and_resume(cfg, name, monkeypatch, k: int, how: str = "signal"):
    """Run `cfg` as `name`, cut after call k, then resumed to its end; returns its run directory."""
    cfg = replace(cfg, name=name)
    if how == "signal":
        request = stop_after(monkeypatch, k)
        with pytest.raises(run.RunInterrupted):
            run.train(cfg, "test", progress=False, stop=request)
        monkeypatch.undo()
    else:  # died after call k with its newest checkpoint older (checkpoint_every 2): the watchdog's exit
        run.train(cfg, "test", progress=False, stop_after_calls=k)
    run_dir = run.run_path(cfg)
    assert not (run_dir / "done.json").exists()
    run.train(cfg, "test", resume=True, progress=False)
    assert (run_dir / "done.json").exists()
    return run_dir


@pytest.mark.parametrize("method", METHODS)
def test_a_cut_minigrid_run_resumed_is_the_uncut_run_bit_for_bit(method, tmp_path, monkeypatch):
    cfg = minigrid_cfg(method, run_dir=str(tmp_path))
    uncut = run.train(replace(cfg, name="uncut"), "test", progress=False)
    cut = cut_and_resume(cfg, "cut", monkeypatch, k=2)
    assert lines(cut) == lines(uncut)
    assert len(lines(uncut)) == 5 * cfg.num_seeds
    (ca, a, meta_a), (cb, b, meta_b) = final_state(uncut, cfg), final_state(cut, cfg)
    assert ca == cb == 5 and meta_a == meta_b
    assert_same_state(a, b)
    assert "envs and every RNG restored from the checkpoint (exact)" in (cut / "events.log").read_text()


def request_during(monkeypatch, where: str, k: int) -> run.StopRequest:
    """A stop request that lands after the loop's stop check of call k: while call k's metrics line
    is written (`line`) or while its checkpoint is saved (`checkpoint`)."""
    request = run.StopRequest()
    owner, name = {"line": (sinks.MetricLines, "write"), "checkpoint": (loop.Checkpoints, "after_call")}[where]
    real = getattr(owner, name)

    def wrapped(self, state_or_tree, done, *args, **kw):
        out = real(self, state_or_tree, done, *args, **kw)
        if done == k:
            request.request(signal.SIGUSR2)
        return out

    monkeypatch.setattr(owner, name, wrapped)
    return request


@pytest.mark.parametrize("where", ["line", "checkpoint"])
def test_a_stop_that_lands_after_the_loop_s_check_still_checkpoints_that_call(where, tmp_path, monkeypatch):
    """SLURM's USR2 can land while a call's line or checkpoint is being written, after the loop
    asked whether to stop. The run still stops after that call with its checkpoint (no periodic
    one is due: checkpoint_every 100), and the resumed run is the uncut run."""
    cfg = minigrid_cfg("rnd", run_dir=str(tmp_path))
    uncut = run.train(replace(cfg, name="uncut"), "test", progress=False)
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


def shift_cfg(method: str, tmp_path):
    cfg = minigrid_cfg(method, calls=6, seeds=2, run_dir=str(tmp_path))
    return replace(cfg, shift=replace(cfg.shift, phases=("A:64", "B:64", "A:64"), b=("floor_colour=blue",),
                                      probe_size=40, probe_every=2))


@pytest.mark.parametrize("k", [3, 2])
def test_a_phase_shift_run_cut_in_b_or_at_a_switch_resumes_as_the_uncut_run(k, tmp_path, monkeypatch):
    """A:2 calls, B:2, A:2, cut after call 3 (inside B: the resumed run builds A's trainer only at
    the return, and its pool must draw the levels the uncut run's drew) or after call 2 (the switch:
    the uncut run restarted the envs on B's pool there). The probe sets and every line match."""
    cfg = shift_cfg("far", tmp_path)
    uncut = run.train(replace(cfg, name="uncut"), "test", progress=False)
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


SAME_COMMAND = {
    "minigrid": ["--preset", "minigrid-test", "--method", "rnd", "--num-seeds", "2", "--env.num-levels", "16",
                 "--total-frames", str(3 * CALL_STEPS)],
    "atari": ["--preset", "test", "--method", "far", "--num-seeds", "2", "--total-frames", str(3 * 4 * 8 * 4)],
}


@pytest.mark.parametrize("suite", sorted(SAME_COMMAND))
def test_the_same_command_gives_the_same_bits_with_a_cold_and_a_warm_cache(suite, tmp_path):
    """`farc train` twice with one config (packed seeds) in fresh processes: the first compiles into
    an empty compilation cache, the second reads its programs from it (the init race of envpool's
    warm-up showed only then). Identical lines and final state."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": str(tmp_path / "cache")}
    dirs = []
    for name in ("cold", "warm"):
        args = SAME_COMMAND[suite] + ["--run-dir", str(tmp_path), "--name", name]
        out = subprocess.run([sys.executable, "-m", "farc_jax.cli", "train", *args], cwd=root, env=env,
                             capture_output=True, text=True, timeout=600)
        assert out.returncode == 0, out.stderr[-3000:]
        dirs.append(tmp_path / name)
        if name == "cold":
            assert any((tmp_path / "cache").iterdir())  # the first run filled the cache
    a, b = dirs
    assert lines(a) == lines(b) and len(lines(a)) == 3 * 2
    from farc_jax.log import saved_config

    cfg, _ = saved_config(a)
    assert_same_state(final_state(a, cfg)[1], final_state(b, cfg)[1])


def test_one_seed_run_twice_in_one_process_gives_the_same_bits(tmp_path):
    """The one-seed Atari trainer (no vmap over seeds), twice in one process (the second on the
    programs the first compiled)."""
    cfg = replace(preset("test"), method="rnd", total_frames=2 * 4 * 8 * 4, run_dir=str(tmp_path))
    a = run.train(replace(cfg, name="a"), "test", progress=False)
    b = run.train(replace(cfg, name="b"), "test", progress=False)
    assert lines(a) == lines(b)
    assert_same_state(final_state(a, cfg)[1], final_state(b, cfg)[1])


def trainer_state_after(cfg, calls: int):
    """The checkpoint tree of `cfg`'s state after `calls` jitted calls, made by a trainer directly
    (init and step), outside the run loop and its checkpoints."""
    tr = trainer.make_train(cfg)
    try:
        state = tr.init()
        for _ in range(calls):
            state, _ = tr.step(state)
        return jax.device_get(tr.checkpoint_tree(state))
    finally:
        tr.close()


@pytest.mark.parametrize("suite", ["atari", "minigrid"])
def test_the_stop_checkpoint_holds_the_state_after_the_last_completed_call(suite, tmp_path, monkeypatch):
    """Stopped by a signal during call 2: the checkpoint the stop writes is number 2 and holds, leaf
    for leaf, the state a trainer has after 2 calls of the same config (Atari: envpool's pool, whose
    state a checkpoint does not hold; MiniGrid: the env handle too)."""
    if suite == "atari":
        cfg = replace(preset("test"), method="far", num_seeds=2, total_frames=4 * 4 * 8 * 4, checkpoint_every=100,
                      run_dir=str(tmp_path), name="cut")
    else:
        cfg = minigrid_cfg("far", calls=4, checkpoint_every=100, run_dir=str(tmp_path), name="cut")
    request = stop_after(monkeypatch, 2)
    with pytest.raises(run.RunInterrupted):
        run.train(cfg, "test", progress=False, stop=request)
    monkeypatch.undo()
    call, saved, meta = final_state(tmp_path / "cut", cfg)
    assert call == 2 and meta["call"] == 2 and meta["iteration"] == 2 * cfg.iters_per_call
    want = trainer_state_after(cfg, 2)
    assert ("handle" in want) == (suite == "minigrid")
    assert_same_state(saved, want)


def test_an_atari_resume_restores_everything_but_the_envs_and_the_policy_carry(tmp_path, monkeypatch):
    """envpool's envs cannot be saved: the resumed state is the checkpoint's, leaf for leaf, except the
    env carry (fresh resets) and the policy's recurrent state (zeros); events.log says so."""
    cfg = replace(preset("test"), method="far", total_frames=3 * 4 * 8 * 4, checkpoint_every=1, run_dir=str(tmp_path), name="r")
    cfg = replace(cfg, ppo=replace(cfg.ppo, policy="lstm"))
    run.train(cfg, "test", progress=False, stop_after_calls=2)
    _, saved, _ = final_state(tmp_path / "r", cfg)
    first = {}
    real = trainer.Trainer.step

    def step(self, state):
        first.setdefault("state", jax.device_get(state))
        return real(self, state)

    monkeypatch.setattr(trainer.Trainer, "step", step)
    run.train(cfg, "test", resume=True, progress=False)
    got = first["state"]
    assert int(got.iteration) == int(saved["iteration"])
    agent = saved["agent"]
    assert_same_state(got.agent.replace(carry=agent.carry), agent)  # all but the carry
    assert all(not np.any(np.asarray(x)) for x in jax.tree.leaves(got.agent.carry))  # carry: zeros
    assert any(np.any(np.asarray(x)) for x in jax.tree.leaves(agent.carry))  # ... and it was not before
    assert not np.array_equal(np.asarray(got.env.obs), np.asarray(saved["env"].obs))  # fresh resets
    assert "envs restarted (envpool state cannot be saved)" in (tmp_path / "r" / "events.log").read_text()
