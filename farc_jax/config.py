"""Every knob of farc_jax, as frozen dataclasses.

Each field has a one-line docstring under it, so `farc ... --help` documents the run; the named
whole configurations are in `presets.py`. `validate()` rejects impossible values with one clear
sentence before anything is compiled.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field, replace
from typing import Any, Literal

from .fields import ConfigError, override
from .schedule import check_schedule


def _check(cond: bool, message: str) -> None:
    if not cond:
        raise ConfigError(message)


# --------------------------------------------------------------------------------------------
# Grid toy (paper Sec. 3.3, Fig. 2)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ToyConfig:
    steps: int = 1_000_000
    """Training steps per run (one observation per step, batch 1)."""
    seeds: int = 3
    """Independent seeds per schedule (grid vectors, networks and walk all differ)."""
    grid_size: int = 10
    """Side of the square grid."""
    obs_dim: int = 32
    """Size of each cell's fixed U(0,1) observation vector."""
    start: tuple[int, int] = (5, 5)
    """Start cell (row, col); the walk never re-enters it."""
    hidden: int = 64
    """Hidden width of the two-layer ReLU MLPs (target and predictor)."""
    feature_dim: int = 32
    """Output width of target and predictor."""
    lr: float = 1e-3
    """Adam learning rate of the predictor."""
    fixed_len: int = 200
    """Episode length of the `fixed` schedule."""
    growing_unit: int = 10
    """Episode n of the `growing` schedule lasts growing_unit * n steps."""
    measure_every: int = 200
    """Steps between start-error measurements of the `reset_free` schedule."""
    unroll: int = 10
    """Steps per inner scan block (also the grain at which episode starts are checked)."""
    out_dir: str = "results/grid_toy"
    """Where start_error.csv, fig2.png and config.json are written."""
    seed: int = 0
    """Base PRNG seed; run s of every schedule uses seed + s."""

    def validate(self) -> "ToyConfig":
        _check(self.steps > 0, f"steps must be positive, got {self.steps}.")
        _check(self.seeds > 0, f"seeds must be positive, got {self.seeds}.")
        _check(self.grid_size >= 2, f"grid_size must be at least 2, got {self.grid_size}.")
        r, c = self.start
        _check(
            0 <= r < self.grid_size and 0 <= c < self.grid_size,
            f"start {self.start} lies outside the {self.grid_size}x{self.grid_size} grid.",
        )
        for name in ("obs_dim", "hidden", "feature_dim", "fixed_len", "growing_unit", "measure_every", "unroll"):
            _check(getattr(self, name) > 0, f"{name} must be positive, got {getattr(self, name)}.")
        _check(self.lr > 0, f"lr must be positive, got {self.lr}.")
        for name in ("fixed_len", "growing_unit", "measure_every"):
            _check(
                getattr(self, name) % self.unroll == 0,
                f"{name}={getattr(self, name)} must be a multiple of unroll={self.unroll}, "
                "because episode starts are checked once per unrolled block.",
            )
        _check(self.steps % self.unroll == 0, f"steps={self.steps} must be a multiple of unroll={self.unroll}.")
        return self


