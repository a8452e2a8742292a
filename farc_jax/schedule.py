"""A phase-shift run's schedule as text and numbers (`shift.phases`, e.g. `A:3M B:3M A:2M`, and
`shift.b`'s FIELD=VALUE changes): parsing it, rounding every phase to whole jitted calls, each
phase's env, and `check_schedule`, the check `TrainConfig.validate` runs.

It needs no trainer and sits below `config.py`: it imports only `fields.py` and takes configs as
plain objects (`TrainConfig` and `EnvConfig` in the annotations are config.py's, named, not
imported: their fields and `validate()` are all it uses), so config can import it without climbing.
`shift.py` (the run loop's phases and probe sets) re-exports every name here.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, replace

from .fields import ConfigError, override

PHASE_NAMES = ("A", "B")
"""A: the run's env; B: the env with `shift.b`'s changes."""


@dataclass(frozen=True)
class Phase:
    name: str
    """A or B."""
    label: str
    """Name and occurrence: A1, B1, A2, ..."""
    start_call: int
    """First jitted call of the phase (calls count from 0)."""
    end_call: int
    """One past its last call."""
    steps_per_call: int
    """Agent steps per seed of one call."""
    frames_per_step: int

    @property
    def start_step(self) -> int:
        return self.start_call * self.steps_per_call

    @property
    def end_step(self) -> int:
        return self.end_call * self.steps_per_call

    @property
    def frames(self) -> int:
        return (self.end_call - self.start_call) * self.steps_per_call * self.frames_per_step


_LENGTH = re.compile(r"^(-?[0-9]*\.?[0-9]+)([kKmM]?)$")


def parse_length(text: str) -> int:
    """`3M` -> 3_000_000, `500k` -> 500_000, `2048` -> 2048 (a whole, positive number)."""
    m = _LENGTH.match(text.strip())
    if not m:
        raise ConfigError(f"phase length {text!r} is not a number (e.g. 500k, 3M, 2048).")
    value = float(m.group(1)) * {"": 1, "k": 1e3, "K": 1e3, "m": 1e6, "M": 1e6}[m.group(2)]
    if value <= 0 or value != int(value):
        raise ConfigError(f"phase length {text!r} must be a positive whole number of frames.")
    return int(value)


def parse_phases(items) -> list[tuple[str, int]]:
    """[(name, frames)] of NAME:LENGTH items (a string of them separated by spaces, or a sequence)."""
    if isinstance(items, str):
        items = items.split()
    out = []
    for item in items:
        name, sep, length = item.partition(":")
        if not sep:
            raise ConfigError(f"phase {item!r} must be NAME:LENGTH, e.g. A:3M.")
        if name not in PHASE_NAMES:
            raise ConfigError(f"unknown phase name {name!r} in {item!r}; phases are {' or '.join(PHASE_NAMES)}.")
        out.append((name, parse_length(length)))
    if not out:
        raise ConfigError("the phase schedule is empty.")
    if out[0][0] != "A":
        raise ConfigError(f"the schedule must start with phase A (the run's env), got {out[0][0]}.")
    return out


def _value(text: str):
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def phase_env(cfg: TrainConfig, name: str) -> EnvConfig:
    """The env settings of phase `name`: A = `cfg.env`, B = `cfg.env` with `cfg.shift.b`'s changes."""
    env = cfg.env
    if name == "A":
        return env
    for item in cfg.shift.b:
        key, sep, value = item.partition("=")
        if not sep:
            raise ConfigError(f"shift.b item {item!r} must be FIELD=VALUE, e.g. game=Jamesbond.")
        env = override(env, key.removeprefix("env."), _value(value))
    return env


def phase_config(cfg: TrainConfig, name: str) -> TrainConfig:
    """`cfg` with phase `name`'s env."""
    return replace(cfg, env=phase_env(cfg, name))


def steps_per_call(cfg: TrainConfig) -> int:
    return cfg.rollout_len * cfg.env.num_envs * cfg.iters_per_call


