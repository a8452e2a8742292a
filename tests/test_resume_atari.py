"""On envpool's Atari the envs restart on a resume: the checkpoint written at a stop holds the state
after the last completed call (compared with a trainer's state after that many calls, on Atari and
on the MultiRoom), and the restored state equals the checkpointed one leaf for leaf but the env and
the policy's recurrent state."""

import jax
import numpy as np
import pytest

from farc_jax import run, trainer
from farc_jax.config import replace
from farc_jax.presets import preset
from resume_runs import assert_same_state, final_state, minigrid_cfg, stop_after

pytestmark = pytest.mark.slow  # trainers and runs: not in `make test-fast`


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


def atari_far_lstm():
    """The `test` preset's FAR with the LSTM policy (a recurrent state for the resume to reset) and 2
    packed seeds: both Atari tests below run it, so that they compile one program."""
    cfg = replace(preset("test"), method="far", num_seeds=2)
    return replace(cfg, ppo=replace(cfg.ppo, policy="lstm"))


@pytest.mark.parametrize("suite", ["atari", "minigrid"])
def test_the_stop_checkpoint_holds_the_state_after_the_last_completed_call(suite, tmp_path, monkeypatch):
    """Stopped by a signal during call 2: the checkpoint the stop writes is number 2 and holds, leaf
    for leaf, the state a trainer has after 2 calls of the same config (Atari: envpool's pool, whose
    state a checkpoint does not hold; MiniGrid: the env handle too)."""
    if suite == "atari":
        cfg = replace(atari_far_lstm(), total_frames=4 * 4 * 8 * 4, checkpoint_every=100, run_dir=str(tmp_path),
                      name="cut")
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
    cfg = replace(atari_far_lstm(), total_frames=3 * 4 * 8 * 4, checkpoint_every=1, run_dir=str(tmp_path), name="r")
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
