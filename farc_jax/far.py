"""FARCuriosity: the fragmentation/recall decision scan and the training of a set of modules.

`decide` runs one `lax.scan` over the T steps of a rollout for all N envs at once: per-module
surprisal statistics pooled over the envs sharing a module, the fragmentation test, the cosine skip,
recall to any stored module, LRU allocation of new modules and the per-rollout cooldown, all as
branchless selects/gathers/scatters. `train_modules` gives every module used by some env exactly one
optimizer step on its envs' pooled samples. The exact order of operations is in docs/far.md and in
`decide`'s docstring; tests/far_reference.py is a plain-Python statement of the same rules.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from . import ltm as ltm_lib
from .config import FARConfig
from .ltm import LTM, ModuleSpec
from .rnd import prediction_error, sample_indices
from .stats import RunningMeanStd, forward_filter

NONE, FRAGMENT, RECALL, JOIN = 0, 1, 2, 3
"""Events of `Decision.event`. JOIN (`FARConfig.held_fire` join): a fired test held by the cosine
gate moves the env to the module of the key that held it."""
TESTED, COS_BLOCKED, FIRES = 1, 2, 4
"""Bits of `Decision.gate`: the fragmentation test was made (the env could have an event, no
recall, fresh, its module warm with std >= min_std); the best key's similarity was >= cos_skip (the
cosine gate blocks); the test fired against rho. A fragmentation wants `TESTED | FIRES`."""
_HIGHEST = jax.lax.Precision.HIGHEST


@struct.dataclass
class FARState:
    slot: jax.Array
    """[N] int32 each env's active module."""
    events: jax.Array
    """[N] int32 fragmentation-or-recall events of each env in the current rollout."""
    query: Any = None
    """[N, F] each env's running mean of its recent unit key features (`FARConfig.query_window`),
    carried from rollout to rollout; None: zeros."""


DECISION_SCOPE = "far_decision_scan"
"""The name scope of the decision scan in lowered programs."""


def init_state(num_envs: int, feature_dim: int = 0) -> FARState:
    """Every env on slot 0 (the module `ltm.init` makes), no events; a zero query [N, feature_dim]
    when feature_dim > 0."""
    z = jnp.zeros((num_envs,), jnp.int32)
    return FARState(slot=z, events=z, query=jnp.zeros((num_envs, feature_dim), jnp.float32) if feature_dim else None)


def window_queries(u: jax.Array, query0: jax.Array, window: int) -> tuple[jax.Array, jax.Array]:
    """The env's query at every step: q_t = (1 - a) q_{t-1} + a u_t with a = 1 / window over unit
    features u [T, N, F] from q_{-1} = query0 [N, F]. Returns (unit queries [T, N, F], q_{T-1})."""
    a = 1.0 / window

    def step(q, x):
        q = (1.0 - a) * q + a * x
        return q, q

    last, qs = jax.lax.scan(step, query0.astype(jnp.float32), u)
    return ltm_lib.unit(qs), last


@struct.dataclass
class Decision:
    event: jax.Array
    """[T, N] int8: NONE, FRAGMENT, RECALL or JOIN at step t."""
    src: jax.Array
    """[T, N] int32 slot of env n before step t."""
    dst: jax.Array
    """[T, N] int32 slot of env n after step t."""
    scored: jax.Array
    """[T, N] bool: sample (t, n) was scored by the start slot and precedes env n's first event."""
    start_slot: jax.Array
    """[N] int32 each env's slot at the start of the call."""
    gate: jax.Array
    """[T, N] int8 bits `TESTED | COS_BLOCKED | FIRES` of the fragmentation test at step t (0: not
    tested). Diagnostics only: which condition let a fragmentation through or held it back."""
    stat: jax.Array
    """[T, N] float32 the test's statistic where tested (z-score, or s / mean for the ratio test;
    the test fires when it is >= rho), else -inf."""


def _same_slot(slots: jax.Array) -> tuple[jax.Array, jax.Array]:
    """N x N same-slot matrix and, per env, the first env on its slot (its representative)."""
    same = slots[:, None] == slots[None, :]
    rep = jnp.argmax(same, axis=1)
    return same, rep


def _onehot_mask(capacity: int, idx: jax.Array) -> jax.Array:
    """[C] bool true at the in-range entries of idx."""
    return jnp.zeros((capacity,), bool).at[idx].set(True, mode="drop")


