"""The paper's analyses on trajectories: heterogeneity of a game, trajectories of a trained policy or a
random one, and the intrinsic reward a checkpoint's curiosity gives a fixed trajectory.

* `heterogeneity(frames)`: `mean_{h,w} std_t(I[t, h, w])`, the paper's equation, in 0-255 pixel units.
* `random_frames(game, steps, resolution)`: a uniform random policy's grayscale frames (envpool's host
  API; `raw`: the emulator's 210 x 160 screen, `84`: the agent's 84 x 84 view).
* `RunCheckpoints(run_dir)`: a run's checkpoints behind one trainer: `state(checkpoint)`,
  `trajectory(state, steps)` (observations [T, stack, 84, 84] of the run's own envs under that
  policy, seed 0, env 0) and `score(state, obs)` (the intrinsic reward its curiosity gives each step).
* `kept_checkpoints(run_dir)`: the frames of the checkpoints a run kept (`--checkpoint-keep-at`).
* `probe_run(run_dir, steps)`: the paper's checkpoint probe (`farc probe`, probe.json): one
  trajectory scored by every kept checkpoint, as `ratios` to the earliest (`far_modules`: FAR's
  routing and every module's scores; `probe_ratios` reads a probe.json back).

Which method a run has is its curiosity's business (`Curiosity.probe_scores`, `probe_modules`):
nothing here names one.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Literal

import numpy as np

from .config import ConfigError


def heterogeneity(frames: Any) -> float:
    """`mean_{h,w} std_t(I[t,h,w])` of frames [T, H, W] (or [T, H, W, C]), in pixel units."""
    x = np.asarray(frames, dtype=np.float64)
    if x.ndim < 3 or x.shape[0] < 1:
        raise ValueError(f"frames must be [T, H, W] with T >= 1, got shape {x.shape}.")
    return float(x.std(axis=0).mean())


def random_frames(game: str, steps: int, resolution: Literal["raw", "84"] = "raw", seed: int = 0) -> np.ndarray:
    """[steps, H, W] uint8 grayscale frames of one env under uniformly random actions: the Atari v5
    settings (frame skip 4, sticky actions 0.25, a game over ends the episode, which restarts),
    max-pooled over the last two frames of each skip. `raw`: 210 x 160; `84`: resized as the agent sees."""
    import envpool

    from .envs.atari import check_game

    check_game(game)
    h, w = (210, 160) if resolution == "raw" else (84, 84)
    env = envpool.make(f"{game}-v5", env_type="gymnasium", num_envs=1, batch_size=1, stack_num=1, gray_scale=True,
                       img_height=h, img_width=w, episodic_life=False, reward_clip=False, seed=int(seed))
    rng = np.random.default_rng(seed)
    n = int(env.action_space.n)
    obs, _ = env.reset()
    frames = np.empty((steps, h, w), np.uint8)
    try:
        for t in range(steps):
            frames[t] = obs[0, -1]
            obs, *_ = env.step(rng.integers(n, size=1))
    finally:
        env.close()
    return frames


def kept_checkpoints(run_dir: str | Path) -> list[int]:
    """Frame counts of the checkpoints a run kept (`checkpoint_keep_at`), oldest first."""
    kept = Path(run_dir) / "kept"
    if not kept.is_dir():
        return []
    return sorted(int(p.name) for p in kept.iterdir() if p.is_dir() and p.name.isdigit())


class RunCheckpoints:
    """A run directory's checkpoints behind one trainer (built once from the run's config.json):
    `state(checkpoint)` restores one, `trajectory(state, steps)` plays its policy, `score(state,
    obs)` gives its curiosity's intrinsic reward. `checkpoint` is a kept checkpoint's frames, else a
    call number of checkpoints/ (None: the newest). Close it (or use `with`)."""

    def __init__(self, run_dir: str | Path):
        from .log import saved_config
        from .trainer import Trainer

        self.run_dir = Path(run_dir)
        self.cfg, _ = saved_config(self.run_dir)
        self.trainer = Trainer(self.cfg)
        self.template = self.trainer.init()
        self._rollout = None

    def __enter__(self) -> "RunCheckpoints":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self.trainer.close()

    def state(self, checkpoint: int | None = None):
        """The train state of a checkpoint, on fresh envs."""
        from . import checkpoint as ckpt_lib

        if checkpoint is not None and checkpoint in kept_checkpoints(self.run_dir):
            folder = self.run_dir / "kept"
        elif (self.run_dir / "checkpoints").is_dir():
            folder = self.run_dir / "checkpoints"
        else:
            raise ConfigError(f"{self.run_dir} has no checkpoints.")
        ck = ckpt_lib.Checkpointer(folder)
        try:
            _, saved, _ = ckpt_lib.restore_any(lambda layout: ck.restore(layout, checkpoint),
                                               self.trainer.checkpoint_layouts(self.template))
        finally:
            ck.close()
        return self.trainer.restore(self.template, saved, fresh_envs=True)

    def trajectory(self, state, steps: int, all_envs: bool = False) -> np.ndarray:
        """[steps, *obs] uint8 observations of env 0 of seed 0 under the state's policy, sampling
        its actions, on the run's own env settings (Atari: [steps, stack, 84, 84]). `all_envs`:
        [steps, N, *obs], every env of seed 0 in step order."""
        import jax

        if self._rollout is None:
            self._rollout = jax.jit(self.trainer.rollout)
        out = []
        while sum(len(o) for o in out) < steps:
            agent, env, handle, traj, _ = self._rollout(state)
            state = state.replace(agent=agent, env=env, handle=handle)
            out.append(np.asarray(traj.obs[0] if all_envs else traj.obs[0, :, 0]))
        return np.concatenate(out)[:steps]

    def fresh_envs(self, state):
        """`state` on a new pool of the run's envs that has never stepped (the trainer's own pool
        stepped through the observation warm-up): env 0 then follows the seed exactly as a fresh
        env of the same seed does (`farc video`'s colour frames rely on it)."""
        from . import envs
        from .trainer import wait_for_envs

        wait_for_envs(state.handle)
        self.trainer.pool.close()
        self.trainer.pool = envs.make_pool(self.cfg.env, self.trainer.S * self.trainer.N, self.cfg.seed)
        self._rollout = None
        return self.trainer.restart_envs(state)

    def steps(self, state, steps: int) -> dict[str, np.ndarray]:
        """`trajectory` of env 0 of seed 0 with what happened at each step: `obs` [steps, *obs],
        `first` [steps] (the observation starts an episode), `reward` [steps] (the extrinsic reward
        of the step's action), `action` [steps]."""
        import jax

        if self._rollout is None:
            self._rollout = jax.jit(self.trainer.rollout)
        out: dict[str, list] = {"obs": [], "first": [], "reward": [], "action": []}
        while sum(len(o) for o in out["obs"]) < steps:
            agent, env, handle, traj, _ = self._rollout(state)
            state = state.replace(agent=agent, env=env, handle=handle)
            for k in out:
                out[k].append(np.asarray(getattr(traj, k)[0, :, 0]))
        return {k: np.concatenate(v)[:steps] for k, v in out.items()}

    def score(self, state, obs: np.ndarray) -> np.ndarray:
        """`score_observations` of the run's trainer."""
        return score_observations(self.trainer, state, obs)

    def modules(self, state, obs: np.ndarray, required: bool = True) -> dict[str, np.ndarray] | None:
        """`module_scores` of the run's trainer (FAR runs)."""
        return module_scores(self.trainer, state, obs, required)


def score_observations(trainer, state, obs: np.ndarray) -> np.ndarray:
    """[T] intrinsic reward the state's curiosity (seed 0) gives each observation of obs [T, *obs]:
    prediction error / the reward std, under the state's observation statistics
    (`Curiosity.probe_scores`: RND by its predictor and `rew_rms`; FAR by the module recall would
    pick, i.e. the stored key most similar to the observation's features if that similarity is >=
    psi, else env 0's active module, with that module's reward statistics)."""
    cur, x, phi, key_phi = _curiosity_inputs(trainer, state, obs)
    return np.asarray(trainer.curiosity.probe_scores(cur, x, phi, key_phi))


def module_scores(trainer, state, obs: np.ndarray, required: bool = True) -> dict[str, np.ndarray] | None:
    """How every live module of the state's module memory (seed 0; FAR) scores obs [T, ...], beside
    the slot `score_observations` picks for each observation (`Curiosity.probe_modules`). Returns
    `slots` [M] (live, ascending), `created` [M] (the LTM clock when each was made), `samples` [M]
    (surprisal samples it has seen), `scores` [M, T] (its error / its own reward std), `active`
    (env 0's active slot), `similarity` [T] (the best stored key's cosine) and `chosen` [T] (the
    rule's slot). A method without module memory: None, or with `required` a ConfigError."""
    cur, x, phi, key_phi = _curiosity_inputs(trainer, state, obs)
    out = trainer.curiosity.probe_modules(cur, x, phi, key_phi)
    if out is None and required:
        raise ConfigError(f"a {trainer.cfg.method} run has no module memory (only far runs have).")
    return out


def _curiosity_inputs(trainer, state, obs: np.ndarray):
    """Seed 0's curiosity state and the curiosity's normalized inputs, target features and key
    features (`Curiosity.key_features`: what FAR's keys compare) of obs."""
    import jax
    import jax.numpy as jnp

    agent = jax.tree.map(lambda x: x[0], state.agent)
    o = jnp.asarray(obs)[:, None]
    x, phi = trainer.curiosity.features(agent.target, agent.obs_rms, o)  # [T, 1, ...]
    key_phi = trainer.curiosity.key_features(agent.curiosity, agent.target, agent.obs_rms, o, phi)
    return agent.curiosity, x[:, 0], phi[:, 0], key_phi[:, 0]


# --------------------------------------------------------------------------------------------
# The checkpoint probe (`farc probe`, the paper's Fig. 4)
# --------------------------------------------------------------------------------------------


def ratios(scores: dict[int, np.ndarray]) -> dict[int, np.ndarray]:
    """Each checkpoint's per-step score divided by the earliest checkpoint's (the paper's
    normalization); steps where the earliest score is 0 give NaN."""
    first = scores[min(scores)]
    with np.errstate(divide="ignore", invalid="ignore"):
        return {f: np.where(first != 0, s / first, np.nan) for f, s in scores.items()}


def probe_ratios(probe: dict) -> dict[int, np.ndarray]:
    """checkpoint frames -> per-step score / the earliest checkpoint's (`ratio_to_first` when the
    file has it, else computed from the raw scores)."""
    cks = probe.get("checkpoints", [])
    if all("ratio_to_first" in c for c in cks):
        return {int(c["frames"]): np.asarray(c["ratio_to_first"], np.float64) for c in cks}
    return ratios({int(c["frames"]): np.asarray(c["intrinsic_reward"], np.float64) for c in cks}) if cks else {}


def probe_run(run_dir: Path, steps: int, log=print) -> dict:
    """The checkpoint probe of a run with kept checkpoints: a trajectory of `steps` steps by the
    policy of the earliest one, scored by the curiosity of every one (`score_observations`), each
    step divided by the earliest checkpoint's score; with module memory (FAR), the routing and every
    live module's scores too (`module_scores`). Returns probe.json's content."""
    from .log import saved_config

    cfg, _ = saved_config(run_dir)
    kept = kept_checkpoints(run_dir)
    if not kept:
        raise ConfigError(f"{run_dir} kept no checkpoints: train it with --checkpoint-keep-at FRAMES ...")
    t0 = time.perf_counter()
    scores, modules = {}, {}
    with RunCheckpoints(run_dir) as ckpts:
        obs = ckpts.trajectory(ckpts.state(kept[0]), steps)
        log(f"probe: trajectory of {len(obs)} steps from the checkpoint at {kept[0]:,} frames ({time.perf_counter() - t0:.0f} s)")
        for f in kept:
            state = ckpts.state(f)
            scores[f] = ckpts.score(state, obs)
            log(f"probe: checkpoint at {f:,} frames scores it {float(np.mean(scores[f])):.4f} on average")
            m = ckpts.modules(state, obs, required=False)
            if m is not None:
                modules[f] = m
                each = ", ".join(f"{k}: {float(np.mean(v)):.4f}" for k, v in zip(m["slots"].tolist(), m["scores"]))
                log(f"probe:   {float(np.mean(m['similarity'] >= cfg.far.psi)):.1%} of steps match a stored key (cosine >= psi), "
                    f"the rest go to env 0's active slot {m['active']}; each live module's mean score: {each}")
    rel = ratios(scores)
    out = {
        "game": cfg.env.game, "method": cfg.method, "seed": cfg.seed, "trajectory_frames": kept[0], "steps": len(obs),
        "rule": "rnd: its predictor / sqrt(rew_rms.var + 1e-8); far: the module of the most similar stored key "
                "if cosine >= psi, else env 0's active module, / that module's reward std",
        "checkpoints": [{"frames": f, "intrinsic_reward": scores[f].tolist(), "ratio_to_first": rel[f].tolist(),
                         "mean_ratio": float(np.nanmean(rel[f]))} for f in kept],
    }
    for c in out["checkpoints"]:
        if c["frames"] in modules:
            c.update(far_modules(modules[c["frames"]], scores[kept[0]], cfg.far.psi))
    out["seconds"] = round(time.perf_counter() - t0, 1)
    return out


def far_modules(m: dict, first: np.ndarray, psi: float) -> dict:
    """A FAR checkpoint's routing and modules for probe.json (`m`: `analysis.module_scores`): the
    share of steps the rule sent by key (similarity >= psi), env 0's active slot, the steps per
    chosen slot, and per live module its mean score and mean ratio to the earliest checkpoint's
    rule score (`first`), the scale of `ratio_to_first`."""
    chosen, counts = np.unique(m["chosen"], return_counts=True)
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = np.where(first != 0, m["scores"] / first, np.nan)
    return {
        "routing": {"by_key": float(np.mean(m["similarity"] >= psi)), "active_slot": int(m["active"]),
                    "median_similarity": float(np.median(m["similarity"])),
                    "steps_per_slot": {str(int(k)): int(n) for k, n in zip(chosen, counts)}},
        "modules": [{"slot": int(k), "created": int(c), "samples": float(n), "mean_intrinsic_reward": float(np.mean(s)),
                     "mean_ratio_to_first": float(np.nanmean(r))}
                    for k, c, n, s, r in zip(m["slots"], m["created"], m["samples"], m["scores"], rel)],
    }


__all__ = ["RunCheckpoints", "far_modules", "heterogeneity", "kept_checkpoints", "module_scores", "probe_ratios", "probe_run",
           "random_frames", "ratios", "score_observations"]