# --------------------------------------------------------------------------------------------
# Atari / PPO / RND / FAR
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class EnvConfig:
    suite: Literal["atari", "minigrid", "minatar"] = "atari"
    """Env suite: Atari (envpool `<game>-v5`), MiniGrid (envpool id in `game`, e.g. MiniGrid-MultiRoom-N6-v0)
    or MinAtar (gymnax's JAX games, id in `game`, e.g. Breakout-MinAtar; envs/minatar.py)."""
    game: str = "Riverraid"
    """Atari game name as in shared/reference/atari_scores.csv (envpool id `<game>-v5`), the MiniGrid
    envpool id when suite is minigrid, or the gymnax id (Asterix-MinAtar, Breakout-MinAtar,
    Freeway-MinAtar, SpaceInvaders-MinAtar) when suite is minatar."""
    num_envs: int = 8
    """Parallel environments per seed."""
    minigrid_backend: Literal["jax", "envpool"] = "jax"
    """MiniGrid only. jax: MultiRoom written in JAX on levels made by MiniGrid's own generator (every
    level solvable; envs/multiroom.py); envpool: envpool's XLA step (its generator makes many levels
    that cannot be solved, docs/minigrid.md)."""
    num_levels: int = 20_000
    """MiniGrid jax backend: levels generated once per run (MiniGrid's generator, about 1 ms each);
    every reset draws one of them uniformly."""
    room_colours: bool = False
    """MiniGrid jax backend: tile the floor of room k with MiniGrid's Floor of colour k mod 6 (red,
    green, blue, purple, yellow, grey), so that rooms look different: a heterogeneous MultiRoom
    (docs/minigrid.md). Dynamics and rewards are MultiRoom's."""
    floor_colour: str = ""
    """MiniGrid jax backend: tile the floor of every room with MiniGrid's Floor of this colour (red,
    green, blue, purple, yellow or grey; "" = MultiRoom's empty floor). An appearance shift: the
    levels and dynamics are MultiRoom's, every floor cell of the view looks different (`farc shift`)."""
    full_action_space: bool = False
    """Atari: all 18 actions in every game (envpool's full_action_space), so that games can share one
    policy head (`farc shift` alternates games); MinAtar: all 6 of MinAtar's actions (gymnax's
    use_minimal_action_set False)."""
    minatar_channels: int = 0
    """MinAtar: channels of the observation [10, 10, C]; 0 = the game's own (Asterix 4, Breakout 4,
    Freeway 7, SpaceInvaders 6); more pads the game's channels with zero channels, so that two games
    share one observation shape; fewer than the game's is refused."""
    episodic_life: bool = True
    """End an episode for the agent at every life loss (the score keeps counting)."""
    reward_clip: bool = True
    """Clip extrinsic rewards to their sign for learning (scores are logged unclipped)."""
    noop_max: int = 30
    """Atari: envpool runs U{1..noop_max} no-op emulator frames at every reset (one less when
    fire_reset presses FIRE), also after a life loss with episodic life; 1 is the fewest it runs."""
    fire_reset: bool = True
    """Atari: press FIRE after the no-ops at reset in games that have it (envpool's default)."""
    sticky_actions: float = 0.0
    """Probability of repeating the previous action (0.25 in the RND paper); Atari only (gymnax's
    MinAtar has none)."""
    max_episode_steps: int = 4500
    """Agent steps (after frame skip) before an episode is truncated (Atari; MinAtar keeps gymnax's
    max_steps_in_episode: 1000, Freeway 2500)."""
    frame_skip: int = 4
    """Emulator frames per agent step (Atari; MiniGrid and MinAtar have none: one frame per step)."""
    stack: int = 4
    """Number of stacked 84x84 gray frames the policy sees."""

    @property
    def frames_per_step(self) -> int:
        """Frames one agent step counts for `total_frames` (MiniGrid and MinAtar: 1)."""
        return self.frame_skip if self.suite == "atari" else 1


