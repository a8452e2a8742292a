"""The long-term memory (LTM) of curiosity modules as one pytree with a leading slot axis.

Every FARCuriosity module is an RND predictor with its own optimizer state and statistics. The LTM
stacks `capacity` of them: each leaf of `LTM` (except the scalar `clock`) has the slot axis first.
The operations here are pure and branchless, so the LTM lives on the accelerator inside jit:

* `gather` / `scatter`: the N modules that N envs use, as `[N, ...]` copies (duplicates allowed).
* `allocate_lru`: slots for several simultaneous fragmentations, least recently used first.
* `fresh_modules`: fresh random predictor, optimizer state and statistics in chosen slots
  (`fresh_copies` draws the modules).
* `best_key`: best cosine similarity between features and the valid stored keys.

A `ModuleSpec` makes all of this generic over the predictor (tiny MLPs in tests, RND's conv
predictor on Atari). See docs/far.md for the contract.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import jax
import jax.numpy as jnp
import optax
from flax import struct

from . import nets
from .stats import RunningMeanStd

Params = Any
_HIGHEST = jax.lax.Precision.HIGHEST
_NEVER = -1


@dataclass(frozen=True)
class ModuleSpec:
    """What one curiosity module is: how to make it, run it and train it, and how it is stored."""

    init: Callable[[jax.Array], Params]
    """PRNG key -> fresh predictor params of one module."""
    apply: Callable[[Params, jax.Array], jax.Array]
    """(params, inputs [B, ...]) -> predicted features [B, D]."""
    optimizer: optax.GradientTransformation
    """Optimizer of every module (its state is stored per slot)."""
    storage_dtype: str = "float32"
    """Dtype of the floating params/optimizer leaves in the LTM ("float32" or "bfloat16")."""
    stochastic_rounding: bool = True
    """Round to bfloat16 storage stochastically (unbiased); False rounds to nearest."""

    @property
    def dtype(self):
        return jnp.dtype(self.storage_dtype)

    @property
    def array_dtype(self):
        """Dtype of the LTM arrays that hold the floating leaves. bfloat16 values are kept as their
        uint16 bit patterns: XLA:CPU has no native bfloat16 scatter and rewrites one into a float32
        pass over the WHOLE [C, ...] array (0.45 s per 200 M values here), so a bfloat16 LTM cost time
        in proportion to its capacity on every module update; an integer scatter updates in place."""
        return jnp.dtype(jnp.uint16) if self.dtype == jnp.bfloat16 else self.dtype


def mlp_spec(obs_dim: int, hidden: int, features: int, lr: float, storage_dtype: str = "float32") -> ModuleSpec:
    """Two-layer ReLU MLP predictor (nets.MLPPredictor) trained with Adam."""
    model = nets.MLPPredictor(hidden=hidden, features=features)
    dummy = jnp.zeros((1, obs_dim), jnp.float32)
    return ModuleSpec(
        init=lambda k: model.init(k, dummy),
        apply=model.apply,
        optimizer=optax.adam(lr),
        storage_dtype=storage_dtype,
    )


def atari_spec(
    channels: tuple[int, ...] = (32, 64, 64),
    width: int = 512,
    lr: float = 1e-4,
    max_grad_norm: float = 0.0,
    storage_dtype: str = "float32",
) -> ModuleSpec:
    """RND's conv predictor (nets.AtariPredictor) on [B, 84, 84, 1] inputs, Adam with optional clipping."""
    model = nets.AtariPredictor(channels=tuple(channels), width=width)
    return _predictor_spec(model, (84, 84, 1), lr, max_grad_norm, storage_dtype)


def _predictor_spec(model, input_shape: tuple[int, ...], lr: float, max_grad_norm: float, storage_dtype: str) -> ModuleSpec:
    """A module of `model` on [B, *input_shape] inputs, trained with Adam after an optional
    gradient-norm clip."""
    dummy = jnp.zeros((1,) + input_shape, jnp.float32)
    opt = optax.adam(lr)
    if max_grad_norm > 0:
        opt = optax.chain(optax.clip_by_global_norm(max_grad_norm), opt)
    return ModuleSpec(init=lambda k: model.init(k, dummy), apply=model.apply, optimizer=opt, storage_dtype=storage_dtype)


