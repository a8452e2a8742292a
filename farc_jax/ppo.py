"""PPO pieces as pure functions: GAE (a reverse `lax.scan`) and the two-stream advantage PPO sees
(`advantages`), the clipped loss with two value heads, and the epoch x minibatch update
(`lax.scan` over both, whole envs per minibatch so that the recurrent policy replays each env's
rollout from its stored initial state)."""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import optax

from .config import PPOConfig


def gae(
    rewards: jax.Array, values: jax.Array, last_value: jax.Array, dones: jax.Array, gamma: float, lam: float,
    terminals: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array]:
    """Generalized advantage estimation over the time axis of [T, N] arrays.

    `dones[t]` ends the episode after step t: the advantage of step t takes nothing from step t + 1
    on. `terminals[t]` (default: `dones`) says whether the value of the next observation is 0: at a
    time limit (done, not terminal) step t bootstraps from `values[t + 1]`, the value of the final
    observation (envpool returns it at the done step; the step after is the reset step). `last_value`
    [N] is the value of the observation after the rollout. Returns (advantages, returns =
    advantages + values).
    """
    next_values = jnp.concatenate([values[1:], last_value[None]], axis=0)
    not_done = 1.0 - dones.astype(jnp.float32)
    not_terminal = not_done if terminals is None else 1.0 - terminals.astype(jnp.float32)
    deltas = rewards + gamma * next_values * not_terminal - values

    def step(carry, x):
        delta, nd = x
        carry = delta + gamma * lam * nd * carry
        return carry, carry

    _, adv = jax.lax.scan(step, jnp.zeros_like(last_value), (deltas, not_done), reverse=True)
    return adv, adv + values


