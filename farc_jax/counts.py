"""Count-based intrinsic reward 1/sqrt(N(o)) with decaying counts kept on the device.

N lives in a fixed-size hash table (a pytree of three arrays, updated branchlessly inside jit):

* **Keys.** An observation is hashed from its bytes with two independent multilinear hashes
  (random odd uint32 coefficients, sum mod 2^32, then the murmur3 32-bit finalizer). The first picks
  the home slot `h1 mod size`, the second is a 32-bit fingerprint stored in the slot (0 marks an
  empty slot, so a fingerprint of 0 is mapped to 1).
* **Collisions: open addressing with a bounded linear probe.** An observation may live in any of the
  `probe` slots `home, home+1, ..., home+probe-1 (mod size)`. A visit uses the first slot of that
  window holding its fingerprint, else the first empty slot, else it EVICTS the slot of the window
  with the smallest decayed count (the observation then starts again from a count of 0, and the
  evicted one loses its count). Two kinds of error follow, both measured by `collision_report`:
  two distinct observations with the same fingerprint in overlapping windows share one count
  (merge, probability ~ probe / 2^32 per pair), and evictions when a window is full.
* **Decay: N <- gamma^(t - s) N + visit, applied lazily.** Each slot stores its count and the
  clock value `s` of its last update; a read at clock `t` sees `count * gamma^(t - s)`, and a visit
  writes `count * gamma^(t - s) + 1` with `s = t`. This equals the eager rule "at every tick multiply
  every count by gamma, then add the visits of that tick" (`eager_counts` is that reference) without
  touching the whole table.
* **Unit of time.** The clock `t` is supplied by the caller; gamma applies once per clock tick.
  The paper decays "every iteration": the trainer passes its iteration (rollout + update) index, so
  all visits of one rollout share one tick and gamma = 0.999 means 0.1% forgetting per iteration,
  whatever the rollout size. A caller that passes the env-step index instead gets per-step decay.
* **Reward.** A visit's reward (`reward`) is 1/sqrt(N) with N read AFTER the visit is added (N >= 1, so the
  reward is at most 1). `peek_reward` gives 1/sqrt(N + 1) without writing, the reward the next
  visit would get (used to track the first observation of an episode over training).

Counts are float32: with gamma = 1 they are exact integers up to 2^24 visits of one observation.
"""

from __future__ import annotations

import hashlib

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

_M1 = np.uint32(0x85EBCA6B)
_M2 = np.uint32(0xC2B2AE35)


@struct.dataclass
class CountTable:
    """Hash table of decaying visit counts.

    One uint32 array [size, 3] holds per slot (fingerprint, float32 bits of the count, clock of the
    last update): a visit reads its probe window with one gather and writes one row with a
    dynamic-update-slice, which XLA does in place inside a scan (three separate arrays with scatters
    made XLA CPU copy the whole table on every visit).
    """

    slots: jax.Array
    """[size, 3] uint32: (fingerprint, 0 when empty; count as float32 bits; last update clock)."""
    coef: jax.Array
    """[2, obs_bytes] uint32: hash coefficients (fixed by the table's seed)."""
    gamma: float = struct.field(pytree_node=False, default=1.0)
    """Decay per clock tick."""
    probe: int = struct.field(pytree_node=False, default=8)
    """Slots an observation may occupy (bounded linear probe)."""

    @property
    def size(self) -> int:
        return int(self.slots.shape[-2])

    @property
    def fingerprint(self) -> jax.Array:
        return self.slots[..., 0]

    @property
    def count(self) -> jax.Array:
        """Counts as of each slot's last update (not decayed to now)."""
        return jax.lax.bitcast_convert_type(self.slots[..., 1], jnp.float32)

    @property
    def last(self) -> jax.Array:
        return self.slots[..., 2].astype(jnp.int32)


def init(size: int, obs_bytes: int, gamma: float = 1.0, probe: int = 8, seed: int = 0) -> CountTable:
    """An empty table of `size` slots for observations of `obs_bytes` bytes."""
    if size < probe:
        raise ValueError(f"table size {size} is smaller than the probe window {probe}")
    if not 0.0 < gamma <= 1.0:
        raise ValueError(f"decay gamma must be in (0, 1], got {gamma}")
    rng = np.random.default_rng(np.random.SeedSequence([0xC0DE, seed]))
    coef = rng.integers(0, 2**32, size=(2, obs_bytes), dtype=np.uint64).astype(np.uint32) | np.uint32(1)
    return CountTable(slots=jnp.zeros((size, 3), jnp.uint32), coef=jnp.asarray(coef), gamma=float(gamma), probe=int(probe))