def grid_spec(width: int = 64, lr: float = 1e-4, max_grad_norm: float = 0.0, storage_dtype: str = "float32") -> ModuleSpec:
    """RND's predictor on MiniGrid (nets.GridPredictor) on [B, 980] one-hot views, Adam with optional
    clipping."""
    return _predictor_spec(nets.GridPredictor(width=width), (nets.GRID_INPUT,), lr, max_grad_norm, storage_dtype)


def minatar_spec(obs_shape: tuple[int, ...], channels: int = 16, width: int = 128, lr: float = 1e-4,
                 max_grad_norm: float = 0.0, storage_dtype: str = "float32") -> ModuleSpec:
    """RND's predictor on MinAtar (nets.MinAtarPredictor: one 3x3 conv of `channels`, three dense
    layers of `width`) on [B, *obs_shape] views, Adam with optional clipping."""
    model = nets.MinAtarPredictor(channels=channels, width=width)
    return _predictor_spec(model, tuple(obs_shape), lr, max_grad_norm, storage_dtype)


@struct.dataclass
class LTM:
    params: Params
    """Predictor params; every leaf [C, ...] in the spec's storage dtype (bfloat16 as uint16 bit
    patterns, `ModuleSpec.array_dtype`; read modules with `gather`)."""
    opt_state: Any
    """Optimizer state of every module; every leaf [C, ...]."""
    count: jax.Array
    """[C] surprisal samples seen by each module since it was made (pooled over envs)."""
    mean: jax.Array
    """[C] running mean of each module's surprisal."""
    m2: jax.Array
    """[C] running sum of squared deviations of the surprisal (std = sqrt(m2 / count))."""
    rew: RunningMeanStd
    """Reward-normalization statistics of each module (leaves [C])."""
    key: jax.Array
    """[C, F] unit-norm phi feature of each module's entry observation."""
    key_valid: jax.Array
    """[C] the key may be matched (recall, cosine skip)."""
    centroid: jax.Array
    """[C, F] running mean of the unit phi of the observations each module owns since its key was
    set (`far.FARConfig.key_mode` centroid: its unit vector is the key; unused by entry keys)."""
    key_count: jax.Array
    """[C] observations merged into `centroid`."""
    last_used: jax.Array
    """[C] int32 clock of the last step an env used the slot; -1 = never used."""
    parent: jax.Array
    """[C] int32 slot the module was fragmented from; -1 = none."""
    created: jax.Array
    """[C] int32 clock at which the module was made; -1 = never."""
    live: jax.Array
    """[C] the slot holds a module."""
    clock: jax.Array
    """[] int32 decision steps taken so far (stamps for LRU)."""

    @property
    def capacity(self) -> int:
        return self.count.shape[0]


def _stack_empty(template: Any, capacity: int, dtype) -> Any:
    def empty(x):
        x = jnp.asarray(x)
        dt = dtype if jnp.issubdtype(x.dtype, jnp.floating) else x.dtype
        return jnp.zeros((capacity,) + x.shape, dt)

    return jax.tree.map(empty, template)


def _to_storage(spec: ModuleSpec, tree: Any, slots: jax.Array | None, rng: jax.Array | None) -> Any:
    """Cast floating leaves [N, ...] to the storage dtype, as `spec.array_dtype` arrays.

    bfloat16 storage rounds stochastically (unbiased, so small optimizer updates are not lost) with
    random bits drawn per (rng, slot): copies of one slot round identically. The rounded values are
    returned as their uint16 bit patterns (see `ModuleSpec.array_dtype`).
    """
    dt = spec.dtype
    if dt == jnp.float32:
        return jax.tree.map(lambda x: x.astype(x.dtype if not jnp.issubdtype(x.dtype, jnp.floating) else dt), tree)
    leaves, treedef = jax.tree.flatten(tree)
    out = []
    for i, x in enumerate(leaves):
        if not jnp.issubdtype(x.dtype, jnp.floating):
            out.append(x)
            continue
        if rng is None or dt != jnp.bfloat16 or not spec.stochastic_rounding:
            y = x.astype(dt)
        else:
            keys = jax.vmap(lambda s: jax.random.fold_in(jax.random.fold_in(rng, i), s))(slots)
            y = jax.vmap(_stochastic_round_bf16)(keys, x.astype(jnp.float32))
        out.append(jax.lax.bitcast_convert_type(y, jnp.uint16) if dt == jnp.bfloat16 else y)
    return jax.tree.unflatten(treedef, out)


