"""The metric lines part (`sinks.MetricLines`) on its own: a line only on a line's call or when
forced, its steps/s since the line before, `time` running on from before a resume, a phase's
extra fields, every sink written (metrics.jsonl, TensorBoard) and every sink closed; a sink that
fails to open closes the ones that opened. The line's fields themselves (`MetricAccumulator`)
are held to the trainer's metrics in test_run.py and test_trainer_wiring.py."""

import pytest

from farc_jax import sinks
from farc_jax.config import replace
from farc_jax.presets import preset
from farc_jax.log import read_jsonl


class State:
    def __init__(self, iteration):
        self.iteration = iteration


class Clock:
    """`time.time()` as the test sets it."""

    now = 100.0

    def time(self):
        return self.now

    def strftime(self, fmt):
        return "00:00:00"


class Accumulator:
    """Stands in for MetricAccumulator: one row per seed holding what `rows` was given."""

    def __init__(self):
        self.added = []

    def add(self, metrics):
        self.added.append(metrics)

    def rows(self, cfg, iteration, steps_per_iter, sps, elapsed):
        calls, self.added = len(self.added), []
        return [{"seed": cfg.seed + s, "iteration": iteration, "step": iteration * steps_per_iter, "sps": sps,
                 "time": elapsed, "calls": calls, "frames": 4 * iteration * steps_per_iter, "episodic_return": None}
                for s in range(cfg.num_seeds)]


def test_lines_are_written_on_their_calls_to_every_sink(tmp_path, monkeypatch):
    cfg = replace(preset("test"), log_every=2, num_seeds=2, iters_per_call=3)
    clock = Clock()
    monkeypatch.setattr(sinks, "time", clock)  # this module's clock only
    lines = sinks.MetricLines(cfg, tmp_path, num_calls=5, start_call=1, steps_per_iter=32, time_before=50.0,
                              progress=False, heartbeat_s=None, log=print)
    lines.acc = Accumulator()
    names = [type(s).__name__ for s in lines.sinks]
    assert names[0] == "JsonlSink" and names[-1] == "Progress"
    written = []
    for done, now in ((2, 104.0), (3, 107.0), (4, 110.0)):
        clock.now = now
        lines.add({"call": done})
        if lines.due(done, force=False):
            written.append(lines.write(State(3 * done), done, [{"probe": 1.5}, {"probe": 2.5}]))
    assert not lines.due(5) and lines.due(5, force=True)
    (first,), (second,) = [[w] for w in written]
    # Call 2: 1 call (from start_call 1) x 3 iterations x 32 steps x 2 seeds in 4 s.
    assert first[0]["sps"] == pytest.approx(1 * 3 * 32 * 2 / 4.0) and first[0]["time"] == pytest.approx(54.0)
    assert second[0]["sps"] == pytest.approx(2 * 3 * 32 * 2 / 6.0) and second[1]["calls"] == 2
    assert [r["probe"] for r in first] == [1.5, 2.5] and lines.bar.done == 4
    lines.close()
    got = read_jsonl(tmp_path / "metrics.jsonl")
    assert [(r["seed"], r["iteration"]) for r in got] == [(0, 6), (1, 6), (0, 12), (1, 12)]
    if "TensorBoardSink" in names:
        assert list((tmp_path / "tb").glob("events.out.tfevents.*"))


def test_a_sink_that_fails_to_open_closes_the_ones_that_did(tmp_path, monkeypatch):
    closed = []

    class Sink:
        def write(self, rows):
            pass

        def close(self):
            closed.append("jsonl")

    def no_wandb(cfg, run_dir):
        raise RuntimeError("W&B is down")

    monkeypatch.setattr(sinks, "JsonlSink", lambda path: Sink())
    monkeypatch.setattr(sinks, "_tensorboard", lambda path: None)
    monkeypatch.setattr(sinks, "_wandb", no_wandb)
    with pytest.raises(RuntimeError, match="W&B is down"):
        sinks.MetricLines(preset("test"), tmp_path, 5, 0, 32, 0.0, False, None, print)
    assert closed == ["jsonl"]


def test_a_line_carries_the_frontier_of_the_episodes_that_ended_where_the_suite_measures_it():
    """The frontier path: `StepOut.game_rooms/game_cells` in a rollout -> `episode_metrics` ->
    `Metrics` summed over calls -> the line's per-episode means (Atari: no frontier fields)."""
    import jax.numpy as jnp
    import numpy as np

    from farc_jax import trainer

    cfg = replace(preset("test"), num_seeds=2)
    z = np.zeros((3, 2), np.float32)
    over = np.array([[1, 0], [0, 0], [1, 1]], bool)  # [T, N] of one seed: three episodes end
    rooms, cells = np.where(over, [[2.0, 0], [0, 0], [1.0, 3.0]], 0.0), np.where(over, [[9.0, 0], [0, 0], [4.0, 11.0]], 0.0)
    f = lambda a: jnp.asarray(a)  # noqa: E731
    base = dict(obs=f(z), first=f(z.astype(bool)), action=f(z.astype(np.int32)), logp=f(z), v_ext=f(z), v_int=f(z),
                reward=f(z), done=f(over), terminated=f(over), valid=f(~z.astype(bool)), game_over=f(over),
                game_score=f(z), game_length=f(z.astype(np.int32)), next_game_start=f(z.astype(bool)))
    with_rooms = trainer.episode_metrics(trainer.Transition(**base, game_rooms=f(rooms), game_cells=f(cells)), None, False)
    without = trainer.episode_metrics(trainer.Transition(**base), None, False)
    assert "rooms_sum" not in without and float(with_rooms["rooms_sum"]) == 6.0 and float(with_rooms["cells_sum"]) == 24.0
    for got, want in ((with_rooms, (6.0 / 3, 24.0 / 3)), (without, None)):
        acc = sinks.MetricAccumulator()
        for _ in range(2):  # two calls, seed 1 with no episode
            per_seed = {k: jnp.stack([v, 0.0 * v]) for k, v in got.items()}
            acc.add(trainer.Metrics.make(**{k: per_seed.get(k, jnp.full(2, jnp.nan)) for k in trainer.Metrics.names()}))
        r0, r1 = acc.rows(cfg, iteration=2, steps_per_iter=6, sps=1.0, elapsed=1.0)
        if want is None:
            assert "rooms_reached" not in r0 and "cells_visited" not in r0
        else:
            assert (r0["rooms_reached"], r0["cells_visited"]) == pytest.approx(want)
            assert r1["rooms_reached"] is None and r1["cells_visited"] is None  # no episode ended
