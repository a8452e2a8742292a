"""The run loop's parts (`farc_jax/loop.py`), each on its own, with stand-ins for the trainer and
its state (a state is anything with `agent`, `env` and `iteration`; checkpoints are real orbax
saves): Stops, Checkpoints, the trainers (PlainRun, or shift.Phases), Resume, and close_all. The loop they make is tested
end to end in test_run.py, test_faults.py and test_shift.py."""

import json
import signal
from dataclasses import dataclass, field

import numpy as np
import pytest

from farc_jax import loop, shift, trainers as run_trainers
from farc_jax.config import ConfigError, replace
from farc_jax.presets import preset
from farc_jax.log import read_jsonl


@dataclass
class State:
    iteration: int = 0
    agent: dict = field(default_factory=lambda: {"w": np.zeros(3, np.float32)})
    env: dict = field(default_factory=lambda: {"e": np.zeros(2, np.int32)})


def tree(state):
    """A stand-in state's checkpoint tree (`Trainer.checkpoint_tree` of a pool whose state is not saved)."""
    return {"agent": state.agent, "env": state.env, "iteration": state.iteration}


class FakePool:
    env_step, state_savable = "a stand-in step", False


class FakeTrainer:
    """Calls that add one iteration and set the weights to it; a call may come back non-finite."""

    T, N, num_calls = 8, 4, 6
    pool = FakePool()

    def __init__(self, bad_at: int | None = None):
        self.bad_at, self.restored, self.closed = bad_at, None, False

    def init(self):
        return State()

    def checkpoint_tree(self, state):
        return tree(state)

    def checkpoint_layouts(self, state):
        return [tree(state)]

    def restore(self, state, saved, fresh_envs=False):
        self.restored = saved
        return State(int(saved["iteration"]), {"w": np.asarray(saved["agent"]["w"])}, state.env)

    def step(self, state):
        it = state.iteration + 1
        return State(it, {"w": np.full(3, it, np.float32)}, state.env), {"it": it}

    def non_finite(self, metrics):
        return ["policy_loss"] if metrics["it"] == self.bad_at else []

    def close(self):
        self.closed = True


class FakeTrainers:
    """A plain run's trainers (`trainers.PlainRun`): one trainer, whatever the call."""

    def __init__(self, trainer):
        self.trainer, self.started = trainer, []

    def start(self, call):
        self.started.append(call)
        return self.trainer

    def is_end(self, call):
        return False

    def set_env_resets(self, counts):
        self.env_resets = counts

    def lines_kept(self, lines):
        self.lines = lines


def _cfg(tmp_path, **kw):
    return replace(preset("test"), run_dir=str(tmp_path), name="r", hang_factor=0.0, **kw)


def _saved_run(tmp_path, cfg, calls):
    """A run directory with checkpoints after each of `calls` (fake states) and one metrics line per call."""
    d = tmp_path / "r"
    d.mkdir(exist_ok=True)
    ck = loop.Checkpoints(cfg, d)
    for c in calls:
        ck.after_call(tree(State(c, {"w": np.full(3, c, np.float32)})), c, 32, force=True)
    ck.close()
    (d / "metrics.jsonl").write_text("".join(json.dumps({"iteration": i, "time": 10.0 * i}) + "\n" for i in range(1, 6)))
    return d


def test_checkpoints_save_every_n_calls_when_forced_and_keep_the_frames_asked_for(tmp_path):
    # The test preset: 4 envs x 8 steps, 1 iteration per call, 4 frames per step: 128 frames a call.
    cfg = _cfg(tmp_path, checkpoint_every=3, checkpoint_keep_at=(200, 512))
    ck = loop.Checkpoints(cfg, tmp_path / "r")
    assert ck.copies == 4 and ck.latest() is None
    for done in range(1, 6):
        ck.after_call(tree(State(done)), done, 32, force=done == 5)
    ck.wait(kept=True)
    assert ck.latest_ckpts.steps() == [3, 5]  # every 3rd call, and the forced last one
    assert ck.kept.steps() == [256, 512]  # the first calls at or past 200 and 512 frames
    ck.close()
    assert loop.Checkpoints(_cfg(tmp_path), tmp_path / "r", resume=True).latest() == 5
    with pytest.raises(ConfigError, match="it has no checkpoint"):
        loop.Checkpoints(cfg, tmp_path / "empty", resume=True)


def test_stops_end_the_loop_on_a_count_a_signal_or_a_non_finite_loss(tmp_path):
    cfg = _cfg(tmp_path)
    d = tmp_path / "r"
    d.mkdir()
    ck = loop.Checkpoints(cfg, d)
    request, said = loop.StopRequest(), []
    stops = loop.Stops(cfg, d, request, 2, 1, ck, None, said.append)
    assert not stops.before_call(1) and not stops.before_call(2) and stops.before_call(3)
    state, metrics = stops.call(FakeTrainer(), State(4), 4)
    assert state.iteration == 5 and metrics == {"it": 5}
    with pytest.raises(loop.RunStopped, match=r"non-finite policy_loss at iteration 5; no checkpoint was written yet\. "
                                              r"Nothing of it was kept"):
        stops.call(FakeTrainer(bad_at=5), State(4), 4)
    assert not stops.stopping(3, 6)
    request.request(signal.SIGTERM)
    assert stops.stopping(3, 6) and not stops.stopping(6, 6)
    ck.after_call(tree(State(3)), 3, 32, force=True)
    with pytest.raises(loop.RunInterrupted, match=f"stopped by SIGTERM after call 3; the newest checkpoint is 3. "
                                                  f"Continue with --resume {d}"):
        stops.interrupt(3)
    assert "stopped by SIGTERM after call 3" in (d / "events.log").read_text()
    with pytest.raises(loop.RunInterrupted):
        loop.Stops(cfg, d, request, None, 0, ck, None, said.append).before_call(0)  # asked for before the call
    # Mid-run, a request seen before a call ends the run there only where nothing is lost: the last
    # call's checkpoint written (a request during a phase switch). Else the run stops after this
    # call, with this call's checkpoint.
    later = loop.Stops(cfg, d, request, None, 0, ck, None, said.append)
    with pytest.raises(loop.RunInterrupted, match="after call 3; the newest checkpoint is 3"):
        later.before_call(3)
    assert not later.before_call(4)
    saves = []
    real_save = ck.latest_ckpts.save
    ck.latest_ckpts.save = lambda *a, **k: saves.append(a[0]) or real_save(*a, **k)
    ck.after_call(tree(State(3)), 3, 32, force=True)  # a call is saved once, however often forced
    ck.after_call(tree(State(4)), 4, 32, force=True)
    ck.after_call(tree(State(4)), 4, 32, force=True)
    assert saves == [4] and ck.latest() == 4
    # Metrics that wait for a line keep the run going to the end of this call, even where the
    # last call's checkpoint is written (a periodic one between two lines).
    assert not later.before_call(4, settled=False)
    with pytest.raises(loop.RunInterrupted, match="after call 4; the newest checkpoint is 4"):
        later.before_call(4)
    stops.close()
    later.close()
    ck.close()