@dataclass(frozen=True)
class PPOConfig:
    lr: float = 1e-4
    """Adam learning rate of policy and value."""
    max_grad_norm: float = 1.0
    """Global gradient-norm clip; 0 disables it."""
    num_epochs: int = 4
    """PPO epochs per rollout."""
    num_minibatches: int = 4
    """Minibatches per epoch (whole envs per minibatch)."""
    gamma_ext: float = 0.99
    """Discount of the extrinsic return."""
    gamma_int: float = 0.99
    """Discount of the intrinsic return."""
    gae_lambda: float = 0.95
    """GAE lambda of both streams."""
    ext_adv_coef: float = 1.0
    """Weight of the extrinsic advantage."""
    int_adv_coef: float = 1.0
    """Weight of the intrinsic advantage."""
    int_episodic: bool = True
    """Cut the intrinsic stream at episode ends (False = RND's non-episodic intrinsic return)."""
    bootstrap_truncation: bool = True
    """At a time limit (truncated, not terminated) bootstrap both streams from the value of the final
    observation; False treats the limit as terminal (the trainer's behaviour before this option)."""
    vf_coef: float = 1.0
    """Weight of the value loss."""
    ent_coef: float = 0.001
    """Weight of the entropy bonus."""
    clip_eps: float = 0.1
    """PPO ratio clip."""
    norm_adv: bool = True
    """Normalize the combined advantage over each minibatch."""
    policy: Literal["cnn", "lstm", "cleanrl-rnd", "grid", "grid-lstm", "minatar", "minatar-mlp"] = "lstm"
    """Policy network: Nature CNN, the paper's conv + LSTM policy or CleanRL's RND agent (`cleanrl-rnd`:
    Nature convs -> 256 -> `hidden`, an actor layer of `hidden`, an extra layer of `hidden` added to
    the torso's output for the value heads; `nets.CleanRLRNDPolicy`) (Atari); on MiniGrid's one-hot
    7x7x3 view an MLP (`grid`) or conv + LSTM (`grid-lstm`); on MinAtar's 10x10xC view the MinAtar
    paper's conv 16 3x3 + dense (`minatar`) or PureJaxRL's actor-critic MLP (`minatar-mlp`)."""
    hidden: int = 512
    """Width of the policy's dense layer and LSTM (`minatar-mlp`: of each of its hidden layers;
    `cleanrl-rnd`: of its 448 layers, CleanRL's value)."""
    lr_anneal_frames: int = 0
    """Anneal the learning rate linearly to 0 over this many frames, as CleanRL's `anneal_lr` does over
    its whole run: constant within an iteration, `lr * (1 - i / I)` in iteration i of I. A run cut
    short anneals as the longer run would over its first part (`total_frames` below this value);
    past it the rate stays 0. 0 keeps the rate constant (the default)."""
    clip_vloss: bool = False
    """Clip each value head's change from its rollout value to +-clip_eps and take the larger of the
    clipped and unclipped squared errors (CleanRL's `clip_vloss`); False: the plain squared error
    (the default, as RND's value loss)."""
    clip_vloss_int: bool = True
    """With `clip_vloss`: clip the intrinsic value head too (the default); False clips the extrinsic
    head alone and keeps the intrinsic head's plain squared error (CleanRL's `ppo_rnd_envpool.py`)."""
    minibatch: Literal["envs", "samples"] = "envs"
    """What a minibatch is made of: whole envs (each env's rollout replayed from its stored initial
    state: the only choice for a recurrent policy; the default), or samples drawn across time and
    envs (CleanRL's; feed-forward policies `cnn`, `grid`, `minatar` and `minatar-mlp` only)."""


@dataclass(frozen=True)
class RNDConfig:
    sample_share: float = 0.25
    """Share of samples that train the predictor in each minibatch: a fixed count max(1, round(share * n))."""
    row_draw: Literal["minibatch", "per_env"] = "minibatch"
    """Method rnd: how a minibatch's `sample_share` of samples is drawn. `minibatch` (the default):
    uniformly over its T x envs samples, so an env gives a varying number; `per_env`: the same count
    from each env, drawn as FAR draws its modules' rows (`far.training_rows`), so that RND differs
    from a FAR that never fragments only by float rounding (docs/minatar.md)."""
    obs_clip: float = 5.0
    """Clip of the per-pixel normalized RND input."""
    init_norm_rollouts: int = 50
    """Rollouts of random actions (each `rollout_len` steps per env) whose frames initialize the
    observation statistics before training: RND's 50 (50 x 128 steps per env); 0 = none."""
    channels: tuple[int, int, int] = (32, 64, 64)
    """Conv channels of target and predictor (MinAtar: one 3x3 conv of channels[0]; the others unused)."""
    width: int = 512
    """Feature width of target and predictor (and the predictor's hidden layers)."""
    lr: float = 1e-4
    """Adam learning rate of the predictor(s)."""
    joint_optimizer: bool = False
    """Method rnd: train the predictor inside the PPO update, with the policy's optimizer (CleanRL's
    `ppo_rnd_envpool.py`): every PPO minibatch's loss is the PPO loss plus the predictor loss on that
    minibatch's samples, each sample counted with probability `sample_share` (a Bernoulli mask, the
    mean over the masked samples), and ONE Adam step (the policy's rate and anneal, eps 1e-5) after
    ONE global gradient-norm clip over the policy's and the predictor's gradients. `lr` is then
    unused. False (the default): the predictor has its own Adam and clip and trains after PPO on
    whole-env minibatches of a fixed count of samples (`curiosity.RNDCuriosity.learn`)."""