def _stochastic_round_bf16(key: jax.Array, x: jax.Array) -> jax.Array:
    """float32 -> bfloat16, rounding up with probability equal to the dropped fraction.

    The 16 noise bits per element come from a murmur3-style integer hash of the element index seeded
    from `key` (a few integer ops per element; a threefry draw per element is several times slower
    on CPU).
    """
    seed = jax.random.bits(key, (), jnp.uint32)
    h = jax.lax.iota(jnp.uint32, x.size).reshape(x.shape) * jnp.uint32(0x9E3779B1) + seed
    h = h ^ (h >> 16)
    h = h * jnp.uint32(0x85EBCA6B)
    h = h ^ (h >> 13)
    h = h * jnp.uint32(0xC2B2AE35)
    h = h ^ (h >> 16)
    bits = jax.lax.bitcast_convert_type(x, jnp.uint32)
    rounded = (bits + (h & jnp.uint32(0xFFFF))) & jnp.uint32(0xFFFF0000)
    y = jax.lax.bitcast_convert_type(rounded, jnp.float32)
    y = jnp.where(jnp.isfinite(x), y, x)
    return y.astype(jnp.bfloat16)


def _to_compute(spec: ModuleSpec, tree: Any) -> Any:
    """Stored leaves -> float32 (bfloat16 bit patterns, uint16 arrays, are read back as bfloat16)."""

    def f(x):
        if spec.dtype == jnp.bfloat16 and x.dtype == jnp.uint16:
            x = jax.lax.bitcast_convert_type(x, jnp.bfloat16)
        return x.astype(jnp.float32) if jnp.issubdtype(x.dtype, jnp.floating) else x

    return jax.tree.map(f, tree)


def init(
    spec: ModuleSpec,
    rng: jax.Array,
    capacity: int,
    feature_dim: int,
    initial_key: jax.Array | None = None,
) -> LTM:
    """An LTM with one live module in slot 0 (fresh params, optimizer state, statistics).

    `initial_key` ([F], any norm) becomes slot 0's key when given, so recall can return to it.
    The other slots hold zeros and are marked never used.
    """
    if capacity < 1:
        raise ValueError(f"LTM capacity must be at least 1, got {capacity}.")
    params0 = spec.init(rng)
    opt0 = spec.optimizer.init(params0)
    params = _stack_empty(params0, capacity, spec.array_dtype)
    opt_state = _stack_empty(opt0, capacity, spec.array_dtype)
    zeros = jnp.zeros((capacity,), jnp.float32)
    never = jnp.full((capacity,), _NEVER, jnp.int32)
    ltm = LTM(
        params=params,
        opt_state=opt_state,
        count=zeros,
        mean=zeros,
        m2=zeros,
        rew=RunningMeanStd(mean=zeros, var=jnp.ones((capacity,), jnp.float32), count=jnp.full((capacity,), 1e-4, jnp.float32)),
        key=jnp.zeros((capacity, feature_dim), jnp.float32),
        key_valid=jnp.zeros((capacity,), bool),
        centroid=jnp.zeros((capacity, feature_dim), jnp.float32),
        key_count=zeros,
        last_used=never.at[0].set(0),
        parent=never,
        created=never.at[0].set(0),
        live=jnp.zeros((capacity,), bool).at[0].set(True),
        clock=jnp.asarray(0, jnp.int32),
    )
    slot0 = jnp.zeros((1,), jnp.int32)
    ltm = scatter(spec, ltm, slot0, jax.tree.map(lambda x: x[None], params0), jax.tree.map(lambda x: jnp.asarray(x)[None], opt0))
    if initial_key is not None:
        ltm = set_key(ltm, 0, initial_key)
    return ltm


def set_key(ltm: LTM, slot: int | jax.Array, feature: jax.Array) -> LTM:
    """Store `unit(feature)` ([F], any norm) as the key of `slot` and mark it valid; the slot's
    centroid restarts there with no observations merged."""
    u = unit(jnp.asarray(feature, jnp.float32))
    return ltm.replace(key=ltm.key.at[slot].set(u), key_valid=ltm.key_valid.at[slot].set(True),
                       centroid=ltm.centroid.at[slot].set(u), key_count=ltm.key_count.at[slot].set(0.0))


