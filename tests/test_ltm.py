"""The LTM pytree's operations against plain-Python/NumPy statements of the same rules."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import far_reference as ref
from farc_jax import ltm as L

SPEC = L.mlp_spec(5, 8, 4, 1e-2)
ALLOC = jax.jit(L.allocate_lru)


@settings(max_examples=60, deadline=None)
@given(data=st.data(), C=st.sampled_from([1, 4, 7]), N=st.sampled_from([1, 5]))
def test_allocate_lru_equals_reference(data, C, N):
    last_used = data.draw(st.lists(st.integers(-1, 5), min_size=C, max_size=C))
    protected = data.draw(st.lists(st.booleans(), min_size=C, max_size=C))
    want = data.draw(st.lists(st.booleans(), min_size=N, max_size=N))
    l = L.init(SPEC, jax.random.PRNGKey(0), C, 3).replace(last_used=jnp.asarray(last_used, jnp.int32))
    slots, ok = ALLOC(l, jnp.asarray(want), jnp.asarray(protected))
    r_slots, r_ok = ref.allocate_lru(last_used, want, {c for c in range(C) if protected[c]})
    np.testing.assert_array_equal(np.asarray(ok), r_ok)
    np.testing.assert_array_equal(np.asarray(slots), [s if o else C for s, o in zip(r_slots, r_ok)])
    got = np.asarray(slots)[np.asarray(ok)]
    assert len(set(got)) == len(got)
    assert not np.asarray(protected)[got].any()


def test_allocate_lru_prefers_never_used_then_oldest():
    l = L.init(SPEC, jax.random.PRNGKey(0), 6, 3).replace(last_used=jnp.array([9, 3, -1, 7, 1, -1], jnp.int32))
    slots, ok = L.allocate_lru(l, jnp.array([True, False, True, True, True]), jnp.array([False, False, False, False, True, False]))
    # Never used 2 and 5 first, then the oldest unprotected (slot 4, stamp 1, is protected): 1, 3.
    np.testing.assert_array_equal(np.asarray(slots), [2, 6, 5, 1, 3])
    np.testing.assert_array_equal(np.asarray(ok), [True, False, True, True, True])


def test_init_has_one_live_module_and_optional_key():
    key = jnp.array([3.0, 4.0, 0.0])
    l = L.init(SPEC, jax.random.PRNGKey(0), 4, 3, initial_key=key)
    np.testing.assert_array_equal(np.asarray(l.live), [True, False, False, False])
    np.testing.assert_array_equal(np.asarray(l.key_valid), [True, False, False, False])
    np.testing.assert_allclose(np.asarray(l.key[0]), [0.6, 0.8, 0.0], rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(l.last_used), [0, -1, -1, -1])
    fresh = SPEC.init(jax.random.PRNGKey(0))
    for a, b in zip(jax.tree.leaves(fresh), jax.tree.leaves(l.params)):
        np.testing.assert_array_equal(np.asarray(b[0]), np.asarray(a))
        assert b.shape == (4,) + a.shape
    with pytest.raises(ValueError, match="capacity"):
        L.init(SPEC, jax.random.PRNGKey(0), 0, 3)


def test_gather_scatter_round_trip_with_duplicates():
    l = L.init(SPEC, jax.random.PRNGKey(0), 5, 3)
    l = L.fresh_modules(SPEC, l, jnp.array([1, 2, 3, 4]), jnp.ones(4, bool), jax.random.PRNGKey(1))
    slots = jnp.array([3, 1, 3])
    params, opt = L.gather(SPEC, l, slots)
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(l.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b)[[3, 1, 3]])
    bumped = jax.tree.map(lambda x: x + 1.0, params)
    l2 = L.scatter(SPEC, l, slots, bumped, opt)
    for a, b in zip(jax.tree.leaves(l2.params), jax.tree.leaves(l.params)):
        a, b = np.asarray(a), np.asarray(b)
        np.testing.assert_allclose(a[[1, 3]], b[[1, 3]] + 1.0, rtol=1e-6)
        np.testing.assert_array_equal(a[[0, 2, 4]], b[[0, 2, 4]])


def test_fresh_modules_draw_distinct_inits_and_reset_statistics():
    l = L.init(SPEC, jax.random.PRNGKey(0), 4, 3)
    l = l.replace(count=l.count + 7.0, mean=l.mean + 2.0, m2=l.m2 + 1.0)
    l = L.fresh_modules(SPEC, l, jnp.array([2, 3, 1]), jnp.array([True, True, False]), jax.random.PRNGKey(5))
    np.testing.assert_array_equal(np.asarray(l.count), [7.0, 7.0, 0.0, 0.0])
    np.testing.assert_array_equal(np.asarray(l.rew.var), [1.0, 1.0, 1.0, 1.0])
    kernel = [x for x in jax.tree.leaves(l.params) if x.ndim == 3][0]
    assert np.abs(np.asarray(kernel[2] - kernel[3])).max() > 0.1
    assert np.abs(np.asarray(kernel[1])).max() == 0.0  # not ok: untouched (still empty)
    adam_count = [x for x in jax.tree.leaves(l.opt_state) if x.dtype == jnp.int32][0]
    np.testing.assert_array_equal(np.asarray(adam_count), [0, 0, 0, 0])


@pytest.mark.slow
def test_fresh_copies_behind_a_condition_and_after_reads_change_no_value():
    """The pieces that keep the LTM out of conditionals: with `draw` False the copies are zeros and
    a write with no `ok` changes nothing; with `draw` True they are `fresh_modules`' own draw; and
    `after_reads` returns the LTM unchanged."""
    l = L.init(SPEC, jax.random.PRNGKey(0), 4, 3)
    l = L.fresh_modules(SPEC, l, jnp.arange(4), jnp.ones(4, bool), jax.random.PRNGKey(1))
    slots, ok, key = jnp.array([2, 3]), jnp.array([True, False]), jax.random.PRNGKey(5)
    zeros = jax.jit(lambda k: L.fresh_copies(SPEC, 2, k, draw=jnp.bool_(False)))(key)
    assert all(not np.asarray(x).any() for x in jax.tree.leaves(zeros))
    same = L.fresh_modules(SPEC, l, slots, jnp.zeros(2, bool), key, zeros)
    drawn = jax.jit(lambda k: L.fresh_copies(SPEC, 2, k, draw=jnp.bool_(True)))(key)
    for a, b in zip(jax.tree.leaves(L.fresh_modules(SPEC, l, slots, ok, key, drawn)),
                    jax.tree.leaves(L.fresh_modules(SPEC, l, slots, ok, key))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    params, _ = L.gather(SPEC, l, jnp.array([1, 3]))
    for before in (same, L.after_reads(l, params)):
        for a, b in zip(jax.tree.leaves(before), jax.tree.leaves(l)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_best_key_equals_numpy():
    rng = np.random.default_rng(0)
    keys = rng.normal(size=(6, 5)).astype(np.float32)
    valid = np.array([True, False, True, True, False, True])
    feats = rng.normal(size=(4, 5)).astype(np.float32)
    feats[1] = keys[1] * 3  # matches only an invalid key
    l = L.init(SPEC, jax.random.PRNGKey(0), 6, 5)
    l = l.replace(key=L.unit(jnp.asarray(keys)), key_valid=jnp.asarray(valid))
    best, slot = L.best_key(l, jnp.asarray(feats))
    kn = keys / np.linalg.norm(keys, axis=1, keepdims=True)
    fn = feats / np.linalg.norm(feats, axis=1, keepdims=True)
    sim = np.where(valid[None], fn @ kn.T, -np.inf)
    np.testing.assert_allclose(np.asarray(best), sim.max(1), rtol=1e-5)
    np.testing.assert_array_equal(np.asarray(slot), sim.argmax(1))
    empty = L.init(SPEC, jax.random.PRNGKey(0), 6, 5)
    best, slot = L.best_key(empty, jnp.asarray(feats))
    assert np.isneginf(np.asarray(best)).all() and (np.asarray(slot) == 6).all()


@pytest.mark.slow
def test_bf16_storage_halves_memory_and_rounds_without_bias():
    spec16 = L.mlp_spec(5, 8, 4, 1e-2, storage_dtype="bfloat16")
    l32 = jax.eval_shape(lambda: L.init(SPEC, jax.random.PRNGKey(0), 10, 3))
    l16 = jax.eval_shape(lambda: L.init(spec16, jax.random.PRNGKey(0), 10, 3))
    b32 = L.nbytes((l32.params, l32.opt_state))
    b16 = L.nbytes((l16.params, l16.opt_state))
    assert b16 < 0.52 * b32
    # Stochastic rounding: the mean of many roundings of x is x, far below bf16's resolution.
    x = jnp.full((4000,), 1.0 + 2.0**-10, jnp.float32)  # halfway-free value between bf16 neighbours
    y = L._stochastic_round_bf16(jax.random.PRNGKey(0), x).astype(jnp.float32)
    assert set(np.unique(np.asarray(y))) <= {1.0, 1.0 + 2.0**-7}
    assert abs(float(y.mean()) - (1.0 + 2.0**-10)) < 2.0**-12
    # Copies of one slot round identically.
    l = L.init(spec16, jax.random.PRNGKey(0), 3, 3)
    params, opt = L.gather(spec16, l, jnp.array([1, 1]))
    params = jax.tree.map(lambda p: p + 0.001, params)
    stored = L._to_storage(spec16, params, jnp.array([1, 1]), jax.random.PRNGKey(3))
    for x in jax.tree.leaves(stored):
        assert x.dtype == jnp.uint16  # bfloat16 bit patterns (ModuleSpec.array_dtype)
        np.testing.assert_array_equal(np.asarray(x[0]), np.asarray(x[1]))
    l = L.scatter(spec16, l, jnp.array([1, 1]), params, opt, rng=jax.random.PRNGKey(3))
    assert all(x.dtype == jnp.uint16 for x in jax.tree.leaves(l.params))
    # Read back: the stored bfloat16 values, within bf16's resolution of what was written.
    back, _ = L.gather(spec16, l, jnp.array([1]))
    for a, b in zip(jax.tree.leaves(back), jax.tree.leaves(params)):
        assert a.dtype == jnp.float32
        np.testing.assert_allclose(np.asarray(a[0]), np.asarray(b[0]), rtol=2.0**-7, atol=1e-6)
        np.testing.assert_array_equal(np.asarray(a[0]), np.asarray(a[0]).astype(jnp.bfloat16).astype(np.float32))
