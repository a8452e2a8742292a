"""What the resume tests share (tests/test_resume*.py, tests/test_same_bits.py, tests/test_minatar.py):
small MiniGrid configs, a run's metrics lines without the clock, its newest checkpoint read back, a
leaf-for-leaf comparison of two states, and runs cut by a stop signal (or a death) and resumed."""

import signal

import jax
import numpy as np
import pytest

from farc_jax import experiment, loop, run, sinks, trainer
from farc_jax.checkpoint import Checkpointer
from farc_jax.config import override, replace
from farc_jax.log import read_jsonl
from farc_jax.presets import preset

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


def uncut_run(cfg):
    """`cfg` run uncut, as `uncut`; returns its run directory."""
    return run.train(replace(cfg, name="uncut"), "test", progress=False)


def assert_cut_run_is_the_uncut_run(cfg, monkeypatch, calls: int = 5, uncut=None):
    """`cfg` run uncut and cut by a stop signal after call 2, then resumed (on a suite whose envs a
    checkpoint holds): the same lines, `calls` of them per seed, the same final checkpoint (number
    `calls`) leaf for leaf, and the events log saying the envs were restored. Returns the final state.
    `uncut`: the directory of the uncut run where the caller has run it already (`uncut_run` of
    `cfg` in another run directory, shared by tests that hold their cuts to the same run)."""
    if uncut is None:
        uncut = uncut_run(cfg)
    cut = cut_and_resume(cfg, "cut", monkeypatch, k=2)
    assert lines(cut) == lines(uncut)
    assert len(lines(uncut)) == calls * cfg.num_seeds
    (ca, a, meta_a), (cb, b, meta_b) = final_state(uncut, cfg), final_state(cut, cfg)
    assert ca == cb == calls and meta_a == meta_b
    assert_same_state(a, b)
    assert "envs and every RNG restored from the checkpoint (exact)" in (cut / "events.log").read_text()
    return a