def test_the_trainers_part_builds_one_trainer_for_a_plain_run(tmp_path, monkeypatch):
    built = []
    monkeypatch.setattr(run_trainers, "Trainer", lambda cfg: built.append(FakeTrainer()) or built[-1])
    parts = run_trainers.trainers_for(_cfg(tmp_path), tmp_path, print)
    assert isinstance(parts, run_trainers.PlainRun)
    assert parts.start(0) is parts.start(4) is built[0] and len(built) == 1
    assert not any(parts.is_end(c) for c in range(10)) and parts.row_fields(built[0], State(), 1) is None
    parts.close()
    assert built[0].closed


def test_the_trainers_part_ends_phases_where_the_schedule_does(tmp_path):
    cfg = replace(preset("minigrid-test"), run_dir=str(tmp_path), name="s",
                  shift=replace(preset("minigrid-test").shift, phases=("A:100", "B:1k", "A:64"), b=("floor_colour=blue",)))
    parts = run_trainers.trainers_for(cfg, tmp_path, print)
    assert isinstance(parts, shift.Phases)
    assert [c for c in range(40) if parts.is_end(c)] == [4, 36]  # not the run's last call (38)
    parts.close()


def test_resume_starts_a_new_run_writes_its_config_and_says_what_it_took_over(tmp_path):
    cfg = _cfg(tmp_path)
    d = tmp_path / "r"
    ck = loop.Checkpoints(cfg, d)
    said, trainers = [], FakeTrainers(FakeTrainer())
    begin = loop.Resume(cfg, d, False, said.append)
    trainer, state = begin.start(ck, trainers, "test", took_over="took over the lock of pid 1")
    assert trainer is trainers.trainer and state.iteration == 0 and (begin.start_call, begin.time_before) == (0, 0.0)
    assert json.loads((d / "config.json").read_text())["preset"] == "test" and trainers.started == [0]
    assert said == ["took over the lock of pid 1"] and "took over the lock of pid 1" in (d / "events.log").read_text()
    ck.close()


def test_resume_restores_the_newest_readable_checkpoint_and_drops_the_lost_lines(tmp_path):
    import shutil

    cfg = _cfg(tmp_path)
    d = _saved_run(tmp_path, cfg, [2, 4])
    shutil.rmtree(d / "checkpoints" / "4" / "state")  # the newest is damaged
    ck = loop.Checkpoints(cfg, d, resume=True)
    said, trainers = [], FakeTrainers(FakeTrainer())
    begin = loop.Resume(cfg, d, True, said.append)
    trainer, state = begin.start(ck, trainers, "test")
    assert begin.start_call == 2 and state.iteration == 2 and np.all(state.agent["w"] == 2)
    assert trainers.started == [4, 2]  # the newest's trainer first, then the one of the checkpoint that restored
    assert [r["iteration"] for r in read_jsonl(d / "metrics.jsonl")] == [1, 2] and begin.time_before == 20.0
    assert said[0].startswith("skipped checkpoint 4:") and said[-1].startswith(f"resumed {d} from the checkpoint at "
                                                                                "iteration 2 (call 2)")
    assert [p.name.split(".")[0] for p in (d / "damaged_checkpoints").iterdir()] == ["4"]
    ck.close()


def test_resume_refuses_another_config_s_checkpoint(tmp_path):
    cfg = _cfg(tmp_path)
    d = _saved_run(tmp_path, cfg, [2])
    ck = loop.Checkpoints(cfg, d, resume=True)

    class Wider(FakeTrainer):
        def init(self):
            return State(agent={"w": np.zeros(5, np.float32)})

    with pytest.raises(ConfigError, match=f"cannot resume {d}: .*it was written by another config"):
        loop.Resume(cfg, d, True, print).start(ck, FakeTrainers(Wider()), "test")
    ck.close()


def test_close_all_closes_every_part_and_raises_the_first_failure():
    closed = []

    class Part:
        def __init__(self, name, fails=False):
            self.name, self.fails = name, fails

        def close(self):
            closed.append(self.name)
            if self.fails:
                raise OSError(f"{self.name} failed")

    with pytest.raises(OSError, match="b failed"):
        loop.close_all([Part("a"), Part("b", True), Part("c", True)])
    assert closed == ["a", "b", "c"]
    with pytest.raises(KeyError):  # an error already on its way is not replaced by a close's
        try:
            raise KeyError("first")
        finally:
            loop.close_all([Part("d", True)])
