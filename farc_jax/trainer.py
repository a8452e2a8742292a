"""The trainer: PPO with a curiosity method (`curiosity.py`) on S packed seeds, end to end under
`jax.jit`. `make_train(cfg)` builds it; `Trainer.init(keys)` gives the train state (a function of
the seeds' keys, after a host reset of the envs) and `Trainer.step(state) -> (state, metrics)` runs
`iters_per_call` iterations in one jitted call that donates the state. The state holds everything
that changes (env handle included); the trainer holds only what the config fixes.

One iteration, top to bottom (`Trainer._iteration`; `rollout`, `learn_phases`, `over_seeds` and
`per_seed` are public for probes, the bench and the phase shift):
1. rollout: `lax.scan` over `rollout_len` steps of (policy step for every seed, one env step for the
   whole pool of S x N envs);
2. curiosity: the method's features of every next observation (RND/FAR: the shared target's, once)
   and its scores (`curiosity.Curiosity.score`);
3. two-stream GAE (`ppo.advantages`; extrinsic cut at episode ends, intrinsic episodic or not);
4. PPO update: `lax.scan` over epochs and minibatches of whole envs (the LSTM replays each env's
   rollout from its stored start state, reset at episode starts);
5. the method's predictor update and observation statistics;
6. metrics (`Metrics`: typed fields, each with one declared reduction, reduced once over the
   iterations of a call).
Steps 2 to 6 are `Trainer.learn_phases` (one function per phase, in order; `farc bench` times them).
Seeds: the agent is vmapped over a leading seed axis; the envs of all seeds form one pool (envpool's
XLA step cannot be vmapped).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from . import curiosity, envs, nets, ppo, rnd
from .config import TrainConfig
from .curiosity import Context
from .envs.common import EnvCarry
from .stats import RunningMeanStd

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
    """Fixed random target params (empty for methods without one)."""
    curiosity: Any
    """The method's state: () for ppo, `RNDState`, `FARCurState` or `CountState`."""
    obs_rms: RunningMeanStd
    """Per-dimension statistics of the RND input (Atari [84, 84, 1], MiniGrid [980])."""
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
    handle: Any
    """The pool's handle (envpool's XLA handle, or the JAX env's state); not checkpointed."""
    iteration: jax.Array
    """Iterations done (the same for every seed)."""


def checkpoint_tree(state: TrainState, with_handle: bool = False) -> dict:
    """What a checkpoint holds: the agent (policy carry and RNG included), the env carry and the
    iteration, and with `with_handle` the env handle too. A pool whose envs' state is a pytree (the
    JAX MultiRoom: `pool.state_savable`) saves it, and a resume goes on from it exactly; envpool's
    handle names a C++ pool and cannot be saved, so its envs restart on resume. Without the handle
    the tree (agent, env, iteration) is the one checkpoints always had."""
    tree = {"agent": state.agent, "env": state.env, "iteration": state.iteration}
    if with_handle:
        tree["handle"] = state.handle
    return tree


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
    terminated: jax.Array
    valid: jax.Array
    game_over: jax.Array
    game_score: jax.Array
    game_length: jax.Array
    next_game_start: jax.Array
    game_rooms: jax.Array | None = None
    game_cells: jax.Array | None = None


# --------------------------------------------------------------------------------------------
# Metrics: one declared reduction each
# --------------------------------------------------------------------------------------------

def _metric(reduce: str, doc: str):
    return struct.field(metadata={"reduce": reduce, "doc": doc})