def merge_centroids(ltm: LTM, owner: jax.Array, feats: jax.Array) -> LTM:
    """Merge observations into the centroids of the modules that own them and make each updated
    centroid's unit vector its module's key: owner [...] int32 slots (out of range: merged nowhere),
    feats [..., F] their phi (any norm; the unit vectors are averaged). centroid <- (count x centroid
    + sum of the new unit vectors) / (count + new), count += new; slots with no new observation are
    left as they are."""
    u = unit(feats.astype(jnp.float32)).reshape(-1, feats.shape[-1])
    idx = owner.reshape(-1).astype(jnp.int32)
    sums = jnp.zeros_like(ltm.centroid).at[idx].add(u, mode="drop")
    n = jnp.zeros_like(ltm.key_count).at[idx].add(1.0, mode="drop")
    tot = ltm.key_count + n
    got = n > 0
    centroid = jnp.where(got[:, None], (ltm.key_count[:, None] * ltm.centroid + sums) / jnp.maximum(tot, 1.0)[:, None],
                         ltm.centroid)
    key = jnp.where(got[:, None], unit(centroid), ltm.key)
    return ltm.replace(centroid=centroid, key_count=tot, key=key)


def unit(x: jax.Array) -> jax.Array:
    """Scale vectors (last axis) to unit norm; zero vectors stay zero."""
    norm = jnp.sqrt(jnp.sum(jnp.square(x), axis=-1, keepdims=True))
    return x / jnp.maximum(norm, 1e-12)


def gather(spec: ModuleSpec, ltm: LTM, slots: jax.Array) -> tuple[Params, Any]:
    """The modules at `slots` [N] as float32 copies with leaves [N, ...]."""
    take = lambda x: x[slots]  # noqa: E731
    return _to_compute(spec, jax.tree.map(take, ltm.params)), _to_compute(spec, jax.tree.map(take, ltm.opt_state))


def scatter(
    spec: ModuleSpec, ltm: LTM, slots: jax.Array, params: Params, opt_state: Any, rng: jax.Array | None = None
) -> LTM:
    """Write copies [N, ...] back to `slots` [N]; copies of one slot must be identical.

    Out-of-range slots (e.g. `capacity`) are dropped.
    """
    params = _to_storage(spec, params, slots, rng)
    opt_state = _to_storage(spec, opt_state, slots, rng)
    put = lambda dst, src: dst.at[slots].set(src.astype(dst.dtype), mode="drop")  # noqa: E731
    return ltm.replace(params=jax.tree.map(put, ltm.params, params), opt_state=jax.tree.map(put, ltm.opt_state, opt_state))


def after_reads(ltm: LTM, params: Params) -> LTM:
    """`ltm`, unchanged, made to depend on `params` [N, ...] gathered from it: they are written to no
    slot (index `capacity`, dropped). XLA updates the LTM in place only after the reads it can order
    first; a gather whose result reaches the later update by no data path (a rescoring's, which
    flows into rewards) made it keep a copy of every module's params instead (1.8 GB per iteration
    at 800 small Atari modules, docs/perf.md)."""
    n = jax.tree.leaves(params)[0].shape[0]
    nowhere = jnp.full((n,), ltm.capacity, jnp.int32)
    put = lambda dst, src: dst.at[nowhere].set(src.astype(dst.dtype), mode="drop")  # noqa: E731
    return ltm.replace(params=jax.tree.map(put, ltm.params, params))


