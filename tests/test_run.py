"""The run directory's lifecycle and `farc train`'s command line: bad input stops before compile,
resume refuses another config, a crash keeps the last good checkpoint and resume finishes the run."""

import json

import numpy as np
import pytest

from farc_jax import run, trainer, trainers as run_trainers
from farc_jax.envs import envpool_xla
from farc_jax.commands import train as train_cmd
from farc_jax.config import ConfigError, replace, to_dict
from farc_jax.presets import preset
from farc_jax.log import read_jsonl

pytestmark = pytest.mark.slow  # trainers, commands or subprocesses: not in `make test-fast`


def _cfg(method, **kw):
    return replace(preset("test"), method=method, **kw)


@pytest.mark.parametrize(
    "args, message",
    [
        (["--env.game", "Riverrad"], "unknown Atari game"),
        (["--env.num-envs", "5"], "not divisible by num_minibatches"),
        (["--far.capacity", "2"], "smaller than num_envs"),
        (["--rollout-len", "0"], "rollout_len must be positive"),
        (["--preset", "nope"], "unknown preset"),
    ],
)
def test_bad_input_stops_before_compile(args, message, capsys, tmp_path):
    rc = train_cmd.main(["--preset", "test", "--run-dir", str(tmp_path)] + args)
    assert rc == 2
    err = capsys.readouterr().err
    assert message in err
    assert err.count("\n") == 1
    assert not any(tmp_path.iterdir())


def test_resume_with_an_incompatible_config_is_refused(tmp_path):
    run = tmp_path / "r"
    run.mkdir()
    cfg = preset("test")
    (run / "config.json").write_text(json.dumps({**to_dict(cfg), "preset": "test"}))
    with pytest.raises(ConfigError, match="cannot resume .* env.num_envs was 4 and is now 8"):
        train_cmd.parse_args(["--resume", str(run), "--env.num-envs", "8"])
    cfg2, name, resume = train_cmd.parse_args(["--resume", str(run), "--total-frames", "999"])
    assert cfg2.total_frames == 999 and name == "test" and resume == run
    assert cfg2.env == cfg.env


def _rows(path):
    rows = read_jsonl(path)
    for r in rows:
        r.pop("sps")
        r.pop("time")
    return rows


def test_resume_after_a_crash_continues_the_run(tmp_path, monkeypatch, capsys):
    """Run A goes through uninterrupted; run B's third call returns a non-finite loss, which stops
    it with its last good checkpoint (call 2) kept; resuming B finishes it. B's lines up to the
    crash equal A's, the resumed lines continue where the checkpoint left off."""
    cfg = _cfg("ppo", checkpoint_every=1, total_frames=4 * 8 * 4 * 4, run_dir=str(tmp_path))
    a = run.train(replace(cfg, name="a"), "test", progress=False)
    assert (a / "done.json").exists()
    rows_a = _rows(a / "metrics.jsonl")
    assert [r["iteration"] for r in rows_a] == [1, 2, 3, 4]
    assert not any("rooms_reached" in r or "cells_visited" in r for r in rows_a)  # Atari has no rooms
    assert json.loads((a / "config.json").read_text())["preset"] == "test"
    assert any((a / "tb").iterdir())  # TensorBoard event file
    assert f"env step: {envpool_xla.FIXED}" in (a / "events.log").read_text()  # which step stepped the envs

    real_call = trainer.Trainer.step
    calls = {"n": 0}

    def crashing_call(self, state):
        state, m = real_call(self, state)
        calls["n"] += 1
        if calls["n"] == 3:
            m = m.replace(policy_loss=np.full_like(m["policy_loss"], np.nan))
        return state, m

    monkeypatch.setattr(trainer.Trainer, "step", crashing_call)
    cfg_b = replace(cfg, name="b")
    with pytest.raises(run.RunStopped, match="non-finite policy_loss"):
        run.train(cfg_b, "test", progress=False)
    assert "non-finite policy_loss" in capsys.readouterr().out
    b = tmp_path / "b"
    assert not (b / "done.json").exists()
    from farc_jax.checkpoint import Checkpointer

    ck = Checkpointer(b / "checkpoints")
    assert ck.latest() == 2
    ck.close()
    monkeypatch.setattr(trainer.Trainer, "step", real_call)

    messages = []
    run.train(cfg_b, "test", resume=True, progress=False, log=messages.append)
    assert any("envs restarted" in m for m in messages)
    assert "envs restarted" in (b / "events.log").read_text()
    times = [r["time"] for r in read_jsonl(b / "metrics.jsonl")]
    assert times == sorted(times) and times[2] > times[1] > 0  # the resumed session's clock starts at the kept lines'
    rows_b = _rows(b / "metrics.jsonl")
    assert [r["iteration"] for r in rows_b] == [1, 2, 3, 4]
    assert rows_b[:2] == rows_a[:2]
    for r in rows_b[2:]:
        assert all(r[k] is not None for k in ("policy_loss", "value_loss_ext", "entropy"))
    assert json.loads((b / "done.json").read_text())["iteration"] == 4


