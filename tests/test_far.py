"""far.decide and far.train_modules held equal to the plain-Python reference (tests/far_reference.py)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

import far_reference as ref
from farc_jax import far, rnd
from farc_jax import ltm as L
from farc_jax.config import FARConfig

F = 4
K = 8  # key (phi) width of the decision tests
OBS = 5
SPEC = L.mlp_spec(OBS, 8, F, 1e-2)

CONFIGS = [
    FARConfig(capacity=0, rho=4.0, test="ratio", psi=0.99, cos_skip=0.75, warmup=3, events_per_rollout=1),
    FARConfig(capacity=0, rho=2.0, test="zscore", psi=0.995, cos_skip=0.9, warmup=5, events_per_rollout=0),
    FARConfig(capacity=0, rho=3.0, test="ratio", psi=0.97, cos_skip=0.97, warmup=0, events_per_rollout=2),
]


def _decide(cfg, reset_events):
    return lambda l, s, x, p, r: far.decide(cfg, SPEC, l, s, x, p, r, reset_events=reset_events)


CLIPPED = L.ModuleSpec(init=SPEC.init, apply=SPEC.apply, optimizer=optax.chain(optax.clip_by_global_norm(1.0), optax.adam(1e-2)))
TRAIN = jax.jit(far.train_modules, static_argnums=(0, 7))


def make_stream(rng, T, N, protos, stay=0.9, noise=0.03, spike=25.0):
    """Envs walk between 'rooms' (feature prototypes); surprisal spikes when a room changes."""
    room = rng.integers(len(protos), size=N)
    s = np.empty((T, N))
    phi = np.empty((T, N, protos.shape[1]))
    for t in range(T):
        move = rng.random(N) > stay
        new_room = np.where(move, rng.integers(len(protos), size=N), room)
        changed = new_room != room
        room = new_room
        s[t] = rng.exponential(1.0, N) * np.where(changed | (rng.random(N) < 0.03), spike, 1.0)
        phi[t] = protos[room] + noise * rng.normal(size=(N, protos.shape[1]))
    const = rng.random(N) < 0.2  # some envs see a constant surprisal (std 0: never fragments)
    s[:, const] = 1.0
    return s.astype(np.float32), phi.astype(np.float32)


ref_from_jax = ref.from_ltm


def assert_same_ltm(l: L.LTM, r: ref.RefLTM):
    C = l.capacity
    np.testing.assert_array_equal(np.asarray(l.live), [r.slots[c].live for c in range(C)])
    np.testing.assert_array_equal(np.asarray(l.key_valid), [r.slots[c].key_valid for c in range(C)])
    np.testing.assert_array_equal(np.asarray(l.last_used), [r.slots[c].last_used for c in range(C)])
    np.testing.assert_array_equal(np.asarray(l.parent), [r.slots[c].parent for c in range(C)])
    np.testing.assert_array_equal(np.asarray(l.created), [r.slots[c].created for c in range(C)])
    np.testing.assert_array_equal(np.asarray(l.count), [r.slots[c].count for c in range(C)])
    np.testing.assert_allclose(np.asarray(l.mean), [r.slots[c].mean for c in range(C)], rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(np.asarray(l.m2), [r.slots[c].m2 for c in range(C)], rtol=1e-3, atol=1e-3)
    for c in range(C):
        if r.slots[c].key_valid:
            np.testing.assert_allclose(np.asarray(l.key[c]), r.slots[c].key, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(l.key_count), [r.slots[c].key_count for c in range(C)])
    for c in range(C):
        if r.slots[c].key_count > 0:
            np.testing.assert_allclose(np.asarray(l.centroid[c]), r.slots[c].centroid, atol=1e-5)
    assert int(l.clock) == r.clock


def check_invariants(l: L.LTM, state: far.FARState, d: far.Decision):
    C = l.capacity
    live = np.asarray(l.live)
    slot = np.asarray(state.slot)
    assert ((0 <= slot) & (slot < C)).all()
    assert live[slot].all(), "an env is on a slot without a module"
    assert not (np.asarray(l.key_valid) & ~live).any(), "a valid key points at no module"
    assert live.sum() <= C
    ev, src, dst = np.asarray(d.event), np.asarray(d.src), np.asarray(d.dst)
    start = np.asarray(d.start_slot)
    allocated = set()
    for t in range(ev.shape[0]):
        in_use = set(src[t]) | set(start) | set(dst[t][np.isin(ev[t], [far.RECALL, far.JOIN])]) | allocated
        for n in np.flatnonzero(ev[t] == far.FRAGMENT):
            assert dst[t, n] not in in_use, "a fragmentation evicted a slot in use"
        new = dst[t][ev[t] == far.FRAGMENT]
        assert len(set(new)) == len(new), "two envs got the same new slot"
        allocated |= set(new)
        np.testing.assert_array_equal(dst[t][ev[t] == far.NONE], src[t][ev[t] == far.NONE])
        if t + 1 < ev.shape[0]:
            np.testing.assert_array_equal(src[t + 1], dst[t])
    np.testing.assert_array_equal(dst[-1], slot)


def _flat_params(l):
    return np.concatenate([np.asarray(x).reshape(x.shape[0], -1) for x in jax.tree.leaves(l.params)], axis=1)


def run_and_compare(cfg, capacity, N, T, calls, seed, reset_events, use_initial_key):
    cfg = dataclasses.replace(cfg, capacity=capacity)
    rng = np.random.default_rng(seed)
    protos = rng.normal(size=(10, K)) * 2.0
    init_key = protos[0] if use_initial_key else None
    l = L.init(SPEC, jax.random.PRNGKey(seed), capacity, K, initial_key=None if init_key is None else jnp.asarray(init_key))
    r = ref.RefLTM.create(capacity, init_key)
    assert_same_ltm(l, r)
    state = far.init_state(N, K)
    r_slots, r_events, r_queries = [0] * N, [0] * N, [np.zeros(K) for _ in range(N)]
    decide = _decide(cfg, reset_events)
    n_events = 0
    for call in range(calls):
        s, phi = make_stream(rng, T, N, protos)
        r_before = ref_from_jax(l)
        params_before = _flat_params(l)
        l, state, d = decide(l, state, s, phi, jax.random.PRNGKey(1000 + call))
        r_slots, r_events, records, margin = ref.decide(cfg, r_before, r_slots, r_events, s, phi, reset_events, r_queries)
        assume(margin > 1e-4)  # a float32 tie at a threshold is not a disagreement
        rec = np.asarray(records)  # [T, N, 6]
        np.testing.assert_array_equal(np.asarray(d.event), rec[..., 0])
        np.testing.assert_array_equal(np.asarray(d.src), rec[..., 1])
        np.testing.assert_array_equal(np.asarray(d.dst), rec[..., 2])
        np.testing.assert_array_equal(np.asarray(d.scored), rec[..., 3].astype(bool))
        np.testing.assert_array_equal(np.asarray(d.gate), rec[..., 4])
        np.testing.assert_allclose(np.asarray(d.stat), rec[..., 5], rtol=1e-3, atol=1e-3)  # -inf where untested
        np.testing.assert_array_equal(np.asarray(state.slot), r_slots)
        np.testing.assert_array_equal(np.asarray(state.events), r_events)
        np.testing.assert_allclose(np.asarray(state.query), np.asarray(r_queries), atol=1e-5)
        assert_same_ltm(l, r_before)
        check_invariants(l, state, d)
        # Exactly the slots fragmented into got a fresh predictor; the others kept theirs.
        params_after = _flat_params(l)
        fresh = set(r_before.fresh_inits)
        for c in range(capacity):
            changed = not np.array_equal(params_before[c], params_after[c])
            assert changed == (c in fresh), (c, fresh)
        n_events += int((np.asarray(d.event) != 0).sum())
        r = r_before
    return n_events


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(
    seed=st.integers(0, 2**31 - 1),
    cfg=st.sampled_from(CONFIGS),
    reset_events=st.booleans(),
    use_initial_key=st.booleans(),
)
def test_decide_equals_reference(seed, cfg, reset_events, use_initial_key):
    run_and_compare(cfg, capacity=6, N=4, T=24, calls=3, seed=seed, reset_events=reset_events, use_initial_key=use_initial_key)


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(seed=st.integers(0, 2**31 - 1), cfg=st.sampled_from(CONFIGS[:2]))
def test_decide_equals_reference_when_slots_run_out(seed, cfg):
    # 3 envs, 4 slots: start slots + current slots can protect everything; fragments must be dropped.
    run_and_compare(cfg, capacity=4, N=3, T=24, calls=4, seed=seed, reset_events=True, use_initial_key=False)


def test_streams_exercise_every_event_kind():
    """The random streams above do produce fragments, recalls and LRU evictions (not a vacuous test)."""
    kinds, evictions = set(), 0
    for seed in range(6):
        cfg = dataclasses.replace(CONFIGS[0], capacity=4)
        rng = np.random.default_rng(seed)
        protos = rng.normal(size=(10, K)) * 2.0
        r = ref.RefLTM.create(4)
        slots, events = [0] * 3, [0] * 3
        for _ in range(4):
            s, phi = make_stream(rng, 24, 3, protos)
            live_before = {c for c, x in r.slots.items() if x.live}
            slots, events, records, _ = ref.decide(cfg, r, slots, events, s, phi)
            for row in records:
                for ev, _, dst, *_ in row:
                    kinds.add(ev)
                    evictions += ev == ref.FRAGMENT and dst in live_before
    assert kinds == {ref.NONE, ref.FRAGMENT, ref.RECALL}
    assert evictions > 0


def test_order_within_a_step_by_hand():
    """Two envs fragment in the same step: distinct never-used slots in env order; the test uses the
    statistics from before the step; the triggering sample is counted nowhere."""
    cfg = FARConfig(capacity=5, rho=3.0, warmup=2, cos_skip=0.75, psi=0.99, events_per_rollout=1)
    l = L.init(SPEC, jax.random.PRNGKey(0), 5, F)
    state = far.init_state(3)
    s = np.array([[1.0, 1.0, 1.0], [2.0, 2.0, 2.0], [10.0, 1.5, 9.0], [100.0, 1.5, 100.0]], np.float32)
    phi = np.tile(np.eye(F, dtype=np.float32)[:3][None], (4, 1, 1))
    l, state, d = _decide(cfg, True)(l, state, s, phi, jax.random.PRNGKey(1))
    # After steps 0-1 slot 0 has 6 samples of mean 1.5, std 0.5: 10 >= 4.5 and 9 >= 4.5 fire at t=2.
    np.testing.assert_array_equal(np.asarray(d.event[2]), [far.FRAGMENT, far.NONE, far.FRAGMENT])
    np.testing.assert_array_equal(np.asarray(state.slot), [1, 0, 2])
    # Cooldown: no second event at t=3 for envs 0 and 2; env 1's 1.5 is no outlier.
    np.testing.assert_array_equal(np.asarray(d.event[3]), [far.NONE] * 3)
    # Slot 0: 6 samples, then env 1's 1.5 at t=2 and t=3 -> 8 samples of mean 1.5.
    assert float(l.count[0]) == 8.0
    np.testing.assert_allclose(float(l.mean[0]), 1.5, rtol=1e-6)
    assert float(l.count[1]) == 0.0 and float(l.count[2]) == 0.0  # stale surprisals are not counted
    np.testing.assert_array_equal(np.asarray(l.parent[:3]), [-1, 0, 0])
    np.testing.assert_array_equal(np.asarray(l.created[:3]), [0, 2, 2])
    np.testing.assert_array_equal(np.asarray(d.scored[:, 0]), [True, True, False, False])
    # Keys are the unit features of the entry observations.
    np.testing.assert_allclose(np.asarray(l.key[1]), np.eye(F)[0], atol=1e-6)
    np.testing.assert_allclose(np.asarray(l.key[2]), np.eye(F)[2], atol=1e-6)


def test_recall_goes_to_any_stored_module():
    """An env on slot 2 recalls slot 1, a module it was not fragmented from."""
    cfg = FARConfig(capacity=4, rho=3.0, warmup=1, psi=0.99, cos_skip=0.75, events_per_rollout=0)
    l = L.init(SPEC, jax.random.PRNGKey(0), 4, F)
    key = np.array([0.0, 1.0, 0.0, 0.0], np.float32)
    l = l.replace(
        key=l.key.at[1].set(jnp.asarray(key)), key_valid=l.key_valid.at[1].set(True), live=l.live.at[1:3].set(True),
        parent=l.parent.at[1:3].set(0), last_used=l.last_used.at[1:3].set(0), created=l.created.at[1:3].set(0),
    )
    state = far.FARState(slot=jnp.array([2, 0], jnp.int32), events=jnp.zeros(2, jnp.int32))
    s = np.ones((2, 2), np.float32)
    phi = np.stack([np.stack([2 * key, np.array([1.0, 0, 0, 0])]), np.stack([key, key])]).astype(np.float32)
    l, state, d = _decide(cfg, True)(l, state, s, phi, jax.random.PRNGKey(1))
    np.testing.assert_array_equal(np.asarray(d.event), [[far.RECALL, far.NONE], [far.NONE, far.RECALL]])
    np.testing.assert_array_equal(np.asarray(state.slot), [1, 1])


# ---------------------------------------------------------------------------------------------
# Training a set of modules
# ---------------------------------------------------------------------------------------------


def _selection_mask(rows, B, N):
    """[B, N] float indicator of the rows [k, N] each env trains on."""
    rows = np.asarray(rows)
    mask = np.zeros((B, N), np.float32)
    mask[rows, np.arange(N)[None, :]] = 1.0
    return mask


def _train_reference(spec, l, slots, inputs, targets, mask):
    """Per slot: one optimizer step on the mean loss over all masked samples of its envs (loops)."""
    out = {}
    for k, envs in ref.pooled_groups([int(x) for x in slots]).items():
        params = jax.tree.map(lambda x: x[k], l.params)
        opt = jax.tree.map(lambda x: x[k], l.opt_state)
        xs = np.concatenate([inputs[:, n][mask[:, n] > 0] for n in envs])
        ys = np.concatenate([targets[:, n][mask[:, n] > 0] for n in envs])
        if len(xs) == 0:
            out[k] = (params, opt)
            continue

        def loss(p):
            return jnp.mean(jnp.mean(jnp.square(spec.apply(p, xs) - ys), axis=-1))

        g = jax.grad(loss)(params)
        upd, opt = spec.optimizer.update(g, opt, params)
        out[k] = (optax.apply_updates(params, upd), opt)
    return out


@pytest.mark.slow
@pytest.mark.parametrize("slots", [[0, 1, 0, 2], [3, 3, 3, 3], [0, 1, 2, 3]])
def test_train_modules_pools_gradients_per_slot(slots):
    spec = CLIPPED
    C, N, B = 6, 4, 16
    l = L.init(spec, jax.random.PRNGKey(0), C, F)
    l = L.fresh_modules(spec, l, jnp.arange(1, 5), jnp.ones(4, bool), jax.random.PRNGKey(3))
    rng = np.random.default_rng(0)
    inputs = rng.normal(size=(B, N, OBS)).astype(np.float32)
    targets = rng.normal(size=(B, N, F)).astype(np.float32)
    scored = rng.random((B, N)) < 0.8
    scored[:, 3] = False  # env 3's samples were all after its switch: its slot trains only on others
    key = jax.random.PRNGKey(7)
    slots = jnp.asarray(slots, jnp.int32)
    new, info = TRAIN(spec, l, slots, inputs, targets, scored, key, 0.5)
    # The same selection the function draws (documented: training_rows of the first half of a split
    # of rng), as a mask over the whole batch for the reference.
    mask = _selection_mask(far.training_rows(jax.random.split(key)[0], B, N, 0.5), B, N) * scored
    expected = _train_reference(spec, l, np.asarray(slots), inputs, targets, mask)
    for k, (p, o) in expected.items():
        for a, b in zip(jax.tree.leaves(p), jax.tree.leaves(jax.tree.map(lambda x: x[k], new.params))):
            np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=2e-5, atol=2e-6)
        for a, b in zip(jax.tree.leaves(o), jax.tree.leaves(jax.tree.map(lambda x: x[k], new.opt_state))):
            np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=2e-5, atol=2e-6)
    used = set(np.asarray(slots).tolist())
    for c in range(C):
        if c not in used:
            for a, b in zip(jax.tree.leaves(l.params), jax.tree.leaves(new.params)):
                np.testing.assert_array_equal(np.asarray(a[c]), np.asarray(b[c]))
    # Every env reports its slot's pooled sample count.
    for n in range(N):
        same = np.asarray(slots) == int(slots[n])
        assert float(info["samples"][n]) == mask[:, same].sum()


def test_training_rows_are_distinct_per_env_in_range_and_of_static_size():
    B, N, share = 37, 5, 0.25
    rows = np.asarray(jax.jit(far.training_rows, static_argnums=(1, 2, 3))(jax.random.PRNGKey(0), B, N, share))
    assert rows.shape == (rnd.sample_count(B, share), N) == (9, N) and rows.dtype == np.int32
    assert rows.min() >= 0 and rows.max() < B
    for n in range(N):
        assert len(np.unique(rows[:, n])) == rows.shape[0]
    assert len({rows[:, n].tobytes() for n in range(N)}) == N  # each env draws its own rows


@pytest.mark.parametrize("slots", [[0, 1, 0, 2], [3, 3, 3, 3]])
def test_train_modules_subset_gradient_equals_masked_full_batch_gradient(slots):
    """A slot's pooled gradient from the per-env gathers equals the gradient of the loss over ALL
    B x (its envs) samples masked by the indicator of the selected rows times `scored`. The gradient
    is read from Adam's first moment, which after one step from zero is (1 - b1) = 0.1 times the
    clipped gradient. (Shapes, spec and share as in the test above, so the compiled step is reused.)"""
    C, N, B, share = 6, 4, 16, 0.5
    l = L.init(CLIPPED, jax.random.PRNGKey(0), C, F)
    l = L.fresh_modules(CLIPPED, l, jnp.arange(1, 5), jnp.ones(4, bool), jax.random.PRNGKey(3))
    rng = np.random.default_rng(2)
    inputs = rng.normal(size=(B, N, OBS)).astype(np.float32)
    targets = rng.normal(size=(B, N, F)).astype(np.float32)
    scored = rng.random((B, N)) < 0.7
    key = jax.random.PRNGKey(11)
    new, info = TRAIN(CLIPPED, l, jnp.asarray(slots, jnp.int32), inputs, targets, scored, key, share)
    mask = _selection_mask(far.training_rows(jax.random.split(key)[0], B, N, share), B, N) * scored
    assert 0 < mask.sum() < scored.sum()
    for k, envs in ref.pooled_groups(slots).items():
        p = jax.tree.map(lambda a: a[k], l.params)

        def full_loss(p):
            pred = CLIPPED.apply(p, inputs[:, envs].reshape(-1, OBS))
            per = jnp.mean(jnp.square(pred - targets[:, envs].reshape(-1, F)), -1)
            w = mask[:, envs].reshape(-1)
            return jnp.sum(per * w) / max(w.sum(), 1.0)

        loss, g = jax.value_and_grad(full_loss)(p)
        norm = np.sqrt(sum(float(jnp.sum(jnp.square(x))) for x in jax.tree.leaves(g)))
        clip = min(1.0, 1.0 / norm)
        got = jax.tree.map(lambda m: m[k] / 0.1, new.opt_state[1][0].mu)
        for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(g)):
            np.testing.assert_allclose(np.asarray(a), clip * np.asarray(b), rtol=1e-4, atol=1e-6)
        for n in envs:
            np.testing.assert_allclose(float(info["loss"][n]), float(loss), rtol=1e-5)
            assert float(info["samples"][n]) == mask[:, envs].sum()


def test_train_modules_reduces_the_loss_of_every_used_slot():
    C, N, B = 4, 3, 32
    l = L.init(SPEC, jax.random.PRNGKey(0), C, F)
    l = L.fresh_modules(SPEC, l, jnp.arange(1, 4), jnp.ones(3, bool), jax.random.PRNGKey(3))
    slots = jnp.array([1, 1, 2], jnp.int32)
    rng = np.random.default_rng(1)
    inputs = rng.normal(size=(B, N, OBS)).astype(np.float32)
    targets = rng.normal(size=(B, N, F)).astype(np.float32)
    train = TRAIN
    first = None
    for i in range(60):
        l, info = train(SPEC, l, slots, inputs, targets, jnp.ones((B, N), bool), jax.random.PRNGKey(i), 1.0)
        first = info["loss"] if first is None else first
    assert (np.asarray(info["loss"]) < 0.7 * np.asarray(first)).all()


def test_update_reward_stats_pools_envs_of_a_slot():
    C, N, B = 4, 3, 10
    l = L.init(SPEC, jax.random.PRNGKey(0), C, F)
    slots = jnp.array([2, 0, 2], jnp.int32)
    rng = np.random.default_rng(0)
    v = rng.normal(size=(B, N)).astype(np.float32) * 3 + 1
    m = rng.random((B, N)) < 0.7
    new = far.update_reward_stats(l, slots, v, m)
    for k, envs in ref.pooled_groups([2, 0, 2]).items():
        x = np.concatenate([v[:, n][m[:, n]] for n in envs]).astype(np.float64)
        c0 = 1e-4
        tot = c0 + len(x)
        mean = x.mean() * len(x) / tot
        var = (1.0 * c0 + x.var() * len(x) + x.mean() ** 2 * c0 * len(x) / tot) / tot
        np.testing.assert_allclose(float(new.rew.mean[k]), mean, rtol=1e-4)
        np.testing.assert_allclose(float(new.rew.var[k]), var, rtol=1e-4)
        np.testing.assert_allclose(float(new.rew.count[k]), tot, rtol=1e-6)
    assert float(new.rew.count[1]) == pytest.approx(1e-4)
    np.testing.assert_allclose(np.asarray(far.reward_std(new, slots)), np.sqrt(np.asarray(new.rew.var)[[2, 0, 2]] + 1e-8))


def test_prediction_errors_use_each_envs_module():
    C, N, B = 3, 3, 5
    l = L.init(SPEC, jax.random.PRNGKey(0), C, F)
    l = L.fresh_modules(SPEC, l, jnp.arange(1, 3), jnp.ones(2, bool), jax.random.PRNGKey(3))
    slots = jnp.array([2, 0, 2], jnp.int32)
    rng = np.random.default_rng(0)
    x = rng.normal(size=(B, N, OBS)).astype(np.float32)
    y = rng.normal(size=(B, N, F)).astype(np.float32)
    err = np.asarray(far.prediction_errors(SPEC, l, slots, x, y))
    for n in range(N):
        p = jax.tree.map(lambda a: a[int(slots[n])], l.params)
        expect = 0.5 * np.sum((np.asarray(SPEC.apply(p, x[:, n])) - y[:, n]) ** 2, axis=-1)
        np.testing.assert_allclose(err[:, n], expect, rtol=1e-5)


def test_every_env_fragments_in_the_same_step():
    """16 envs fragment at once: 16 distinct never-used slots in env order, each with a fresh predictor.

    (These sizes also guard against a hang of vmapped orthogonal inits inside the scan program on CPU.)
    """
    N, T, C = 16, 16, 50
    cfg = FARConfig(capacity=C, rho=10.0, warmup=5)
    l = L.init(SPEC, jax.random.PRNGKey(0), C, K)
    rng = np.random.default_rng(0)
    s = (1.0 + 0.1 * rng.random((T, N))).astype(np.float32)
    s[8] = 1000.0
    phi = rng.normal(size=(T, N, K)).astype(np.float32)
    before = _flat_params(l)
    l, state, d = jax.jit(lambda l, s, p: far.decide(cfg, SPEC, l, far.init_state(N), s, p, jax.random.PRNGKey(1)))(l, s, phi)
    np.testing.assert_array_equal(np.asarray(d.event[8]), [far.FRAGMENT] * N)
    np.testing.assert_array_equal(np.asarray(state.slot), np.arange(1, N + 1))
    after = _flat_params(l)
    changed = np.abs(after - before).max(axis=1) > 0
    np.testing.assert_array_equal(changed, np.isin(np.arange(C), np.arange(1, N + 1)))
    assert len({after[i].tobytes() for i in range(1, N + 1)}) == N  # distinct random inits


@pytest.mark.slow
def test_decide_and_train_vmap_over_seeds_like_separate_calls():
    """Seeds packed with vmap (as the trainer does) give the same results as one call per seed."""
    cfg = dataclasses.replace(CONFIGS[0], capacity=6)
    N, T, S = 3, 16, 2
    rng = np.random.default_rng(4)
    protos = rng.normal(size=(10, K)) * 2.0
    streams = [make_stream(rng, T, N, protos) for _ in range(S)]
    s = np.stack([a for a, _ in streams])
    phi = np.stack([b for _, b in streams])
    ltms = [L.init(SPEC, jax.random.PRNGKey(i), 6, K) for i in range(S)]
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *ltms)
    states = jax.tree.map(lambda *xs: jnp.stack(xs), *[far.init_state(N)] * S)
    keys = jax.random.split(jax.random.PRNGKey(9), S)
    x = rng.normal(size=(S, T, N, OBS)).astype(np.float32)

    def one(l, st, s, p, k, xx):
        l, st, d = far.decide(cfg, SPEC, l, st, s, p, k)
        l, info = far.train_modules(SPEC, l, d.start_slot, xx, p[..., :F], d.scored, k, 0.5)
        return l, st, d.event, info["loss"]

    packed = jax.jit(jax.vmap(one))(stacked, states, s, phi, keys, x)
    assert (np.asarray(packed[2]) == far.FRAGMENT).any()  # the packed call fragments (fresh inits run)
    for i in range(S):
        single = jax.jit(one)(ltms[i], far.init_state(N), s[i], phi[i], keys[i], x[i])
        for a, b in zip(jax.tree.leaves(single), jax.tree.leaves(jax.tree.map(lambda v: v[i], packed))):
            np.testing.assert_allclose(np.asarray(a, np.float64), np.asarray(b, np.float64), rtol=1e-5, atol=1e-6)


# ----------------------------------------------------------------------------------------------
# After an event the new module scores, normalizes and trains (far.score_and_decide, train_segments)
# ----------------------------------------------------------------------------------------------


def _room_rollout(rng, protos, T, N):
    """Envs that stay in a room for a few steps; the targets (and keys) are the room's prototype."""
    room = np.empty((T, N), int)
    room[0] = rng.integers(len(protos), size=N)
    for t in range(1, T):
        move = rng.random(N) < 0.25
        room[t] = np.where(move, rng.integers(len(protos), size=N), room[t - 1])
    y = (protos[room] + 0.05 * rng.normal(size=(T, N, protos.shape[1]))).astype(np.float32)
    x = (rng.normal(size=(T, N, OBS)) + 2.0 * room[..., None]).astype(np.float32)
    return jnp.asarray(x), jnp.asarray(y)