def decide(
    cfg: FARConfig,
    spec: ModuleSpec,
    ltm: LTM,
    state: FARState,
    surprisal: jax.Array,
    phi: jax.Array,
    rng: jax.Array,
    reset_events: bool = True,
) -> tuple[LTM, FARState, Decision]:
    """Fragmentation and recall decisions for a rollout: surprisal [T, N], phi [T, N, F].

    `surprisal[t, n]` is the intrinsic reward env n's module at the start of the call gave sample
    (t, n); `phi[t, n]` the key features of that observation (the shared target's features, under
    the statistics `FARConfig.key_stats` names). Order within step t, for all envs at once:

    1. best cosine similarity of the env's query to the valid keys as they stood at the start of
       step t; the query is unit phi(o_t) (the paper), or with `query_window` k > 1 the unit running
       mean of the env's last unit features at rate 1/k (`window_queries`);
    2. an env may have an event only if `events_per_rollout == 0` or its events < the cap;
    3. recall if best >= psi and the best key's slot is not the env's slot;
    4. otherwise fragment if the env's surprisals are still fresh (no event earlier in this call),
       its module has >= warmup samples and std >= min_std, best < cos_skip, and the test fires
       against the module's statistics as they stood before step t;
       The cosine gate compares the query, or with `gate_features` observation (and a window) the
       unit phi of the current observation alone;
    4b. `held_fire` join: a tested env whose test fired but was held by the cosine gate (best >=
       cos_skip) joins the slot of the key that held it if it is not the env's own (a JOIN event);
    5. fragmenting envs get `ltm.allocate_lru` slots in env order; protected are the envs' slots
       before the step, the call's start slots, this step's recall and join targets and every slot
       allocated earlier in this call; an env left without a slot does not fragment;
    6. samples of fresh envs without an event are merged into their pre-step module's statistics,
       pooled over the envs on that slot (an event's own sample is counted nowhere);
    7. new modules get fresh statistics, key = the env's query, parent, created = clock, live; envs
       switch; last_used of each env's slot before and after := clock; events += 1; clock += 1.

    After the scan the modules fragmented into get fresh params, optimizer state and reward
    statistics (`ltm.fresh_modules`), and their centroids restart at their keys. Then every
    module's centroid merges the observations it owns in this rollout (`ltm.merge_centroids` with
    owner `dst[t, n]`); with `key_mode` centroid the centroids' unit vectors become the keys (entry
    keys stay as they are). Returns (ltm, state, Decision).
    """
    limits = _Limits(
        rho=jnp.asarray(cfg.rho, jnp.float32),
        psi=jnp.asarray(cfg.psi, jnp.float32),
        cos_skip=jnp.asarray(cfg.cos_skip, jnp.float32),
        warmup=jnp.asarray(cfg.warmup, jnp.float32),
        min_std=jnp.asarray(cfg.min_std, jnp.float32),
        cap=jnp.asarray(cfg.events_per_rollout, jnp.int32),
        zscore=jnp.asarray(cfg.test == "zscore"),
        reset_events=jnp.asarray(reset_events),
        join=jnp.asarray(cfg.held_fire == "join"),
        centroid=jnp.asarray(cfg.key_mode == "centroid"),
    )
    return _decide(spec, limits, ltm, state, surprisal, phi, rng, cfg.query_window, cfg.gate_features == "observation")


@struct.dataclass
class _Limits:
    """FARConfig's numbers as arrays: changing rho, psi, ... does not recompile the scan."""

    rho: jax.Array
    psi: jax.Array
    cos_skip: jax.Array
    warmup: jax.Array
    min_std: jax.Array
    cap: jax.Array
    zscore: jax.Array
    reset_events: jax.Array
    join: jax.Array
    centroid: jax.Array


class _Meta(NamedTuple):
    """The LTM's per-slot surprisal statistics and LRU clock, as the decision scan changes them."""

    count: jax.Array
    mean: jax.Array
    m2: jax.Array
    last_used: jax.Array
    clock: jax.Array


class _Carry(NamedTuple):
    """What the decision scan carries from one step to the next (leading axis N: the envs)."""

    meta: _Meta
    slot: jax.Array
    """[N] each env's active module."""
    events: jax.Array
    """[N] events so far in this rollout."""
    fresh: jax.Array
    """[N] no event at the previous step (the sample may be tested and counted)."""
    alloc_prot: jax.Array
    """[C] slots given to new modules during this call (protected, and their stored keys stale)."""
    frag_slot: jax.Array
    """[N] the slot of each env's new module this call (C: none yet): the key buffer's rows."""
    new_key: jax.Array
    """[N, F] the key of each env's new module (the buffer best matches compare with)."""
    new_parent: jax.Array
    new_created: jax.Array