def advantages(p: PPOConfig, traj, reward_int: jax.Array, last_v_ext: jax.Array, last_v_int: jax.Array,
               use_int: bool) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Two-stream GAE of one seed's [T, N] rollout `traj` (a `trainer.Transition`: `reward`,
    `v_ext`, `v_int`, `done`, `terminated`): (combined advantage, extrinsic return, intrinsic
    return). The extrinsic stream is cut at every `done`; the intrinsic stream too when
    `p.int_episodic`, else it runs on through episode ends (RND's non-episodic intrinsic return).
    A cut at a time limit bootstraps from the final observation's value when
    `p.bootstrap_truncation` (`terminated` steps do not). The advantage PPO sees is
    `ext_adv_coef * A_ext + int_adv_coef * A_int` (A_int only when the method has an intrinsic
    reward)."""
    terminals = traj.terminated if p.bootstrap_truncation else traj.done
    adv_ext, ret_ext = gae(traj.reward, traj.v_ext, last_v_ext, traj.done, p.gamma_ext, p.gae_lambda, terminals)
    if p.int_episodic:
        adv_int, ret_int = gae(reward_int, traj.v_int, last_v_int, traj.done, p.gamma_int, p.gae_lambda, terminals)
    else:
        never = jnp.zeros_like(traj.done)
        adv_int, ret_int = gae(reward_int, traj.v_int, last_v_int, never, p.gamma_int, p.gae_lambda)
    adv = p.ext_adv_coef * adv_ext + (p.int_adv_coef * adv_int if use_int else 0.0)
    return adv, ret_ext, ret_int


class Batch(NamedTuple):
    """One rollout laid out for the update: leading axes [T, N] (carry: [N, ...])."""

    obs: Any  # [T, N, ...] observations, or what `nets.update_inputs` made of them (a pytree)
    first: jax.Array
    actions: jax.Array
    logp: jax.Array
    advantages: jax.Array
    ret_ext: jax.Array
    ret_int: jax.Array
    valid: jax.Array
    carry: Any
    v_ext: Any = None  # [T, N] the rollout's values: the reference of `clip_vloss` (None without it)
    v_int: Any = None
    extra: Any = None  # a pytree of [T, N, ...] leaves that `joint_update`'s extra loss reads (None: none)


class LossAux(NamedTuple):
    policy_loss: jax.Array
    value_loss_ext: jax.Array
    value_loss_int: jax.Array
    entropy: jax.Array
    approx_kl: jax.Array
    clip_frac: jax.Array


def _wmean(x: jax.Array, w: jax.Array) -> jax.Array:
    return jnp.sum(x * w) / jnp.maximum(jnp.sum(w), 1.0)


def loss_terms(
    logits: jax.Array,
    v_ext: jax.Array,
    v_int: jax.Array,
    actions: jax.Array,
    logp_old: jax.Array,
    advantages: jax.Array,
    ret_ext: jax.Array,
    ret_int: jax.Array,
    valid: jax.Array,
    cfg: PPOConfig,
    use_int: bool,
    v_old_ext: jax.Array | None = None,
    v_old_int: jax.Array | None = None,
) -> tuple[jax.Array, LossAux]:
    """Clipped PPO loss = policy + vf_coef * (ext + int value losses) - ent_coef * entropy.

    Advantages are normalized over the valid samples of the minibatch when `cfg.norm_adv`. Policy
    loss, entropy, KL and clip fraction average over `valid` samples (envpool's reset steps, whose
    action had no effect, are left out). With `cfg.bootstrap_truncation` the extrinsic value loss
    leaves them out too (a reset step's observation is the final one of an episode, whose value a
    time limit bootstraps from; its target would be the next episode's start), and so does the
    intrinsic one when `cfg.int_episodic`; otherwise the value losses average over all samples (the
    behaviour before the option). Value losses are 0.5 * squared error, unclipped (as RND), or with
    `cfg.clip_vloss` 0.5 * the larger of the squared errors of the new value and of the old value
    (`v_old_*`, the rollout's) moved by at most `clip_eps` toward it (CleanRL's); the intrinsic head
    is clipped so only when `cfg.clip_vloss_int` too (CleanRL's RND clips the extrinsic head alone).
    """
    w = valid.astype(jnp.float32)
    if cfg.norm_adv:
        mean = _wmean(advantages, w)
        std = jnp.sqrt(_wmean(jnp.square(advantages - mean), w))
        advantages = (advantages - mean) / (std + 1e-8)
    logp_all = jax.nn.log_softmax(logits)
    logp = jnp.take_along_axis(logp_all, actions[..., None].astype(jnp.int32), axis=-1)[..., 0]
    log_ratio = logp - logp_old
    ratio = jnp.exp(log_ratio)
    pg = jnp.maximum(-advantages * ratio, -advantages * jnp.clip(ratio, 1.0 - cfg.clip_eps, 1.0 + cfg.clip_eps))
    policy_loss = _wmean(pg, w)
    entropy = _wmean(-jnp.sum(jnp.exp(logp_all) * logp_all, axis=-1), w)
    w_ext = w if cfg.bootstrap_truncation else jnp.ones_like(w)
    w_int = w_ext if cfg.int_episodic else jnp.ones_like(w)
    v_loss_ext = 0.5 * _wmean(_value_error(v_ext, ret_ext, v_old_ext, cfg), w_ext)
    int_cfg = cfg if cfg.clip_vloss_int else dataclasses.replace(cfg, clip_vloss=False)
    v_loss_int = 0.5 * _wmean(_value_error(v_int, ret_int, v_old_int, int_cfg), w_int) if use_int else jnp.zeros(())
    loss = policy_loss + cfg.vf_coef * (v_loss_ext + v_loss_int) - cfg.ent_coef * entropy
    approx_kl = _wmean((ratio - 1.0) - log_ratio, w)
    clip_frac = _wmean((jnp.abs(ratio - 1.0) > cfg.clip_eps).astype(jnp.float32), w)
    return loss, LossAux(policy_loss, v_loss_ext, v_loss_int, entropy, approx_kl, clip_frac)


def _value_error(v: jax.Array, ret: jax.Array, v_old: jax.Array | None, cfg: PPOConfig) -> jax.Array:
    """The squared error of a value head; with `cfg.clip_vloss`, the larger of the unclipped one and
    that of the old value moved toward the new by at most `clip_eps`."""
    err = jnp.square(v - ret)
    if not cfg.clip_vloss:
        return err
    if v_old is None:
        raise ValueError("clip_vloss needs the rollout's values (v_old_ext, v_old_int).")
    clipped = v_old + jnp.clip(v - v_old, -cfg.clip_eps, cfg.clip_eps)
    return jnp.maximum(err, jnp.square(clipped - ret))


def lr_schedule(lr: float, updates_per_iteration: int, anneal_iterations: float) -> Callable[[jax.Array], jax.Array]:
    """The learning rate at optimizer update `count`: `lr * (1 - i / anneal_iterations)` in iteration
    i = count // updates_per_iteration (constant within an iteration, as CleanRL's `anneal_lr`), never
    below 0."""

    def schedule(count):
        i = (count // updates_per_iteration).astype(jnp.float32)
        return lr * jnp.maximum(0.0, 1.0 - i / anneal_iterations)

    return schedule


def make_optimizer(lr: float | Callable, max_grad_norm: float) -> optax.GradientTransformation:
    """Adam (eps 1e-5) at a constant rate or a schedule (`lr_schedule`), after a global-norm clip
    when `max_grad_norm` > 0."""
    adam = optax.adam(lr, eps=1e-5)
    return optax.chain(optax.clip_by_global_norm(max_grad_norm), adam) if max_grad_norm > 0 else adam


def policy_optimizer(p: PPOConfig, frames_per_iteration: int) -> optax.GradientTransformation:
    """The policy's optimizer of a run: constant rate, or annealed over `p.lr_anneal_frames` frames
    (`frames_per_iteration`: one iteration's frames over all envs of a seed)."""
    if p.lr_anneal_frames <= 0:
        return make_optimizer(p.lr, p.max_grad_norm)
    iterations = max(1, p.lr_anneal_frames // frames_per_iteration)  # CleanRL: total_timesteps // batch_size
    schedule = lr_schedule(p.lr, p.num_epochs * p.num_minibatches, iterations)
    return make_optimizer(schedule, p.max_grad_norm)


def samples_batch(b: Batch) -> Batch:
    """A [T, N] rollout as one step of T * N samples ([1, T * N]; sample t * N + n is env n's step t),
    for minibatches drawn across time and envs (`ppo.minibatch` samples, feed-forward policies: the
    carry is tiled, unused)."""
    t, n = b.actions.shape[:2]

    def flat(a):
        return a.reshape((1, t * n) + a.shape[2:])

    timed = {k: jax.tree.map(flat, v) for k, v in b._asdict().items() if k != "carry"}
    return Batch(**timed, carry=jax.tree.map(lambda c: jnp.tile(c, (t,) + (1,) * (c.ndim - 1)), b.carry))


def update(
    params: Any,
    opt_state: Any,
    batch: Batch,
    key: jax.Array,
    apply_fn: Callable,
    optimizer: optax.GradientTransformation,
    cfg: PPOConfig,
    use_int: bool,
) -> tuple[Any, Any, LossAux]:
    """`cfg.num_epochs` epochs of `cfg.num_minibatches` minibatches of whole envs, or of samples
    drawn across time and envs (`cfg.minibatch` samples).

    `apply_fn(params, carry, obs [T, B, ...], first [T, B]) -> (carry, logits, v_ext, v_int)`.
    Returns the new params and optimizer state and the loss terms averaged over all minibatches.
    """
    params, opt_state, aux, _ = _update(params, opt_state, batch, key, apply_fn, optimizer, cfg, use_int, None)
    return params, opt_state, aux


def joint_update(
    params: dict,
    opt_state: Any,
    batch: Batch,
    key: jax.Array,
    apply_fn: Callable,
    optimizer: optax.GradientTransformation,
    cfg: PPOConfig,
    use_int: bool,
    extra_loss: Callable[[Any, Any, jax.Array], jax.Array],
) -> tuple[dict, Any, LossAux, jax.Array]:
    """`update` with a second loss in every minibatch, minimized by the same optimizer steps (CleanRL's
    RND: `loss = ppo loss + forward loss`, one Adam, one gradient clip over both nets).

    `params` is {"policy": the policy's, "extra": the extra loss's}; `opt_state` is `optimizer`'s state
    of that dict (so a global-norm clip in `optimizer` clips both nets' gradients together).
    `extra_loss(extra params, the minibatch's rows of batch.extra, key) -> scalar`: `batch.extra`'s
    leaves are [T, N, ...] and arrive laid out as the minibatch's other fields ([T, B, ...] for whole
    envs, [1, B, ...] for samples); each minibatch has a key of its own. The minibatches and their
    order are `update`'s for the same `key`. Returns (params, optimizer state, the PPO loss terms
    averaged over all minibatches, the extra loss averaged over them)."""
    return _update(params, opt_state, batch, key, apply_fn, optimizer, cfg, use_int, extra_loss)


def _update(params, opt_state, batch: Batch, key, apply_fn, optimizer, cfg: PPOConfig, use_int: bool, extra_loss):
    if cfg.minibatch == "samples":
        batch = samples_batch(batch)
    num_envs = batch.actions.shape[1]
    mb = num_envs // cfg.num_minibatches

    def ppo_loss(p, b: Batch):
        _, logits, v_ext, v_int = apply_fn(p, b.carry, b.obs, b.first)
        return loss_terms(
            logits, v_ext, v_int, b.actions, b.logp, b.advantages, b.ret_ext, b.ret_int, b.valid, cfg, use_int,
            b.v_ext, b.v_int,
        )

    def joint_loss(p, b: Batch, k):
        loss, aux = ppo_loss(p["policy"], b)
        extra = extra_loss(p["extra"], b.extra, k)
        return loss + extra, (aux, extra)

    grad_fn = jax.value_and_grad(ppo_loss if extra_loss is None else joint_loss, has_aux=True)

    def take(b: Batch, idx: jax.Array) -> Batch:
        timed = {k: jax.tree.map(lambda a: jnp.take(a, idx, axis=1), v) for k, v in b._asdict().items() if k != "carry"}
        return Batch(**timed, carry=jax.tree.map(lambda c: jnp.take(c, idx, axis=0), b.carry))

    def minibatch(carry, inp):
        p, o = carry
        if extra_loss is None:
            (_, aux), grads = grad_fn(p, take(batch, inp))
        else:
            idx, k = inp
            (_, aux), grads = grad_fn(p, take(batch, idx), k)
        updates, o = optimizer.update(grads, o, p)
        return (optax.apply_updates(p, updates), o), aux

    def epoch(carry, k):
        perm = jax.random.permutation(k, num_envs).reshape(cfg.num_minibatches, mb)
        if extra_loss is None:
            return jax.lax.scan(minibatch, carry, perm)
        # The extra loss's keys come from a fold of the epoch's key: the permutation is `update`'s.
        return jax.lax.scan(minibatch, carry, (perm, jax.random.split(jax.random.fold_in(k, 1), cfg.num_minibatches)))

    (params, opt_state), aux = jax.lax.scan(epoch, (params, opt_state), jax.random.split(key, cfg.num_epochs))
    if extra_loss is None:
        return params, opt_state, jax.tree.map(jnp.mean, aux), None
    aux, extra = aux
    return params, opt_state, jax.tree.map(jnp.mean, aux), jnp.mean(extra)


__all__ = ["Batch", "LossAux", "advantages", "gae", "joint_update", "loss_terms", "lr_schedule", "make_optimizer",
           "policy_optimizer", "samples_batch", "update"]
