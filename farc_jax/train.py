"""`farc train`: PPO, RND or FARCuriosity on an Atari game (or PPO with decaying visit counts on
MiniGrid), end to end under `jax.jit`.

One iteration, top to bottom (`Trainer._iteration`):
1. rollout: `lax.scan` over `rollout_len` steps of (policy step for every seed, one envpool XLA step
   for the whole pool of S x N envs);
2. curiosity (`ppo | rnd | far | count`, the `Curiosity` seam below): the shared fixed target's
   features of every next observation are computed once and reused for scoring, FAR's keys and
   predictor training (`count` hashes the next observations into its table of decaying counts);
3. two-stream GAE (extrinsic; intrinsic episodic or not per preset);
4. PPO update: `lax.scan` over epochs and minibatches of whole envs (the LSTM replays each env's
   rollout from its stored initial state, reset at episode starts);
5. predictor update (RND: one module; FAR: every module that scored samples, pooled per slot);
6. the per-pixel observation statistics of the RND input merge the rollout.
`iters_per_call` iterations run in one jitted call; the host loop between calls only logs, draws the
progress bar and checkpoints. Seeds: the agent is vmapped over a leading seed axis; the envs of all
seeds form one envpool pool (its XLA step cannot be vmapped).
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from . import counts, envs, nets, ppo, rnd
from .config import ConfigError, PPOConfig, TrainConfig, from_dict, preset, to_dict
from .envs.common import EnvCarry
from .stats import RunningMeanStd, forward_filter


# --------------------------------------------------------------------------------------------
# State
# --------------------------------------------------------------------------------------------


@struct.dataclass
class Agent:
    """One seed's learner (under the seed vmap every leaf has a leading [S] axis)."""

    policy: Any
    """Policy params."""
    policy_opt: Any
    """Policy optimizer state."""
    target: Any
    """Fixed random target params (empty for `ppo`)."""
    curiosity: Any
    """The method's state: () for ppo, `RNDState`, or `FARCurState`."""
    obs_rms: RunningMeanStd
    """Per-pixel statistics of the RND input ([84, 84, 1])."""
    rew_filter: jax.Array
    """[N] RND's discounted forward filter of raw intrinsic rewards, per env, carried over rollouts."""
    carry: Any
    """Recurrent policy state of each env ([N, ...])."""
    rng: jax.Array
    """PRNG key (raw uint32[2], so checkpoints need no key dtype)."""


@struct.dataclass
class TrainState:
    agent: Agent
    """Learners, leaves [S, ...]."""
    env: EnvCarry
    """Env carry of the whole pool, leaves [S * N, ...]."""
    iteration: jax.Array
    """Iterations done (the same for every seed)."""


class Transition(NamedTuple):
    """One rollout step of every env of one seed (leading axis N; stacked to [T, N])."""

    obs: jax.Array
    first: jax.Array
    action: jax.Array
    logp: jax.Array
    v_ext: jax.Array
    v_int: jax.Array
    reward: jax.Array
    done: jax.Array
    valid: jax.Array
    game_over: jax.Array
    game_score: jax.Array
    game_length: jax.Array
    next_game_start: jax.Array


# --------------------------------------------------------------------------------------------
# Curiosity methods: one seam, three implementations
# --------------------------------------------------------------------------------------------


def normalize_intrinsic(
    rms: RunningMeanStd, filter_state: jax.Array, errors: jax.Array, gamma: float
) -> tuple[jax.Array, RunningMeanStd, jax.Array]:
    """RND's intrinsic-reward normalization for one module over a [T, N] rollout.

    The discounted intrinsic return is filtered over TIME per env (`forward_filter` scans axis 0 and
    keeps one filter value per env), its variance merges into `rms`, and the rewards are divided by
    the updated std. Returns (normalized rewards [T, N], rms, filter state [N]).
    """
    filter_state, filtered = forward_filter(filter_state, errors, gamma)
    rms = rms.update(filtered.reshape(-1))
    return errors / jnp.sqrt(rms.var + 1e-8), rms, filter_state


class Context(NamedTuple):
    """What a curiosity method may read besides the RND input and target features."""

    next_obs: jax.Array
    """[T, N, ...] uint8 the observation after each step (the policy's input format)."""
    iteration: jax.Array
    """int32 index of this iteration (the clock of decaying counts)."""


class Scored(NamedTuple):
    """What a curiosity method hands back after scoring a rollout."""

    reward: jax.Array
    """[T, N] intrinsic reward the policy gets (normalized)."""
    error: jax.Array
    """[T, N] raw prediction error."""
    aux: Any
    """Method-specific data for `learn` (FAR: the decision)."""


class NoCuriosity:
    """Plain PPO: no intrinsic reward."""

    name = "ppo"
    uses_target = False
    intrinsic = False

    def __init__(self, cfg: TrainConfig):
        self.cfg = cfg

    def init(self, key, phi0):
        return ()

    def score(self, state, x, phi, filt, key, ctx):
        z = jnp.zeros(x.shape[:2], jnp.float32)
        return state, filt, Scored(z, z, ())

    def learn(self, state, x, phi, scored, key):
        return state, {"predictor_loss": jnp.float32(jnp.nan)}

    def summary(self, state, scored):
        nan = jnp.float32(jnp.nan)
        return {"last_n_modules": nan, "sum_fragmentations": nan, "sum_recalls": nan}