def _best_match(x, sim_x, c: _Carry, capacity: int):
    """Best similarity of x [N, F] to the keys as they stand at this step (the stored ones, less the
    slots given away during the call, plus the buffer of new keys), and its slot (C: none)."""
    sim = jnp.where(c.alloc_prot[None, :], -jnp.inf, sim_x)
    sim_new = jnp.dot(x, c.new_key.T, precision=_HIGHEST)  # [N envs, N buffer rows]
    sim = sim.at[:, c.frag_slot].set(sim_new, mode="drop")
    b = jnp.max(sim, axis=-1)
    return b, jnp.where(jnp.isfinite(b), jnp.argmax(sim, axis=-1), capacity).astype(jnp.int32)


def _test(cfg: _Limits, meta: _Meta, slot, s, can, recall, fresh):
    """The fragmentation test of each env's sample against its module's statistics: (tested, fires,
    the test statistic, the module's count and mean)."""
    n_k, mu_k = meta.count[slot], meta.mean[slot]
    std_k = jnp.sqrt(meta.m2[slot] / jnp.maximum(n_k, 1.0))
    z = (s - mu_k) / jnp.maximum(std_k, 1e-30)
    fires = jnp.where(cfg.zscore, z >= cfg.rho, s >= cfg.rho * mu_k)
    tested = can & ~recall & fresh & (n_k >= cfg.warmup) & (std_k >= cfg.min_std)
    stat = jnp.where(tested, jnp.where(cfg.zscore, z, s / jnp.maximum(mu_k, 1e-30)), -jnp.inf)
    return tested, fires, stat


def _pooled_stats(meta: _Meta, slot, s, contributes) -> _Meta:
    """Each env's pre-step module's surprisal statistics, updated with the samples that count,
    pooled over the envs on that slot (Chan et al.'s parallel update)."""
    n_k, mu_k, m2_k = meta.count[slot], meta.mean[slot], meta.m2[slot]
    same, rep = _same_slot(slot)
    w = jnp.where(same & contributes[None, :], 1.0, 0.0)
    nb = jnp.sum(w, axis=1)
    mb = jnp.sum(w * s[None, :], axis=1) / jnp.maximum(nb, 1.0)
    m2b = jnp.sum(w * jnp.square(s[None, :] - mb[:, None]), axis=1)
    tot = n_k + nb
    delta = mb - mu_k
    new_mean = mu_k + delta * nb / jnp.maximum(tot, 1.0)
    new_m2 = m2_k + m2b + jnp.square(delta) * n_k * nb / jnp.maximum(tot, 1.0)
    upd = nb > 0
    return meta._replace(count=meta.count.at[slot].set(jnp.where(upd, tot, n_k)[rep]),
                         mean=meta.mean.at[slot].set(jnp.where(upd, new_mean, mu_k)[rep]),
                         m2=meta.m2.at[slot].set(jnp.where(upd, new_m2, m2_k)[rep]))


