"""The same-session A/B against CleanRL (experiments/perf/cleanrl_ab.py) measures what it says: its
adaptations of CleanRL's script apply exactly once or stop the run, its steps/s over iterations
2..N is read right from CleanRL's cumulative prints, and its FLOP hand count of the full-size nets
agrees with XLA's cost analysis of the same networks."""

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

ROOT = Path(__file__).parent.parent
sys.path.insert(0, str(ROOT / "experiments" / "perf"))
import cleanrl_ab  # noqa: E402

from farc_jax import nets  # noqa: E402
from farc_jax import benchmark as bench  # noqa: E402


def test_every_adaptation_applies_once_or_the_run_stops_naming_it():
    source = "".join(old + "\n# between\n" for old, _, _ in cleanrl_ab.ADAPTATIONS)
    out = cleanrl_ab.adapt(source)
    for old, new, _ in cleanrl_ab.ADAPTATIONS:
        assert new in out
    missing = source.replace('env_type="gym"', "env_type=None")
    with pytest.raises(SystemExit, match="env_type"):
        cleanrl_ab.adapt(missing)


def test_training_steps_per_second_leaves_out_the_first_iteration():
    steps, first, rest = 1024, 20.0, 8.0  # a slow first iteration, then 8 s each
    elapsed = first + rest * np.arange(10)
    prints = [int(round((k + 1) * steps / e)) for k, e in enumerate(elapsed)]
    assert cleanrl_ab.training_sps(prints, steps) == pytest.approx(steps / rest, rel=0.01)
    with pytest.raises(SystemExit):
        cleanrl_ab.training_sps(prints[:1], steps)


def _xla_gflop(fn, *args) -> float:
    return bench.compiled_flops(jax.jit(fn).lower(*args).compile()) / 1e9


@pytest.mark.slow  # compiles the full-size nets (about 20 s)
def test_the_hand_count_agrees_with_xla_on_the_full_size_nets():
    frames = 4
    hand = cleanrl_ab.hand_count_gflop(envs=frames, steps=1, epochs=1, sample_share=1.0)
    key = jax.random.PRNGKey(0)
    policy = nets.NatureCNNPolicy(18, 512)
    obs = jnp.zeros((frames, 4, 84, 84), jnp.uint8)
    carry, first = policy.initial_carry(frames), jnp.zeros((frames,), bool)
    pp = policy.init(key, carry, obs, first)
    assert _xla_gflop(lambda p: policy.apply(p, carry, obs, first), pp) == pytest.approx(hand["rollout"], rel=0.03)
    x = nets.rnd_input(obs)
    target, predictor = nets.AtariTarget(), nets.AtariPredictor()
    tp, prp = target.init(key, x), predictor.init(key, x)
    assert _xla_gflop(lambda p: target.apply(p, x), tp) == pytest.approx(hand["target features"], rel=0.03)
    assert _xla_gflop(lambda p: predictor.apply(p, x), prp) == pytest.approx(hand["score"], rel=0.03)

    def predictor_loss(p):
        return jnp.sum(predictor.apply(p, x) ** 2)

    assert _xla_gflop(jax.grad(predictor_loss), prp) == pytest.approx(hand["curiosity update"], rel=0.05)
