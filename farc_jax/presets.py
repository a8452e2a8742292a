"""The named whole configurations (`farc train --preset NAME`): the papers' settings, a CPU-sized
default, CleanRL's PPO and RND, the MiniGrid and MinAtar suites' presets, and tiny ones for the tests
(docs/atari.md, "Presets"; docs/minigrid.md; docs/minatar.md)."""

from __future__ import annotations

from .config import ConfigError, CountConfig, EnvConfig, FARConfig, PPOConfig, RNDConfig, TrainConfig, replace


def _paper() -> TrainConfig:
    """The FARCuriosity paper and its released code (ALGORITHM.md section 3)."""
    return TrainConfig(env=EnvConfig(num_envs=32), total_frames=100_000_000, iters_per_call=1)


def _rnd_paper() -> TrainConfig:
    """The RND paper's settings."""
    return TrainConfig(
        method="rnd",
        # RND's Atari wrappers: sticky actions, 18,000-frame episodes, no episodic life, no no-op
        # starts and no FIRE at reset. envpool runs at least one no-op frame per reset: noop_max=1.
        env=EnvConfig(num_envs=128, sticky_actions=0.25, max_episode_steps=18000 // 4, episodic_life=False,
                      noop_max=1, fire_reset=False),
        ppo=PPOConfig(gamma_ext=0.999, ext_adv_coef=2.0, int_episodic=False, max_grad_norm=0.0, policy="cnn"),
        total_frames=100_000_000,
    )


def _small() -> TrainConfig:
    """A CPU-sized default that finishes on a 2-core laptop in about ten minutes (docs/atari.md)."""
    return TrainConfig(
        env=EnvConfig(num_envs=8),
        ppo=PPOConfig(policy="lstm", hidden=256, lr=2.5e-4),
        # One rollout of warm-up (8 x 128 random steps) instead of RND's 50: the warm-up of a
        # 200k-frame run would otherwise be a quarter of it.
        rnd=RNDConfig(channels=(16, 32, 32), width=256, init_norm_rollouts=1),
        far=FARConfig(capacity=32, rho=5.0),
        total_frames=200_000,
        iters_per_call=2,
        checkpoint_every=10,
    )


def _cleanrl_ppo() -> TrainConfig:
    """CleanRL's `ppo_atari_envpool.py` (its defaults; docs/learning.md): Breakout, 8 envs x 128 steps,
    Nature CNN without an LSTM, lr 2.5e-4 annealed linearly over a 10M-step run (40M frames), 4 epochs
    x 4 minibatches of samples drawn across time and envs, gamma 0.99, GAE 0.95, clip 0.1 on the ratio
    and on the value, entropy 0.01, value coefficient 0.5, max grad norm 0.5; envpool's Atari wrappers
    at CleanRL's settings (episodic life, clipped rewards, up to 30 no-ops, FIRE at reset, no sticky
    actions, 27,000-step episodes); a time limit ends the episode as a terminal does. 500k agent steps
    (2M frames) by default: the first twentieth of CleanRL's run, annealed as that run anneals."""
    return TrainConfig(
        method="ppo",
        env=EnvConfig(game="Breakout", num_envs=8, max_episode_steps=27_000),
        ppo=PPOConfig(policy="cnn", hidden=512, lr=2.5e-4, lr_anneal_frames=40_000_000, max_grad_norm=0.5,
                      num_epochs=4, num_minibatches=4, gamma_ext=0.99, gae_lambda=0.95, clip_eps=0.1,
                      ent_coef=0.01, vf_coef=0.5, clip_vloss=True, minibatch="samples", bootstrap_truncation=False),
        rollout_len=128,
        total_frames=2_000_000,
        iters_per_call=2,
        log_every=5,
        checkpoint_every=10,
    )


CLEANRL_RND_STEPS = 2_000_000_000
"""CleanRL `ppo_rnd_envpool.py`'s default `total_timesteps` (agent steps): its learning rate anneals
to 0 over these."""