@struct.dataclass
class RNDState:
    params: Any
    opt_state: Any
    rew_rms: RunningMeanStd


def predictor_spec(cfg: TrainConfig):
    """RND's conv predictor as an LTM module: `nets.PatchAtariPredictor` on [B, 84, 84, 1] inputs,
    Adam (lr `rnd.lr`) after the policy's gradient-norm clip. RND uses one such module, FAR an LTM."""
    from . import ltm

    model = nets.PatchAtariPredictor(channels=tuple(cfg.rnd.channels), width=cfg.rnd.width)
    dummy = jnp.zeros((1, 84, 84, 1), jnp.float32)
    opt = optax.adam(cfg.rnd.lr)
    if cfg.ppo.max_grad_norm > 0:
        opt = optax.chain(optax.clip_by_global_norm(cfg.ppo.max_grad_norm), opt)
    return ltm.ModuleSpec(init=lambda k: model.init(k, dummy), apply=model.apply, optimizer=opt)


def advantages(p: PPOConfig, traj: Transition, reward_int: jax.Array, last_v_ext: jax.Array, last_v_int: jax.Array,
               use_int: bool) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Two-stream GAE of one seed's [T, N] rollout: (combined advantage, extrinsic return, intrinsic
    return). The extrinsic stream is cut at every `done`; the intrinsic stream too when
    `p.int_episodic`, else it runs on through episode ends (RND's non-episodic intrinsic return).
    The advantage PPO sees is `ext_adv_coef * A_ext + int_adv_coef * A_int` (A_int only when the
    method has an intrinsic reward)."""
    adv_ext, ret_ext = ppo.gae(traj.reward, traj.v_ext, last_v_ext, traj.done, p.gamma_ext, p.gae_lambda)
    int_dones = traj.done if p.int_episodic else jnp.zeros_like(traj.done)
    adv_int, ret_int = ppo.gae(reward_int, traj.v_int, last_v_int, int_dones, p.gamma_int, p.gae_lambda)
    adv = p.ext_adv_coef * adv_ext + (p.int_adv_coef * adv_int if use_int else 0.0)
    return adv, ret_ext, ret_int


def _minibatch_envs(key, num_envs, cfg: TrainConfig):
    """[epochs, minibatches, N / minibatches] env indices, a fresh permutation every epoch."""
    m = cfg.ppo.num_minibatches
    keys = jax.random.split(key, cfg.ppo.num_epochs)
    return jax.vmap(lambda k: jax.random.permutation(k, num_envs).reshape(m, num_envs // m))(keys)


def minibatch_rows(key, t: int, n: int, ids: jax.Array, share: float) -> jax.Array:
    """Rows of the flattened [T * N] rollout (row = step * N + env) of the samples of one minibatch
    that train the predictor: `rnd.sample_indices` over the minibatch's T x len(ids) samples (envs
    `ids`), mapped back to rollout rows. Static size, distinct, all from envs in `ids`."""
    nb = ids.shape[0]
    sel = rnd.sample_indices(key, t * nb, share)
    return (sel // nb) * n + ids[sel % nb]


def rnd_subset_loss(apply, params, x_flat, phi_flat, rows) -> jax.Array:
    """RND's predictor loss on the gathered rows only: the predictor never sees the other samples."""
    return rnd.predictor_loss(phi_flat[rows], apply(params, x_flat[rows]))


