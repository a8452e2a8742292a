"""Plain-Python reference of the LTM bookkeeping and of FARCuriosity's decisions (no JAX).

Loops, dicts and float64 arithmetic, written to be read next to docs/far.md. The jitted versions in
farc_jax.ltm / farc_jax.far must make the same decisions on the same streams. Besides the results,
`decide` reports the smallest margin of any threshold comparison it made, so a test can tell a real
disagreement from float32-vs-float64 rounding exactly at a threshold.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

NONE, FRAGMENT, RECALL, JOIN = 0, 1, 2, 3


@dataclass
class Slot:
    count: float = 0.0
    mean: float = 0.0
    m2: float = 0.0
    key: np.ndarray | None = None
    key_valid: bool = False
    centroid: np.ndarray | None = None
    """Mean of the unit phi of the observations the module owned since its key was set."""
    key_count: float = 0.0
    last_used: int = -1
    parent: int = -1
    created: int = -1
    live: bool = False


@dataclass
class RefLTM:
    slots: dict[int, Slot]
    clock: int = 0
    fresh_inits: list[int] = field(default_factory=list)
    """Slots that received a fresh predictor, in order (one entry per fresh_modules write)."""

    @classmethod
    def create(cls, capacity: int, initial_key=None) -> "RefLTM":
        slots = {c: Slot() for c in range(capacity)}
        slots[0].live, slots[0].last_used, slots[0].created = True, 0, 0
        if initial_key is not None:
            slots[0].key, slots[0].key_valid = _unit(initial_key), True
            slots[0].centroid = slots[0].key.copy()
        return cls(slots=slots)

    @property
    def capacity(self) -> int:
        return len(self.slots)


def from_ltm(l) -> RefLTM:
    """The reference's copy of a JAX LTM (`farc_jax.ltm.LTM`): its slots' statistics, keys and
    bookkeeping (not the params)."""
    slots = {}
    for c in range(int(l.live.shape[0])):
        slots[c] = Slot(
            count=float(l.count[c]), mean=float(l.mean[c]), m2=float(l.m2[c]),
            key=np.asarray(l.key[c], np.float64), key_valid=bool(l.key_valid[c]),
            centroid=np.asarray(l.centroid[c], np.float64), key_count=float(l.key_count[c]),
            last_used=int(l.last_used[c]), parent=int(l.parent[c]), created=int(l.created[c]), live=bool(l.live[c]),
        )
    return RefLTM(slots=slots, clock=int(l.clock))


def _unit(x) -> np.ndarray:
    x = np.asarray(x, np.float64)
    n = math.sqrt(float(np.dot(x, x)))
    return x / max(n, 1e-12)


def allocate_lru(last_used: list[int], want: list[bool], protected: set[int]) -> tuple[list[int], list[bool]]:
    """The j-th wanting env (env order) gets the j-th free slot by (last_used, index); -1 = none."""
    free = sorted((c for c in range(len(last_used)) if c not in protected), key=lambda c: (last_used[c], c))
    out, ok, j = [], [], 0
    for w in want:
        if w and j < len(free):
            out.append(free[j])
            ok.append(True)
            j += 1
        else:
            out.append(-1)
            ok.append(False)
    return out, ok


def best_key(ltm: RefLTM, feat) -> tuple[float, int, float]:
    """(best cosine, its slot or -1, gap to the best similarity of another slot)."""
    u = _unit(feat)
    sims = [(float(np.dot(u, s.key)), c) for c, s in ltm.slots.items() if s.key_valid]
    if not sims:
        return -math.inf, -1, math.inf
    best = max(v for v, _ in sims)
    slot = min(c for v, c in sims if v == best)
    others = [v for v, c in sims if c != slot]
    gap = best - max(others) if others else math.inf
    return best, slot, gap


def decide(cfg, ltm: RefLTM, slots: list[int], events: list[int], surprisal, phi, reset_events: bool = True,
           queries: list | None = None):
    """Run the decisions of one call on `ltm` (mutated in place).

    surprisal: [T][N]; phi: [T][N][F]. Returns (slots, events, records, margin) where records[t][n] =
    (event, src, dst, scored, gate, stat) and margin is the smallest distance of any compared value to its
    threshold (ties of the best key included).

    `cfg.held_fire` join: a tested env whose test fired but was held by the cosine gate moves to the
    best key's slot when that is not its own (JOIN). After the steps, every module's centroid takes
    in the unit phi of the samples it owns (the env's slot after each step) and, with `cfg.key_mode`
    centroid, its unit vector becomes the key. `cfg.query_window` k > 1: what is compared with the
    keys, and a new module's key, is the unit of the env's running query q <- (1 - 1/k) q + unit
    phi / k; `queries` [N] holds each env's q (zeros if None) and is updated in place; with
    `cfg.gate_features` observation the cosine gate (and a join's target) uses the observation's
    own features instead.
    """
    window = getattr(cfg, "query_window", 1)
    gate_obs = window > 1 and getattr(cfg, "gate_features", "query") == "observation"
    if queries is None:
        queries = [np.zeros(len(phi[0][0])) for _ in slots]
    join_mode = getattr(cfg, "held_fire", "skip") == "join"
    centroid_mode = getattr(cfg, "key_mode", "entry") == "centroid"
    owned: list[tuple[int, np.ndarray]] = []
    T, N = len(surprisal), len(slots)
    cap = cfg.events_per_rollout
    start = list(slots)
    slots = list(slots)
    events = [0] * N if reset_events else list(events)
    fresh = [True] * N
    allocated: set[int] = set()
    fragmented_into: list[int] = []
    margin = math.inf
    records = []
    for t in range(T):
        s = [float(v) for v in surprisal[t]]
        recall, want, best_slot = [False] * N, [False] * N, [-1] * N
        join = [False] * N
        gate, stat = [0] * N, [-math.inf] * N
        query = []
        for n in range(N):
            if window > 1:
                queries[n] = (1.0 - 1.0 / window) * queries[n] + _unit(phi[t][n]) / window
                query.append(_unit(queries[n]))
            else:
                query.append(_unit(phi[t][n]))
        gate_slot = [-1] * N
        for n in range(N):
            best, bslot, gap = best_key(ltm, query[n])
            gbest, gslot, ggap = best_key(ltm, phi[t][n]) if gate_obs else (best, bslot, gap)
            gate_slot[n] = gslot
            best_slot[n] = bslot
            can = cap == 0 or events[n] < cap
            if not can:
                continue
            if bslot >= 0:
                margin = min(margin, abs(best - cfg.psi), abs(best - cfg.cos_skip), gap)
            if gslot >= 0:
                margin = min(margin, abs(gbest - cfg.cos_skip), ggap)
            if best >= cfg.psi and bslot != slots[n]:
                recall[n] = True
                continue
            if not fresh[n]:
                continue
            mod = ltm.slots[slots[n]]
            std = math.sqrt(mod.m2 / max(mod.count, 1.0))
            if mod.count < cfg.warmup:
                continue
            if std > 0.0:
                margin = min(margin, abs(std - cfg.min_std) / max(std, cfg.min_std))
            if std < cfg.min_std:
                continue
            # Tested: the cosine gate and the test, each recorded (gate bits 1 tested, 2 cosine
            # gate blocks, 4 fires); a fragmentation wants the test to fire and the gate to pass.
            blocked = gbest >= cfg.cos_skip
            if cfg.test == "ratio":
                lhs, rhs = s[n], cfg.rho * mod.mean
                stat[n] = s[n] / max(mod.mean, 1e-30)
            else:
                lhs, rhs = (s[n] - mod.mean) / std, cfg.rho
                stat[n] = lhs
            margin = min(margin, abs(lhs - rhs) / max(1.0, abs(rhs)))
            fires = lhs >= rhs
            gate[n] = 1 + 2 * blocked + 4 * fires
            want[n] = fires and not blocked
            join[n] = join_mode and fires and blocked and gslot != slots[n]

        protected = (set(start) | allocated | set(slots) | {best_slot[n] for n in range(N) if recall[n]}
                     | {gate_slot[n] for n in range(N) if join[n]})
        new, frag = allocate_lru([ltm.slots[c].last_used for c in range(ltm.capacity)], want, protected)
        has_event = [recall[n] or join[n] or frag[n] for n in range(N)]
        contributes = [fresh[n] and not has_event[n] for n in range(N)]

        # Pooled statistics of each pre-step slot (Chan's merge of this step's batch).
        for k in sorted(set(slots)):
            batch = [s[n] for n in range(N) if slots[n] == k and contributes[n]]
            if not batch:
                continue
            mod = ltm.slots[k]
            nb = float(len(batch))
            mb = sum(batch) / nb
            m2b = sum((x - mb) ** 2 for x in batch)
            tot = mod.count + nb
            delta = mb - mod.mean
            mod.mean = mod.mean + delta * nb / tot
            mod.m2 = mod.m2 + m2b + delta * delta * mod.count * nb / tot
            mod.count = tot

        after = list(slots)
        for n in range(N):
            if recall[n]:
                after[n] = best_slot[n]
            elif join[n]:
                after[n] = gate_slot[n]
            elif frag[n]:
                d = new[n]
                ltm.slots[d] = Slot(
                    count=0.0, mean=0.0, m2=0.0, key=query[n], key_valid=True, centroid=query[n],
                    key_count=0.0, last_used=ltm.slots[d].last_used, parent=slots[n], created=ltm.clock, live=True,
                )
                allocated.add(d)
                fragmented_into.append(d)
                after[n] = d
        for n in range(N):
            ltm.slots[slots[n]].last_used = ltm.clock
        for n in range(N):
            ltm.slots[after[n]].last_used = ltm.clock
        records.append(
            [
                (RECALL if recall[n] else JOIN if join[n] else FRAGMENT if frag[n] else NONE, slots[n], after[n],
                 contributes[n], gate[n], stat[n])
                for n in range(N)
            ]
        )
        owned += [(after[n], _unit(phi[t][n])) for n in range(N)]
        for n in range(N):
            if has_event[n]:
                events[n] += 1
                fresh[n] = False
        slots = after
        ltm.clock += 1
    for d in fragmented_into:
        ltm.slots[d].count, ltm.slots[d].mean, ltm.slots[d].m2 = 0.0, 0.0, 0.0
        ltm.fresh_inits.append(d)
    merge_centroids(ltm, owned, centroid_mode)
    return slots, events, records, margin


def merge_centroids(ltm: RefLTM, owned: list[tuple[int, np.ndarray]], as_keys: bool) -> None:
    """Each slot's centroid becomes the mean of its old centroid (weighted by its count) and the unit
    features `owned` assigns to it; with `as_keys` the updated centroids' unit vectors become keys."""
    for c in sorted({c for c, _ in owned}):
        new = [u for k, u in owned if k == c]
        slot = ltm.slots[c]
        old = np.zeros_like(new[0]) if slot.centroid is None else slot.centroid
        slot.centroid = (slot.key_count * old + np.sum(new, axis=0)) / (slot.key_count + len(new))
        slot.key_count += len(new)
        if as_keys:
            slot.key = _unit(slot.centroid)


def pooled_groups(slots: list[int]) -> dict[int, list[int]]:
    """slot -> the envs on it, in env order."""
    groups: dict[int, list[int]] = {}
    for n, k in enumerate(slots):
        groups.setdefault(k, []).append(n)
    return groups


def score_and_assign(errors: dict, start, event, dst, filter_state, gamma: float, rew: dict):
    """After `decide`: who scores each sample, its reward, and which module each sample trains
    (docs/far.md, "After an event", steps 3 and 4), in loops and float64.

    errors: slot -> [T, N] error of every sample under that slot's module (as the LTM stands after
    the decision); start [N]; event, dst [T, N]; filter_state [N]; rew: slot -> (mean, var, count),
    the reward statistics after the decision (fresh ones for new modules), before this rollout's
    merge. Returns (err [T, N], reward [T, N], filter state [N], rew, passes), where passes[k] is
    (slots [N] with None for an env without a segment k, mask [T, N]) of training pass k.
    """
    event, dst = np.asarray(event), np.asarray(dst)
    T, N = event.shape
    owner = np.zeros((T, N), int)
    seg = np.zeros((T, N), int)
    for n in range(N):
        cur, k = int(start[n]), 0
        for t in range(T):
            if event[t, n] != NONE:
                cur, k = int(dst[t, n]), k + 1
            owner[t, n], seg[t, n] = cur, k
    err = np.array([[float(errors[owner[t, n]][t, n]) for n in range(N)] for t in range(T)])
    filt = np.asarray(filter_state, np.float64).copy()
    filtered = np.zeros((T, N))
    for t in range(T):
        filt = gamma * filt + err[t]
        filtered[t] = filt
    rew = dict(rew)
    for slot in sorted(set(owner.ravel().tolist())):
        values = filtered[owner == slot]
        mean, var, count = rew[slot]
        bm, bv, bn = values.mean(), values.var(), values.size
        delta, tot = bm - mean, count + bn
        rew[slot] = (mean + delta * bn / tot, (var * count + bv * bn + delta**2 * count * bn / tot) / tot, tot)
    reward = np.array([[err[t, n] / math.sqrt(rew[owner[t, n]][1] + 1e-8) for n in range(N)] for t in range(T)])
    passes = []
    for k in range(int(seg.max()) + 1):
        slots = [next((int(owner[t, n]) for t in range(T) if seg[t, n] == k), None) for n in range(N)]
        passes.append((slots, seg == k))
    return err, reward, filt, rew, passes