@functools.partial(jax.jit, static_argnums=(0, 7, 8))
def _decide(spec: ModuleSpec, cfg: _Limits, ltm: LTM, state: FARState, surprisal, phi, rng, window: int = 1,
            gate_obs: bool = False):
    T, N = surprisal.shape
    C = ltm.capacity
    start = state.slot.astype(jnp.int32)
    events0 = jnp.where(cfg.reset_events, 0, state.events).astype(jnp.int32)
    start_prot = _onehot_mask(C, start)

    # Similarities to the keys stored at the call start, for every step at once (one matmul). Keys
    # written during the call (at most one new module per env) live in a small [N, F] buffer; the
    # slots they went to are masked out of the precomputed similarities.
    u_all = ltm_lib.unit(phi.astype(jnp.float32))
    query = state.query
    if window > 1:
        q0 = jnp.zeros((N, phi.shape[-1]), jnp.float32) if query is None else query
        q_all, query = window_queries(u_all, q0, window)
    else:
        q_all = u_all
    def similarities(x):
        sim = jnp.einsum("tnf,cf->tnc", x, ltm.key, precision=_HIGHEST)
        return jnp.where(ltm.key_valid[None, None, :], sim, -jnp.inf)

    gate_apart = gate_obs and window > 1  # the gate compares the observation, recall the query
    xs = (surprisal, q_all, similarities(q_all)) + ((u_all, similarities(u_all)) if gate_apart else ())
    view = ltm.replace(params=None, opt_state=None)

    def step(c: _Carry, xs):
        s, u, sim_t = xs[0].astype(jnp.float32), xs[1], xs[2]
        # 1. The best match: recall's (the query) and the cosine gate's (the observation, or the query).
        best, best_slot = _best_match(u, sim_t, c, C)
        gate_best, gate_slot = _best_match(*xs[3:], c, C) if gate_apart else (best, best_slot)
        can = (cfg.cap == 0) | (c.events < cfg.cap)
        recall = can & (best >= cfg.psi) & (best_slot != c.slot)
        # 2. The test, where no recall: it fires, and the cosine gate holds it back or lets it through.
        tested, fires, stat = _test(cfg, c.meta, c.slot, s, can, recall, c.fresh)
        cos_blocked = gate_best >= cfg.cos_skip
        gate = jnp.where(tested, TESTED + COS_BLOCKED * cos_blocked + FIRES * fires, 0).astype(jnp.int8)
        # 3. The event: recall; join (a held fire moves to the holding key's module); fragmentation.
        want = tested & ~cos_blocked & fires
        join = cfg.join & tested & cos_blocked & fires & (gate_slot != c.slot) & (gate_slot < C)
        moves = recall | join
        target = jnp.where(recall, best_slot, gate_slot)

        def allocate(_):
            protected = start_prot | c.alloc_prot | _onehot_mask(C, c.slot) | _onehot_mask(C, jnp.where(moves, target, C))
            return ltm_lib.allocate_lru(view.replace(last_used=c.meta.last_used), want, protected)

        none = (jnp.full((N,), C, jnp.int32), jnp.zeros((N,), bool))
        new_slot, frag = jax.lax.cond(jnp.any(want), allocate, lambda _: none, None)
        has_event = moves | frag
        contributes = c.fresh & ~has_event
        # 4. The statistics of each env's pre-step module; a new module's start fresh.
        meta = _pooled_stats(c.meta, c.slot, s, contributes)
        idx = jnp.where(frag, new_slot, C)
        zeros = jnp.zeros((N,), jnp.float32)
        meta = meta._replace(count=meta.count.at[idx].set(zeros, mode="drop"), mean=meta.mean.at[idx].set(zeros, mode="drop"),
                             m2=meta.m2.at[idx].set(zeros, mode="drop"))
        # 5. Where each env goes, the LRU stamps, and the new modules' buffer rows (written to the LTM
        #    after the scan: key, parent, creation stamp, liveness).
        after = jnp.where(moves, target, jnp.where(frag, new_slot, c.slot)).astype(jnp.int32)
        stamp = jnp.full((N,), meta.clock, jnp.int32)
        meta = meta._replace(last_used=meta.last_used.at[c.slot].set(stamp).at[after].set(stamp), clock=meta.clock + 1)
        event = jnp.where(recall, RECALL, jnp.where(join, JOIN, jnp.where(frag, FRAGMENT, NONE))).astype(jnp.int8)
        carry = _Carry(meta=meta, slot=after, events=c.events + has_event.astype(c.events.dtype), fresh=contributes,
                       alloc_prot=c.alloc_prot | _onehot_mask(C, idx), frag_slot=jnp.where(frag, new_slot, c.frag_slot),
                       new_key=jnp.where(frag[:, None], u, c.new_key), new_parent=jnp.where(frag, c.slot, c.new_parent),
                       new_created=jnp.where(frag, c.meta.clock, c.new_created))
        return carry, (event, c.slot, after, contributes, gate, stat)

    minus1 = jnp.full((N,), -1, jnp.int32)
    carry0 = _Carry(meta=_Meta(ltm.count, ltm.mean, ltm.m2, ltm.last_used, ltm.clock), slot=start, events=events0,
                    fresh=jnp.ones((N,), bool), alloc_prot=jnp.zeros((C,), bool), frag_slot=jnp.full((N,), C, jnp.int32),
                    new_key=jnp.zeros((N, phi.shape[-1]), jnp.float32), new_parent=minus1, new_created=minus1)
    with jax.named_scope(DECISION_SCOPE):  # the GPU program's census finds this scan's `while` by it (gpu_program.py)
        c, (event, src, dst, scored, gate, stat) = jax.lax.scan(step, carry0, xs)
    put = lambda x, v: x.at[c.frag_slot].set(v, mode="drop")  # noqa: E731
    ltm = ltm.replace(
        **c.meta._asdict(),
        key=put(ltm.key, c.new_key),
        key_valid=put(ltm.key_valid, jnp.ones((N,), bool)),
        centroid=put(ltm.centroid, c.new_key),
        key_count=put(ltm.key_count, jnp.zeros((N,), jnp.float32)),
        parent=put(ltm.parent, c.new_parent),
        created=put(ltm.created, c.new_created),
        live=put(ltm.live, jnp.ones((N,), bool)),
    )
    merged = ltm_lib.merge_centroids(ltm, dst, u_all)
    ltm = merged.replace(key=jnp.where(cfg.centroid, merged.key, ltm.key))
    fragmented = c.frag_slot < C
    # Only the N new modules' inits sit in a conditional; the write is unconditional (nothing is
    # written without a fragmentation), so XLA updates the LTM in place instead of copying it.
    copies = ltm_lib.fresh_copies(spec, N, rng, draw=jnp.any(fragmented))
    ltm = ltm_lib.fresh_modules(spec, ltm, c.frag_slot, fragmented, rng, copies)
    decision = Decision(event=event, src=src, dst=dst, scored=scored, start_slot=start, gate=gate, stat=stat)
    return ltm, FARState(slot=c.slot, events=c.events, query=query), decision