def schedule(cfg: TrainConfig) -> list[Phase]:
    """Every phase of `cfg.shift.phases`, each rounded up to whole calls (`iters_per_call` iterations
    of num_envs x rollout_len steps per seed)."""
    per_call = steps_per_call(cfg)
    fps = cfg.env.frames_per_step
    out, call, seen = [], 0, {}
    for name, frames in parse_phases(cfg.shift.phases):
        calls = max(1, math.ceil(frames / (per_call * fps)))
        seen[name] = seen.get(name, 0) + 1
        out.append(Phase(name, f"{name}{seen[name]}", call, call + calls, per_call, fps))
        call += calls
    return out


def schedule_frames(cfg: TrainConfig) -> int:
    """Frames per seed of the whole schedule (what `total_frames` must be)."""
    phases = schedule(cfg)
    return phases[-1].end_call * steps_per_call(cfg) * cfg.env.frames_per_step


MINATAR_CHANNELS = {"Asterix-MinAtar": 4, "Breakout-MinAtar": 4, "Freeway-MinAtar": 7, "SpaceInvaders-MinAtar": 6}
"""Channels of each MinAtar game's own observation in gymnax (what `envs.minatar.game_channels` reads
off the game; tests/test_minatar_shift.py holds the two equal), known here without importing gymnax."""


def obs_spec(env: EnvConfig) -> tuple[tuple[int, ...], str]:
    """(observation shape, what fixes the action count) of an env config, without building it."""
    if env.suite == "minigrid":
        return (7, 7, 3), "MiniGrid's 7 actions"
    if env.suite == "minatar":
        if env.game not in MINATAR_CHANNELS:
            raise ConfigError(f"unknown MinAtar game {env.game!r}; choose one of {', '.join(MINATAR_CHANNELS)}.")
        channels = env.minatar_channels or MINATAR_CHANNELS[env.game]
        return (10, 10, channels), "MinAtar's 6 actions" if env.full_action_space else f"{env.game}'s minimal action set"
    return (env.stack, 84, 84), "18 actions" if env.full_action_space else f"{env.game}'s minimal action set"


def check_schedule(cfg: TrainConfig) -> None:
    """Stop with one sentence unless the schedule can run: known phase names, positive lengths, a B
    that `shift.b` can make, the same observations and actions in every phase, and `total_frames`
    equal to the schedule's total."""
    phases = schedule(cfg)
    a = cfg.env
    for name in sorted({p.name for p in phases} - {"A"}):
        b = phase_env(cfg, name)
        if b.num_envs != a.num_envs:
            raise ConfigError(f"phase {name} may not change num_envs ({a.num_envs} in A, {b.num_envs} in {name}).")
        (shape_a, act_a), (shape_b, act_b) = obs_spec(a), obs_spec(b)
        if shape_a != shape_b or a.suite != b.suite:
            pad = (" (set env.minatar_channels to the larger game's channel count: zero channels pad the other)"
                   if a.suite == b.suite == "minatar" else "")
            raise ConfigError(f"phase {name}'s observations are {shape_b} ({b.suite}) but A's are {shape_a} ({a.suite}); "
                              f"every phase must give the policy the same observations{pad}.")
        if a.suite in ("atari", "minatar") and b.game != a.game and not (a.full_action_space and b.full_action_space):
            every = "18" if a.suite == "atari" else "6"
            raise ConfigError(f"phases A ({a.game}) and {name} ({b.game}) play different games: set "
                              f"env.full_action_space true so that both have the same {every} actions.")
        replace(cfg, env=b, shift=replace(cfg.shift, phases=())).validate()  # B's own settings
    want = schedule_frames(cfg)
    if cfg.total_frames != want:
        raise ConfigError(f"total_frames is {cfg.total_frames} but the phases {' '.join(cfg.shift.phases)} make "
                          f"{want} frames per seed (rounded to whole calls); set total_frames {want}.")


def phase_at(phases: list[Phase], call: int) -> int:
    """Index of the phase that call number `call` (from 0) belongs to; the last phase past the end."""
    for i, p in enumerate(phases):
        if call < p.end_call:
            return i
    return len(phases) - 1


__all__ = ["MINATAR_CHANNELS", "PHASE_NAMES", "Phase", "check_schedule", "obs_spec", "parse_length", "parse_phases", "phase_at",
           "phase_config", "phase_env", "schedule", "schedule_frames", "steps_per_call"]