def _cleanrl_rnd() -> TrainConfig:
    """CleanRL's `ppo_rnd_envpool.py` (its defaults; docs/learning.md, "RND: farc's cleanrl-rnd
    preset against CleanRL's settings"): MontezumaRevenge-v5 through envpool with sticky actions
    0.25, episodic life, clipped rewards, up to 30 no-ops, FIRE at reset and envpool's 27,000-step
    episodes (a time limit ends the episode as a terminal does); 128 envs x 128 steps; CleanRL's
    RND agent (`cleanrl-rnd`: Nature convs -> 256 -> 448, a 448 actor layer, an extra 448 layer added
    to the torso's output for the two value heads); gamma 0.999 extrinsic, 0.99 intrinsic and
    non-episodic, GAE 0.95, advantage 2 x extrinsic + 1 x intrinsic normalized per minibatch; lr 1e-4
    annealed linearly as CleanRL's 2B-step run anneals it; 4 epochs x 4 minibatches of samples drawn
    across time and envs; clip 0.1 on the ratio and on the extrinsic value alone; entropy 0.001,
    value coefficient 0.5 on the sum of both heads' losses; RND's target (conv + 512) and predictor
    (conv + 512, 512, 512) on the last frame normalized per pixel and clipped to 5, statistics
    initialized from 50 rollouts of random actions; the intrinsic reward is half the summed squared
    error over the std of a discounted (0.99) forward filter of it; the predictor trains inside the
    PPO update with ONE Adam (eps 1e-5) and ONE gradient clip (0.5) over the policy and the
    predictor, on a Bernoulli 25% of each minibatch's samples (`rnd.joint_optimizer`). 10M agent
    steps (40M frames) by default, a line per iteration.

    Where farc differs (docs/learning.md has the whole table): the forward filter runs over time per
    env (CleanRL's loop runs it across envs, a transposition); the predictor trains on the rollout's
    next observations normalized under the statistics before this rollout's update (CleanRL: the
    current observations, after it); envpool's reset steps are left out of the policy loss; the
    warm-up's envs are reset before training; kernels are Gaussians of the orthogonal scale, not
    orthogonal; the minibatch advantage std is the population one."""
    return TrainConfig(
        method="rnd",
        env=EnvConfig(game="MontezumaRevenge", num_envs=128, sticky_actions=0.25, episodic_life=True,
                      reward_clip=True, noop_max=30, fire_reset=True, max_episode_steps=27_000),
        ppo=PPOConfig(policy="cleanrl-rnd", hidden=448, lr=1e-4, lr_anneal_frames=CLEANRL_RND_STEPS * 4,
                      max_grad_norm=0.5, num_epochs=4, num_minibatches=4, gamma_ext=0.999, gamma_int=0.99,
                      gae_lambda=0.95, ext_adv_coef=2.0, int_adv_coef=1.0, int_episodic=False,
                      bootstrap_truncation=False, vf_coef=0.5, ent_coef=0.001, clip_eps=0.1, norm_adv=True,
                      clip_vloss=True, clip_vloss_int=False, minibatch="samples"),
        rnd=RNDConfig(sample_share=0.25, obs_clip=5.0, init_norm_rollouts=50, channels=(32, 64, 64), width=512,
                      joint_optimizer=True),
        rollout_len=128,
        total_frames=40_000_000,
        iters_per_call=1,
        log_every=1,
        checkpoint_every=20,
    )


def _test() -> TrainConfig:
    """Tiny nets and few envs for unit tests."""
    return TrainConfig(
        env=EnvConfig(num_envs=4, max_episode_steps=200),
        ppo=PPOConfig(policy="cnn", hidden=32, num_minibatches=2, num_epochs=1),
        rnd=RNDConfig(channels=(4, 8, 8), width=16, init_norm_rollouts=1),
        far=FARConfig(capacity=8),
        rollout_len=8,
        total_frames=4 * 8 * 4 * 2,
        iters_per_call=1,
    )


def _minigrid() -> TrainConfig:
    """Paper Sec. 3.4 (Fig. 3): PPO with decaying visit counts on MiniGrid MultiRoom-N6 (docs/minigrid.md)."""
    return TrainConfig(
        method="count",
        env=EnvConfig(suite="minigrid", game="MiniGrid-MultiRoom-N6-v0", num_envs=16),
        ppo=PPOConfig(
            policy="grid", hidden=64, lr=1e-3, max_grad_norm=0.5, clip_eps=0.2, ent_coef=0.01,
            vf_coef=0.5, gamma_ext=0.99, gamma_int=0.99, int_episodic=False, ext_adv_coef=2.0, int_adv_coef=0.2,
        ),
        count=CountConfig(gamma=1.0, table_size=1 << 21),
        # RND and FAR on the one-hot view (dense nets, docs/minigrid.md). An LTM of 32 slots: runs
        # of 1M steps on N4-S5 made 4-9 modules per seed; 128 slots (610 MB for 5 seeds) cost FAR 18%
        # more time per iteration (docs/perf.md, section 8).
        rnd=RNDConfig(width=64),
        far=FARConfig(capacity=32),
        total_frames=10_000_000,
        iters_per_call=8,
        log_every=2,
        checkpoint_every=100,
        name="",
    )