def prediction_errors(spec: ModuleSpec, ltm: LTM, slots: jax.Array, inputs: jax.Array, targets: jax.Array) -> jax.Array:
    """RND's raw error [B, N] of every sample under its env's module: inputs [B, N, ...], targets [B, N, D]."""
    params, _ = ltm_lib.gather(spec, ltm, slots)
    pred = jax.vmap(spec.apply, in_axes=(0, 1), out_axes=1)(params, inputs)
    return prediction_error(targets, pred)


def training_rows(rng: jax.Array, batch: int, num_envs: int, sample_share: float) -> jax.Array:
    """[k, N] int32: the rows of each env's [B] samples that may train its module, k =
    `rnd.sample_count(B, sample_share)`. Column n holds k distinct rows of env n drawn uniformly
    without replacement (`rnd.sample_indices` with the n-th key of `split(rng, N)`): a fixed count
    per env, not RND's Binomial mask."""
    keys = jax.random.split(rng, num_envs)
    return jax.vmap(lambda k: sample_indices(k, batch, sample_share), out_axes=1)(keys)


def train_modules(
    spec: ModuleSpec,
    ltm: LTM,
    slots: jax.Array,
    inputs: jax.Array,
    targets: jax.Array,
    scored: jax.Array,
    rng: jax.Array,
    sample_share: float = 0.25,
) -> tuple[LTM, dict[str, jax.Array]]:
    """One optimizer step for every module some env uses, on the pooled samples of its envs.

    slots [N]; inputs [B, N, ...]; targets [B, N, D] (the shared target's features); scored [B, N]
    (e.g. `Decision.scored`). Each env's predictor runs forward and backward only on k =
    `rnd.sample_count(B, sample_share)` of its B samples, `training_rows(split(rng)[0], B, N,
    sample_share)`, a static-size gather; within those, `scored` masks (it is data-dependent). The
    per-sample loss is RND's mean squared error over features. A slot's loss is the mean over the
    selected scored samples of all envs on it; the per-env gradients of the masked sums are pooled
    with the N x N same-slot matrix, so each slot takes exactly one step (none if it has no such
    sample). This equals the masked full-batch update whose mask is the indicator of the selected
    rows times `scored`. Returns (ltm, {"loss": [N] pooled loss of env n's slot before the step,
    "samples": [N]}).
    """
    k_rows, k_round = jax.random.split(rng)
    params, opt_state = ltm_lib.gather(spec, ltm, slots)
    new_params, new_opt, loss, n_samples = _train_step(spec, params, opt_state, slots, inputs, targets, scored, k_rows,
                                                        sample_share)
    ltm = ltm_lib.scatter(spec, ltm, slots, new_params, new_opt, k_round)
    return ltm, {"loss": loss, "samples": n_samples}