class RNDCuriosity:
    """One RND predictor for all envs of a seed."""

    name = "rnd"
    uses_target = True
    intrinsic = True

    def __init__(self, cfg: TrainConfig):
        self.cfg = cfg
        self.spec = predictor_spec(cfg)

    def init(self, key, phi0):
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
        gather (`minibatch_rows`), with the loss averaged over them. `phi` is the target's features
        computed once per rollout by `Trainer._learn`; nothing here runs the target."""
        cfg = self.cfg
        t, n = x.shape[:2]
        k_perm, k_rows = jax.random.split(key)
        idx = _minibatch_envs(k_perm, n, cfg).reshape(-1, n // cfg.ppo.num_minibatches)
        keys = jax.random.split(k_rows, idx.shape[0])
        x_flat = x.reshape((t * n,) + x.shape[2:])
        phi_flat = phi.reshape(t * n, -1)

        def step(carry, inp):
            p, o = carry
            ids, k = inp
            rows = minibatch_rows(k, t, n, ids, cfg.rnd.sample_share)
            loss, g = jax.value_and_grad(rnd_subset_loss, argnums=1)(self.spec.apply, p, x_flat, phi_flat, rows)
            upd, o = self.spec.optimizer.update(g, o, p)
            return (optax.apply_updates(p, upd), o), loss

        (params, opt), losses = jax.lax.scan(step, (state.params, state.opt_state), (idx, keys))
        return state.replace(params=params, opt_state=opt), {"predictor_loss": jnp.mean(losses)}

    def summary(self, state, scored):
        zero = jnp.float32(0.0)
        return {"last_n_modules": jnp.float32(1.0), "sum_fragmentations": zero, "sum_recalls": zero}


@struct.dataclass
class FARCurState:
    ltm: Any
    far: Any


class FARCuriosity:
    """FARCuriosity: an LTM of RND predictors, fragmentation and recall decided over each rollout.

    Surprisal for the decision = the normalized intrinsic reward the policy gets. Each env's module at
    the rollout start scores the env's whole rollout (the policy sees no intrinsic reward while it acts,
    so scoring after the rollout changes nothing for the policy); `far.decide` then replays the rollout
    step by step to fragment and recall. Samples at and after an env's first event train no module
    (docs/far.md): the new or recalled module trains from the next rollout on.
    """

    name = "far"
    uses_target = True
    intrinsic = True

    def __init__(self, cfg: TrainConfig):
        from . import far, ltm

        self.far, self.ltm = far, ltm
        self.cfg = cfg
        self.spec = dataclasses.replace(predictor_spec(cfg), storage_dtype=cfg.far.storage_dtype)

    def init(self, key, phi0):
        ltm_state = self.ltm.init(self.spec, key, self.cfg.far.capacity, self.cfg.rnd.width, initial_key=phi0)
        return FARCurState(ltm_state, self.far.init_state(self.cfg.env.num_envs))

    def score(self, state, x, phi, filt, key, ctx):
        cfg = self.cfg
        slots = state.far.slot
        err = self.far.prediction_errors(self.spec, state.ltm, slots, x, phi)
        filt, filtered = forward_filter(filt, err, cfg.ppo.gamma_int)
        ltm_state = self.far.update_reward_stats(state.ltm, slots, filtered, jnp.ones_like(err, bool))
        reward = err / self.far.reward_std(ltm_state, slots)[None]
        ltm_state, far_state, decision = self.far.decide(cfg.far, self.spec, ltm_state, state.far, reward, phi, key)
        return FARCurState(ltm_state, far_state), filt, Scored(reward, err, decision)

    def learn(self, state, x, phi, scored, key):
        cfg = self.cfg
        n = x.shape[1]
        decision = scored.aux
        k_perm, k_train = jax.random.split(key)
        idx = _minibatch_envs(k_perm, n, cfg).reshape(-1, n // cfg.ppo.num_minibatches)

        def step(ltm_state, inp):
            ids, k = inp
            ltm_state, info = self.far.train_modules(
                self.spec,
                ltm_state,
                decision.start_slot[ids],
                x[:, ids],
                phi[:, ids],
                decision.scored[:, ids],
                k,
                sample_share=cfg.rnd.sample_share,
            )
            w = info["samples"].astype(jnp.float32)
            return ltm_state, (jnp.sum(info["loss"] * w), jnp.sum(w))

        keys = jax.random.split(k_train, idx.shape[0])
        ltm_state, (loss_sum, count) = jax.lax.scan(step, state.ltm, (idx, keys))
        loss = jnp.sum(loss_sum) / jnp.maximum(jnp.sum(count), 1.0)
        return state.replace(ltm=ltm_state), {"predictor_loss": loss}

    def summary(self, state, scored):
        ev = scored.aux.event
        return {
            "last_n_modules": self.ltm.n_live(state.ltm).astype(jnp.float32),
            "sum_fragmentations": jnp.sum(ev == self.far.FRAGMENT).astype(jnp.float32),
            "sum_recalls": jnp.sum(ev == self.far.RECALL).astype(jnp.float32),
        }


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

    name = "count"
    uses_target = False
    intrinsic = True

    def __init__(self, cfg: TrainConfig, obs_shape: tuple[int, ...]):
        super().__init__(cfg)
        self.obs_bytes = int(np.prod(obs_shape))

    def init(self, key, phi0):
        c = self.cfg.count
        return CountState(counts.init(c.table_size, self.obs_bytes, c.gamma, c.probe, seed=self.cfg.seed))

    def score(self, state, x, phi, filt, key, ctx):
        t, n = ctx.next_obs.shape[:2]
        table, n_after, _ = counts.visit(state.table, ctx.next_obs.reshape((t * n,) + ctx.next_obs.shape[2:]), ctx.iteration)
        n_after = n_after.reshape(t, n)
        return CountState(table), filt, Scored(counts.reward(n_after), n_after, ())

    def summary(self, state, scored):
        load = jnp.mean((state.table.fingerprint != 0).astype(jnp.float32))
        return {**super().summary(state, scored), "last_table_load": load}


CURIOSITY = {"ppo": NoCuriosity, "rnd": RNDCuriosity, "far": FARCuriosity, "count": CountCuriosity}


# --------------------------------------------------------------------------------------------
# The trainer
# --------------------------------------------------------------------------------------------


def _reduce(metrics: dict, axis: int = 0) -> dict:
    """Combine metrics over an axis: `sum_*` add up, `last_*` keep the last, the rest average."""
    out = {}
    for k, v in metrics.items():
        if k.startswith("sum_"):
            out[k] = jnp.sum(v, axis=axis)
        elif k.startswith("last_"):
            out[k] = jnp.take(v, -1, axis=axis)
        else:
            out[k] = jnp.mean(v, axis=axis)
    return out


class Trainer:
    """Everything built from one config: the env pool, the nets and the jitted functions."""

    def __init__(self, cfg: TrainConfig):
        self.cfg = cfg
        self.S, self.N, self.T = cfg.num_seeds, cfg.env.num_envs, cfg.rollout_len
        self.pool = envs.make_pool(cfg.env, self.S * self.N, cfg.seed)
        self.policy = nets.make_policy(cfg.ppo.policy, self.pool.num_actions, cfg.ppo.hidden)
        self.policy_opt = ppo.make_optimizer(cfg.ppo.lr, cfg.ppo.max_grad_norm)
        self.target = nets.PatchAtariTarget(tuple(cfg.rnd.channels), cfg.rnd.width)
        if cfg.method == "count":
            self.curiosity = CountCuriosity(cfg, self.pool.obs_shape)
        else:
            self.curiosity = CURIOSITY[cfg.method](cfg)
        self.frames_per_iter = self.T * self.N * cfg.env.frames_per_step
        self.num_iterations = max(1, math.ceil(cfg.total_frames / self.frames_per_iter))
        self.num_calls = math.ceil(self.num_iterations / cfg.iters_per_call)
        self._init_norm = jax.jit(self._init_obs_norm)
        self._call = jax.jit(self._train_call, donate_argnums=(0,))

    # ---- shapes -------------------------------------------------------------------------------

    def _over_seeds(self, f):
        """`jax.vmap(f)` over the leading seed axis; with one seed, a plain call (XLA:CPU runs the
        vmapped convolutions of a size-1 batch markedly slower)."""
        if self.S > 1:
            return jax.vmap(f)

        def one(*args):
            out = f(*jax.tree.map(lambda x: x[0], args))
            return jax.tree.map(lambda x: x[None], out)

        return one

    def _per_seed(self, x):
        return x.reshape((self.S, self.N) + x.shape[1:])

    def _pooled(self, x):
        return x.reshape((self.S * self.N,) + x.shape[2:])

    # ---- init ---------------------------------------------------------------------------------

    def init(self) -> TrainState:
        """Fresh learners; observation statistics from random-policy steps; envs reset afterwards."""
        cfg = self.cfg
        env = self.pool.reset()
        keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(self.S) + cfg.seed)
        agent = jax.jit(self._over_seeds(self._init_agent))(keys, self._per_seed(env.obs))
        if self.curiosity.uses_target:
            handle, rms = self._init_norm(self.pool.handle, env, agent.obs_rms, keys)
            self.pool.handle = handle
            agent = agent.replace(obs_rms=rms)
            # Donated: FAR's LTM is the bulk of the agent, and a second copy would double peak memory.
            refresh = jax.jit(self._over_seeds(self._refresh_first_key), donate_argnums=(0,))
            agent = refresh(agent, self._per_seed(env.obs))
            env = self.pool.reset()
        return TrainState(agent=agent, env=env, iteration=jnp.zeros((), jnp.int32))

    def _init_agent(self, key, obs0):
        k_pol, k_tgt, k_cur, k_rng = jax.random.split(key, 4)
        carry = self.policy.initial_carry(self.N)
        first = jnp.ones((1, self.N), bool)
        params = self.policy.init(k_pol, carry, obs0[None], first)
        rms = RunningMeanStd.create((84, 84, 1))
        target = self.target.init(k_tgt, jnp.zeros((1, 84, 84, 1))) if self.curiosity.uses_target else {}
        phi0 = self._phi(target, rms, obs0[:1])[0] if self.curiosity.uses_target else None
        return Agent(
            policy=params,
            policy_opt=self.policy_opt.init(params),
            target=target,
            curiosity=self.curiosity.init(k_cur, phi0),
            obs_rms=rms,
            rew_filter=jnp.zeros(self.N, jnp.float32),
            carry=carry,
            rng=k_rng,
        )

    def _refresh_first_key(self, agent: Agent, obs0):
        """FAR's first module's key: phi of the first observation under the initialized statistics."""
        if self.cfg.method != "far":
            return agent
        phi0 = self._phi(agent.target, agent.obs_rms, obs0[:1])[0]
        ltm_state = agent.curiosity.ltm
        ltm_state = ltm_state.replace(key=ltm_state.key.at[0].set(phi0 / (jnp.linalg.norm(phi0) + 1e-8)))
        return agent.replace(curiosity=agent.curiosity.replace(ltm=ltm_state))

    def _init_obs_norm(self, handle, env, rms, keys):
        """`init_norm_steps` random-policy steps per env; their last frames initialize the statistics."""

        def step(c, k):
            handle, env, rms = c
            actions = jax.vmap(lambda ki: jax.random.randint(ki, (self.N,), 0, self.pool.num_actions))(k).reshape(-1)
            handle, env, _ = self.pool.step(handle, env, actions)
            x = self._per_seed(nets.rnd_input(env.obs))
            rms = self._over_seeds(lambda r, xi: r.update(xi))(rms, x)
            return (handle, env, rms), None

        # Each seed draws its own actions from its own key, so packed seed s warms up exactly as a
        # single-seed run with seed `cfg.seed + s` does.
        ks = jax.vmap(lambda k: jax.random.split(jax.random.fold_in(k, 1), self.cfg.rnd.init_norm_steps))(keys)
        (handle, _, rms), _ = jax.lax.scan(step, (handle, env, rms), jnp.swapaxes(ks, 0, 1))
        return handle, rms

    # ---- pieces -------------------------------------------------------------------------------

    def _phi(self, target, rms, frames_obs):
        """Shared target's features of observations [..., stack, 84, 84] -> [..., F]."""
        x = rms.normalize(nets.rnd_input(frames_obs), self.cfg.rnd.obs_clip)
        lead = x.shape[:-3]
        return self.target.apply(target, x.reshape((-1,) + x.shape[-3:])).reshape(lead + (-1,))

    def _act(self, agent: Agent, obs, first, key):
        carry, logits, v_ext, v_int = self.policy.apply(agent.policy, agent.carry, obs[None], first[None])
        action = jax.random.categorical(key, logits[0])
        logp = jax.nn.log_softmax(logits[0])[jnp.arange(self.N), action]
        return carry, action, logp, v_ext[0], v_int[0]

    def _rollout(self, state: TrainState, handle):
        def step(c, _):
            agent, env, handle = c
            rngs = jax.vmap(jax.random.split)(agent.rng)
            obs, first = self._per_seed(env.obs), self._per_seed(env.first)
            carry, action, logp, v_ext, v_int = self._over_seeds(self._act)(agent, obs, first, rngs[:, 1])
            handle, env, out = self.pool.step(handle, env, self._pooled(action))
            ps = self._per_seed
            tr = Transition(
                obs=obs,
                first=first,
                action=action,
                logp=logp,
                v_ext=v_ext,
                v_int=v_int,
                reward=ps(out.reward),
                done=ps(out.done),
                valid=ps(out.valid),
                game_over=ps(out.game_over),
                game_score=ps(out.game_score),
                game_length=ps(out.game_length),
                next_game_start=ps(out.next_game_start),
            )
            agent = agent.replace(carry=carry, rng=rngs[:, 0])
            return (agent, env, handle), tr

        start_carry = state.agent.carry
        (agent, env, handle), traj = jax.lax.scan(step, (state.agent, state.env, handle), None, length=self.T)
        # [T, S, N, ...] -> [S, T, N, ...]
        traj = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), traj)
        return agent, env, handle, traj, start_carry

    def _learn(self, agent: Agent, traj: Transition, start_carry, last_obs, last_first, iteration):
        """Everything after the rollout for one seed: curiosity, GAE, PPO and predictor updates."""
        cfg = self.cfg
        rng, k_score, k_ppo, k_learn = jax.random.split(agent.rng, 4)
        # Value of the observation after the rollout.
        _, _, last_v_ext, last_v_int = self.policy.apply(agent.policy, agent.carry, last_obs[None], last_first[None])
        next_obs = jnp.concatenate([traj.obs[1:], last_obs[None]], axis=0)  # [T, N, *obs_shape]

        # Curiosity: target features once, reused by scoring, FAR keys and predictor training.
        cur = self.curiosity
        if cur.uses_target:
            frames = nets.rnd_input(next_obs)
            x = agent.obs_rms.normalize(frames, cfg.rnd.obs_clip)
            t, n = x.shape[:2]
            phi = self.target.apply(agent.target, x.reshape((t * n,) + x.shape[2:])).reshape(t, n, -1)
        else:
            frames = x = jnp.zeros(traj.reward.shape + (1,), jnp.float32)
            phi = jnp.zeros(traj.reward.shape + (1,), jnp.float32)
        ctx = Context(next_obs=next_obs, iteration=iteration)
        cstate, rew_filter, scored = cur.score(agent.curiosity, x, phi, agent.rew_filter, k_score, ctx)

        p = cfg.ppo
        use_int = cur.intrinsic
        adv, ret_ext, ret_int = advantages(p, traj, scored.reward, last_v_ext[0], last_v_int[0], use_int)

        batch = ppo.Batch(
            obs=traj.obs,
            first=traj.first,
            actions=traj.action,
            logp=traj.logp,
            advantages=adv,
            ret_ext=ret_ext,
            ret_int=ret_int,
            valid=traj.valid,
            carry=start_carry,
        )
        params, opt, aux = ppo.update(
            agent.policy, agent.policy_opt, batch, k_ppo, self.policy.apply, self.policy_opt, p, use_int
        )
        cstate, cmetrics = cur.learn(cstate, x, phi, scored, k_learn)
        obs_rms = agent.obs_rms.update(frames) if cur.uses_target else agent.obs_rms

        first_mask = traj.next_game_start.astype(jnp.float32)
        metrics = {
            "sum_episodes": jnp.sum(traj.game_over).astype(jnp.float32),
            "sum_return": jnp.sum(traj.game_score),
            "sum_length": jnp.sum(traj.game_length).astype(jnp.float32),
            "sum_first_int": jnp.sum(scored.reward * first_mask),
            "sum_first_count": jnp.sum(first_mask),
            "intrinsic_reward": jnp.mean(scored.reward) if use_int else jnp.float32(jnp.nan),
            "intrinsic_error": jnp.mean(scored.error) if use_int else jnp.float32(jnp.nan),
            "extrinsic_reward": jnp.mean(traj.reward),
            "policy_loss": aux.policy_loss,
            "value_loss_ext": aux.value_loss_ext,
            "value_loss_int": aux.value_loss_int if use_int else jnp.float32(jnp.nan),
            "entropy": aux.entropy,
            "approx_kl": aux.approx_kl,
            "clip_frac": aux.clip_frac,
            **cmetrics,
            **cur.summary(cstate, scored),
        }
        agent = agent.replace(
            policy=params, policy_opt=opt, curiosity=cstate, obs_rms=obs_rms, rew_filter=rew_filter, rng=rng
        )
        return agent, metrics

    def _iteration(self, state: TrainState, handle):
        agent, env, handle, traj, start_carry = self._rollout(state, handle)
        last_obs, last_first = self._per_seed(env.obs), self._per_seed(env.first)
        it = jnp.broadcast_to(state.iteration, (self.S,))
        agent, metrics = self._over_seeds(self._learn)(agent, traj, start_carry, last_obs, last_first, it)
        return TrainState(agent=agent, env=env, iteration=state.iteration + 1), handle, metrics

    def _train_call(self, state: TrainState, handle):
        def body(c, _):
            state, handle = c
            state, handle, metrics = self._iteration(state, handle)
            return (state, handle), metrics

        (state, handle), metrics = jax.lax.scan(body, (state, handle), None, length=self.cfg.iters_per_call)
        return state, handle, _reduce(metrics, axis=0)

    # ---- host API -----------------------------------------------------------------------------

    def call(self, state: TrainState) -> tuple[TrainState, dict]:
        """Run `iters_per_call` iterations; returns the new state and per-seed metrics ([S] numpy)."""
        state, handle, metrics = self._call(state, self.pool.handle)
        self.pool.handle = handle
        return state, jax.device_get(metrics)

    def restart_envs(self, state: TrainState) -> TrainState:
        """Fresh envs (envpool's state cannot be saved): reset the pool and the policy's carry."""
        env = self.pool.reset()
        agent = state.agent.replace(carry=jax.tree.map(jnp.zeros_like, state.agent.carry))
        return state.replace(env=env, agent=agent)

    def close(self) -> None:
        try:
            self.pool.close()
        except Exception:  # noqa: BLE001 - closing is best effort
            pass


