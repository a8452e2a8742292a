"""The curiosity methods behind one protocol: plain PPO, RND, FARCuriosity and decaying counts.

What the trainer asks of a method (`Curiosity`), in the order of one iteration:

1. `init_target(key)` / `init(key, target, obs_rms, obs0)`: the method's params and state;
2. `obs_norm_steps`: random-policy steps per env that initialize the RND input statistics (0: none;
   RND and FAR: `rnd.init_norm_rollouts` x `rollout_len`),
   then `after_warmup(state, target, obs_rms, obs0)` (FAR: its first module's key);
3. `features(target, obs_rms, next_obs)`: the RND input x and the shared target's features phi of
   every next observation of the rollout, computed ONCE and reused by scoring, FAR's keys and
   predictor training;
4. `score(...)`: intrinsic rewards (normalized), raw errors and what `learn` needs;
5. `learn(...)`: the predictor update; `update_obs_stats(obs_rms, next_obs)` merges the rollout;
6. `summary(state, scored)`: modules, fragmentations, recalls, table load (NaN where a method has none).

`intrinsic` says whether the method gives an intrinsic reward (a second value stream and advantage);
`loss_keys` names the losses it computes (checked for NaN by the run loop). The trainer tests no
method name: everything a method does differently lives in its class here.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple, Protocol

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from . import counts, far, nets, rnd
from . import ltm as ltm_lib
from .config import ConfigError, TrainConfig
from .stats import RunningMeanStd, normalize_intrinsic



class Context(NamedTuple):
    """What a curiosity method may read besides the RND input and target features."""

    next_obs: jax.Array
    """[T, N, ...] uint8 the observation after each step (the policy's input format)."""
    iteration: jax.Array
    """int32 index of this iteration (the clock of decaying counts)."""
    target: Any = None
    """The shared target's params (FAR's key features under frozen statistics run it again)."""


class Scored(NamedTuple):
    """What a curiosity method hands back after scoring a rollout."""

    reward: jax.Array
    """[T, N] intrinsic reward the policy gets (normalized)."""
    error: jax.Array
    """[T, N] raw prediction error."""
    aux: Any
    """Method-specific data for `learn` (FAR: the decision)."""


class Curiosity(Protocol):
    """What the trainer asks of a curiosity method (one seed; the trainer vmaps over seeds)."""

    intrinsic: bool
    loss_keys: tuple[str, ...]
    obs_norm_steps: int

    def init_target(self, key) -> Any: ...
    def init(self, key, target, obs_rms: RunningMeanStd, obs0) -> Any: ...
    def after_warmup(self, state, target, obs_rms: RunningMeanStd, obs0) -> Any: ...
    def features(self, target, obs_rms: RunningMeanStd, next_obs) -> tuple[jax.Array, jax.Array]: ...
    def score(self, state, x, phi, filt, key, ctx: Context) -> tuple[Any, jax.Array, Scored]: ...
    def learn(self, state, x, phi, scored: Scored, key) -> tuple[Any, dict]: ...
    """(new state, the `trainer.Metrics` fields it reports, e.g. predictor_loss)."""
    def update_obs_stats(self, obs_rms: RunningMeanStd, next_obs) -> RunningMeanStd: ...
    def summary(self, state, scored: Scored) -> dict: ...
    """`trainer.Metrics` fields of the method's state (n_modules, ...); the ones left out are NaN."""
    # Probes of a checkpoint (`analysis`): `state` is one seed's curiosity state, x/phi [T, ...].
    def key_features(self, state, target, obs_rms: RunningMeanStd, obs, phi) -> jax.Array: ...
    """What FAR's keys compare for observations obs [T, N, ...] whose target features are phi
    (the others: phi)."""
    def probe_scores(self, state, x, phi, key_phi=None) -> jax.Array: ...
    def probe_modules(self, state, x, phi, key_phi=None) -> dict | None: ...
    """How every module of a module memory scores the samples, or None without one."""


POLICY_LOSSES = ("policy_loss", "value_loss_ext", "entropy")


class NoCuriosity:
    """Plain PPO: no intrinsic reward, no target, no predictor."""

    intrinsic = False
    loss_keys = POLICY_LOSSES
    obs_norm_steps = 0
    input_shape: tuple[int, ...] = (84, 84, 1)
    """Shape of one RND input (`Agent.obs_rms`). Methods without a target keep Atari's, unused, so
    their checkpoints keep the tree they always had."""

    def __init__(self, cfg: TrainConfig, obs_shape: tuple[int, ...]):
        self.cfg = cfg

    def encode(self, obs):
        """RND's input of observations [..., *obs_shape] uint8 -> [..., *input_shape] float32 (before
        normalization): Atari's last frame, channels last; MiniGrid's one-hot view."""
        return nets.rnd_input(obs)

    def init_target(self, key):
        return {}

    def init(self, key, target, obs_rms, obs0):
        return ()

    def after_warmup(self, state, target, obs_rms, obs0):
        return state

    def features(self, target, obs_rms, next_obs):
        z = jnp.zeros(next_obs.shape[:2] + (1,), jnp.float32)
        return z, z

    def score(self, state, x, phi, filt, key, ctx):
        z = jnp.zeros(x.shape[:2], jnp.float32)
        return state, filt, Scored(z, z, ())

    def learn(self, state, x, phi, scored, key):
        return state, {}

    def update_obs_stats(self, obs_rms, next_obs):
        return obs_rms

    def summary(self, state, scored):
        return {}

    def key_features(self, state, target, obs_rms, obs, phi):
        return phi

    def probe_scores(self, state, x, phi, key_phi=None):
        """[T] intrinsic reward the curiosity would give each sample (a probe's score)."""
        raise ConfigError(f"a {self.cfg.method} run has no curiosity to probe (only rnd and far runs have).")

    def probe_modules(self, state, x, phi, key_phi=None):
        """How every module of a module memory scores the samples (`analysis.module_scores`), or
        None for a method without one."""
        return None


def predictor_spec(cfg: TrainConfig, obs_shape: tuple[int, ...] | None = None) -> ltm_lib.ModuleSpec:
    """RND's predictor as an LTM module, Adam with lr `rnd.lr` after the policy's gradient-norm clip:
    on Atari the conv predictor (`ltm.atari_spec`: `nets.AtariPredictor` on [B, 84, 84, 1]), on
    MiniGrid the dense one (`ltm.grid_spec`: `nets.GridPredictor` on the [B, 980] one-hot view), on
    MinAtar `nets.MinAtarPredictor` on the [B, 10, 10, C] view (`obs_shape`, the pool's; C may be
    padded: `EnvConfig.minatar_channels`). RND uses one such module, FAR an LTM of them."""
    if cfg.env.suite == "minatar":
        return minatar_spec(cfg, obs_shape)
    if cfg.env.suite == "minigrid":
        return ltm_lib.grid_spec(cfg.rnd.width, cfg.rnd.lr, cfg.ppo.max_grad_norm, storage_dtype=cfg.far.storage_dtype)
    return ltm_lib.atari_spec(cfg.rnd.channels, cfg.rnd.width, cfg.rnd.lr, cfg.ppo.max_grad_norm,
                              storage_dtype=cfg.far.storage_dtype)


def minatar_spec(cfg: TrainConfig, obs_shape: tuple[int, ...] | None) -> ltm_lib.ModuleSpec:
    """`nets.MinAtarPredictor` (one 3x3 conv of `rnd.channels[0]`, three dense layers of `rnd.width`)
    on [B, *obs_shape] MinAtar views, Adam with lr `rnd.lr` after the policy's gradient-norm clip."""
    if obs_shape is None:
        from .envs import minatar

        obs_shape = (10, 10, minatar.obs_channels(cfg.env))
    return ltm_lib.minatar_spec(obs_shape, cfg.rnd.channels[0], cfg.rnd.width, cfg.rnd.lr, cfg.ppo.max_grad_norm,
                                storage_dtype=cfg.far.storage_dtype)


def minibatch_envs(key, num_envs: int, cfg: TrainConfig) -> jax.Array:
    """[epochs * minibatches, N / minibatches] env indices, a fresh permutation every epoch."""
    m = cfg.ppo.num_minibatches
    keys = jax.random.split(key, cfg.ppo.num_epochs)
    perm = jax.vmap(lambda k: jax.random.permutation(k, num_envs).reshape(m, num_envs // m))(keys)
    return perm.reshape(-1, num_envs // m)


def minibatch_rows(key, t: int, n: int, ids: jax.Array, share: float) -> jax.Array:
    """Rows of the flattened [T * N] rollout (row = step * N + env) of the samples of one minibatch
    that train the predictor: `rnd.sample_indices` over the minibatch's T x len(ids) samples (envs
    `ids`), mapped back to rollout rows. Static size, distinct, all from envs in `ids`."""
    nb = ids.shape[0]
    sel = rnd.sample_indices(key, t * nb, share)
    return (sel // nb) * n + ids[sel % nb]


def per_env_rows(key, t: int, n: int, ids: jax.Array, share: float) -> jax.Array:
    """`minibatch_rows` with the same count from each env of `ids` (`rnd.row_draw per_env`): the rows
    FAR's `far.train_modules` draws with the same minibatch key (`far.training_rows` with its first
    split), mapped back to rollout rows."""
    steps = far.training_rows(jax.random.split(key)[0], t, ids.shape[0], share)  # [k, len(ids)]
    return (steps * n + ids[None, :]).reshape(-1)


def rnd_subset_loss(apply, params, x_flat, phi_flat, rows) -> jax.Array:
    """RND's predictor loss on the gathered rows only: the predictor never sees the other samples."""
    return rnd.predictor_loss(phi_flat[rows], apply(params, x_flat[rows]))


class _TargetCuriosity(NoCuriosity):
    """A method with the shared fixed random target on RND's input (RND and FAR).

    The input and the nets follow the suite. Atari: the last frame [84, 84, 1] and RND's conv nets.
    MiniGrid: the one-hot view [980] (`nets.grid_one_hot`) and dense nets (`nets.GridTarget`,
    `nets.GridPredictor`); the one-hot code is the exact content and position of every cell, which
    is what makes a view new, and a 7x7 view is too small for RND's strided convolutions. MinAtar:
    the 0/1 view [10, 10, C] as float (`nets.minatar_input`) and one 3x3 conv + dense layers
    (`nets.MinAtarTarget`, `nets.MinAtarPredictor`). Either way the input is normalized per
    dimension by the running statistics and clipped (RND's rule)."""

    intrinsic = True
    loss_keys = POLICY_LOSSES + ("value_loss_int", "intrinsic_reward", "predictor_loss")

    def __init__(self, cfg: TrainConfig, obs_shape: tuple[int, ...]):
        super().__init__(cfg, obs_shape)
        self.grid = cfg.env.suite == "minigrid"
        self.minatar = cfg.env.suite == "minatar"
        if self.grid:
            self.target = nets.GridTarget(cfg.rnd.width)
            self.input_shape = (nets.GRID_INPUT,)
        elif self.minatar:
            self.target = nets.MinAtarTarget(cfg.rnd.channels[0], cfg.rnd.width)
            self.input_shape = tuple(obs_shape)
        else:
            self.target = nets.AtariTarget(tuple(cfg.rnd.channels), cfg.rnd.width)
        self.obs_norm_steps = cfg.rnd.init_norm_rollouts * cfg.rollout_len

    def encode(self, obs):
        if self.minatar:
            return nets.minatar_input(obs)
        return nets.grid_one_hot(obs) if self.grid else nets.rnd_input(obs)

    def init_target(self, key):
        return self.target.init(key, jnp.zeros((1,) + self.input_shape))

    def features(self, target, obs_rms, next_obs):
        """x = RND's normalized input [T, N, *input_shape], phi = target(x) [T, N, F]: the one call
        of the target per iteration."""
        x = obs_rms.normalize(self.encode(next_obs), self.cfg.rnd.obs_clip)
        t, n = x.shape[:2]
        phi = self.target.apply(target, x.reshape((t * n,) + x.shape[2:])).reshape(t, n, -1)
        return x, phi

    def update_obs_stats(self, obs_rms, next_obs):
        return obs_rms.update(self.encode(next_obs))


@struct.dataclass
class RNDState:
    params: Any
    opt_state: Any
    rew_rms: RunningMeanStd


class RNDCuriosity(_TargetCuriosity):
    """One RND predictor for all envs of a seed."""

    def __init__(self, cfg: TrainConfig, obs_shape: tuple[int, ...]):
        super().__init__(cfg, obs_shape)
        self.spec = dataclasses.replace(predictor_spec(cfg, obs_shape), storage_dtype="float32")

    def init(self, key, target, obs_rms, obs0):
        params = self.spec.init(key)
        return RNDState(params, self.spec.optimizer.init(params), RunningMeanStd.create(()))

    def _errors(self, params, x, phi):
        t, n = x.shape[:2]
        pred = self.spec.apply(params, x.reshape((t * n,) + x.shape[2:]))
        return rnd.prediction_error(phi.reshape(t * n, -1), pred).reshape(t, n)

    def score(self, state, x, phi, filt, key, ctx):
        err = self._errors(state.params, x, phi)
        reward, rms, filt = normalize_intrinsic(state.rew_rms, filt, err, self.cfg.ppo.gamma_int)
        return state.replace(rew_rms=rms), filt, Scored(reward, err, ())

    def learn(self, state, x, phi, scored, key):
        """Epochs x minibatches of whole envs (as PPO); in each minibatch the predictor runs forward
        and backward only on `rnd.sample_count(T * N/m, sample_share)` of its samples, a static-size
        gather (`minibatch_rows`; `per_env_rows` under `rnd.row_draw per_env`), with the loss
        averaged over them. `phi` is the target's features computed once per rollout by `features`;
        nothing here runs the target."""
        cfg = self.cfg
        t, n = x.shape[:2]
        k_perm, k_rows = jax.random.split(key)
        idx = minibatch_envs(k_perm, n, cfg)
        keys = jax.random.split(k_rows, idx.shape[0])
        x_flat = x.reshape((t * n,) + x.shape[2:])
        phi_flat = phi.reshape(t * n, -1)
        draw_rows = per_env_rows if cfg.rnd.row_draw == "per_env" else minibatch_rows

        def step(carry, inp):
            p, o = carry
            ids, k = inp
            rows = draw_rows(k, t, n, ids, cfg.rnd.sample_share)
            loss, g = jax.value_and_grad(rnd_subset_loss, argnums=1)(self.spec.apply, p, x_flat, phi_flat, rows)
            upd, o = self.spec.optimizer.update(g, o, p)
            return (optax.apply_updates(p, upd), o), loss

        (params, opt), losses = jax.lax.scan(step, (state.params, state.opt_state), (idx, keys))
        return state.replace(params=params, opt_state=opt), {"predictor_loss": jnp.mean(losses)}

    def probe_scores(self, state, x, phi, key_phi=None):
        """Prediction error / sqrt(rew_rms.var + 1e-8): the policy's reward for the samples."""
        return rnd.prediction_error(phi, self.spec.apply(state.params, x)) / jnp.sqrt(state.rew_rms.var + 1e-8)

    def summary(self, state, scored):
        zero = jnp.float32(0.0)
        return {"n_modules": jnp.float32(1.0), "fragmentations": zero, "recalls": zero}


@struct.dataclass
class FARCurState:
    ltm: Any
    far: Any
    key_rms: RunningMeanStd
    """The observation statistics at the end of the warm-up: the key features' under
    `far.key_stats` frozen (kept, unused, under running)."""


class FARCuriosity(_TargetCuriosity):
    """FARCuriosity: an LTM of RND predictors, fragmentation and recall decided over each rollout.

    Scored after the rollout (the policy sees no intrinsic reward while it acts, so this changes
    nothing for the policy): `far.score_and_decide` scores each env's rollout with its start module,
    replays it step by step to fragment and recall, and, from each env's event on, scores its samples
    again with the module it switched to, under that module's reward statistics; every sample then
    trains the module that scored it (`far.train_segments`). `far.rescore_after_event` False keeps
    the start module's scores for the whole rollout (docs/far.md).
    """

    def __init__(self, cfg: TrainConfig, obs_shape: tuple[int, ...]):
        super().__init__(cfg, obs_shape)
        self.spec = predictor_spec(cfg, obs_shape)

    def _first_key(self, target, obs_rms, obs0):
        return self.features(target, obs_rms, obs0[None, :1])[1][0, 0]

    def init(self, key, target, obs_rms, obs0):
        phi0 = self._first_key(target, obs_rms, obs0)
        ltm_state = ltm_lib.init(self.spec, key, self.cfg.far.capacity, self.cfg.rnd.width, initial_key=phi0)
        return FARCurState(ltm_state, far.init_state(self.cfg.env.num_envs, self.cfg.rnd.width), obs_rms)

    def after_warmup(self, state, target, obs_rms, obs0):
        """The first module's key: phi of the first observation under the warmed-up statistics, which
        are also the snapshot frozen keys are computed under."""
        phi0 = self._first_key(target, obs_rms, obs0)
        return state.replace(ltm=ltm_lib.set_key(state.ltm, 0, phi0), key_rms=obs_rms)

    def key_features(self, state, target, obs_rms, obs, phi):
        """The features FAR's keys compare for observations `obs` [T, N, ...] whose target features
        under `obs_rms` are `phi`: `phi` itself (`far.key_stats` running), or the target's features
        under the warm-up's snapshot `state.key_rms` (frozen)."""
        if self.cfg.far.key_stats == "running":
            return phi
        return self.features(target, state.key_rms, obs)[1]

    def score(self, state, x, phi, filt, key, ctx):
        cfg = self.cfg
        key_phi = self.key_features(state, ctx.target, None, ctx.next_obs, phi)
        ltm_state, far_state, filt, err, reward, decision = far.score_and_decide(
            cfg.far, self.spec, state.ltm, state.far, x, phi, filt, cfg.ppo.gamma_int, key, cfg.far.rescore_after_event,
            key_feats=key_phi,
        )
        return state.replace(ltm=ltm_state, far=far_state), filt, Scored(reward, err, decision)

    def learn(self, state, x, phi, scored, key):
        cfg = self.cfg
        n = x.shape[1]
        decision = scored.aux
        k_perm, k_train = jax.random.split(key)
        idx = minibatch_envs(k_perm, n, cfg)

        def step(ltm_state, inp):
            ids, k = inp
            envs = jax.tree.map(lambda a: a[ids] if a.ndim == 1 else a[:, ids], decision)  # this minibatch's envs
            ltm_state, loss_sum, count = far.train_segments(
                self.spec, ltm_state, envs, x[:, ids], phi[:, ids], k, cfg.rnd.sample_share, cfg.far.rescore_after_event,
                cfg.far.events_per_rollout,
            )
            return ltm_state, (loss_sum, count)

        keys = jax.random.split(k_train, idx.shape[0])
        ltm_state, (loss_sum, count) = jax.lax.scan(step, state.ltm, (idx, keys))
        loss = jnp.sum(loss_sum) / jnp.maximum(jnp.sum(count), 1.0)
        return state.replace(ltm=ltm_state), {"predictor_loss": loss}

    def summary(self, state, scored):
        counted = far.summary(state.ltm, scored.aux)
        return counted

    def _probe_rule(self, state, key_phi):
        """The probe's rule on the samples' key features: (best key similarity [T], env 0's active
        slot, chosen slot [T]); the best key's slot where its similarity is >= psi, else the active
        slot."""
        sim, best = ltm_lib.best_key(state.ltm, key_phi)
        active = state.far.slot[0]
        return sim, active, jnp.where(sim >= self.cfg.far.psi, best, active).astype(jnp.int32)

    def _errors_by_slot(self, mem, slots, x, phi):
        """[T] error of sample t under module slots[t] (one gather per distinct slot)."""
        err = jnp.zeros(slots.shape, jnp.float32)
        for k in np.unique(np.asarray(slots)).tolist():
            e = far.prediction_errors(self.spec, mem, jnp.asarray([k], jnp.int32), x[:, None], phi[:, None])[:, 0]
            err = jnp.where(slots == k, e, err)
        return err

    def probe_scores(self, state, x, phi, key_phi=None):
        """The module recall would pick (the most similar stored key if its cosine is >= psi, else
        env 0's active module) scores each sample, under that module's reward statistics. key_phi:
        the samples' key features (`key_features`; default phi)."""
        _, _, slots = self._probe_rule(state, phi if key_phi is None else key_phi)
        return self._errors_by_slot(state.ltm, slots, x, phi) / far.reward_std(state.ltm, slots)

    def probe_modules(self, state, x, phi, key_phi=None):
        mem = state.ltm
        sim, active, chosen = self._probe_rule(state, phi if key_phi is None else key_phi)
        slots = np.flatnonzero(np.asarray(mem.live))
        scores = []
        for k in slots.tolist():
            every = jnp.full(chosen.shape, k, jnp.int32)
            scores.append(np.asarray(self._errors_by_slot(mem, every, x, phi) / far.reward_std(mem, every)))
        return {"slots": slots, "created": np.asarray(mem.created)[slots], "samples": np.asarray(mem.count)[slots],
                "scores": np.stack(scores), "active": int(active), "similarity": np.asarray(sim),
                "chosen": np.asarray(chosen)}


@struct.dataclass
class CountState:
    table: counts.CountTable


class CountCuriosity(NoCuriosity):
    """Decaying visit counts (paper Sec. 3.4): intrinsic reward 1/sqrt(N(o)) of each next observation.

    One hash table per seed (`counts`). The clock is the iteration index, so the decay
    N <- gamma N + visits applies once per iteration (rollout + update). The rollout's next
    observations are visited after the rollout in step order, all envs of a step before the next
    step; that equals counting online while acting (the policy sees no intrinsic reward while it
    acts), so a second visit within a rollout already earns less. The first observation of an
    episode is counted too (it arrives on envpool's reset step). The reward is not normalized.
    """

    intrinsic = True
    loss_keys = POLICY_LOSSES + ("value_loss_int", "intrinsic_reward")

    def __init__(self, cfg: TrainConfig, obs_shape: tuple[int, ...]):
        super().__init__(cfg, obs_shape)
        self.obs_bytes = int(np.prod(obs_shape))

    def init(self, key, target, obs_rms, obs0):
        c = self.cfg.count
        return CountState(counts.init(c.table_size, self.obs_bytes, c.gamma, c.probe, seed=self.cfg.seed))

    def score(self, state, x, phi, filt, key, ctx):
        t, n = ctx.next_obs.shape[:2]
        table, n_after, _ = counts.visit(state.table, ctx.next_obs.reshape((t * n,) + ctx.next_obs.shape[2:]), ctx.iteration)
        n_after = n_after.reshape(t, n)
        return CountState(table), filt, Scored(counts.reward(n_after), n_after, ())

    def summary(self, state, scored):
        load = jnp.mean((state.table.fingerprint != 0).astype(jnp.float32))
        return {"table_load": load}


METHODS = {"ppo": NoCuriosity, "rnd": RNDCuriosity, "far": FARCuriosity, "count": CountCuriosity}


def make(cfg: TrainConfig, obs_shape: tuple[int, ...]) -> Curiosity:
    """The method `cfg.method` for observations of `obs_shape` (one env's, uint8)."""
    return METHODS[cfg.method](cfg, obs_shape)


__all__ = [
    "Context", "CountCuriosity", "Curiosity", "FARCuriosity", "METHODS", "NoCuriosity", "RNDCuriosity", "Scored",
    "make", "minibatch_envs", "minibatch_rows", "normalize_intrinsic", "predictor_spec", "rnd_subset_loss",
]