def _train_step(spec: ModuleSpec, params, opt_state, slots, inputs, targets, scored, k_rows, sample_share: float):
    """`train_modules` on gathered copies [N, ...] of the modules at `slots`: (new params, new
    optimizer state, loss [N], samples [N]); copies of one slot come out identical."""
    B, N = scored.shape
    rows = training_rows(k_rows, B, N, sample_share)  # [k, N]
    envs = jnp.arange(N)[None, :]
    inputs, targets = inputs[rows, envs], targets[rows, envs]  # [k, N, ...]
    mask = scored[rows, envs].astype(jnp.float32)

    def masked_sum(p, x, y, m):
        pred = spec.apply(p, x)
        per_sample = jnp.mean(jnp.square(pred - jax.lax.stop_gradient(y)), axis=-1)
        return jnp.sum(per_sample * m)

    sums, grads = jax.vmap(jax.value_and_grad(masked_sum), in_axes=(0, 1, 1, 1))(params, inputs, targets, mask)
    same, rep = _same_slot(slots)
    samef = same.astype(jnp.float32)
    n_samples = jnp.dot(samef, jnp.sum(mask, axis=0), precision=_HIGHEST)[rep]
    denom = jnp.maximum(n_samples, 1.0)

    def pool(g):
        flat = g.reshape(g.shape[0], -1).astype(jnp.float32)
        pooled = jnp.dot(samef, flat, precision=_HIGHEST) / denom[:, None]
        return pooled[rep].reshape(g.shape)

    grads = jax.tree.map(pool, grads)
    updates, new_opt = jax.vmap(spec.optimizer.update)(grads, opt_state, params)
    new_params = jax.vmap(lambda p, u: jax.tree.map(lambda a, b: a + b.astype(a.dtype), p, u))(params, updates)
    stepped = n_samples > 0

    def keep_unstepped(new, old):
        cond = stepped.reshape((-1,) + (1,) * (new.ndim - 1))
        return jnp.where(cond, new, old)[rep]

    new_params = jax.tree.map(keep_unstepped, new_params, params)
    new_opt = jax.tree.map(keep_unstepped, new_opt, opt_state)
    loss = (jnp.dot(samef, sums, precision=_HIGHEST) / denom)[rep]
    return new_params, new_opt, loss, n_samples


# --------------------------------------------------------------------------------------------
# A rollout's samples after an event: scored by, normalized by and training the env's new module
# --------------------------------------------------------------------------------------------


def event_segments(decision: Decision) -> jax.Array:
    """[T, N] int32: the events env n had at steps <= t. Segment k of env n (the samples with value k)
    belongs to the module the env switched to at its k-th event (segment 0: its start module), which
    is `decision.dst[t, n]` at every sample of the segment."""
    return jnp.cumsum((decision.event != NONE).astype(jnp.int32), axis=0)


def segment_slots(decision: Decision, seg: jax.Array, k) -> jax.Array:
    """[N] the module of each env's segment k: its start slot for k = 0, else its slot after its k-th
    event. An env with fewer than k events has an empty segment k; its entry is then meaningless."""
    t = jnp.argmax(seg == k, axis=0)
    after = decision.dst[t, jnp.arange(seg.shape[1])]
    return jnp.where(k == 0, decision.start_slot, after).astype(jnp.int32)


def _over_later_segments(body, init, seg, cap: int):
    """`body(k, value, active)` for the later segments k = 1 .. `cap` (`active`: some env had k
    events, so pass k has samples), or, without a cap (`cap` 0), a `lax.while_loop` over k = 1 ..
    the most events of any env (its carry holds what `body` closes over). `body` must leave `value`
    unchanged when `active` is False; it keeps the LTM out of any conditional (a module-sized
    `lax.cond` inside), so XLA never copies the LTM to skip a pass."""
    last = jnp.max(seg)
    if cap > 0:
        value = init
        for k in range(1, cap + 1):
            value = body(k, value, last >= k)
        return value

    def step(c):
        k, value = c
        return k + 1, body(k, value, jnp.bool_(True))

    return jax.lax.while_loop(lambda c: c[0] <= last, step, (jnp.int32(1), init))[1]


