"""Phase shifts: a run whose environment changes at fixed step counts, and probe sets that measure
what the curiosity still knows of each phase.

* The schedule (`shift.phases`, e.g. `A:3M B:3M A:2M`): phase A is the run's env (`cfg.env`), phase
  B the env with `shift.b`'s changes (e.g. `game=Jamesbond`, `floor_colour=blue`). Lengths are
  frames per seed (MiniGrid: steps), each rounded up to whole jitted calls; `schedule(cfg)` gives
  every phase's calls, steps and frames, and `total_frames` must be their sum (`farc shift` sets it).
  The switch is on the step count, never on what the agent does.
* `Phases`: the run loop's part for it (`run.train`; `trainers.trainers_for` picks it). One `Trainer`
  per phase name, built on first use and kept, so a return to A reuses A's pool and compiled step.
  At a switch the pool is swapped on the host and the envs restart from fresh resets; events.log
  says so.
* Probe sets: at the end of every phase but the last, `collect` plays the current policy (no
  learning) for `shift.probe_size` observations of every packed seed and freezes them, with a
  snapshot of the observation statistics and, for FAR, each env's active module, in
  `probes/<label>.npz` (label: phase name and occurrence, A1, B1, A2, ...).
* `evaluate` scores every saved probe set at a metrics line (`probe_<label>_<field>` per seed; every
  `shift.probe_every`-th line, a phase's last and the run's last):
  - `error`: the raw prediction error under the FROZEN statistics (the running statistics drift in
    the next phase; that drift must not count as forgetting). RND: its predictor. FAR: the module
    the rule routes each observation to (the best stored key if its cosine is >= psi, else the
    active module of the env the observation came from), the routing made with the CURRENT
    statistics, as FAR would route now;
  - `reward`: the normalized intrinsic reward the policy would get now (current statistics, the
    routed module's reward std);
  - FAR only: `error_saved` (the error of the module each observation's env had active when the
    set was saved), `route_key` (share routed by a stored key), `route_saved` (share routed to that
    saved module: the routing accuracy), `active_saved` (share of the seed's envs whose active
    module now is the one most envs had when the set was saved: has recall brought it back?),
    `key_drift` (mean cosine between an observation's key features when the set was saved and
    now: 1 when keys stay comparable) and `routes` (the share routed to each module,
    `route_shares`: a row of the phase-by-module confusion table);
  - FAR, over all saved sets: `probe_route_purity` and `probe_route_nmi`, the purity and NMI of
    the routed modules against the sets (`stats.purity_nmi`: the RL analogue of the rooms toy's
    fragment quality).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .config import ConfigError, TrainConfig
from .schedule import (PHASE_NAMES, Phase, check_schedule, obs_spec, parse_length, parse_phases, phase_at, phase_config,
                       phase_env, schedule, schedule_frames, steps_per_call)
from .stats import purity_nmi

# --------------------------------------------------------------------------------------------
# Probe sets
# --------------------------------------------------------------------------------------------


@dataclass
class ProbeSet:
    """A phase's frozen observations and the snapshot taken with them (leading axis: packed seeds)."""

    label: str
    step: int
    obs: np.ndarray
    """[S, P, *obs_shape] uint8."""
    env_index: np.ndarray
    """[P] the env (of each seed's N) each observation came from."""
    rms_mean: np.ndarray
    rms_var: np.ndarray
    rms_count: np.ndarray
    active: np.ndarray | None
    """FAR: [S, P] the module active in each observation's env when the set was saved."""

    def save(self, folder: Path) -> Path:
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / f"{self.label}.npz"
        tmp = folder / f".{self.label}.tmp.npz"
        extra = {} if self.active is None else {"active": self.active}
        np.savez(tmp, label=self.label, step=self.step, obs=self.obs, env_index=self.env_index, rms_mean=self.rms_mean,
                 rms_var=self.rms_var, rms_count=self.rms_count, **extra)
        tmp.replace(path)
        return path

    @classmethod
    def load(cls, path: Path) -> "ProbeSet":
        z = np.load(path)
        return cls(label=str(z["label"]), step=int(z["step"]), obs=z["obs"], env_index=z["env_index"],
                   rms_mean=z["rms_mean"], rms_var=z["rms_var"], rms_count=z["rms_count"],
                   active=z["active"] if "active" in z.files else None)