def allocate_lru(ltm: LTM, want: jax.Array, protected: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Slots for the envs with `want` [N] true, never a `protected` [C] slot.

    Unprotected slots are ranked by (last_used, slot index), so never-used slots (last_used = -1)
    come first, then the least recently used; the j-th wanting env in env order gets the j-th slot.
    Returns (slots [N] int32, ok [N] bool); envs that want but find none get ok=False and slot C.
    """
    capacity = ltm.capacity
    big = jnp.iinfo(jnp.int32).max
    rank_key = jnp.where(protected, big, ltm.last_used)
    order = jnp.argsort(rank_key, stable=True).astype(jnp.int32)
    n_free = jnp.sum(~protected)
    rank = jnp.cumsum(want.astype(jnp.int32)) - 1
    ok = want & (rank < n_free)
    slots = jnp.where(ok, order[jnp.clip(rank, 0, capacity - 1)], capacity)
    return slots.astype(jnp.int32), ok


def fresh_copies(spec: ModuleSpec, n: int, rng: jax.Array, draw: jax.Array | bool = True) -> tuple[Params, Any]:
    """`n` fresh modules (params, optimizer state) [n, ...] from `rng`, as `fresh_modules(..., rng)`
    draws them; zeros instead when `draw` is False (a module-sized `lax.cond`: the inits run only
    when some module is wanted)."""
    k_init, _ = jax.random.split(rng)

    def init(_):
        # lax.map, not vmap: on the XLA CPU backend a vmapped orthogonal init (batched QR) compiled into
        # the same program as the decision scan hangs at run time (jax 0.10.2); one init at a time does not.
        params = jax.lax.map(spec.init, jax.random.split(k_init, n))
        return params, jax.vmap(spec.optimizer.init)(params)

    if draw is True:
        return init(None)
    zeros = lambda _: jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), jax.eval_shape(init, None))  # noqa: E731
    return jax.lax.cond(draw, init, zeros, None)


def fresh_modules(spec: ModuleSpec, ltm: LTM, slots: jax.Array, ok: jax.Array, rng: jax.Array,
                  copies: tuple[Params, Any] | None = None) -> LTM:
    """Fresh random params, fresh optimizer state, surprisal and reward statistics at `slots[ok]`.

    `slots` [N] must be distinct where `ok`; keys, stamps, parent and liveness are left as they are.
    `copies`: the modules to write, `fresh_copies(spec, N, rng)` if not given. With no `ok`, nothing
    is written, so a caller may pass zeros (`fresh_copies(..., draw=False)`) and write unconditionally:
    the LTM then stays out of any conditional, which XLA would copy whole to skip the write.
    """
    n = slots.shape[0]
    _, k_round = jax.random.split(rng)
    params, opt_state = fresh_copies(spec, n, rng) if copies is None else copies
    idx = jnp.where(ok, slots, ltm.capacity)
    ltm = scatter(spec, ltm, idx, params, opt_state, k_round)
    z = jnp.zeros((n,), jnp.float32)
    put = lambda dst, v: dst.at[idx].set(v, mode="drop")  # noqa: E731
    rew = RunningMeanStd(mean=put(ltm.rew.mean, z), var=put(ltm.rew.var, z + 1.0), count=put(ltm.rew.count, z + 1e-4))
    return ltm.replace(count=put(ltm.count, z), mean=put(ltm.mean, z), m2=put(ltm.m2, z), rew=rew)


def similarity(ltm: LTM, feats: jax.Array) -> jax.Array:
    """Cosine similarity [N, C] of features [N, F] to every key; -inf where the key is not valid."""
    sim = jnp.dot(unit(feats.astype(jnp.float32)), ltm.key.T, precision=_HIGHEST)
    return jnp.where(ltm.key_valid[None, :], sim, -jnp.inf)


def best_key(ltm: LTM, feats: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Best cosine similarity over the valid keys and its slot (lowest slot on ties; C when none)."""
    sim = similarity(ltm, feats)
    best = jnp.max(sim, axis=-1)
    slot = jnp.argmax(sim, axis=-1).astype(jnp.int32)
    return best, jnp.where(jnp.isfinite(best), slot, ltm.capacity).astype(jnp.int32)


def n_live(ltm: LTM) -> jax.Array:
    return jnp.sum(ltm.live.astype(jnp.int32))


def nbytes(tree: Any) -> int:
    """Bytes of every array leaf (works on jax.eval_shape outputs too)."""
    return int(sum(x.size * jnp.dtype(x.dtype).itemsize for x in jax.tree.leaves(tree)))


__all__ = [
    "LTM",
    "ModuleSpec",
    "after_reads",
    "allocate_lru",
    "atari_spec",
    "set_key",
    "best_key",
    "fresh_copies",
    "fresh_modules",
    "gather",
    "grid_spec",
    "init",
    "merge_centroids",
    "minatar_spec",
    "mlp_spec",
    "n_live",
    "nbytes",
    "scatter",
    "similarity",
    "unit",
]