@struct.dataclass
class Metrics:
    """What an iteration reports, per seed (leaves [S], or [iterations, S] before the reduction).
    Each field declares how iterations combine: sum, mean or last. Metrics a method does not have
    are NaN (`Metrics.make` fills them)."""

    episodes: jax.Array = _metric("sum", "games finished")
    score_sum: jax.Array = _metric("sum", "their unclipped scores, summed")
    length: jax.Array = _metric("sum", "their agent steps, summed")
    rooms_sum: jax.Array = _metric("sum", "rooms their episodes reached, summed (JAX MultiRoom only)")
    cells_sum: jax.Array = _metric("sum", "distinct cells their episodes visited, summed (JAX MultiRoom only)")
    first_int: jax.Array = _metric("sum", "intrinsic reward of the first observations of new games, summed")
    first_count: jax.Array = _metric("sum", "how many such first observations")
    intrinsic_reward: jax.Array = _metric("mean", "normalized intrinsic reward")
    intrinsic_error: jax.Array = _metric("mean", "raw prediction error (or count bonus)")
    extrinsic_reward: jax.Array = _metric("mean", "reward used for learning")
    policy_loss: jax.Array = _metric("mean", "PPO clipped surrogate")
    value_loss_ext: jax.Array = _metric("mean", "extrinsic value loss")
    value_loss_int: jax.Array = _metric("mean", "intrinsic value loss")
    predictor_loss: jax.Array = _metric("mean", "curiosity predictor loss")
    entropy: jax.Array = _metric("mean", "policy entropy")
    approx_kl: jax.Array = _metric("mean", "approximate KL of the update")
    clip_frac: jax.Array = _metric("mean", "share of samples whose ratio was clipped")
    n_modules: jax.Array = _metric("last", "live curiosity modules at the end")
    fragmentations: jax.Array = _metric("sum", "FAR fragmentations")
    recalls: jax.Array = _metric("sum", "FAR recalls")
    joins: jax.Array = _metric("sum", "FAR joins (far.held_fire join: a held fire moved the env to the holding key's module)")
    frag_tested: jax.Array = _metric("sum", "FAR samples the fragmentation test was made on")
    frag_fired: jax.Array = _metric("sum", "FAR tested samples whose test fired against rho")
    frag_cos_blocked: jax.Array = _metric("sum", "FAR fired samples the cosine gate (cos_skip) held back")
    frag_stat_max: jax.Array = _metric("max", "FAR largest test statistic of a tested sample")
    table_load: jax.Array = _metric("last", "share of the count table's slots in use")

    @classmethod
    def make(cls, **values) -> "Metrics":
        """The metrics named in `values`; every other one NaN. An unknown name is a TypeError."""
        unknown = set(values) - set(cls.names())
        if unknown:
            raise TypeError(f"unknown metrics: {sorted(unknown)}")
        nan = jnp.float32(jnp.nan)
        return cls(**{k: jnp.asarray(values.get(k, nan), jnp.float32) for k in cls.names()})

    @classmethod
    def names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(cls))

    @classmethod
    def reduction(cls, name: str) -> str:
        return next(f.metadata["reduce"] for f in dataclasses.fields(cls) if f.name == name)

    def reduce(self, axis: int = 0, xp=jnp) -> "Metrics":
        """Combine over `axis` (iterations) by each field's reduction; `xp` is jnp or np."""
        ops = {"sum": lambda v: xp.sum(v, axis=axis), "mean": lambda v: xp.mean(v, axis=axis),
               "max": lambda v: xp.max(v, axis=axis), "last": lambda v: xp.take(v, -1, axis=axis)}
        return type(self)(**{f.name: ops[f.metadata["reduce"]](getattr(self, f.name)) for f in dataclasses.fields(self)})

    def __getitem__(self, name: str):
        return getattr(self, name)

    def as_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.names()}


# --------------------------------------------------------------------------------------------
# Pieces
# --------------------------------------------------------------------------------------------


def episode_metrics(traj: Transition, scored: curiosity.Scored, intrinsic: bool) -> dict:
    """Game counts, scores and lengths, and the intrinsic reward of each new game's first observation
    (`Metrics` fields)."""
    first_mask = traj.next_game_start.astype(jnp.float32)
    out = {
        "episodes": jnp.sum(traj.game_over),
        "score_sum": jnp.sum(traj.game_score),
        "length": jnp.sum(traj.game_length),
        "first_count": jnp.sum(first_mask),
        "extrinsic_reward": jnp.mean(traj.reward),
    }
    if traj.game_rooms is not None:  # the exploration frontier of suites with rooms
        out |= {"rooms_sum": jnp.sum(traj.game_rooms), "cells_sum": jnp.sum(traj.game_cells)}
    if intrinsic:
        out |= {"first_int": jnp.sum(scored.reward * first_mask), "intrinsic_reward": jnp.mean(scored.reward),
                "intrinsic_error": jnp.mean(scored.error)}
    return out


