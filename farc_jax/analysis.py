"""The paper's analyses on trajectories: heterogeneity of a game, trajectories of a trained policy or a
random one, and the intrinsic reward a checkpoint's curiosity gives a fixed trajectory.

* `heterogeneity(frames)`: `mean_{h,w} std_t(I[t, h, w])`, the paper's equation, in 0-255 pixel units.
* `random_frames(game, steps, resolution)`: a uniform random policy's grayscale frames (envpool's host
  API; `raw`: the emulator's 210 x 160 screen, `84`: the agent's 84 x 84 view).
* `RunCheckpoints(run_dir)`: a run's checkpoints behind one trainer: `state(checkpoint)`,
  `trajectory(state, steps)` (observations [T, stack, 84, 84] of the run's own envs under that
  policy, seed 0, env 0) and `score(state, obs)` (the intrinsic reward its curiosity gives each step).
* `kept_checkpoints(run_dir)`: the frames of the checkpoints a run kept (`--checkpoint-keep-at`).
"""

from __future__ import annotations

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
        from .run import saved_config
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
        from .trainer import checkpoint_tree

        if checkpoint is not None and checkpoint in kept_checkpoints(self.run_dir):
            folder = self.run_dir / "kept"
        elif (self.run_dir / "checkpoints").is_dir():
            folder = self.run_dir / "checkpoints"
        else:
            raise ConfigError(f"{self.run_dir} has no checkpoints.")
        ck = ckpt_lib.Checkpointer(folder)
        try:
            _, saved, _ = ck.restore(checkpoint_tree(self.template), checkpoint)
        finally:
            ck.close()
        return self.trainer.restore(self.template, saved)

    def trajectory(self, state, steps: int, all_envs: bool = False) -> np.ndarray:
        """[steps, *obs] uint8 observations of env 0 of seed 0 under the state's policy, sampling
        its actions, on the run's own env settings (Atari: [steps, stack, 84, 84]). `all_envs`:
        [steps, N, *obs], every env of seed 0 in step order."""
        import jax

        if self._rollout is None:
            self._rollout = jax.jit(self.trainer._rollout)
        out = []
        while sum(len(o) for o in out) < steps:
            agent, env, handle, traj, _ = self._rollout(state)
            state = state.replace(agent=agent, env=env, handle=handle)
            out.append(np.asarray(traj.obs[0] if all_envs else traj.obs[0, :, 0]))
        return np.concatenate(out)[:steps]

    def score(self, state, obs: np.ndarray) -> np.ndarray:
        """`score_observations` of the run's trainer."""
        return score_observations(self.trainer, state, obs)

    def modules(self, state, obs: np.ndarray) -> dict[str, np.ndarray]:
        """`module_scores` of the run's trainer (FAR runs)."""
        return module_scores(self.trainer, state, obs)


def score_observations(trainer, state, obs: np.ndarray) -> np.ndarray:
    """[T] intrinsic reward the state's curiosity (seed 0) gives each observation of obs [T, stack,
    84, 84]: prediction error / the reward std, under the state's observation statistics. RND: its
    predictor and `rew_rms`. FAR: the module recall would pick, i.e. the stored key most similar to
    the observation's features if that similarity is >= psi, else env 0's active module, with that
    module's reward statistics."""
    import jax.numpy as jnp

    from . import far
    from .rnd import prediction_error

    agent, x, phi = _curiosity_inputs(trainer, state, obs)
    if trainer.cfg.method == "rnd":
        err = prediction_error(phi, trainer.curiosity.spec.apply(agent.curiosity.params, x))
        return np.asarray(err / jnp.sqrt(agent.curiosity.rew_rms.var + 1e-8))
    mem = agent.curiosity.ltm
    _, _, slots = _far_rule(trainer.cfg, agent, phi)
    err = _errors_by_slot(trainer.curiosity.spec, mem, slots, x, phi)
    return np.asarray(err / far.reward_std(mem, slots))


def module_scores(trainer, state, obs: np.ndarray) -> dict[str, np.ndarray]:
    """FAR: how every live module of the state's LTM (seed 0) scores obs [T, ...], beside the slot
    `score_observations` picks for each observation. Returns `slots` [M] (live, ascending),
    `created` [M] (the LTM clock when each was made), `samples` [M] (surprisal samples it has seen),
    `scores` [M, T] (its error / its own reward std), `active` (env 0's active slot), `similarity`
    [T] (the best stored key's cosine) and `chosen` [T] (the rule's slot)."""
    import jax.numpy as jnp

    from . import far

    if trainer.cfg.method != "far":
        raise ConfigError(f"a {trainer.cfg.method} run has no module memory (only far runs have).")
    agent, x, phi = _curiosity_inputs(trainer, state, obs)
    mem = agent.curiosity.ltm
    sim, active, chosen = _far_rule(trainer.cfg, agent, phi)
    slots = np.flatnonzero(np.asarray(mem.live))
    scores = []
    for k in slots.tolist():
        every = jnp.full(chosen.shape, k, jnp.int32)
        scores.append(np.asarray(_errors_by_slot(trainer.curiosity.spec, mem, every, x, phi) / far.reward_std(mem, every)))
    return {"slots": slots, "created": np.asarray(mem.created)[slots], "samples": np.asarray(mem.count)[slots],
            "scores": np.stack(scores), "active": int(active), "similarity": np.asarray(sim), "chosen": np.asarray(chosen)}


def _curiosity_inputs(trainer, state, obs: np.ndarray):
    """Seed 0's agent state and the curiosity's normalized inputs and target features of obs."""
    import jax
    import jax.numpy as jnp

    if trainer.cfg.method not in ("rnd", "far"):
        raise ConfigError(f"a {trainer.cfg.method} run has no curiosity to probe (only rnd and far runs have).")
    agent = jax.tree.map(lambda x: x[0], state.agent)
    x, phi = trainer.curiosity.features(agent.target, agent.obs_rms, jnp.asarray(obs)[:, None])  # [T, 1, ...]
    return agent, x[:, 0], phi[:, 0]


def _far_rule(cfg, agent, phi):
    """The probe's FAR rule: (best key similarity [T], env 0's active slot, chosen slot [T]); the
    best key's slot where its similarity is >= psi, else the active slot."""
    import jax.numpy as jnp

    from . import ltm as ltm_lib

    sim, best = ltm_lib.best_key(agent.curiosity.ltm, phi)
    active = agent.curiosity.far.slot[0]
    return sim, active, jnp.where(sim >= cfg.far.psi, best, active).astype(jnp.int32)


def _errors_by_slot(spec, mem, slots, x, phi):
    """[T] error of sample t under module slots[t] (one gather per distinct slot)."""
    import jax.numpy as jnp

    from . import far

    err = jnp.zeros(slots.shape, jnp.float32)
    for k in np.unique(np.asarray(slots)).tolist():
        e = far.prediction_errors(spec, mem, jnp.asarray([k], jnp.int32), x[:, None], phi[:, None])[:, 0]
        err = jnp.where(slots == k, e, err)
    return err


__all__ = ["RunCheckpoints", "heterogeneity", "kept_checkpoints", "module_scores", "random_frames", "score_observations"]