def test_a_config_saved_before_a_field_existed_keeps_its_old_behaviour(tmp_path):
    """config.json files written before `ppo.bootstrap_truncation` existed trained with the time
    limit as terminal: they load (and resume) with False, new runs default to True."""
    cfg = _cfg("ppo")
    d = to_dict(cfg)
    del d["ppo"]["bootstrap_truncation"]
    (tmp_path / "config.json").write_text(json.dumps({**d, "preset": "test"}))
    saved, name = run.saved_config(tmp_path)
    assert name == "test" and saved.ppo.bootstrap_truncation is False and cfg.ppo.bootstrap_truncation is True
    assert "bootstrap_truncation" in run.config_change(saved, cfg)
    assert run.config_change(saved, replace(cfg, ppo=replace(cfg.ppo, bootstrap_truncation=False))) is None


def test_config_change_ignores_only_the_groups_the_method_does_not_use():
    cfg = _cfg("ppo")
    other_rnd = replace(cfg, rnd=replace(cfg.rnd, width=7), far=replace(cfg.far, rho=3.0))
    assert run.config_change(cfg, other_rnd) is None  # ppo reads neither
    count = replace(cfg, method="count")
    assert run.config_change(count, replace(count, rnd=other_rnd.rnd)) is None
    assert "count.gamma" in run.config_change(count, replace(count, count=replace(cfg.count, gamma=0.5)))
    rnd_cfg = replace(cfg, method="rnd")
    assert run.config_change(rnd_cfg, replace(rnd_cfg, far=other_rnd.far)) is None
    assert "rnd.width" in run.config_change(rnd_cfg, replace(rnd_cfg, rnd=other_rnd.rnd))
    far_cfg = replace(cfg, method="far")
    assert "far.rho" in run.config_change(far_cfg, replace(far_cfg, far=other_rnd.far))
    assert "method" in run.config_change(cfg, replace(other_rnd, method="rnd"))


# ----------------------------------------------------------------------------------------------
# The hang watchdog
# ----------------------------------------------------------------------------------------------


def test_watchdog_fires_only_on_a_call_far_over_the_median():
    import time

    fired = []
    dog = run.Watchdog(factor=4.0, floor_s=0.5, first_s=3.0, on_hang=fired.append, poll_s=0.02)
    try:
        assert dog.limit() == 3.0  # the first call compiles: no median yet
        for call in range(4):
            dog.begin(call)
            time.sleep(0.05)
            dog.end()
        assert not fired and dog.limit() == 0.5  # 4 x a 0.05 s median is under the floor
        dog.begin(4)
        time.sleep(2.0)
        assert len(fired) == 1 and fired[0].startswith("hang: jitted call 5 has run")
        assert "4 x the median call" in fired[0] and "floor 0.5 s" in fired[0]
    finally:
        dog.close()
    assert run.Watchdog(0.0, 1.0, 1.0, fired.append)._thread is None  # factor 0: off
    # After a phase switch the next call compiles B's program: the first call's limit, not in the median.
    dog = run.Watchdog(factor=4.0, floor_s=0.5, first_s=3.0, on_hang=fired.append, poll_s=0.02)
    try:
        for call in range(3):
            dog.begin(call)
            dog.end()
        dog.compile_next()
        assert dog.limit() == 3.0
        dog.begin(3)
        time.sleep(1.0)  # past the floor, within the compiling call's limit
        dog.end()
        assert len(fired) == 1 and len(dog.durations) == 3 and dog.limit() == 0.5
    finally:
        dog.close()