def collect(trainer, state, size: int, label: str, step: int) -> ProbeSet:
    """`size` observations per packed seed from the state's policy on the trainer's envs (rollouts
    without learning; the state is not changed, the envs are: call it where they restart next),
    step-major (every env at step 0, then step 1, ...), with the state's observation statistics and
    (FAR) each env's active module."""
    import jax

    roll = jax.jit(trainer.rollout)
    per = trainer.T * trainer.N
    chunks, s = [], state
    for _ in range(math.ceil(size / per)):
        agent, env, handle, traj, _ = roll(s)
        s = s.replace(agent=agent, env=env, handle=handle)
        o = np.asarray(traj.obs)  # [S, T, N, ...]
        chunks.append(o.reshape((o.shape[0], per) + o.shape[3:]))
    obs = np.concatenate(chunks, axis=1)[:, :size]
    env_index = (np.arange(size) % trainer.N).astype(np.int32)
    rms = jax.device_get(state.agent.obs_rms)
    active = None
    if trainer.cfg.method == "far":
        slots = np.asarray(state.agent.curiosity.far.slot)  # [S, N]
        active = slots[:, env_index].astype(np.int32)
    return ProbeSet(label, int(step), obs, env_index, np.asarray(rms.mean), np.asarray(rms.var), np.asarray(rms.count), active)