@pytest.mark.slow
@pytest.mark.parametrize("cap", [1, 0])
def test_score_and_decide_and_train_segments_equal_the_reference(cap):
    """cap 1: the later pass unrolled behind a cond; cap 0 (unlimited events): the while loop over
    as many segments as the most events of any env."""
    cfg = FARConfig(capacity=8, rho=1.2, test="ratio", psi=0.9, cos_skip=1.0, warmup=2, events_per_rollout=cap)
    N, T, gamma = 4, 12, 0.9
    rng = np.random.default_rng(cap)
    protos = rng.normal(size=(4, F)) * 2.0
    l = L.init(SPEC, jax.random.PRNGKey(0), cfg.capacity, F)
    state, filt = far.init_state(N), jnp.zeros(N, jnp.float32)
    sd = jax.jit(lambda l, st, x, y, f, k: far.score_and_decide(cfg, SPEC, l, st, x, y, f, gamma, k))
    sd_old = jax.jit(lambda l, st, x, y, f, k: far.score_and_decide(cfg, SPEC, l, st, x, y, f, gamma, k, rescore=False))
    train = jax.jit(lambda l, d, x, y, k: far.train_segments(SPEC, l, d, x, y, k, 0.5, max_events=cap))
    seen = {far.FRAGMENT: 0, far.RECALL: 0, "two segments": 0}
    for call in range(4):
        x, y = _room_rollout(rng, protos, T, N)
        key = jax.random.PRNGKey(100 + call)
        new_l, new_state, new_filt, err, reward, dec = sd(l, state, x, y, filt, key)
        *_, dec_old = sd_old(l, state, x, y, filt, key)
        np.testing.assert_array_equal(np.asarray(dec.event), np.asarray(dec_old.event))  # one decision pass
        event, dst = np.asarray(dec.event), np.asarray(dec.dst)
        seen[far.FRAGMENT] += int((event == far.FRAGMENT).sum())
        seen[far.RECALL] += int((event == far.RECALL).sum())
        seen["two segments"] += int(((event != far.NONE).sum(0) >= 2).sum())
        # The reference, from the LTM as the decision left it (new modules: fresh statistics).
        fresh = set(dst[event == far.FRAGMENT].tolist())
        rew0 = {c: (0.0, 1.0, 1e-4) if c in fresh else (float(l.rew.mean[c]), float(l.rew.var[c]), float(l.rew.count[c]))
                for c in range(cfg.capacity)}
        errors = {c: np.asarray(far.prediction_errors(SPEC, new_l, jnp.full((N,), c, jnp.int32), x, y), np.float64)
                  for c in range(cfg.capacity)}
        r_err, r_reward, r_filt, r_rew, passes = ref.score_and_assign(errors, np.asarray(state.slot), event, dst,
                                                                      np.asarray(filt), gamma, rew0)
        np.testing.assert_allclose(np.asarray(err), r_err, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(np.asarray(reward), r_reward, rtol=1e-4, atol=1e-6)
        np.testing.assert_allclose(np.asarray(new_filt), r_filt, rtol=1e-5, atol=1e-6)
        for c in range(cfg.capacity):
            np.testing.assert_allclose([float(new_l.rew.mean[c]), float(new_l.rew.var[c]), float(new_l.rew.count[c])],
                                       r_rew[c], rtol=1e-4, atol=1e-7, err_msg=f"slot {c}")
        # Training: one train_modules pass per segment index, with the reference's slots and masks.
        expect = new_l
        for k, (slots, mask) in enumerate(passes):
            slots = jnp.asarray([s if s is not None else 0 for s in slots], jnp.int32)
            kk = key if k == 0 else jax.random.fold_in(key, k)
            expect, _ = TRAIN(SPEC, expect, slots, x, y, jnp.asarray(mask), kk, 0.5)
        got, loss_sum, count = train(new_l, dec, x, y, key)
        np.testing.assert_allclose(_flat_params(got), _flat_params(expect), rtol=1e-5, atol=1e-6)
        assert float(count) > 0 and np.isfinite(float(loss_sum))
        l, state, filt = got, new_state, new_filt
    assert seen[far.FRAGMENT] > 0 and seen[far.RECALL] > 0, seen
    if cap != 1:
        assert seen["two segments"] > 0, seen


@pytest.mark.slow
def test_without_events_both_rules_agree_and_the_new_module_trains_only_under_the_new_rule():
    N, T = 3, 8
    rng = np.random.default_rng(5)
    x = jnp.asarray(rng.normal(size=(T, N, OBS)).astype(np.float32))
    y = jnp.asarray(rng.normal(size=(T, N, F)).astype(np.float32))
    l = L.init(SPEC, jax.random.PRNGKey(0), 6, F)
    filt = jnp.zeros(N, jnp.float32)
    quiet = FARConfig(capacity=6, rho=1e6, psi=0.999999, warmup=0)
    new = far.score_and_decide(quiet, SPEC, l, far.init_state(N), x, y, filt, 0.9, jax.random.PRNGKey(1))
    old = far.score_and_decide(quiet, SPEC, l, far.init_state(N), x, y, filt, 0.9, jax.random.PRNGKey(1), rescore=False)
    assert not np.asarray(new[-1].event).any()
    for a, b in zip(jax.tree.leaves(new), jax.tree.leaves(old)):  # equal up to XLA's float rounding
        np.testing.assert_allclose(np.asarray(a, np.float64), np.asarray(b, np.float64), rtol=1e-6, atol=1e-7)
    # Env 1 fragments at step 3: under the new rule its new module trains on steps 3..7, under the
    # old one on nothing.
    s = (1.0 + 0.1 * rng.random((T, N))).astype(np.float32)  # std > 0: the test may fire
    s[3, 1] = 100.0
    cfg = FARConfig(capacity=6, rho=10.0, psi=0.999999, cos_skip=1.0, warmup=2)
    l2, _, dec = far.decide(cfg, SPEC, l, far.init_state(N), jnp.asarray(s), y, jax.random.PRNGKey(2))
    new_slot = int(dec.dst[3, 1])
    assert int(dec.event[3, 1]) == far.FRAGMENT and new_slot != 0
    seg = np.asarray(far.event_segments(dec))
    np.testing.assert_array_equal(seg[:, 1], [0, 0, 0, 1, 1, 1, 1, 1])
    np.testing.assert_array_equal(np.asarray(far.segment_slots(dec, jnp.asarray(seg), 1))[1], new_slot)
    before = _flat_params(l2)[new_slot]
    trained_new, _, _ = far.train_segments(SPEC, l2, dec, x, y, jax.random.PRNGKey(3), 1.0)
    trained_old, _, _ = far.train_segments(SPEC, l2, dec, x, y, jax.random.PRNGKey(3), 1.0, rescore=False)
    assert np.abs(_flat_params(trained_new)[new_slot] - before).max() > 0
    np.testing.assert_array_equal(_flat_params(trained_old)[new_slot], before)