HANGING_TRAIN = """
import sys, time
from farc_jax import trainer
from farc_jax.commands import train
real = trainer.Trainer.step
calls = {"n": 0}
def step(self, state):
    calls["n"] += 1
    if calls["n"] == 4:
        time.sleep(600)  # a wedged call
    return real(self, state)
trainer.Trainer.step = step
sys.exit(train.main(sys.argv[1:]))
"""


def test_a_hung_call_exits_75_and_resume_finishes_the_run(tmp_path):
    """`farc train` whose 4th jitted call never returns: the watchdog ends the process with exit
    status 75 and a clear message, the checkpoint of call 3 is kept, and --resume finishes the run."""
    import subprocess
    import sys

    d = tmp_path / "h"
    args = ["--preset", "test", "--method", "ppo", "--total-frames", str(6 * 8 * 4 * 4), "--checkpoint-every", "1",
            "--hang-factor", "5", "--hang-floor-s", "3", "--run-dir", str(tmp_path), "--name", "h"]
    proc = subprocess.run([sys.executable, "-c", HANGING_TRAIN] + args, capture_output=True, text=True, timeout=300)
    assert proc.returncode == run.HANG_EXIT, proc.stderr[-2000:]
    assert "farc train: hang: jitted call 4 has run" in proc.stderr
    assert "the last checkpoint (call 3) is kept. Continue with --resume" in proc.stderr
    assert "hang: jitted call 4" in (d / "events.log").read_text()
    assert run.status(d) == "resume" and not (d / "done.json").exists()
    assert train_cmd.main(["--resume", str(d)]) == 0
    assert [r["iteration"] for r in read_jsonl(d / "metrics.jsonl")] == [1, 2, 3, 4, 5, 6]



def test_sigterm_checkpoints_the_last_call_and_resume_goes_on(tmp_path, monkeypatch, capsys):
    """`farc train` on SIGTERM (a batch system's stop): the call under way finishes, its metrics
    line (off the log_every grid) and checkpoint are written, the exit status is 143, and --resume
    continues with no line missing or repeated. A second SIGTERM while it stops is ignored."""
    import signal

    real_call = trainer.Trainer.step
    calls = {"n": 0}

    def signalled_call(self, state):
        out = real_call(self, state)
        calls["n"] += 1
        if calls["n"] == 2:
            signal.raise_signal(signal.SIGTERM)
            signal.raise_signal(signal.SIGTERM)
        return out

    monkeypatch.setattr(trainer.Trainer, "step", signalled_call)
    before = signal.getsignal(signal.SIGTERM)
    args = ["--preset", "test", "--method", "ppo", "--run-dir", str(tmp_path), "--name", "r",
            "--total-frames", str(4 * 8 * 4 * 4), "--log-every", "3", "--checkpoint-every", "100"]
    assert train_cmd.main(args) == 128 + signal.SIGTERM
    assert signal.getsignal(signal.SIGTERM) is before  # the handler is gone again
    err = capsys.readouterr().err
    assert "stopped by SIGTERM after call 2; the newest checkpoint is 2" in err
    run_dir = tmp_path / "r"
    assert [r["iteration"] for r in read_jsonl(run_dir / "metrics.jsonl")] == [2]
    assert "stopped by SIGTERM after call 2" in (run_dir / "events.log").read_text()
    assert run.status(run_dir) == "resume"

    monkeypatch.setattr(trainer.Trainer, "step", real_call)
    assert train_cmd.main(["--resume", str(run_dir)]) == 0
    assert [r["iteration"] for r in read_jsonl(run_dir / "metrics.jsonl")] == [2, 3, 4]
    assert (run_dir / "done.json").exists()