# --------------------------------------------------------------------------------------------
# The trainer
# --------------------------------------------------------------------------------------------


class Trainer:
    """Everything built from one config: the env pool, the nets, the curiosity method and the jitted
    functions. It holds no state that training changes: that is all in `TrainState`."""

    def __init__(self, cfg: TrainConfig):
        self.cfg = cfg
        self.S, self.N, self.T = cfg.num_seeds, cfg.env.num_envs, cfg.rollout_len
        self.pool = envs.make_pool(cfg.env, self.S * self.N, cfg.seed)
        self.policy = nets.make_policy(cfg.ppo.policy, self.pool.num_actions, cfg.ppo.hidden)
        self.frames_per_iter = self.T * self.N * cfg.env.frames_per_step
        self.policy_opt = ppo.policy_optimizer(cfg.ppo, self.frames_per_iter)
        self.curiosity = curiosity.make(cfg, self.pool.obs_shape)
        self.joint = cfg.method == "rnd" and cfg.rnd.joint_optimizer
        """The predictor trains inside the PPO update with the policy's optimizer (`rnd.joint_optimizer`):
        `Agent.policy_opt` is then that optimizer's state of {"policy", "extra": the predictor}."""
        self.num_iterations = max(1, math.ceil(cfg.total_frames / self.frames_per_iter))
        self.num_calls = math.ceil(self.num_iterations / cfg.iters_per_call)
        self._init_norm = jax.jit(self._init_obs_norm)
        self._step = jax.jit(self._train_call, donate_argnums=(0,))

    # ---- shapes -------------------------------------------------------------------------------

    def over_seeds(self, f):
        """`jax.vmap(f)` over the leading seed axis; with one seed, a plain call (XLA:CPU runs the
        vmapped convolutions of a size-1 batch markedly slower)."""
        if self.S > 1:
            return jax.vmap(f)

        def one(*args):
            out = f(*jax.tree.map(lambda x: x[0], args))
            return jax.tree.map(lambda x: x[None], out)

        return one

    def per_seed(self, x):
        """[S * N, ...] (the pool's envs) -> [S, N, ...] (each seed's envs)."""
        return x.reshape((self.S, self.N) + x.shape[1:])

    def _pooled(self, x):
        return x.reshape((self.S * self.N,) + x.shape[2:])

    # ---- init ---------------------------------------------------------------------------------

    def seed_keys(self) -> jax.Array:
        """The default keys of `init`: `PRNGKey(cfg.seed + s)` for packed seed s, so packed seed s
        starts as a single-seed run with seed `cfg.seed + s` does."""
        return jax.vmap(jax.random.PRNGKey)(jnp.arange(self.S) + self.cfg.seed)

    def init(self, keys: jax.Array | None = None) -> TrainState:
        """Fresh learners from `keys` ([S] raw keys; default `seed_keys()`); observation statistics
        from random-policy steps (methods that have them); envs reset afterwards. The env resets are
        host calls (envpool's reset cannot run under jit); everything else is jitted."""
        cur = self.curiosity
        keys = self.seed_keys() if keys is None else jnp.asarray(keys)
        if keys.shape != (self.S, 2):
            raise ValueError(f"init needs one raw key per packed seed, shape ({self.S}, 2); got {keys.shape}.")
        handle, env = self.pool.reset()
        agent = jax.jit(self.over_seeds(self._init_agent))(keys, self.per_seed(env.obs))
        if cur.obs_norm_steps > 0:
            handle, rms = self._init_norm(handle, env, agent.obs_rms, keys)
            agent = agent.replace(obs_rms=rms)
            # Donated: FAR's LTM is the bulk of the agent, and a second copy would double peak memory.
            warmed = jax.jit(self.over_seeds(self._after_warmup), donate_argnums=(0,))
            agent = warmed(agent, self.per_seed(env.obs))
            handle, env = self._reset_after(handle)
        return on_device(TrainState(agent=agent, env=env, handle=handle, iteration=jnp.zeros((), jnp.int32)))

    def _init_agent(self, key, obs0):
        k_pol, k_tgt, k_cur, k_rng = jax.random.split(key, 4)
        carry = self.policy.initial_carry(self.N)
        first = jnp.ones((1, self.N), bool)
        params = self.policy.init(k_pol, carry, obs0[None], first)
        rms = RunningMeanStd.create(self.curiosity.input_shape)
        target = self.curiosity.init_target(k_tgt)
        cstate = self.curiosity.init(k_cur, target, rms, obs0)
        return Agent(
            policy=params,
            policy_opt=self.policy_opt.init({"policy": params, "extra": cstate.params} if self.joint else params),
            target=target,
            curiosity=cstate,
            obs_rms=rms,
            rew_filter=jnp.zeros(self.N, jnp.float32),
            carry=carry,
            rng=k_rng,
        )

    def _after_warmup(self, agent: Agent, obs0):
        cstate = self.curiosity.after_warmup(agent.curiosity, agent.target, agent.obs_rms, obs0)
        return agent.replace(curiosity=cstate)

    def _init_obs_norm(self, handle, env, rms, keys):
        """`obs_norm_steps` random-policy steps per env; their last frames initialize the statistics."""

        def step(c, k):
            handle, env, rms = c
            actions = jax.vmap(lambda ki: jax.random.randint(ki, (self.N,), 0, self.pool.num_actions))(k).reshape(-1)
            handle, env, _ = self.pool.step(handle, env, actions)
            x = self.per_seed(self.curiosity.encode(env.obs))
            rms = self.over_seeds(lambda r, xi: r.update(xi))(rms, x)
            return (handle, env, rms), None

        # Each seed draws its own actions from its own key, so packed seed s warms up exactly as a
        # single-seed run with seed `cfg.seed + s` does.
        ks = jax.vmap(lambda k: jax.random.split(jax.random.fold_in(k, 1), self.curiosity.obs_norm_steps))(keys)
        (handle, _, rms), _ = jax.lax.scan(step, (handle, env, rms), jnp.swapaxes(ks, 0, 1))
        return handle, rms

    # ---- one iteration ------------------------------------------------------------------------

    def _act(self, agent: Agent, obs, first, key):
        carry, logits, v_ext, v_int = self.policy.apply(agent.policy, agent.carry, obs[None], first[None])
        action = jax.random.categorical(key, logits[0])
        logp = jax.nn.log_softmax(logits[0])[jnp.arange(self.N), action]
        return carry, action, logp, v_ext[0], v_int[0]

    def rollout(self, state: TrainState):
        """One rollout of `rollout_len` steps of every env under the state's policy, without learning
        (jit it): (agent with its carry and RNG moved on, env carry, handle, the trajectory as
        `Transition` leaves [S, T, N, ...], the policy's carry at the rollout's start). The
        iteration's first phase; probes and the bench call it alone."""
        def step(c, _):
            agent, env, handle = c
            rngs = jax.vmap(jax.random.split)(agent.rng)
            obs, first = self.per_seed(env.obs), self.per_seed(env.first)
            carry, action, logp, v_ext, v_int = self.over_seeds(self._act)(agent, obs, first, rngs[:, 1])
            handle, env, out = self.pool.step(handle, env, self._pooled(action))
            ps = self.per_seed
            tr = Transition(
                obs=obs,
                first=first,
                action=action,
                logp=logp,
                v_ext=v_ext,
                v_int=v_int,
                reward=ps(out.reward),
                done=ps(out.done),
                terminated=ps(out.terminated),
                valid=ps(out.valid),
                game_over=ps(out.game_over),
                game_score=ps(out.game_score),
                game_length=ps(out.game_length),
                next_game_start=ps(out.next_game_start),
                game_rooms=None if out.game_rooms is None else ps(out.game_rooms),
                game_cells=None if out.game_cells is None else ps(out.game_cells),
            )
            agent = agent.replace(carry=carry, rng=rngs[:, 0])
            return (agent, env, handle), tr

        start_carry = state.agent.carry
        (agent, env, handle), traj = jax.lax.scan(step, (state.agent, state.env, state.handle), None, length=self.T)
        # [T, S, N, ...] -> [S, T, N, ...]
        traj = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), traj)
        return agent, env, handle, traj, start_carry

    def _learn(self, agent: Agent, traj: Transition, start_carry, last_obs, last_first, iteration):
        """Everything after the rollout for one seed: curiosity, GAE, PPO and predictor updates
        (`learn_phases`, in order)."""
        c = dict(agent=agent, traj=traj, start_carry=start_carry, last_obs=last_obs, last_first=last_first,
                 iteration=iteration)
        for _, phase in self.learn_phases():
            c = phase(c)
        return c["agent"], c["metrics"]

    def learn_phases(self) -> tuple[tuple[str, Callable[[dict], dict]], ...]:
        """The steps of `_learn` as (name, function of one dict of values -> that dict with the
        step's results added); `farc bench` times them one by one."""
        cur, p = self.curiosity, self.cfg.ppo

        def target_features(c):
            traj, agent = c["traj"], c["agent"]
            next_obs = jnp.concatenate([traj.obs[1:], c["last_obs"][None]], axis=0)  # [T, N, *obs_shape]
            x, phi = cur.features(agent.target, agent.obs_rms, next_obs)
            return {**c, "keys": jax.random.split(agent.rng, 4), "next_obs": next_obs, "x": x, "phi": phi}

        def score(c):
            ctx = Context(next_obs=c["next_obs"], iteration=c["iteration"], target=c["agent"].target)
            cstate, rew_filter, scored = cur.score(c["agent"].curiosity, c["x"], c["phi"], c["agent"].rew_filter,
                                                   c["keys"][1], ctx)
            return {**c, "cstate": cstate, "rew_filter": rew_filter, "scored": scored}

        def gae(c):
            agent, traj = c["agent"], c["traj"]
            # Value of the observation after the rollout.
            _, _, last_v_ext, last_v_int = self.policy.apply(agent.policy, agent.carry, c["last_obs"][None],
                                                             c["last_first"][None])
            adv, ret_ext, ret_int = ppo.advantages(p, traj, c["scored"].reward, last_v_ext[0], last_v_int[0], cur.intrinsic)
            batch = ppo.Batch(obs=nets.update_inputs(self.cfg.ppo.policy, traj.obs), first=traj.first,
                              actions=traj.action, logp=traj.logp, advantages=adv, ret_ext=ret_ext, ret_int=ret_int,
                              valid=traj.valid, carry=c["start_carry"],
                              **({"v_ext": traj.v_ext, "v_int": traj.v_int} if p.clip_vloss else {}),
                              **({"extra": (c["x"], c["phi"])} if self.joint else {}))
            return {**c, "batch": batch}

        def ppo_epochs(c):
            agent = c["agent"]
            if self.joint:
                both = {"policy": agent.policy, "extra": c["cstate"].params}
                both, opt, aux, fwd = ppo.joint_update(both, agent.policy_opt, c["batch"], c["keys"][2],
                                                       self.policy.apply, self.policy_opt, p, cur.intrinsic,
                                                       self._joint_predictor_loss)
                return {**c, "policy": both["policy"], "policy_opt": opt, "ppo_aux": aux,
                        "cstate": c["cstate"].replace(params=both["extra"]), "joint_loss": fwd}
            params, opt, aux = ppo.update(agent.policy, agent.policy_opt, c["batch"], c["keys"][2], self.policy.apply,
                                          self.policy_opt, p, cur.intrinsic)
            return {**c, "policy": params, "policy_opt": opt, "ppo_aux": aux}

        def curiosity_update(c):
            scored, aux = c["scored"], c["ppo_aux"]
            if self.joint:  # the predictor has trained in the PPO epochs
                cstate, cmetrics = c["cstate"], {"predictor_loss": c["joint_loss"]}
            else:
                cstate, cmetrics = cur.learn(c["cstate"], c["x"], c["phi"], scored, c["keys"][3])
            obs_rms = cur.update_obs_stats(c["agent"].obs_rms, c["next_obs"])
            metrics = Metrics.make(
                **episode_metrics(c["traj"], scored, cur.intrinsic),
                policy_loss=aux.policy_loss,
                value_loss_ext=aux.value_loss_ext,
                entropy=aux.entropy,
                approx_kl=aux.approx_kl,
                clip_frac=aux.clip_frac,
                **({"value_loss_int": aux.value_loss_int} if cur.intrinsic else {}),
                **cmetrics,
                **cur.summary(cstate, scored),
            )
            agent = c["agent"].replace(policy=c["policy"], policy_opt=c["policy_opt"], curiosity=cstate,
                                       obs_rms=obs_rms, rew_filter=c["rew_filter"], rng=c["keys"][0])
            return {**c, "agent": agent, "metrics": metrics}

        return (("target features", target_features), ("score", score), ("advantages", gae),
                ("ppo epochs", ppo_epochs), ("curiosity update", curiosity_update))

    def _joint_predictor_loss(self, params, extra, key):
        """`rnd.joint_optimizer`'s predictor loss on one PPO minibatch's samples (`extra` = their RND
        inputs x and target features phi, leaves [T', B, ...]): `rnd.masked_loss`, CleanRL's."""
        x, phi = (a.reshape((-1,) + a.shape[2:]) for a in extra)
        return rnd.masked_loss(phi, self.curiosity.spec.apply(params, x), key, self.cfg.rnd.sample_share)

    def _iteration(self, state: TrainState) -> tuple[TrainState, Metrics]:
        agent, env, handle, traj, start_carry = self.rollout(state)
        last_obs, last_first = self.per_seed(env.obs), self.per_seed(env.first)
        it = jnp.broadcast_to(state.iteration, (self.S,))
        agent, metrics = self.over_seeds(self._learn)(agent, traj, start_carry, last_obs, last_first, it)
        return TrainState(agent=agent, env=env, handle=handle, iteration=state.iteration + 1), metrics

    def _train_call(self, state: TrainState) -> tuple[TrainState, Metrics]:
        def body(state, _):
            return self._iteration(state)

        state, metrics = jax.lax.scan(body, state, None, length=self.cfg.iters_per_call)
        return state, metrics.reduce(axis=0)

    # ---- host API -----------------------------------------------------------------------------

    def step(self, state: TrainState) -> tuple[TrainState, Metrics]:
        """Run `iters_per_call` iterations in one jitted call (the state is donated: do not reuse
        the argument); returns the new state and the call's per-seed metrics ([S] numpy)."""
        state, metrics = self._step(state)
        return state, jax.device_get(metrics)

    def abstract_state(self) -> TrainState:
        """The train state's shapes and dtypes (`jax.ShapeDtypeStruct` leaves) after one host reset of
        the envs, with no program run: what `lower` traces the train call on."""
        handle, env = self.pool.reset()
        agent = jax.eval_shape(self.over_seeds(self._init_agent), self.seed_keys(), self.per_seed(env.obs))
        spec = lambda x: jax.ShapeDtypeStruct(jnp.shape(x), jnp.result_type(x))  # noqa: E731
        return TrainState(agent=agent, env=jax.tree.map(spec, env), handle=jax.tree.map(spec, handle),
                          iteration=jax.ShapeDtypeStruct((), jnp.int32))

    def lower(self, platform: str = "cuda") -> Any:
        """`step`'s program (the jitted train call) lowered for `platform` ("cuda", "cpu", ...) on any
        machine, a CPU-only one included: traced on `abstract_state()`, nothing compiled or run. The
        backend branches (the nets' convolutions, envpool's step) take the side of the backend the
        trainer was built under (`backend.seen_as`; `gpu_program.lower_train_call` builds it so)."""
        return self._step.trace(self.abstract_state()).lower(lowering_platforms=(platform,))

    def restart_envs(self, state: TrainState) -> TrainState:
        """Fresh envs (envpool's state cannot be saved): reset the pool and the policy's carry."""
        handle, env = self._reset_after(state.handle)
        agent = state.agent.replace(carry=jax.tree.map(jnp.zeros_like, state.agent.carry))
        return on_device(state.replace(env=env, handle=handle, agent=agent))

    def _reset_after(self, handle: Any) -> tuple[Any, EnvCarry]:
        """Reset the pool once the program that returned `handle` has run (`wait_for_envs`)."""
        wait_for_envs(handle)
        return self.pool.reset()

    def checkpoint_tree(self, state: TrainState) -> dict:
        """What this trainer's checkpoints hold (`checkpoint_tree`): the env handle too where the pool's
        state can be saved."""
        return checkpoint_tree(state, self.pool.state_savable)

    def checkpoint_layouts(self, state: TrainState) -> list[dict]:
        """The trees a checkpoint of this trainer's config may hold, the one it writes first: where
        the pool's state can be saved, also the tree of checkpoints written before it was."""
        return [self.checkpoint_tree(state)] + ([checkpoint_tree(state)] if self.pool.state_savable else [])

    def restore(self, state: TrainState, saved: dict, fresh_envs: bool = False) -> TrainState:
        """`state` with a checkpoint's tree in it. Where the tree holds the env handle (and not
        `fresh_envs`) the envs go on exactly where the checkpoint left them: handle, env carry and
        policy carry; otherwise they restart from fresh resets (`restart_envs`)."""
        state = state.replace(agent=saved["agent"], iteration=saved["iteration"])
        if "handle" in saved and not fresh_envs:
            return on_device(state.replace(env=saved["env"], handle=saved["handle"]))
        return self.restart_envs(state)  # committed there

    def non_finite(self, metrics: Metrics) -> list[str]:
        """Names of the method's losses that are NaN or infinite for some seed."""
        return [k for k in self.curiosity.loss_keys if not np.all(np.isfinite(metrics[k]))]

    def close(self) -> None:
        try:
            self.pool.close()
        except Exception:  # noqa: BLE001 - closing is best effort
            pass


