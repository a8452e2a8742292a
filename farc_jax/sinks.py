"""The run's metric lines and where they go, a part of the run loop (`run.train`).

* `MetricAccumulator`: each jitted call's `trainer.Metrics` between two lines, reduced to one
  metrics.jsonl line per packed seed (the format is documented in docs/atari.md);
* the sinks, each with `write(rows)` and `close()`: `JsonlSink` (metrics.jsonl, flushed at once),
  `TensorBoardSink` (`tb/`, where tensorboardX is installed), `wandb_sink.WandbSink` (`--wandb`)
  and `Progress` (a progress bar on a terminal, else heartbeat lines);
* `MetricLines`: the part the run loop asks after every call: gather the call's metrics, and on a
  line's call (every `log_every` calls, and wherever the loop forces one) write the line, with
  its steps/s and a `time` that runs on across resumes, to every sink.

A new sink is one more class with `write` and `close` in `MetricLines`'s list.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import TYPE_CHECKING

import jax
import numpy as np

from .config import TrainConfig

if TYPE_CHECKING:  # the annotations' name only: the sinks are handed metrics, they never build a trainer
    from .trainer import Metrics

LOSS_KEYS = ("policy_loss", "value_loss_ext", "value_loss_int", "predictor_loss", "entropy", "approx_kl", "clip_frac")


def _finite(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def _count(x) -> int | None:
    x = float(x)
    return int(x) if math.isfinite(x) else None


class MetricAccumulator:
    """Per-call metrics between two metric lines (per seed), reduced by `Metrics.reduce`."""

    def __init__(self):
        self.calls: list[Metrics] = []

    def add(self, metrics: Metrics) -> None:
        self.calls.append(jax.tree.map(lambda v: np.asarray(v, np.float64), metrics))

    def rows(self, cfg: TrainConfig, iteration: int, steps_per_iter: int, sps: float, elapsed: float) -> list[dict]:
        """One metrics.jsonl line per seed (the format is documented in docs/atari.md)."""
        m = jax.tree.map(lambda *v: np.stack(v), *self.calls).reduce(axis=0, xp=np)
        self.calls = []
        rows = []
        step = iteration * steps_per_iter
        for s in range(cfg.num_seeds):
            eps, firsts = m["episodes"][s], m["first_count"][s]
            row = {
                "seed": cfg.seed + s,
                "iteration": iteration,
                "step": step,
                "frames": step * cfg.env.frames_per_step,
                "sps": sps,
                "time": elapsed,
                "episodic_return": _finite(m["score_sum"][s] / eps) if eps > 0 else None,
                "episode_length": _finite(m["length"][s] / eps) if eps > 0 else None,
                "episodes": int(eps),
                **({"rooms_reached": _finite(m["rooms_sum"][s] / eps) if eps > 0 else None,
                    "cells_visited": _finite(m["cells_sum"][s] / eps) if eps > 0 else None}
                   if np.isfinite(m["rooms_sum"][s]) else {}),
                "intrinsic_reward": _finite(m["intrinsic_reward"][s]),
                "intrinsic_error": _finite(m["intrinsic_error"][s]),
                "first_obs_intrinsic": _finite(m["first_int"][s] / firsts) if firsts > 0 else None,
                "extrinsic_reward": _finite(m["extrinsic_reward"][s]),
                "n_modules": _count(m["n_modules"][s]),
                "fragmentations": _count(m["fragmentations"][s]),
                "recalls": _count(m["recalls"][s]),
            }
            if np.all(np.isfinite(m["table_load"])):
                row["table_load"] = _finite(m["table_load"][s])
            if not np.isnan(m["frag_tested"][s]):  # FAR: the fragmentation test's gates, and joins
                for k in ("frag_tested", "frag_fired", "frag_cos_blocked", "joins"):
                    row[k] = _count(m[k][s])
                row["frag_stat_max"] = _finite(m["frag_stat_max"][s])
            for k in LOSS_KEYS:
                row[k] = _finite(m[k][s])
            rows.append(row)
        return rows


class TensorBoardSink:
    """The rows' scalars for TensorBoard in `runs/<name>/tb/`, tagged `seed<k>/<field>` (tensorboardX)."""

    def __init__(self, path: Path):
        from tensorboardX import SummaryWriter

        self.writer = SummaryWriter(str(path))

    def write(self, rows: list[dict]) -> None:
        for r in rows:
            for k, v in r.items():
                if isinstance(v, (int, float)) and k not in ("seed", "step", "iteration"):
                    self.writer.add_scalar(f"seed{r['seed']}/{k}", v, r["step"])

    def close(self) -> None:
        self.writer.close()


class JsonlSink:
    """One metrics.jsonl line per row, flushed at once (nothing lost on a crash)."""

    def __init__(self, path: Path):
        from .log import JsonlWriter

        self.writer = JsonlWriter(path)

    def write(self, rows: list[dict]) -> None:
        for r in rows:
            self.writer.write(r)

    def close(self) -> None:
        self.writer.close()