def make_train(cfg: TrainConfig) -> Trainer:
    """Validate `cfg` (before anything compiles) and build its trainer."""
    cfg.validate()
    envs.check(cfg.env)
    return Trainer(cfg)


# --------------------------------------------------------------------------------------------
# Metric lines
# --------------------------------------------------------------------------------------------

LOSS_KEYS = ("policy_loss", "value_loss_ext", "value_loss_int", "predictor_loss", "entropy", "approx_kl", "clip_frac")


class MetricAccumulator:
    """Sums and means of per-call metrics between two metric lines (per seed)."""

    def __init__(self):
        self.calls: list[dict] = []

    def add(self, metrics: dict) -> None:
        self.calls.append({k: np.asarray(v, np.float64) for k, v in metrics.items()})

    def rows(self, cfg: TrainConfig, iteration: int, steps_per_iter: int, sps: float, elapsed: float) -> list[dict]:
        stacked = {k: np.stack([c[k] for c in self.calls]) for k in self.calls[0]}
        m = {}
        for k, v in stacked.items():
            if k.startswith("sum_"):
                m[k] = v.sum(0)
            elif k.startswith("last_"):
                m[k] = v[-1]
            else:
                m[k] = v.mean(0)
        self.calls = []
        rows = []
        modules = cfg.method in ("rnd", "far")
        step = iteration * steps_per_iter
        for s in range(cfg.num_seeds):
            eps = m["sum_episodes"][s]
            firsts = m["sum_first_count"][s]

            def f(x):
                x = float(x)
                return x if math.isfinite(x) else None

            row = {
                "seed": cfg.seed + s,
                "iteration": iteration,
                "step": step,
                "frames": step * cfg.env.frames_per_step,
                "sps": sps,
                "time": elapsed,
                "episodic_return": f(m["sum_return"][s] / eps) if eps > 0 else None,
                "episode_length": f(m["sum_length"][s] / eps) if eps > 0 else None,
                "episodes": int(eps),
                "intrinsic_reward": f(m["intrinsic_reward"][s]),
                "intrinsic_error": f(m["intrinsic_error"][s]),
                "first_obs_intrinsic": f(m["sum_first_int"][s] / firsts) if firsts > 0 and cfg.method != "ppo" else None,
                "extrinsic_reward": f(m["extrinsic_reward"][s]),
                "n_modules": int(m["last_n_modules"][s]) if modules else None,
                "fragmentations": int(m["sum_fragmentations"][s]) if modules else None,
                "recalls": int(m["sum_recalls"][s]) if modules else None,
            }
            if "last_table_load" in m:
                row["table_load"] = f(m["last_table_load"][s])
            for k in LOSS_KEYS:
                row[k] = f(m[k][s])
            rows.append(row)
        return rows