def score_and_decide(
    cfg: FARConfig, spec: ModuleSpec, ltm: LTM, state: FARState, inputs: jax.Array, targets: jax.Array,
    filter_state: jax.Array, gamma: float, rng: jax.Array, rescore: bool = True, key_feats: jax.Array | None = None,
) -> tuple[LTM, FARState, jax.Array, jax.Array, jax.Array, Decision]:
    """Score a rollout, decide its fragmentations and recalls, and score it again from each event on.

    1. Decision pass: each env's start module scores the env's whole rollout; the discounted returns
       of those errors, filtered per env, are merged into a copy of the start modules' reward
       statistics, and errors / std are the surprisals `decide` tests (RND's order: merge, then
       divide). The copy is not kept.
    2. `decide` replays the rollout: events, new modules (fresh params and statistics).
    3. Final pass (`rescore`): sample (t, n) is scored by `decision.dst[t, n]`, the module env n has
       after step t (the start module before its first event; from an event at step t on, the module
       it switched to, the event's own sample included). The env's filter runs over these errors; the
       filtered values are merged into the reward statistics of the module that scored them, pooled
       over all envs and segments on it; rewards = errors / that module's std after the merge.
       Without events this equals the decision pass.
    With `rescore` False, the decision pass's errors, statistics and rewards are final (the start
    module scores the whole rollout). `key_feats` [T, N, F]: the features `decide` compares with the
    keys (default `targets`). Returns (ltm, state, filter_state, errors, rewards, decision).
    """
    key_feats = targets if key_feats is None else key_feats
    start = state.slot
    err0 = prediction_errors(spec, ltm, start, inputs, targets)
    filt_after0, filtered0 = forward_filter(filter_state, err0, gamma)
    provisional = update_reward_stats(ltm, start, filtered0, jnp.ones_like(err0, bool))
    surprisal = err0 / reward_std(provisional, start)[None]
    if not rescore:
        ltm, state, decision = decide(cfg, spec, provisional, state, surprisal, key_feats, rng)
        return ltm, state, filt_after0, err0, surprisal, decision
    ltm, state, decision = decide(cfg, spec, ltm, state, surprisal, key_feats, rng)
    seg = event_segments(decision)

    def rescore_segment(k, c, active):
        err, l = c
        params, _ = ltm_lib.gather(spec, l, segment_slots(decision, seg, k))

        def predict(err):
            pred = jax.vmap(spec.apply, in_axes=(0, 1), out_axes=1)(params, inputs)
            return jnp.where(seg == k, prediction_error(targets, pred), err)

        # The LTM leaves with a dependency on these reads, so that the predictor update after them
        # changes it in place (`ltm.after_reads`).
        return jax.lax.cond(active, predict, lambda e: e, err), ltm_lib.after_reads(l, params)

    err, ltm = _over_later_segments(rescore_segment, (err0, ltm), seg, cfg.events_per_rollout)
    filter_state, filtered = forward_filter(filter_state, err, gamma)
    ltm = update_reward_stats(ltm, start, filtered, seg == 0)
    # The loop carries only the reward statistics, not the LTM's params.
    rew = _over_later_segments(  # an empty segment merges nothing: no cond needed
        lambda k, r, _: update_reward_stats(ltm.replace(rew=r), segment_slots(decision, seg, k), filtered, seg == k).rew,
        ltm.rew, seg, cfg.events_per_rollout,
    )
    ltm = ltm.replace(rew=rew)
    return ltm, state, filter_state, err, err / reward_std(ltm, decision.dst), decision


def train_segments(
    spec: ModuleSpec, ltm: LTM, decision: Decision, inputs: jax.Array, targets: jax.Array, rng: jax.Array,
    sample_share: float = 0.25, rescore: bool = True, max_events: int = 0,
) -> tuple[LTM, jax.Array, jax.Array]:
    """Every sample trains the module that scored it (`score_and_decide`): one `train_modules` pass
    per segment index k, on the samples of each env's segment k (pass 0: the start modules on the
    samples before each env's first event, with `rng`; pass k >= 1 with `fold_in(rng, k)`, only when
    some env had k events). A module takes one step per pass that has samples for it. With `rescore`
    False only pass 0 runs: samples from an event on train no module. `max_events`: the decision's
    `events_per_rollout` (0: unlimited), which bounds the passes. Returns (ltm, sum over envs of the
    pooled loss x samples, sum of samples): their ratio is the mean predictor loss."""
    seg = event_segments(decision)

    def one_pass(l, slots, mask, key):
        l, info = train_modules(spec, l, slots, inputs, targets, mask, key, sample_share)
        w = info["samples"].astype(jnp.float32)
        return l, jnp.sum(info["loss"] * w), jnp.sum(w)

    ltm, loss_sum, count = one_pass(ltm, decision.start_slot, seg == 0, rng)
    if not rescore:
        return ltm, loss_sum, count

    def later(k, c, active):
        l, ls, n = c
        slots = segment_slots(decision, seg, k)
        k_rows, k_round = jax.random.split(jax.random.fold_in(rng, k))
        params, opt_state = ltm_lib.gather(spec, l, slots)

        def step(_):
            return _train_step(spec, params, opt_state, slots, inputs, targets, seg == k, k_rows, sample_share)

        def skip(_):
            z = jnp.zeros(slots.shape, jnp.float32)
            return params, opt_state, z, z

        new_params, new_opt, loss, samples = jax.lax.cond(active, step, skip, None)
        l = ltm_lib.scatter(spec, l, slots, new_params, new_opt, k_round)  # a skipped pass writes the copies back
        w = samples.astype(jnp.float32)
        return l, ls + jnp.sum(loss * w), n + jnp.sum(w)

    return _over_later_segments(later, (ltm, loss_sum, count), seg, max_events)