def on_device(state: TrainState) -> TrainState:
    """`state` committed to the default device. `init`, `restart_envs` and `restore` all return
    their state so, whether its arrays came from a jitted init, a pool's reset or a checkpoint: the
    train call then sees one argument sharding in a fresh run, after a phase switch's restart and
    after a resume, and so is one program (a committed and an uncommitted state lower to two, and a
    state mixing both to a third); a resumed run's program is the fresh run's, so a compilation
    cache serves it. On the device the arrays are already on, nothing is copied."""
    return jax.device_put(state, jax.devices()[0])


def wait_for_envs(handle: Any) -> None:
    """Block until the program that returned `handle` has run. JAX dispatches a program without
    waiting for it, and envpool's envs live outside XLA: a host reset or close while a program still
    steps them would land in the middle of its steps. (A handle already donated to a later call has
    nothing left to wait for.)"""
    jax.block_until_ready([x for x in jax.tree.leaves(handle) if not (isinstance(x, jax.Array) and x.is_deleted())])


def make_train(cfg: TrainConfig) -> Trainer:
    """Validate `cfg` (before anything compiles) and build its trainer."""
    cfg.validate()
    envs.check(cfg.env)
    return Trainer(cfg)


__all__ = ["Agent", "Metrics", "TrainState", "Trainer", "Transition", "checkpoint_tree", "episode_metrics",
           "make_train", "on_device", "wait_for_envs"]