def non_finite(metrics: dict, cfg: TrainConfig) -> list[str]:
    """Names of losses that are NaN or infinite for some seed (the ones the method computes)."""
    keys = ["policy_loss", "value_loss_ext", "entropy"]
    if cfg.method != "ppo":
        keys += ["value_loss_int", "intrinsic_reward"]
    if cfg.method in ("rnd", "far"):
        keys += ["predictor_loss"]
    return [k for k in keys if not np.all(np.isfinite(metrics[k]))]


# --------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------

RESUMABLE_CHANGES = ("total_frames", "log_every", "checkpoint_every")
"""Fields a resumed run may change; any other difference from the saved config is refused."""


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def parse_args(argv: list[str]) -> tuple[TrainConfig, str, Path | None]:
    """(config, preset name, resume dir). `--preset` and `--resume` are read here, the rest by tyro."""
    import tyro

    name, resume, rest = "small", None, []
    it = iter(argv)
    for a in it:
        if a == "--preset" or a == "--resume":
            val = next(it, None)
            if val is None:
                raise ConfigError(f"{a} needs a value.")
            name, resume = (val, resume) if a == "--preset" else (name, Path(val))
        elif a.startswith("--preset="):
            name = a.split("=", 1)[1]
        elif a.startswith("--resume="):
            resume = Path(a.split("=", 1)[1])
        else:
            rest.append(a)
    if resume is None:
        default = preset(name)
    else:
        cfg_path = resume / "config.json"
        if not cfg_path.exists():
            raise ConfigError(f"cannot resume {resume}: it has no config.json.")
        saved = json.loads(cfg_path.read_text())
        name = saved.pop("preset", name)
        default = from_dict(TrainConfig, saved)
    cfg = tyro.cli(
        TrainConfig,
        default=default,
        args=rest,
        prog="farc train",
        description="Train PPO, RND or FARCuriosity on an Atari game, or PPO with decaying visit counts on "
        "MiniGrid. Also: --preset small|paper|rnd|test|minigrid|minigrid-test "
        "(default small) picks the defaults below; --resume runs/NAME continues a run.",
    )
    if resume is not None:
        a, b = _flatten(to_dict(default)), _flatten(to_dict(cfg))
        changed = [k for k in a if a[k] != b.get(k) and k not in RESUMABLE_CHANGES]
        if changed:
            k = changed[0]
            raise ConfigError(
                f"cannot resume {resume} with a different config: {k} was {a[k]!r} and is now {b[k]!r} "
                f"(only {', '.join(RESUMABLE_CHANGES)} may change)."
            )
        cfg = dataclasses.replace(cfg, run_dir=str(resume.parent), name=resume.name)
    return cfg, name, resume