def _fmix32(h: jax.Array) -> jax.Array:
    h = h ^ (h >> 16)
    h = h * _M1
    h = h ^ (h >> 13)
    h = h * _M2
    return h ^ (h >> 16)


def hash_obs(coef: jax.Array, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(home hash, fingerprint) of observations [..., *obs_shape] (uint8 or any integer bytes)."""
    n = coef.shape[1]
    flat = obs.reshape(obs.shape[: obs.ndim - _obs_ndim(obs, n)] + (n,)).astype(jnp.uint32) + jnp.uint32(1)
    h1 = _fmix32(jnp.sum(flat * coef[0], axis=-1, dtype=jnp.uint32))
    h2 = _fmix32(jnp.sum(flat * coef[1], axis=-1, dtype=jnp.uint32) ^ jnp.uint32(0x9E3779B9))
    return h1, jnp.where(h2 == 0, jnp.uint32(1), h2)


def _obs_ndim(obs: jax.Array, n: int) -> int:
    """Number of trailing axes of `obs` that make up one observation of n bytes."""
    size = 1
    for k in range(obs.ndim, 0, -1):
        size *= obs.shape[k - 1]
        if size == n:
            return obs.ndim - k + 1
    raise ValueError(f"observation of shape {obs.shape} has no trailing block of {n} bytes")


def _window(table: CountTable, h1: jax.Array, t: jax.Array):
    """Slot indices of the probe window of home hash h1 and their (keys, counts decayed to t)."""
    idx = ((h1 % jnp.uint32(table.size)).astype(jnp.int32) + jnp.arange(table.probe, dtype=jnp.int32)) % table.size
    rows = table.slots[idx]
    keys = rows[:, 0]
    count = jax.lax.bitcast_convert_type(rows[:, 1], jnp.float32)
    if table.gamma != 1.0:
        dt = (t - rows[:, 2].astype(jnp.int32)).astype(jnp.float32)
        count = count * jnp.exp(dt * jnp.float32(np.log(table.gamma)))
    return idx, keys, count


def visit(table: CountTable, obs: jax.Array, t: jax.Array, mask: jax.Array | None = None):
    """Add one visit per observation in the batch `obs` [B, *obs_shape] at clock `t`.

    Visits are applied in batch order (a scan), so repeated observations in one batch count each
    time. Rows with `mask` False are not counted (they report their current count, read-only).
    Returns (table, counts [B] = N after the visit, evicted [B] bool); `reward(counts)` is the
    intrinsic reward.
    """
    t = jnp.asarray(t, jnp.int32)
    h1, fp = hash_obs(table.coef, obs)
    if mask is None:
        mask = jnp.ones(h1.shape, bool)

    def one(slots: jax.Array, x):
        a, f, m = x
        idx, keys, decayed = _window(table.replace(slots=slots), a, t)
        hit = keys == f
        empty = keys == 0
        found = jnp.any(hit)
        has_empty = jnp.any(empty)
        j = jnp.where(found, jnp.argmax(hit), jnp.where(has_empty, jnp.argmax(empty), jnp.argmin(decayed)))
        old = jnp.where(found, decayed[j], 0.0)
        new = old + 1.0
        row = jnp.stack([f, jax.lax.bitcast_convert_type(new, jnp.uint32), t.astype(jnp.uint32)])
        row = jnp.where(m, row, slots[idx[j]])
        slots = jax.lax.dynamic_update_slice(slots, row[None], (idx[j], jnp.int32(0)))
        evict = jnp.logical_not(jnp.logical_or(found, has_empty))
        return slots, (jnp.where(m, new, old), jnp.logical_and(evict, m))

    slots, (counts, evicted) = jax.lax.scan(one, table.slots, (h1, fp, mask))
    return table.replace(slots=slots), counts, evicted


def reward(counts: jax.Array) -> jax.Array:
    """Intrinsic reward 1/sqrt(N) of visit counts (N >= 1 after a visit; smaller N are read as 1)."""
    return jax.lax.rsqrt(jnp.maximum(counts, 1.0))


def lookup(table: CountTable, obs: jax.Array, t: jax.Array) -> jax.Array:
    """Decayed counts N(o) at clock `t` of observations [B, *obs_shape] (0 for unseen), read-only."""
    t = jnp.asarray(t, jnp.int32)
    h1, fp = hash_obs(table.coef, obs)

    def one(a, f):
        _, keys, decayed = _window(table, a, t)
        hit = keys == f
        return jnp.where(jnp.any(hit), decayed[jnp.argmax(hit)], 0.0)

    return jax.vmap(one)(h1, fp)


def peek_reward(table: CountTable, obs: jax.Array, t: jax.Array) -> jax.Array:
    """1/sqrt(N(o) + 1): the reward a visit at clock `t` would get, without writing the table."""
    return jax.lax.rsqrt(lookup(table, obs, t) + 1.0)


# ---------------------------------------------------------------------------------------------
# Host-side references


def eager_counts(keys: list[list[Any]], gamma: float) -> list[dict[Any, float]]:
    """Eager reference of the decay rule with an exact dict.

    `keys[t]` is the list of (hashable) observations visited at clock tick t = 0, 1, ...; at every
    tick every count is multiplied by gamma, then that tick's visits add 1 each. Returns the dict
    after each tick.
    """
    n: dict[Any, float] = {}
    out = []
    for tick in keys:
        n = {k: v * gamma for k, v in n.items()}
        for k in tick:
            n[k] = n.get(k, 0.0) + 1.0
        out.append(dict(n))
    return out


def collision_report(obs: np.ndarray, size: int, probe: int = 8, batch: int = 1, seed: int = 0) -> dict[str, Any]:
    """Hash-table counts against an exact Python dict on a recorded trajectory (gamma = 1).

    `obs` [T, *obs_shape] is visited `batch` rows per clock tick. Returns:
    `visits`, `distinct` (exact distinct observations), `wrong_visits` / `collision_rate` (visits
    whose table count differs from the dict's), `md5_distinct` and the wrong visits of the table and
    of a dict keyed by the MD5 of the view (the paper's key) against each other and the exact dict,
    `load` (distinct observations per slot), `fingerprint_clashes` (distinct observations whose
    fingerprint equals another's: a superset of the merged ones), `evictions`, and `table_counts` / `exact_counts`
    (per visit, for tests).
    """
    obs = np.asarray(obs)
    t_len = obs.shape[0] - obs.shape[0] % batch
    obs = obs[:t_len]
    table = init(size, int(np.prod(obs.shape[1:])), gamma=1.0, probe=probe, seed=seed)

    def run(tab, xs):
        def tick(tab, x):
            o, t = x
            tab, counts, evicted = visit(tab, o, t)
            return tab, (counts, evicted)

        return jax.lax.scan(tick, tab, xs)

    xs = (jnp.asarray(obs.reshape((t_len // batch, batch) + obs.shape[1:])), jnp.arange(t_len // batch, dtype=jnp.int32))
    _, (counts, evicted) = jax.jit(run)(table, xs)
    table_counts = np.rint(np.asarray(counts, np.float64).reshape(-1)).astype(np.int64)

    exact: dict[bytes, int] = {}
    by_md5: dict[bytes, int] = {}
    exact_counts = np.empty(t_len, np.int64)
    md5_counts = np.empty(t_len, np.int64)
    for i in range(t_len):
        k = obs[i].tobytes()
        exact[k] = exact.get(k, 0) + 1
        exact_counts[i] = exact[k]
        m = hashlib.md5(k).digest()
        by_md5[m] = by_md5.get(m, 0) + 1
        md5_counts[i] = by_md5[m]

    distinct = list(exact)
    h1, fp = hash_obs(table.coef, jnp.asarray(np.stack([np.frombuffer(k, obs.dtype) for k in distinct])))
    _, inverse, mult = np.unique(np.asarray(fp), return_inverse=True, return_counts=True)
    wrong = int(np.sum(table_counts != exact_counts))
    return {
        "visits": int(t_len),
        "distinct": len(distinct),
        "md5_distinct": len(by_md5),
        "table_vs_md5_wrong_visits": int(np.sum(table_counts != md5_counts)),
        "md5_vs_exact_wrong_visits": int(np.sum(md5_counts != exact_counts)),
        "load": len(distinct) / size,
        "size": int(size),
        "probe": int(probe),
        "wrong_visits": wrong,
        "collision_rate": wrong / max(t_len, 1),
        "fingerprint_clashes": int(np.sum(mult[inverse] > 1)),
        "evictions": int(np.asarray(evicted).sum()),
        "table_counts": table_counts,
        "exact_counts": exact_counts,
    }


__all__ = ["CountTable", "collision_report", "eager_counts", "hash_obs", "init", "lookup", "peek_reward", "reward", "visit"]