class ProbeScorer:
    """The jitted pieces of `evaluate` for one trainer (built once per trainer)."""

    def __init__(self, trainer):
        import jax
        import jax.numpy as jnp

        from . import far, rnd
        from . import ltm as ltm_lib
        from .stats import RunningMeanStd

        self.trainer = trainer
        cfg, cur = trainer.cfg, trainer.curiosity
        over = trainer.over_seeds

        def feats(agent, obs, mean, var, count):
            frozen = RunningMeanStd(mean=mean, var=var, count=count)
            xf, phif = cur.features(agent.target, frozen, obs[:, None])
            xc, phic = cur.features(agent.target, agent.obs_rms, obs[:, None])
            return xf[:, 0], phif[:, 0], xc[:, 0], phic[:, 0]

        def keys(agent, obs, phif, phic, mean, var, count):
            """The observations' key features now (what recall compares, `far.key_stats`) and the
            cosine between their key features when the set was saved and now: the drift of a key
            written at the save."""
            frozen = RunningMeanStd(mean=mean, var=var, count=count)
            o = obs[:, None]
            key_then = cur.key_features(agent.curiosity, agent.target, frozen, o, phif[:, None])[:, 0]
            key_now = cur.key_features(agent.curiosity, agent.target, agent.obs_rms, o, phic[:, None])[:, 0]
            drift = jnp.sum(ltm_lib.unit(key_then) * ltm_lib.unit(key_now), axis=-1)
            return queries(key_now), drift

        def queries(feats):
            """What recall compares for each probe observation: its unit key features, or with
            `far.query_window` k > 1 its env's running query over the set's own sequence of that
            env's observations (the set is step-major: observation p is env p % N's step p // N),
            from a zero query."""
            window = cfg.far.query_window if cfg.method == "far" else 1
            if window <= 1:
                return feats
            P, F = feats.shape
            N = trainer.N
            rows = -(-P // N)
            u = ltm_lib.unit(jnp.pad(feats, ((0, rows * N - P), (0, 0)))).reshape(rows, N, F)
            q, _ = far.window_queries(u, jnp.zeros((N, F), jnp.float32), window)
            return q.reshape(rows * N, F)[:P]

        def rnd_scores(agent, xf, phif, xc, phic):
            err_f = rnd.prediction_error(phif, cur.spec.apply(agent.curiosity.params, xf))
            err_c = rnd.prediction_error(phic, cur.spec.apply(agent.curiosity.params, xc))
            return err_f, err_c / jnp.sqrt(agent.curiosity.rew_rms.var + 1e-8)

        def route(agent, key_now, env_index):
            mem = agent.curiosity.ltm
            sim, best = ltm_lib.best_key(mem, key_now)
            by_key = sim >= cfg.far.psi
            active_now = agent.curiosity.far.slot[env_index]
            return jnp.where(by_key, best, active_now).astype(jnp.int32), by_key, agent.curiosity.far.slot

        def slot_errors(agent, slot, xf, phif, xc, phic):
            """Errors of every probe observation under module `slot` (frozen and current inputs), and
            the reward the policy would get from it."""
            mem = agent.curiosity.ltm
            k = slot[None]
            ef = far.prediction_errors(cur.spec, mem, k, xf[:, None], phif[:, None])[:, 0]
            ec = far.prediction_errors(cur.spec, mem, k, xc[:, None], phic[:, None])[:, 0]
            return ef, ec / far.reward_std(mem, k)[0]

        self.feats = jax.jit(over(feats))
        self.keys = jax.jit(over(keys))
        self.rnd_scores = jax.jit(over(rnd_scores))
        self.route = jax.jit(over(route))
        self.slot_errors = jax.jit(over(slot_errors))

    def evaluate(self, state, probe: ProbeSet, routes: dict | None = None) -> list[dict]:
        """One dict of `probe_<label>_<field>` values per packed seed (module docstring). FAR:
        `routes[probe.label]`, when `routes` is given, receives the slot each observation is routed
        to ([S, P])."""
        import jax.numpy as jnp

        method = self.trainer.cfg.method
        if method not in ("rnd", "far"):
            return [{} for _ in range(self.trainer.S)]
        agent = state.agent
        obs = jnp.asarray(probe.obs)
        rms = jnp.asarray(probe.rms_mean), jnp.asarray(probe.rms_var), jnp.asarray(probe.rms_count)
        xf, phif, xc, phic = self.feats(agent, obs, *rms)
        p = f"probe_{probe.label}_"
        if method == "rnd":
            err, rew = (np.asarray(v, np.float64) for v in self.rnd_scores(agent, xf, phif, xc, phic))
            return [{p + "error": float(err[s].mean()), p + "reward": float(rew[s].mean())} for s in range(err.shape[0])]
        S, P = probe.obs.shape[:2]
        env_index = jnp.broadcast_to(jnp.asarray(probe.env_index), (S, P))
        key_now, drift = self.keys(agent, obs, phif, phic, *rms)
        chosen, by_key, slots_now = (np.asarray(v) for v in self.route(agent, key_now, env_index))
        drift = np.asarray(drift, np.float64)
        if routes is not None:
            routes[probe.label] = chosen
        saved = probe.active
        wanted = [np.unique(np.concatenate([chosen[s], saved[s]])) for s in range(S)]
        err_chosen, rew_chosen, err_saved = (np.zeros((S, P)) for _ in range(3))
        for j in range(max(len(w) for w in wanted)):
            slot = np.asarray([w[min(j, len(w) - 1)] for w in wanted], np.int32)
            ef, rc = (np.asarray(v, np.float64) for v in self.slot_errors(agent, jnp.asarray(slot), xf, phif, xc, phic))
            here = chosen == slot[:, None]
            err_chosen = np.where(here, ef, err_chosen)
            rew_chosen = np.where(here, rc, rew_chosen)
            err_saved = np.where(saved == slot[:, None], ef, err_saved)
        out = []
        for s in range(S):
            mode = int(np.bincount(saved[s]).argmax())
            out.append({p + "error": float(err_chosen[s].mean()), p + "reward": float(rew_chosen[s].mean()),
                        p + "error_saved": float(err_saved[s].mean()), p + "route_key": float(by_key[s].mean()),
                        p + "route_saved": float((chosen[s] == saved[s]).mean()),
                        p + "active_saved": float((slots_now[s] == mode).mean()),
                        p + "key_drift": float(drift[s].mean()), p + "routes": route_shares(chosen[s])})
        return out


def route_shares(slots: np.ndarray) -> str:
    """The share of a probe set routed to each module, as `slot:share` items by share (largest first,
    ties by slot), e.g. "3:0.750 0:0.250": one row of the phase-by-module confusion table."""
    values, counts = np.unique(np.asarray(slots), return_counts=True)
    order = sorted(range(len(values)), key=lambda i: (-counts[i], values[i]))
    return " ".join(f"{int(values[i])}:{counts[i] / counts.sum():.3f}" for i in order)


def parse_route_shares(text: str | None) -> dict[int, float]:
    """`route_shares`' text -> {slot: share} (empty for None or empty text)."""
    return {int(k): float(v) for k, v in (item.split(":") for item in (text or "").split())}


# --------------------------------------------------------------------------------------------
# The run loop's side
# --------------------------------------------------------------------------------------------


class Phases:
    """The schedule of a run and its trainers; `run.train` asks it which trainer runs a call, what a
    metrics line adds, and to switch at a phase's end."""

    def __init__(self, cfg: TrainConfig, run_dir: Path, log=print):
        self.cfg, self.run_dir, self.log = cfg, Path(run_dir), log
        self.phases = schedule(cfg)
        self.trainers: dict = {}
        self.pending_resets: dict[str, int] = {}
        self.scorers: dict[str, ProbeScorer] = {}
        self.probes: list[ProbeSet] = []
        self.lines = 0

    @property
    def probe_dir(self) -> Path:
        return self.run_dir / "probes"

    def trainer(self, name: str):
        """Phase `name`'s trainer (built on first use, then kept)."""
        from .trainer import Trainer

        if name not in self.trainers:
            t = Trainer(phase_config(self.cfg, name))
            first = next(iter(self.trainers.values()), None)
            if first is not None and (t.pool.num_actions, t.pool.obs_shape) != (first.pool.num_actions, first.pool.obs_shape):
                t.close()
                raise ConfigError(f"phase {name}'s env has {t.pool.num_actions} actions and observations "
                                  f"{t.pool.obs_shape}, unlike the other phase's {first.pool.num_actions} and "
                                  f"{first.pool.obs_shape}.")
            if name in self.pending_resets and hasattr(t.pool, "resets"):
                t.pool.resets = self.pending_resets.pop(name)
            self.trainers[name] = t
        return self.trainers[name]

    def env_resets(self) -> dict:
        """What a checkpoint's meta records of the pools: the reset count of every phase's pool that
        draws its resets from one (the JAX MultiRoom), the built ones' and those a resumed run has
        not built yet (from its checkpoint)."""
        counts = dict(self.pending_resets)
        counts.update({n: t.pool.resets for n, t in self.trainers.items() if hasattr(t.pool, "resets")})
        return {"env_resets": counts}

    def set_env_resets(self, counts: dict[str, int] | None) -> None:
        """Reset counts from a checkpoint: a built pool takes its phase's (0 when the run that saved
        had not built it yet), a pool built later takes it then."""
        if counts is None:
            return
        self.pending_resets = {n: int(c) for n, c in counts.items() if n not in self.trainers}
        for n, t in self.trainers.items():
            if hasattr(t.pool, "resets"):
                t.pool.resets = int(counts.get(n, 0))

    def lines_kept(self, lines: int) -> None:
        """A resumed run's metrics lines before its first call: the probe schedule counts on from them."""
        self.lines = lines

    def at(self, call: int) -> Phase:
        return self.phases[phase_at(self.phases, call)]

    def start(self, call: int):
        """The trainer of the phase that call `call` runs in; loads the probe sets of the phases that
        ended before it (a resumed run)."""
        phase = self.at(call)
        self.probes = []
        for p in self.phases:
            if p.end_call <= call and p is not self.phases[-1]:
                path = self.probe_dir / f"{p.label}.npz"
                if not path.exists():
                    raise ConfigError(f"cannot resume {self.run_dir} at call {call}: phase {p.label} ended but its "
                                      f"probe set {path} is missing.")
                self.probes.append(ProbeSet.load(path))
        return self.trainer(phase.name)

    def is_end(self, done_calls: int) -> bool:
        """A phase (not the last) ends with call number `done_calls` (counted from 1)."""
        return any(p.end_call == done_calls for p in self.phases[:-1])

    def freeze_probe(self, trainer, state, done_calls: int) -> None:
        """Collect and save the probe set of the phase that just ended."""
        phase = self.at(done_calls - 1)
        probe = collect(trainer, state, self.cfg.shift.probe_size, phase.label, phase.end_step)
        path = probe.save(self.probe_dir)
        self.probes = [p for p in self.probes if p.label != probe.label] + [probe]
        self.log(f"probe set {phase.label}: {probe.obs.shape[1]} observations per seed -> {path}")

    def switch(self, state, done_calls: int):
        """(next phase's trainer, state on its fresh envs) after the phase ending at `done_calls`."""
        old, new = self.at(done_calls - 1), self.at(done_calls)
        trainer = self.trainer(new.name)
        state = trainer.restart_envs(state)
        env = trainer.cfg.env
        what = env.game + (f", floor {env.floor_colour}" if env.floor_colour else "")
        text = (f"phase switch at call {done_calls} (step {new.start_step} per seed): {old.label} -> {new.label} "
                f"({what}); envs restarted")
        from .faults import event

        event(self.run_dir, text)
        self.log(text)
        return trainer, state

    def row_fields(self, trainer, state, done_calls: int) -> list[dict]:
        """Per seed: the phase of the call just done and (every `probe_every` lines) the probe scores."""
        phase = self.at(done_calls - 1)
        rows = [{"phase": phase.label} for _ in range(trainer.S)]
        self.lines += 1
        last = done_calls == self.phases[-1].end_call
        if self.probes and (self.lines % self.cfg.shift.probe_every == 0 or self.is_end(done_calls) or last):
            if phase.name not in self.scorers:
                self.scorers[phase.name] = ProbeScorer(trainer)
            routes: dict[str, np.ndarray] = {}
            for probe in self.probes:
                for row, extra in zip(rows, self.scorers[phase.name].evaluate(state, probe, routes)):
                    row.update(extra)
            if len(routes) > 1:  # FAR: how well the modules the sets are routed to separate the phases
                for s, row in enumerate(rows):
                    labels = np.concatenate([routes[k][s] for k in routes])
                    sets = np.concatenate([np.full(routes[k].shape[1], i) for i, k in enumerate(routes)])
                    row["probe_route_purity"], row["probe_route_nmi"] = purity_nmi(labels, sets)
        return rows

    def close(self) -> None:
        for t in self.trainers.values():
            t.close()


__all__ = ["PHASE_NAMES", "Phase", "Phases", "ProbeScorer", "ProbeSet", "check_schedule", "collect", "parse_length",
           "parse_phases", "parse_route_shares", "phase_at", "phase_config", "phase_env", "route_shares", "schedule",
           "schedule_frames"]