def run_name(cfg: TrainConfig) -> str:
    return cfg.name or f"{cfg.env.game}_{cfg.method}_s{cfg.seed}"


def train(cfg: TrainConfig, preset_name: str = "custom", resume: bool = False, stop_after_calls: int | None = None,
          progress: bool = True, log=print, heartbeat_s: float | None = None) -> Path:
    """Run (or continue) a training run into `cfg.run_dir/<name>`; returns the run directory.

    `progress` draws a progress bar; without it, `heartbeat_s` logs a one-line status at most that
    often (for logs and batch jobs). `stop_after_calls` ends the host loop early without writing
    done.json (an interruption, for tests).
    """
    from . import checkpoint
    from .log import JsonlWriter, read_jsonl, save_config

    cfg.validate()
    envs.check(cfg.env)
    run_dir = Path(cfg.run_dir) / run_name(cfg)
    metrics_path = run_dir / "metrics.jsonl"
    if not resume and (metrics_path.exists() or (run_dir / "checkpoints").exists()):
        raise ConfigError(f"run directory {run_dir} already holds a run; pass --resume {run_dir} or pick --name.")
    ckpt = checkpoint.Checkpointer(run_dir / "checkpoints")
    if resume and ckpt.latest() is None:
        raise ConfigError(f"cannot resume {run_dir}: it has no checkpoint.")
    save_config(run_dir, cfg, {"preset": preset_name})

    trainer = Trainer(cfg)
    steps_per_iter = trainer.T * trainer.N
    start_call = 0
    state = trainer.init()
    if resume:
        start_call, restored, meta = ckpt.restore(state)
        state = trainer.restart_envs(restored)
        # Lines written after the checkpoint belong to the lost interval: drop them.
        last_iter = int(meta["iteration"])
        rows = [r for r in read_jsonl(metrics_path) if r.get("iteration", 0) <= last_iter] if metrics_path.exists() else []
        metrics_path.write_text("".join(json.dumps(r) + "\n" for r in rows))
        log(f"resumed {run_dir} from the checkpoint at iteration {last_iter} (call {start_call}); "
            "envpool state cannot be saved, so the envs restarted from fresh resets.")
        with open(run_dir / "events.log", "a") as f:
            f.write(f"{time.strftime('%Y-%m-%dT%H:%M:%S')} resumed at iteration {last_iter}: envs restarted\n")

    acc = MetricAccumulator()
    writer = JsonlWriter(metrics_path)
    tb = _tensorboard(run_dir / "tb")
    bar = _Progress(trainer.num_calls, start_call, enabled=progress, heartbeat_s=None if progress else heartbeat_s, log=log)
    t_last, steps_last, t0 = time.time(), None, time.time()
    status = 0
    try:
        for call in range(start_call, trainer.num_calls):
            if stop_after_calls is not None and call - start_call >= stop_after_calls:
                return run_dir
            state, metrics = trainer.call(state)
            bad = non_finite(metrics, cfg)
            if bad:
                last = ckpt.latest()
                where = f"the last good checkpoint (call {last}) is kept" if last is not None else "no checkpoint was written yet"
                log(f"stopped: non-finite {', '.join(bad)} at iteration {int(state.iteration)}; {where}.")
                status = 1
                return run_dir
            acc.add(metrics)
            done_calls = call + 1
            if done_calls % cfg.log_every == 0 or done_calls == trainer.num_calls:
                now = time.time()
                iteration = int(state.iteration)
                n_steps = (done_calls - (steps_last if steps_last is not None else start_call)) * cfg.iters_per_call
                sps = n_steps * steps_per_iter * cfg.num_seeds / max(now - t_last, 1e-9)
                rows = acc.rows(cfg, iteration, steps_per_iter, sps, now - t0)
                for r in rows:
                    writer.write(r)
                    if tb is not None:
                        for k, v in r.items():
                            if isinstance(v, (int, float)) and k not in ("seed", "step", "iteration"):
                                tb.add_scalar(f"seed{r['seed']}/{k}", v, r["step"])
                t_last, steps_last = now, done_calls
                bar.update(done_calls, rows[0])
            if done_calls % cfg.checkpoint_every == 0 or done_calls == trainer.num_calls:
                ckpt.save(done_calls, state, {"iteration": int(state.iteration), "call": done_calls})
        ckpt.wait()
        final = {"iteration": int(state.iteration), "step": int(state.iteration) * steps_per_iter,
                 "frames": int(state.iteration) * steps_per_iter * cfg.env.frames_per_step,
                 "wall_s": time.time() - t0, "calls": trainer.num_calls}
        (run_dir / "done.json").write_text(json.dumps(final, indent=2) + "\n")
        return run_dir
    finally:
        bar.close()
        writer.close()
        if tb is not None:
            tb.close()
        ckpt.close()
        trainer.close()
        if status:
            raise SystemExit(status)


