import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from farc_jax.config import ToyConfig
from farc_jax.envs import grid_toy
from farc_jax.commands.toy import binned_curve, run_experiment

pytestmark = pytest.mark.slow  # trainers, commands or subprocesses: not in `make test-fast`

SIZE, START = 10, (5, 5)
START_CELL = START[0] * SIZE + START[1]


def _neighbours(r, c):
    return [(r + dr, c + dc) for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1))]


@settings(deadline=None, max_examples=30)
@given(st.integers(0, SIZE - 1), st.integers(0, SIZE - 1))
def test_legal_moves_match_a_plain_check(r, c):
    legal = np.asarray(grid_toy.legal_moves(jnp.array([r, c]), SIZE, jnp.array(START)))
    expected = [0 <= rr < SIZE and 0 <= cc < SIZE and (rr, cc) != START for rr, cc in _neighbours(r, c)]
    assert legal.tolist() == expected


def test_random_move_is_uniform_over_legal_moves():
    pos = jnp.array([0, 0])  # corner: two legal moves (down, right)
    us = jax.random.uniform(jax.random.PRNGKey(0), (4000,))
    moves = jax.vmap(lambda u: grid_toy.random_move(pos, u, SIZE, jnp.array(START)))(us)
    moves = np.asarray(moves)
    down = np.all(moves == [1, 0], axis=1).mean()
    right = np.all(moves == [0, 1], axis=1).mean()
    assert down + right == 1.0
    assert abs(down - 0.5) < 0.04
    # next to the start cell the move into it is never taken
    pos = jnp.array([5, 4])
    moves = np.asarray(jax.vmap(lambda u: grid_toy.random_move(pos, u, SIZE, jnp.array(START)))(us))
    assert not np.any(np.all(moves == [5, 5], axis=1))
    assert len({tuple(m) for m in moves}) == 3


def _walk(name, steps, fixed_len=200, unit=10, seed=0):
    first, growth = grid_toy.schedule_params(name, steps, fixed_len, unit)
    cells, resets = jax.jit(grid_toy.walk, static_argnums=(1, 2, 3))(
        jax.random.PRNGKey(seed), steps, SIZE, START, jnp.asarray(first), jnp.asarray(growth)
    )
    return np.asarray(cells), np.asarray(resets)


@pytest.mark.parametrize("name", grid_toy.SCHEDULES)
def test_walk_steps_to_neighbours_and_never_reenters_start(name):
    cells, resets = _walk(name, 3000)
    rows, cols = cells // SIZE, cells % SIZE
    moved = np.abs(np.diff(rows)) + np.abs(np.diff(cols))
    # every step moves to a neighbour, except the jump back to the start at a reset
    assert np.all((moved == 1) | resets[1:])
    assert np.all((cells == START_CELL) == resets)


def test_reset_boundaries_of_each_schedule():
    steps = 3000
    _, resets = _walk("reset_free", steps)
    assert np.nonzero(resets)[0].tolist() == [0]
    _, resets = _walk("fixed", steps, fixed_len=200)
    assert np.nonzero(resets)[0].tolist() == list(range(0, steps, 200))
    _, resets = _walk("growing", steps, unit=10)
    starts, t, n = [], 0, 1
    while t < steps:  # episode n lasts 10 n steps
        starts.append(t)
        t += 10 * n
        n += 1
    assert np.nonzero(resets)[0].tolist() == starts


def test_unknown_schedule():
    with pytest.raises(ValueError, match="unknown schedule"):
        grid_toy.schedule_params("weekly", 10, 200, 10)


def test_binned_curve_mean_and_standard_error():
    steps = np.array([0, 5, 10, 15, 0, 5, 10, 15])
    values = np.array([1.0, 3.0, 5.0, 7.0, 3.0, 5.0, 7.0, 9.0])
    seeds = np.array([0, 0, 0, 0, 1, 1, 1, 1])
    x, mean, se = binned_curve(steps, values, seeds, n_bins=2, total=20)
    np.testing.assert_allclose(x, [5, 15])
    np.testing.assert_allclose(mean, [3.0, 7.0])
    np.testing.assert_allclose(se, [1.0, 1.0])  # per-seed means 2,4 and 6,8


@pytest.fixture(scope="module")
def reduced_run():
    # Reduced scale: 400k steps (the paper runs 1M) and 4 seeds, through the same code path as
    # `make toy`. Below ~400k steps the growing schedule's episodes are still too short for its
    # rise to stand out of the noise. The thresholds hold for base seeds 7, 99 and 123.
    cfg = ToyConfig(steps=400_000, seeds=4, seed=7)
    return cfg, run_experiment(cfg)


@pytest.mark.optimized  # 400k steps: 70 s optimized, 377 s without XLA's optimizations
def test_measurement_points(reduced_run):
    cfg, cols = reduced_run
    for name, every in (("reset_free", cfg.measure_every), ("fixed", cfg.fixed_len)):
        for s in range(cfg.seeds):
            steps = cols["step"][(cols["schedule"] == name) & (cols["seed"] == s)]
            assert steps.tolist() == list(range(0, cfg.steps, every))
    for s in range(cfg.seeds):
        steps = cols["step"][(cols["schedule"] == "growing") & (cols["seed"] == s)]
        assert np.all(np.diff(steps) == cfg.growing_unit * np.arange(1, len(steps)))


def _mean_curve(cfg, cols, name, n_bins=20):
    m = cols["schedule"] == name
    _, mean, _ = binned_curve(cols["step"][m], cols["start_error"][m], cols["seed"][m], n_bins, cfg.steps)
    assert len(mean) == n_bins
    return mean


@pytest.mark.optimized  # builds `reduced_run` when run alone
def test_paper_directions(reduced_run):
    """Fixed episodes: the start error falls. Reset-free and growing: it rises from its minimum."""
    cfg, cols = reduced_run
    q = 5  # a quarter of the 20 bins
    fixed = _mean_curve(cfg, cols, "fixed")
    assert np.argmin(fixed) >= 20 - q, "fixed: the error should reach its minimum at the end"
    assert fixed[-q:].mean() < 0.9 * fixed[q : 2 * q].mean(), "fixed: the error should keep falling"
    for name in ("reset_free", "growing"):
        curve = _mean_curve(cfg, cols, name)
        lo = int(np.argmin(curve))
        assert lo < 20 - q, f"{name}: the minimum should come before the last quarter"
        assert curve[-q:].mean() > 1.08 * curve[lo], f"{name}: the error should rise from its minimum"