class Progress:
    """A rich progress bar with ETA on a terminal; else, with `heartbeat_s`, a plain status line at
    most every `heartbeat_s` seconds; else silent (tests)."""

    def __init__(self, total: int, start: int, enabled: bool, heartbeat_s: float | None = None, log=print):
        self.p = None
        self.total, self.start, self.t0 = total, start, time.time()
        self.heartbeat_s, self.log, self.last_beat = heartbeat_s, log, time.time()
        self.done = start
        if not enabled:
            return
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

        self.p = Progress(
            TextColumn("[bold]train"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), TextColumn("eta"),
            TimeRemainingColumn(), TextColumn("{task.fields[info]}"),
        )
        self.task = self.p.add_task("train", total=total, completed=start, info="compiling...")
        self.p.start()

    def write(self, rows: list[dict]) -> None:
        row = rows[0]
        ret = row["episodic_return"]
        info = f"frames {row['frames']:,}  return {ret if ret is None else round(ret, 3)}  sps {row['sps']:.0f}"
        if row.get("n_modules") is not None:
            info += f"  modules {row['n_modules']}"
        if self.p is not None:
            self.p.update(self.task, completed=self.done, info=info)
            return
        now = time.time()
        if self.heartbeat_s is not None and (now - self.last_beat >= self.heartbeat_s or self.done == self.total):
            self.last_beat = now
            rate = (self.done - self.start) / max(now - self.t0, 1e-9)
            eta = (self.total - self.done) / rate if rate > 0 else float("nan")
            self.log(f"[{time.strftime('%H:%M:%S')}] call {self.done}/{self.total}  {info}  eta {eta / 60:.1f} min")

    def close(self) -> None:
        if self.p is not None:
            self.p.stop()


def _tensorboard(path: Path) -> TensorBoardSink | None:
    try:
        return TensorBoardSink(path)
    except ImportError:
        return None


def _wandb(cfg: TrainConfig, run_dir: Path):
    """The Weights & Biases sink when `cfg.wandb` is set (`wandb_sink.py`), else None."""
    if not cfg.wandb:
        return None
    from .wandb_sink import WandbSink

    return WandbSink(cfg, run_dir)


class MetricLines:
    """The metric lines of a run, a part of the run loop. `add` gathers each call's metrics; when
    `due` (every `cfg.log_every` calls, or `force`: the run's last call, a phase's end, a stop),
    `write` turns them into one line per seed and hands it to every sink: metrics.jsonl,
    TensorBoard, W&B (`cfg.wandb`) and the progress bar or heartbeat. steps/s counts the steps
    since the line before (from `start_call` for the first); `time` adds `time_before` (the
    seconds of the run before a resume) to the seconds since this part started."""

    def __init__(self, cfg: TrainConfig, run_dir: Path, num_calls: int, start_call: int, steps_per_iter: int,
                 time_before: float, progress: bool, heartbeat_s: float | None, log):
        self.cfg, self.start_call, self.steps_per_iter, self.time_before = cfg, start_call, steps_per_iter, time_before
        self.acc = MetricAccumulator()
        self.bar = Progress(num_calls, start_call, enabled=progress, heartbeat_s=None if progress else heartbeat_s, log=log)
        self.sinks = []
        try:
            for make in (lambda: JsonlSink(run_dir / "metrics.jsonl"), lambda: _tensorboard(run_dir / "tb"),
                         lambda: _wandb(cfg, run_dir)):
                sink = make()
                if sink is not None:
                    self.sinks.append(sink)
        except BaseException:
            self.sinks.append(self.bar)
            self.close(quiet=True)  # the bar and the sinks that opened before the one that failed
            raise
        self.sinks.append(self.bar)
        self.t_last, self.steps_last, self.t0 = time.time(), None, time.time()

    def add(self, metrics: Metrics) -> None:
        self.acc.add(metrics)

    @property
    def pending(self) -> bool:
        """Calls gathered since the last line: a stop must write their line first."""
        return bool(self.acc.calls)

    def due(self, done_calls: int, force: bool = False) -> bool:
        return done_calls % self.cfg.log_every == 0 or force

    def write(self, state, done_calls: int, extra: list[dict] | None = None) -> list[dict]:
        """The line of the calls since the last one (fields of `extra`, one dict per seed, added),
        written to every sink; returns its rows."""
        now = time.time()
        n_steps = (done_calls - (self.steps_last if self.steps_last is not None else self.start_call)) * self.cfg.iters_per_call
        sps = n_steps * self.steps_per_iter * self.cfg.num_seeds / max(now - self.t_last, 1e-9)
        rows = self.acc.rows(self.cfg, int(state.iteration), self.steps_per_iter, sps, self.time_before + now - self.t0)
        for row, fields in zip(rows, extra or ()):
            row.update(fields)
        self.bar.done = done_calls
        for sink in self.sinks:
            sink.write(rows)
        self.t_last, self.steps_last = now, done_calls
        return rows

    def close(self, quiet: bool = False) -> None:
        """Close every sink, even when one close fails; the first failure is raised after (unless `quiet`)."""
        failed = []
        for sink in self.sinks:
            try:
                sink.close()
            except Exception as e:  # noqa: BLE001
                failed.append(e)
        if failed and not quiet:
            raise failed[0]


__all__ = ["LOSS_KEYS", "JsonlSink", "MetricAccumulator", "MetricLines", "Progress", "TensorBoardSink"]