def reward_std(ltm: LTM, slots: jax.Array) -> jax.Array:
    """[N] std of each env's module's reward-normalization statistics, sqrt(var + 1e-8) as RND's."""
    return jnp.sqrt(ltm.rew.var[slots] + 1e-8)


def update_reward_stats(ltm: LTM, slots: jax.Array, values: jax.Array, mask: jax.Array) -> LTM:
    """Merge values [B, N] (forward-filtered intrinsic returns) where mask [B, N] into the reward
    statistics of each env's module, pooled over the envs sharing a slot."""
    m = mask.astype(jnp.float32)
    v = values.astype(jnp.float32)
    same, rep = _same_slot(slots)
    samef = same.astype(jnp.float32)
    nb = jnp.dot(samef, jnp.sum(m, axis=0), precision=_HIGHEST)
    mb = jnp.dot(samef, jnp.sum(m * v, axis=0), precision=_HIGHEST) / jnp.maximum(nb, 1.0)
    # Squared deviations of env m's samples from the pooled mean of env n's slot: [N(n), N(m)].
    dev = jnp.sum(m[:, None, :] * jnp.square(v[:, None, :] - mb[None, :, None]), axis=0)
    m2b = jnp.sum(samef * dev, axis=1)
    old = RunningMeanStd(mean=ltm.rew.mean[slots], var=ltm.rew.var[slots], count=ltm.rew.count[slots])
    merged = old.merge(mb, m2b / jnp.maximum(nb, 1.0), nb)
    upd = nb > 0
    pick = lambda new, o: jnp.where(upd, new, o)[rep]  # noqa: E731
    rew = RunningMeanStd(
        mean=ltm.rew.mean.at[slots].set(pick(merged.mean, old.mean)),
        var=ltm.rew.var.at[slots].set(pick(merged.var, old.var)),
        count=ltm.rew.count.at[slots].set(pick(merged.count, old.count)),
    )
    return ltm.replace(rew=rew)


def summary(ltm: LTM, decision: Decision) -> dict[str, Any]:
    """Per-rollout counters for logging: fragmentations, recalls, joins, live modules, and the test's
    gates: samples tested, samples whose test fired, fired samples the cosine gate held back, and
    the largest statistic of a tested sample (-inf if none was tested)."""
    gate = decision.gate
    fired = (gate & FIRES) != 0
    return {
        "fragmentations": jnp.sum(decision.event == FRAGMENT),
        "recalls": jnp.sum(decision.event == RECALL),
        "joins": jnp.sum(decision.event == JOIN),
        "n_modules": ltm_lib.n_live(ltm),
        "frag_tested": jnp.sum((gate & TESTED) != 0),
        "frag_fired": jnp.sum(fired),
        "frag_cos_blocked": jnp.sum(fired & ((gate & COS_BLOCKED) != 0)),
        "frag_stat_max": jnp.max(decision.stat),
    }


__all__ = [
    "COS_BLOCKED",
    "Decision",
    "FARState",
    "FIRES",
    "FRAGMENT",
    "JOIN",
    "NONE",
    "RECALL",
    "TESTED",
    "decide",
    "init_state",
    "prediction_errors",
    "reward_std",
    "event_segments",
    "score_and_decide",
    "segment_slots",
    "summary",
    "train_modules",
    "train_segments",
    "training_rows",
    "update_reward_stats",
]
