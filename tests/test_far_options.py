"""FARCuriosity's departures from the paper's rule (`FARConfig.held_fire`, `key_mode`, `key_stats`,
`query_window`): each held equal to tests/far_reference.py, the centroid update against NumPy, a
join by hand, frozen key statistics, and the paper's rule unchanged when every option is off."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import far_reference as ref
from farc_jax import curiosity, far
from farc_jax import ltm as L
from farc_jax.config import FARConfig, replace
from farc_jax.presets import preset
from farc_jax.stats import RunningMeanStd
from test_far import CONFIGS, K, SPEC, _decide, make_stream, run_and_compare

OPTIONS = [
    dict(held_fire="join"),
    dict(key_mode="centroid"),
    dict(query_window=4),
    dict(held_fire="join", key_mode="centroid", query_window=8),
    dict(held_fire="join", key_mode="centroid", query_window=8, gate_features="observation"),
]
"""Each option alone and all three (frozen key statistics change only the features decide is
given: `test_frozen_keys_do_not_move_with_the_running_statistics`)."""


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(seed=st.integers(0, 2**31 - 1), base=st.sampled_from(CONFIGS), option=st.sampled_from(OPTIONS),
       use_initial_key=st.booleans())
def test_every_option_equals_the_reference(seed, base, option, use_initial_key):
    cfg = dataclasses.replace(base, **option)
    run_and_compare(cfg, capacity=6, N=4, T=24, calls=3, seed=seed, reset_events=True, use_initial_key=use_initial_key)


def test_option_streams_make_joins():
    """The streams of the reference test do make joins under `held_fire` join (not a vacuous test)."""
    joins = 0
    for seed in range(4):
        cfg = dataclasses.replace(CONFIGS[0], capacity=6, held_fire="join")
        rng = np.random.default_rng(seed)
        protos = rng.normal(size=(10, K)) * 2.0
        r = ref.RefLTM.create(6, protos[0])
        slots, events = [0] * 4, [0] * 4
        for _ in range(3):
            s, phi = make_stream(rng, 24, 4, protos)
            slots, events, records, _ = ref.decide(cfg, r, slots, events, s, phi)
            joins += sum(ev == ref.JOIN for row in records for ev, *_ in row)
    assert joins > 0


def _warm_ltm(keys: dict[int, np.ndarray]):
    """An LTM of 4 slots whose modules at `keys` are live, keyed and warm (30 surprisals of mean 1)."""
    l = L.init(SPEC, jax.random.PRNGKey(0), 4, K)
    for slot, key in keys.items():
        l = L.set_key(l, slot, jnp.asarray(key))
        l = l.replace(live=l.live.at[slot].set(True), last_used=l.last_used.at[slot].set(0),
                      created=l.created.at[slot].set(0))
    return l.replace(count=l.count.at[:].set(30.0), mean=l.mean.at[:].set(1.0), m2=l.m2.at[:].set(3.0))


def test_join_moves_exactly_the_held_envs_to_the_holding_keys_slot():
    e = np.eye(K, dtype=np.float32)
    l = _warm_ltm({0: e[0], 1: e[1]})
    # Env 0 fires, held by slot 1's key (cos 0.96 >= cos_skip 0.75, < psi): joins slot 1. Env 1
    # fires, held by its own module's key: stays. Env 2 does not fire, near slot 1's key: stays.
    # Env 3 fires, no key within cos_skip: fragments.
    s = np.array([[10.0, 10.0, 1.0, 10.0]], np.float32)
    phi = np.stack([e[1] + 0.3 * e[2], e[0] + 0.3 * e[2], e[1] + 0.3 * e[2], e[3]])[None].astype(np.float32)
    state = far.FARState(slot=jnp.zeros(4, jnp.int32), events=jnp.zeros(4, jnp.int32))
    base = FARConfig(capacity=4, rho=4.0, warmup=5, psi=0.99, cos_skip=0.75)
    for held_fire, want_event, want_slot in (
        ("skip", [far.NONE, far.NONE, far.NONE, far.FRAGMENT], [0, 0, 0, 2]),
        ("join", [far.JOIN, far.NONE, far.NONE, far.FRAGMENT], [1, 0, 0, 2]),
    ):
        cfg = dataclasses.replace(base, held_fire=held_fire)
        out, st_, d = _decide(cfg, True)(l, state, s, phi, jax.random.PRNGKey(1))
        np.testing.assert_array_equal(np.asarray(d.event[0]), want_event)
        np.testing.assert_array_equal(np.asarray(st_.slot), want_slot)
        np.testing.assert_array_equal(np.asarray(d.gate[0]), [7, 7, 3, 5])  # tested | blocked | fired bits
        assert int(far.summary(out, d)["joins"]) == (held_fire == "join")
        # A join is an event: the env's later samples belong to the slot it joined.
        assert int(st_.events[0]) == (held_fire == "join")


def test_centroid_update_equals_numpy_over_a_rollout_with_events():
    rng = np.random.default_rng(3)
    protos = rng.normal(size=(6, K)) * 2.0
    cfg = dataclasses.replace(CONFIGS[1], capacity=8, key_mode="centroid")
    l = L.init(SPEC, jax.random.PRNGKey(0), 8, K, initial_key=jnp.asarray(protos[0]))
    state = far.init_state(5, K)
    decide = _decide(cfg, True)
    events = 0
    for call in range(3):
        s, phi = make_stream(rng, 32, 5, protos)
        before = jax.device_get(l)
        l, state, d = decide(l, state, s, phi, jax.random.PRNGKey(call))
        ev, dst = np.asarray(d.event), np.asarray(d.dst)
        events += int((ev == far.FRAGMENT).sum())
        u = phi / np.linalg.norm(phi, axis=-1, keepdims=True)
        centroid, count = np.asarray(before.centroid, np.float64), np.asarray(before.key_count, np.float64)
        for t, n in zip(*np.nonzero(ev == far.FRAGMENT)):  # a new module's centroid starts at its key
            centroid[dst[t, n]], count[dst[t, n]] = u[t, n], 0.0
        sums = np.zeros_like(centroid)
        np.add.at(sums, dst.ravel(), u.reshape(-1, K))
        new = np.bincount(dst.ravel(), minlength=8).astype(np.float64)
        got = new > 0
        centroid[got] = (count[got, None] * centroid[got] + sums[got]) / (count[got] + new[got])[:, None]
        np.testing.assert_allclose(np.asarray(l.centroid), centroid, atol=1e-5)
        np.testing.assert_array_equal(np.asarray(l.key_count), count + new)
        keys = centroid[got] / np.linalg.norm(centroid[got], axis=-1, keepdims=True)
        np.testing.assert_allclose(np.asarray(l.key)[got], keys, atol=1e-5)
    assert events > 0


def test_every_option_off_is_the_papers_rule_bit_for_bit():
    """The defaults make the same decisions and the same LTM, to the bit, as before the options:
    keys untouched by the centroids the LTM tracks beside them."""
    rng = np.random.default_rng(5)
    protos = rng.normal(size=(6, K)) * 2.0
    cfg = dataclasses.replace(CONFIGS[0], capacity=6)
    explicit = dataclasses.replace(cfg, held_fire="skip", key_mode="entry", key_stats="running", query_window=1)
    l = L.init(SPEC, jax.random.PRNGKey(0), 6, K, initial_key=jnp.asarray(protos[0]))
    s, phi = make_stream(rng, 24, 4, protos)
    a = _decide(cfg, True)(l, far.init_state(4, K), s, phi, jax.random.PRNGKey(1))
    b = _decide(explicit, True)(l, far.init_state(4), s, phi, jax.random.PRNGKey(1))
    for x, y in zip(jax.tree.leaves(a[0]), jax.tree.leaves(b[0])):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    ref_ltm = ref.RefLTM.create(6, protos[0])
    ref.decide(cfg, ref_ltm, [0] * 4, [0] * 4, s, phi)
    for c in range(6):  # entry keys: the unit features of the observation each module was made at
        if ref_ltm.slots[c].key_valid:
            np.testing.assert_allclose(np.asarray(a[0].key[c]), ref_ltm.slots[c].key, atol=1e-6)
    assert (np.asarray(a[2].event) == far.FRAGMENT).any()


def _far_curiosity(key_stats: str):
    cfg = preset("minigrid-test")
    cfg = replace(cfg, method="far", far=replace(cfg.far, key_stats=key_stats))
    return cfg, curiosity.FARCuriosity(cfg, (7, 7, 3))


def test_frozen_keys_do_not_move_with_the_running_statistics():
    rng = np.random.default_rng(0)
    obs = rng.integers(0, 6, size=(3, 4, 7, 7, 3)).astype(np.uint8)
    other = rng.integers(0, 6, size=(64, 7, 7, 3)).astype(np.uint8)
    for key_stats in ("running", "frozen"):
        cfg, cur = _far_curiosity(key_stats)
        target = cur.init_target(jax.random.PRNGKey(0))
        warm = RunningMeanStd.create(cur.input_shape).update(cur.encode(obs.reshape(-1, 7, 7, 3)))
        state = cur.init(jax.random.PRNGKey(1), target, warm, obs[0])
        state = cur.after_warmup(state, target, warm, obs[0])
        moved = warm.update(cur.encode(other))  # the running statistics move on
        _, phi_warm = cur.features(target, warm, obs)
        _, phi_moved = cur.features(target, moved, obs)
        assert float(jnp.max(jnp.abs(phi_warm - phi_moved))) > 1e-3
        keys = cur.key_features(state, target, moved, obs, phi_moved)
        if key_stats == "frozen":  # under the warm-up's snapshot, whatever the running statistics are
            np.testing.assert_array_equal(np.asarray(keys), np.asarray(phi_warm))
        else:
            np.testing.assert_array_equal(np.asarray(keys), np.asarray(phi_moved))


def test_window_queries_are_the_running_mean_of_unit_features():
    rng = np.random.default_rng(1)
    u = rng.normal(size=(6, 2, K)).astype(np.float32)
    u /= np.linalg.norm(u, axis=-1, keepdims=True)
    q0 = rng.normal(size=(2, K)).astype(np.float32)
    got, last = far.window_queries(jnp.asarray(u), jnp.asarray(q0), 4)
    q, want = q0.astype(np.float64), []
    for t in range(6):
        q = 0.75 * q + 0.25 * u[t]
        want.append(q / np.linalg.norm(q, axis=-1, keepdims=True))
    np.testing.assert_allclose(np.asarray(got), np.stack(want), atol=1e-6)
    np.testing.assert_allclose(np.asarray(last), q, atol=1e-6)


@pytest.mark.parametrize("field, value, message", [
    ("held_fire", "always", "far.held_fire must be 'skip' or 'join', got 'always'"),
    ("key_mode", "median", "far.key_mode must be 'entry' or 'centroid', got 'median'"),
    ("key_stats", "moving", "far.key_stats must be 'running' or 'frozen', got 'moving'"),
    ("query_window", 0, "far.query_window must be at least 1, got 0"),
    ("gate_features", "both", "far.gate_features must be 'query' or 'observation', got 'both'"),
])
def test_bad_option_values_are_refused_in_one_sentence(field, value, message):
    from farc_jax.config import ConfigError

    cfg = preset("minigrid-test")
    with pytest.raises(ConfigError) as err:
        replace(cfg, method="far", far=replace(cfg.far, **{field: value})).validate()
    assert str(err.value) == message + "."


def test_the_observation_gate_without_a_window_is_refused():
    """With `query_window` 1 the query is the observation's unit phi, so `gate_features`
    observation would run the paper's rule under another name."""
    from farc_jax.config import ConfigError

    cfg = preset("minigrid-test")
    with pytest.raises(ConfigError) as err:
        replace(cfg, method="far", far=replace(cfg.far, gate_features="observation")).validate()
    assert str(err.value) == ("far.gate_features observation needs far.query_window > 1 (with one frame the query "
                              "is the observation, so the gate would be the paper's).")
    replace(cfg, method="far", far=replace(cfg.far, gate_features="observation", query_window=2)).validate()