def test_a_second_ctrl_c_stops_at_once():
    import signal

    before = signal.getsignal(signal.SIGINT)
    stop = run.StopRequest().install((signal.SIGINT,))
    try:
        signal.raise_signal(signal.SIGINT)
        assert stop and stop.signum == signal.SIGINT
        with pytest.raises(KeyboardInterrupt):
            signal.raise_signal(signal.SIGINT)
    finally:
        stop.restore()
    assert signal.getsignal(signal.SIGINT) is before


@pytest.fixture
def library_hooks_restored(monkeypatch):
    """A run that fails leaves `faults.LibraryNoise`'s log filters and stderr filter in place for
    the rest of the process (orbax's threads may still print); tests that fail runs on purpose put
    them back after, so that later tests see the loggers as they were."""
    import logging
    import sys

    monkeypatch.setattr(sys, "stderr", sys.stderr)
    monkeypatch.setattr(sys, "unraisablehook", sys.unraisablehook)
    for name in ("absl", "asyncio"):
        logger = logging.getLogger(name)
        monkeypatch.setattr(logger, "filters", list(logger.filters))


class _NoTrainer:
    """A trainer that cannot be built (a missing device, a bad env): the start fails before its
    first call, after the run directory was written. It notes what the directory held then."""

    seen: list[list[str]] = []

    def __init__(self, cfg):
        self.seen.append(sorted(p.name for p in run.run_path(cfg).iterdir()))
        raise RuntimeError("no trainer")


def test_a_start_that_fails_before_its_first_call_leaves_the_directory_startable(tmp_path, monkeypatch,
                                                                                library_hooks_restored):
    """The failed start had written config.json and checkpoints/; it takes them back:
    a directory it made is gone, one that was there keeps what it held (and events.log), and the
    next plain start is not refused (it fails again on the trainer, not on the directory)."""
    monkeypatch.setattr(run_trainers, "Trainer", _NoTrainer)
    _NoTrainer.seen.clear()
    cfg = replace(preset("test"), run_dir=str(tmp_path), name="f", hang_factor=0.0)
    with pytest.raises(RuntimeError, match="no trainer"):
        run.train(cfg, progress=False)
    assert {"config.json", "checkpoints", "lock"} <= set(_NoTrainer.seen[0])
    assert not (tmp_path / "f").exists()

    old = tmp_path / "g"
    old.mkdir()
    (old / "notes.txt").write_text("mine\n")
    (old / "events.log").write_text("earlier\n")
    for _ in range(2):
        with pytest.raises(RuntimeError, match="no trainer"):
            run.train(replace(cfg, name="g"), progress=False)
        assert sorted(p.name for p in old.iterdir()) == ["events.log", "lock", "notes.txt"]
        assert run.status(old) == "new"


def test_a_run_with_lines_and_no_checkpoint_is_refused_with_how_to_start_it(tmp_path, monkeypatch, capsys,
                                                                            library_hooks_restored):
    """A run that wrote metrics lines but stopped before its first checkpoint keeps them; a plain
    start then says in one sentence that it cannot be resumed and how to start it again."""
    monkeypatch.setattr(run_trainers, "Trainer", _NoTrainer)
    d = tmp_path / "r"
    (d / "checkpoints").mkdir(parents=True)
    (d / "metrics.jsonl").write_text('{"iteration": 1}\n')
    args = ["--preset", "test", "--run-dir", str(tmp_path), "--name", "r"]
    assert train_cmd.main(args) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "stopped before its first checkpoint, so it cannot be resumed" in err
    assert f"remove {d} (or move it aside) to start it again" in err
    assert (d / "metrics.jsonl").read_text() == '{"iteration": 1}\n'
    assert run.next_step(d).startswith("It has no checkpoint to resume")
    (d / "checkpoints" / "3").mkdir()
    assert run.next_step(d) == f"Continue with --resume {d}."