def _tensorboard(path: Path):
    """A TensorBoard writer into `runs/<name>/tb/` (tensorboardX), or None when it is not installed."""
    try:
        from tensorboardX import SummaryWriter
    except ImportError:
        return None
    return SummaryWriter(str(path))


class _Progress:
    """A rich progress bar with ETA on a terminal; else, with `heartbeat_s`, a plain status line at
    most every `heartbeat_s` seconds; else silent (tests)."""

    def __init__(self, total: int, start: int, enabled: bool, heartbeat_s: float | None = None, log=print):
        self.p = None
        self.total, self.start, self.t0 = total, start, time.time()
        self.heartbeat_s, self.log, self.last_beat = heartbeat_s, log, time.time()
        if not enabled:
            return
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

        self.p = Progress(
            TextColumn("[bold]train"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), TextColumn("eta"),
            TimeRemainingColumn(), TextColumn("{task.fields[info]}"),
        )
        self.task = self.p.add_task("train", total=total, completed=start, info="compiling...")
        self.p.start()

    def update(self, done: int, row: dict) -> None:
        ret = row["episodic_return"]
        info = f"frames {row['frames']:,}  return {ret if ret is None else round(ret, 3)}  sps {row['sps']:.0f}"
        if row.get("n_modules") is not None:
            info += f"  modules {row['n_modules']}"
        if self.p is not None:
            self.p.update(self.task, completed=done, info=info)
            return
        now = time.time()
        if self.heartbeat_s is not None and (now - self.last_beat >= self.heartbeat_s or done == self.total):
            self.last_beat = now
            rate = (done - self.start) / max(now - self.t0, 1e-9)
            eta = (self.total - done) / rate if rate > 0 else float("nan")
            self.log(f"[{time.strftime('%H:%M:%S')}] call {done}/{self.total}  {info}  eta {eta / 60:.1f} min")

    def close(self) -> None:
        if self.p is not None:
            self.p.stop()


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        cfg, name, resume = parse_args(argv)
        cfg.validate()
        envs.check(cfg.env)
        run_dir = train(cfg, name, resume=resume is not None, progress=sys.stdout.isatty(), heartbeat_s=30.0)
    except ConfigError as e:
        print(f"farc train: {e}", file=sys.stderr)
        return 2
    print(f"run written to {run_dir}")
    return 0


__all__ = ["Agent", "Trainer", "TrainState", "make_train", "main", "normalize_intrinsic", "parse_args", "train"]