@dataclass(frozen=True)
class FARConfig:
    capacity: int = 800
    """LTM slots (curiosity modules kept; least recently used replaced first)."""
    rho: float = 10.0
    """Fragmentation threshold (ratio test: s >= rho * mean; z test: (s - mean)/std >= rho)."""
    test: Literal["ratio", "zscore"] = "ratio"
    """Fragmentation test."""
    psi: float = 0.99
    """Recall threshold on the cosine similarity to a stored key."""
    cos_skip: float = 0.75
    """Skip fragmentation when a stored key has at least this cosine similarity."""
    warmup: int = 25
    """Surprisal samples a module must have before it may fragment."""
    min_std: float = 1e-8
    """Skip fragmentation when the module's surprisal std is below this."""
    events_per_rollout: int = 1
    """Fragmentation-or-recall events allowed per env per rollout (0 = unlimited)."""
    rescore_after_event: bool = True
    """From an env's event on, its samples in that rollout are scored by, normalized by and train the
    module it switched to (the paper's rule, `far.score_and_decide`). False: the start module scores
    the whole rollout and samples from an event on train no module (the trainer before this option)."""
    held_fire: Literal["skip", "join"] = "skip"
    """What a fragmentation test that fired but was held by the cosine gate does: `skip` (the paper:
    nothing, the env stays on its module) or `join`: the env moves to the module of the stored key
    that held it (a `JOIN` event; the surprise is real and its regime already has a module), so it
    stops training its old module on the new regime (docs/far.md, "Departures")."""
    key_mode: Literal["entry", "centroid"] = "entry"
    """A module's key: `entry` (the paper: phi of the observation it was made at) or `centroid`: the
    unit running mean of the unit phi of every observation the module owns (scores and trains),
    updated after each rollout's decisions; recall and the cosine gate compare against it."""
    key_stats: Literal["running", "frozen"] = "running"
    """The observation statistics the key features are computed under: `running` (the paper: the
    same phi as the error, under RND's running statistics, which move on as new observations come)
    or `frozen`: a snapshot of the statistics taken at the end of the warm-up, kept for the run, so a
    stored key and the same observation seen later stay comparable (a second target pass per
    rollout)."""
    query_window: int = 1
    """What an env compares with the keys (recall, the cosine gate) and what a new module's key is:
    1 (the paper) the unit phi of the current observation alone; k > 1 the unit running mean of the
    env's recent unit features at rate 1/k, carried across rollouts (`far.window_queries`): one
    frame is a noisy address of a regime, k frames of it much less (docs/shift.md, "Keys")."""
    gate_features: Literal["query", "observation"] = "query"
    """What the cosine gate (cos_skip) compares with the keys when `query_window` > 1: the env's
    query, as recall does, or the current observation's unit phi alone (a window query lags a
    switch by about `query_window` steps, and meanwhile still matches the old module's key)."""
    storage_dtype: Literal["float32", "bfloat16"] = "float32"
    """LTM storage of the modules' params and Adam moments. bfloat16 halves the LTM (800 full-size
    modules: 10.6 GB instead of 21.2 GB); modules are trained in float32 and written back with
    stochastic rounding (docs/far.md)."""


@dataclass(frozen=True)
class CountConfig:
    gamma: float = 1.0
    """Decay of the visit counts per training iteration: N <- gamma N + visits (1 = no forgetting)."""
    table_size: int = 1 << 20
    """Slots of each seed's hash table of counts (12 MiB at 2^20)."""
    probe: int = 8
    """Slots an observation may occupy (bounded linear probe)."""


