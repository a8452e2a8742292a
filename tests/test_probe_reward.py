"""RND's probe reward is the prediction error over the reward filter's std, on both scoring paths:
the checkpoint probe's (`analysis.score_observations`, `farc probe`) and the phase shift's probe
sets' (`shift.ProbeScorer.evaluate`), on a state whose reward statistics are far from 1 (and differ
between the packed seeds), against the raw error / std computed here from the state's fields."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from farc_jax import analysis, shift, trainer
from farc_jax.config import replace
from farc_jax.presets import preset
from farc_jax.stats import RunningMeanStd

pytestmark = pytest.mark.slow  # builds a trainer: not in `make test-fast`

REW_VAR = (16.0, 0.04)
"""The packed seeds' reward variances (std 4 and 0.2): a raw error is off by 4x and 5x."""


def _raw_errors(tr, agent, obs):
    """[P] RND's raw error of obs [P, ...] for one seed's `agent`: the one-hot input normalized and
    clipped in NumPy (float64) under `agent.obs_rms`, the nets, half the squared error in NumPy."""
    x = np.asarray(tr.curiosity.encode(jnp.asarray(obs)), np.float64)
    clip = tr.cfg.rnd.obs_clip
    x = np.clip((x - np.asarray(agent.obs_rms.mean, np.float64))
                / np.sqrt(np.asarray(agent.obs_rms.var, np.float64) + 1e-8), -clip, clip)
    x = jnp.asarray(x, jnp.float32)
    phi = np.asarray(tr.curiosity.target.apply(agent.target, x), np.float64)
    pred = np.asarray(tr.curiosity.spec.apply(agent.curiosity.params, x), np.float64)
    return 0.5 * np.sum((pred - phi) ** 2, axis=-1)


def test_rnd_probe_reward_is_the_raw_error_over_the_reward_std():
    cfg = replace(preset("minigrid-test"), method="rnd", num_seeds=2)
    tr = trainer.make_train(cfg)
    try:
        state = tr.init()
        cur = state.agent.curiosity
        rms = RunningMeanStd(mean=cur.rew_rms.mean, var=jnp.asarray(REW_VAR, jnp.float32), count=cur.rew_rms.count)
        state = state.replace(agent=state.agent.replace(curiosity=cur.replace(rew_rms=rms)))
        probe = shift.collect(tr, state, 16, "A1", 32)
        agents = [jax.tree.map(lambda v, s=s: v[s], jax.device_get(state.agent)) for s in range(2)]
        raw = [_raw_errors(tr, agents[s], probe.obs[s]) for s in range(2)]
        std = [np.sqrt(float(agents[s].curiosity.rew_rms.var) + 1e-8) for s in range(2)]
        np.testing.assert_allclose(std, np.sqrt(REW_VAR), rtol=1e-6)
        assert all(r.mean() > 0 for r in raw)

        # The checkpoint probe (seed 0's curiosity).
        got = analysis.score_observations(tr, state, probe.obs[0])
        np.testing.assert_allclose(got, raw[0] / std[0], rtol=1e-4,
                                   err_msg="farc probe: RND's score is not the raw error / sqrt(rew_rms.var + 1e-8)")

        # The shift's probe set, every packed seed under its own reward std (statistics = the set's).
        rows = shift.ProbeScorer(tr).evaluate(state, probe)
        assert len(rows) == 2
        for s in range(2):
            assert rows[s]["probe_A1_error"] == pytest.approx(raw[s].mean(), rel=1e-4)
            assert rows[s]["probe_A1_reward"] == pytest.approx((raw[s] / std[s]).mean(), rel=1e-4), (
                f"shift probe set, seed {s}: probe_A1_reward {rows[s]['probe_A1_reward']} is not the raw error "
                f"{raw[s].mean()} / std {std[s]}")
    finally:
        tr.close()