def _minigrid_paper() -> TrainConfig:
    """Fig. 3 with the main experiments' settings, as the paper's MiniGrid appendix states ("other
    hyperparameters are the same as the main experiments"): 32 envs x 128 steps, PPO's lr 1e-4, clip
    0.1, entropy 0.001, value coefficient 1, 4 epochs x 4 minibatches, a recurrent policy (conv + LSTM
    on the view, `grid-lstm`). docs/minigrid.md says what is chosen where the paper is silent."""
    cfg = _minigrid()
    return replace(
        cfg,
        env=replace(cfg.env, num_envs=32),
        ppo=PPOConfig(policy="grid-lstm", hidden=64),
        iters_per_call=4,
        log_every=2,
    )


def _minigrid_test() -> TrainConfig:
    """Tiny MiniGrid config for unit tests."""
    cfg = _minigrid()
    return replace(
        cfg,
        env=replace(cfg.env, game="MiniGrid-MultiRoom-N2-S4-v0", num_envs=4, num_levels=64),
        ppo=replace(cfg.ppo, hidden=16, num_minibatches=2, num_epochs=1),
        count=CountConfig(table_size=1 << 12),
        rnd=RNDConfig(width=16, init_norm_rollouts=1),
        far=FARConfig(capacity=8),
        rollout_len=8,
        total_frames=4 * 8 * 2,
        iters_per_call=1,
        log_every=1,
    )


def _minatar() -> TrainConfig:
    """PureJaxRL's PPO on gymnax's MinAtar (examples/brax_minatar.ipynb, its config cell: LR 5e-3
    annealed linearly over the run, 64 envs x 128 steps, 4 epochs x 8 minibatches of samples drawn
    across time and envs, gamma 0.99, GAE 0.95, clip 0.2 on the ratio and on the value, entropy
    0.01, value coefficient 0.5, max grad norm 0.5; a time limit ends the episode as a terminal
    does) on Breakout-MinAtar, with the MinAtar paper's conv policy (`minatar`; `--ppo.policy
    minatar-mlp --ppo.hidden 64` is PureJaxRL's own network). 5M steps (PureJaxRL runs 10M),
    annealed over those 5M. RND and FAR at MinAtar's size: target and predictor on one 3x3 conv of
    16 channels, 128 features; RND's 2:1 weights of the extrinsic and the non-episodic intrinsic
    advantage (they change nothing for `--method ppo`: the advantage is normalized); an LTM of
    128 slots (2 per env)."""
    total = 5_000_000
    return TrainConfig(
        env=EnvConfig(suite="minatar", game="Breakout-MinAtar", num_envs=64),
        ppo=PPOConfig(policy="minatar", hidden=128, lr=5e-3, lr_anneal_frames=total, max_grad_norm=0.5,
                      num_epochs=4, num_minibatches=8, gamma_ext=0.99, gamma_int=0.99, gae_lambda=0.95,
                      clip_eps=0.2, ent_coef=0.01, vf_coef=0.5, clip_vloss=True, minibatch="samples",
                      bootstrap_truncation=False, ext_adv_coef=2.0, int_adv_coef=1.0, int_episodic=False),
        rnd=RNDConfig(channels=(16, 16, 16), width=128),
        far=FARConfig(capacity=128),
        rollout_len=128,
        total_frames=total,
        iters_per_call=8,
        log_every=2,
        checkpoint_every=20,
    )


def _minatar_test() -> TrainConfig:
    """Tiny MinAtar config for unit tests."""
    cfg = _minatar()
    return replace(
        cfg,
        env=replace(cfg.env, num_envs=4),
        ppo=replace(cfg.ppo, hidden=16, num_minibatches=2, num_epochs=1, lr_anneal_frames=0),
        rnd=RNDConfig(channels=(4, 4, 4), width=16, init_norm_rollouts=1),
        far=FARConfig(capacity=8),
        rollout_len=8,
        total_frames=4 * 8 * 2,
        iters_per_call=1,
        log_every=1,
        checkpoint_every=50,
    )


PRESETS = {"paper": _paper, "rnd": _rnd_paper, "small": _small, "cleanrl-ppo": _cleanrl_ppo,
           "cleanrl-rnd": _cleanrl_rnd, "test": _test,
           "minigrid": _minigrid,
           "minigrid-paper": _minigrid_paper, "minigrid-test": _minigrid_test, "minatar": _minatar,
           "minatar-test": _minatar_test}


def preset(name: str) -> TrainConfig:
    """Return the named preset; unknown names stop with the list of known ones."""
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}; choose one of {', '.join(sorted(PRESETS))}.")
    return PRESETS[name]()


__all__ = ["PRESETS", "preset"]