@dataclass(frozen=True)
class ShiftConfig:
    phases: tuple[str, ...] = ()
    """Phase schedule as NAME:LENGTH, e.g. A:3M B:3M A:2M (frames per seed; k and M suffixes). A is
    the run's env, B the env with `b`'s changes; the env switches at these step counts (`shift.py`).
    Empty: no shift."""
    b: tuple[str, ...] = ()
    """Phase B's env as changes of the env settings, FIELD=VALUE (e.g. game=Jamesbond, floor_colour=blue)."""
    probe_size: int = 2048
    """Observations per probe set, saved at the end of each phase from the current policy."""
    probe_every: int = 1
    """Metric lines between two evaluations of the probe sets (1: every line)."""


@dataclass(frozen=True)
class TrainConfig:
    method: Literal["ppo", "rnd", "far", "count"] = "far"
    """Curiosity: none (plain PPO), one RND module, FARCuriosity's LTM of modules, or decaying visit
    counts 1/sqrt(N(o)) (MiniGrid)."""
    env: EnvConfig = field(default_factory=EnvConfig)
    """Environment settings."""
    ppo: PPOConfig = field(default_factory=PPOConfig)
    """PPO settings."""
    rnd: RNDConfig = field(default_factory=RNDConfig)
    """RND target/predictor settings."""
    far: FARConfig = field(default_factory=FARConfig)
    """FARCuriosity settings."""
    count: CountConfig = field(default_factory=CountConfig)
    """Count-based intrinsic reward settings (method count)."""
    shift: ShiftConfig = field(default_factory=ShiftConfig)
    """Phase shift: the env changes at fixed step counts, probe sets of each phase (`farc shift`)."""
    rollout_len: int = 128
    """Steps per env per rollout."""
    total_frames: int = 10_000_000
    """Emulator frames per seed (agent steps x frame_skip; MiniGrid: agent steps)."""
    num_seeds: int = 1
    """Independent agents packed into one process."""
    seed: int = 0
    """Base PRNG seed."""
    iters_per_call: int = 1
    """Training iterations fused into one jitted call."""
    log_every: int = 1
    """Jitted calls between metric lines."""
    checkpoint_every: int = 50
    """Jitted calls between checkpoints."""
    checkpoint_keep_at: tuple[int, ...] = ()
    """Frames (per seed) at which a checkpoint is kept for good in `kept/<frames>/` (the first call
    that reaches each; `farc probe` reads them). The rolling checkpoints/ keep only the newest two."""
    hang_factor: float = 20.0
    """Hang watchdog: a jitted call that runs longer than this many times the median of the calls
    before it (and longer than `hang_floor_s`) ends the run with exit status 75, its last checkpoint
    kept, to be resumed; 0 disables the watchdog."""
    hang_floor_s: float = 300.0
    """The watchdog never fires before a call has run this long."""
    hang_first_s: float = 3600.0
    """The limit of the first call of a process (it compiles, so there is no median yet)."""
    run_dir: str = "runs"
    """Parent folder of run directories."""
    name: str = ""
    """Run name (default: <game>_<method>_s<seed>)."""
    wandb: bool = False
    """Also log to Weights & Biases: config.json and every metrics line under its JSONL keys (needs the
    `wandb` extra: pip install -e '.[wandb]')."""
    wandb_project: str = "farc_jax"
    """W&B project."""
    wandb_entity: str = ""
    """W&B entity (team or user; empty: your default)."""
    wandb_mode: Literal["online", "offline"] = "online"
    """online, or offline (written under the run directory's wandb/, for `wandb sync` later)."""
    wandb_group: str = ""
    """W&B group (`farc sweep` sets it to the sweep's name)."""

    def validate(self) -> "TrainConfig":
        _check(self.rollout_len > 0, f"rollout_len must be positive, got {self.rollout_len}.")
        _check(self.env.num_envs > 0, f"num_envs must be positive, got {self.env.num_envs}.")
        _check(self.ppo.num_minibatches > 0, f"ppo.num_minibatches must be positive, got {self.ppo.num_minibatches}.")
        _check(
            self.env.num_envs % self.ppo.num_minibatches == 0,
            f"num_envs={self.env.num_envs} is not divisible by num_minibatches={self.ppo.num_minibatches}.",
        )
        _check(self.num_seeds > 0, f"num_seeds must be positive, got {self.num_seeds}.")
        _check(self.ppo.minibatch in ("envs", "samples"),
               f"ppo.minibatch must be 'envs' or 'samples', got {self.ppo.minibatch!r}.")
        _check(self.ppo.minibatch == "envs" or self.ppo.policy in ("cnn", "cleanrl-rnd", "grid") + MINATAR_POLICIES,
               f"ppo.minibatch samples needs a feed-forward policy (cnn, cleanrl-rnd or grid), or on MinAtar minatar or "
               f"minatar-mlp: the {self.ppo.policy} policy replays whole envs' rollouts.")
        if self.method == "far":
            _check(
                self.far.capacity >= self.env.num_envs,
                f"LTM capacity {self.far.capacity} is smaller than num_envs={self.env.num_envs}.",
            )
        _check(0.0 < self.rnd.sample_share <= 1.0, f"sample_share must be in (0, 1], got {self.rnd.sample_share}.")
        _check(self.rnd.row_draw in ("minibatch", "per_env"),
               f"rnd.row_draw must be minibatch or per_env, got {self.rnd.row_draw!r}.")
        _check(self.rnd.row_draw == "minibatch" or (self.method == "rnd" and not self.rnd.joint_optimizer),
               f"rnd.row_draw per_env is for method rnd with its own optimizer (FAR always draws per env), "
               f"got method {self.method}{' with rnd.joint_optimizer' if self.rnd.joint_optimizer else ''}.")
        _check(not self.rnd.joint_optimizer or self.method == "rnd",
               f"rnd.joint_optimizer is for method rnd (one predictor beside the policy), got method {self.method}.")
        _check(self.env.noop_max >= 1,
               f"env.noop_max must be at least 1 (envpool runs 1 to noop_max no-ops), got {self.env.noop_max}.")
        _check(0.0 <= self.env.sticky_actions < 1.0, f"sticky_actions must be in [0, 1), got {self.env.sticky_actions}.")
        _check(self.far.test in ("ratio", "zscore"), f"far.test must be 'ratio' or 'zscore', got {self.far.test!r}.")
        _check(self.far.held_fire in ("skip", "join"), f"far.held_fire must be 'skip' or 'join', got {self.far.held_fire!r}.")
        _check(self.far.key_mode in ("entry", "centroid"),
               f"far.key_mode must be 'entry' or 'centroid', got {self.far.key_mode!r}.")
        _check(self.far.key_stats in ("running", "frozen"),
               f"far.key_stats must be 'running' or 'frozen', got {self.far.key_stats!r}.")
        _check(self.far.gate_features in ("query", "observation"),
               f"far.gate_features must be 'query' or 'observation', got {self.far.gate_features!r}.")
        _check(self.far.gate_features == "query" or self.far.query_window > 1,
               "far.gate_features observation needs far.query_window > 1 (with one frame the query is the "
               "observation, so the gate would be the paper's).")
        _check(self.method in METHODS, f"method must be one of {', '.join(METHODS)}, got {self.method!r}.")
        _check(self.env.suite in ("atari", "minigrid", "minatar"),
               f"env.suite must be atari, minigrid or minatar, got {self.env.suite!r}.")
        if self.env.suite == "minatar":
            _check(self.ppo.policy in MINATAR_POLICIES,
                   f"MinAtar needs ppo.policy minatar or minatar-mlp, got {self.ppo.policy!r}.")
            _check(self.env.minatar_channels >= 0,
                   f"env.minatar_channels must be at least 0 (0: the game's own), got {self.env.minatar_channels}.")
            _check(self.env.sticky_actions == 0.0,
                   f"env.sticky_actions is for Atari: gymnax's MinAtar has no sticky actions, got "
                   f"{self.env.sticky_actions}.")
        else:
            _check(self.ppo.policy not in MINATAR_POLICIES,
                   f"ppo.policy {self.ppo.policy} is for MinAtar (env.suite minatar).")
            _check(self.env.minatar_channels == 0, "env.minatar_channels is for MinAtar (env.suite minatar).")
        if self.env.suite == "minigrid":
            _check(self.ppo.policy in ("grid", "grid-lstm"),
                   f"MiniGrid needs ppo.policy grid or grid-lstm, got {self.ppo.policy!r}.")
            _check(self.env.minigrid_backend in ("jax", "envpool"),
                   f"env.minigrid_backend must be jax or envpool, got {self.env.minigrid_backend!r}.")
            _check(self.env.num_levels >= 1, f"env.num_levels must be at least 1, got {self.env.num_levels}.")
            _check(not self.env.room_colours or self.env.minigrid_backend == "jax",
                   "env.room_colours needs env.minigrid_backend jax (envpool's levels cannot be painted).")
            _check(self.env.floor_colour in ("",) + FLOOR_COLOURS,
                   f"env.floor_colour must be one of {', '.join(FLOOR_COLOURS)} (or empty), got {self.env.floor_colour!r}.")
            _check(not self.env.floor_colour or self.env.minigrid_backend == "jax",
                   "env.floor_colour needs env.minigrid_backend jax (envpool's levels cannot be painted).")
            _check(not (self.env.floor_colour and self.env.room_colours),
                   "env.floor_colour and env.room_colours both paint the floor; choose one.")
        else:
            _check(not self.env.room_colours, "env.room_colours is for MiniGrid (env.suite minigrid).")
            _check(not self.env.floor_colour, "env.floor_colour is for MiniGrid (env.suite minigrid).")
            _check(not self.ppo.policy.startswith("grid"),
                   f"ppo.policy {self.ppo.policy} is for MiniGrid (env.suite minigrid).")
        if self.method == "count":
            _check(0.0 < self.count.gamma <= 1.0, f"count.gamma must be in (0, 1], got {self.count.gamma}.")
            _check(self.count.table_size >= 16 and self.count.table_size & (self.count.table_size - 1) == 0,
                   f"count.table_size must be a power of two >= 16, got {self.count.table_size}.")
            _check(0 < self.count.probe <= self.count.table_size,
                   f"count.probe must be in [1, table_size], got {self.count.probe}.")
        _check(self.total_frames > 0, f"total_frames must be positive, got {self.total_frames}.")
        if self.shift.phases:
            check_schedule(self)
        for name, value, lo, hi, lo_open, hi_open in self._ranges():
            check_range(name, value, lo, hi, lo_open, hi_open)
        return self


    def _ranges(self) -> list[tuple]:
        """(field, value, low, high, low excluded, high excluded) for every numeric field that
        `validate` does not check with a message of its own; None = unbounded."""
        inf = None
        e, p, r, f, c = self.env, self.ppo, self.rnd, self.far, self.count
        at_least_1 = [
            ("env.num_levels", e.num_levels), ("env.max_episode_steps", e.max_episode_steps),
            ("env.frame_skip", e.frame_skip), ("env.stack", e.stack), ("ppo.num_epochs", p.num_epochs),
            ("ppo.hidden", p.hidden),
            ("rnd.width", r.width), ("far.capacity", f.capacity), ("count.probe", c.probe),
            ("iters_per_call", self.iters_per_call), ("log_every", self.log_every),
            ("checkpoint_every", self.checkpoint_every), ("shift.probe_size", self.shift.probe_size),
            ("shift.probe_every", self.shift.probe_every),
        ] + [(f"rnd.channels[{i}]", ch) for i, ch in enumerate(r.channels)]
        out = [(name, v, 1, inf, False, False) for name, v in at_least_1]
        out += [
            ("ppo.lr", p.lr, 0.0, inf, True, False),
            ("ppo.max_grad_norm", p.max_grad_norm, 0.0, inf, False, False),
            ("ppo.gamma_ext", p.gamma_ext, 0.0, 1.0, True, False),
            ("ppo.gamma_int", p.gamma_int, 0.0, 1.0, True, False),
            ("ppo.gae_lambda", p.gae_lambda, 0.0, 1.0, False, False),
            ("ppo.ext_adv_coef", p.ext_adv_coef, 0.0, inf, False, False),
            ("ppo.int_adv_coef", p.int_adv_coef, 0.0, inf, False, False),
            ("ppo.vf_coef", p.vf_coef, 0.0, inf, False, False),
            ("ppo.ent_coef", p.ent_coef, 0.0, inf, False, False),
            ("ppo.clip_eps", p.clip_eps, 0.0, inf, True, False),
            ("ppo.lr_anneal_frames", p.lr_anneal_frames, 0, inf, False, False),
            ("rnd.obs_clip", r.obs_clip, 0.0, inf, True, False),
            ("rnd.init_norm_rollouts", r.init_norm_rollouts, 0, inf, False, False),
            ("rnd.lr", r.lr, 0.0, inf, True, False),
            ("far.psi", f.psi, 0.0, 1.0, True, False),
            ("far.cos_skip", f.cos_skip, -1.0, 1.0, False, False),
            ("far.warmup", f.warmup, 0, inf, False, False),
            ("far.min_std", f.min_std, 0.0, inf, False, False),
            ("far.events_per_rollout", f.events_per_rollout, 0, inf, False, False),
            ("far.query_window", f.query_window, 1, inf, False, False),
            ("count.gamma", c.gamma, 0.0, 1.0, True, False),
            ("seed", self.seed, 0, inf, False, False),
            ("hang_factor", self.hang_factor, 0.0, inf, False, False),
            ("hang_floor_s", self.hang_floor_s, 0.0, inf, True, False),
            ("hang_first_s", self.hang_first_s, 0.0, inf, True, False),
        ] + [(f"checkpoint_keep_at[{i}]", v, 1, inf, False, False) for i, v in enumerate(self.checkpoint_keep_at)]
        if f.test == "ratio":  # s >= rho * mean: rho <= 0 fires at every step
            out.append(("far.rho", f.rho, 0.0, inf, True, False))
        return out


def check_range(name: str, value, lo, hi=None, lo_open: bool = False, hi_open: bool = False) -> None:
    """Stop with one sentence unless `value` lies in the interval (None = unbounded)."""
    import math

    ok = isinstance(value, (int, float)) and math.isfinite(value)
    ok = ok and (lo is None or (value > lo if lo_open else value >= lo))
    ok = ok and (hi is None or (value < hi if hi_open else value <= hi))
    if not ok:
        if hi is None:
            want = f"> {lo}" if lo_open else f"at least {lo}"
        else:
            want = f"in {'(' if lo_open else '['}{lo}, {hi}{')' if hi_open else ']'}"
        raise ConfigError(f"{name} must be {want}, got {value}.")


METHODS = ("ppo", "rnd", "far", "count")
MINATAR_POLICIES = ("minatar", "minatar-mlp")
"""Policies on MinAtar's view (`nets.MINATAR_POLICIES`; the suite needs one, and they need the suite)."""
FLOOR_COLOURS = ("red", "green", "blue", "purple", "yellow", "grey")
"""MiniGrid's colours (COLOR_TO_IDX order), the values of `env.floor_colour`."""

def to_dict(cfg: Any) -> dict:
    """Config dataclass -> plain JSON-able dict (tuples become lists)."""
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def from_dict(cls: type, data: dict) -> Any:
    """Inverse of `to_dict` for nested config dataclasses."""
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in data:
            continue
        value = data[f.name]
        ftype = f.type if not isinstance(f.type, str) else eval(f.type, globals())  # noqa: S307
        if dataclasses.is_dataclass(ftype):
            value = from_dict(ftype, value)
        elif isinstance(value, list):
            value = tuple(value)
        kwargs[f.name] = value
    return cls(**kwargs)


__all__ = [
    "ConfigError",
    "CountConfig",
    "EnvConfig",
    "FARConfig",
    "PPOConfig",
    "RNDConfig",
    "ShiftConfig",
    "ToyConfig",
    "TrainConfig",
    "check_range",
    "from_dict",
    "override",
    "replace",
    "to_dict",
]
