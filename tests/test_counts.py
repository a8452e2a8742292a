"""Count table: exact counts against a dict, lazy decay against the eager rule, jit/vmap use."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from farc_jax import counts


@pytest.fixture(scope="module")
def trajectory():
    """2000 egocentric views of a random policy in MultiRoom-N6 (4 envs x 500 steps, host steps)."""
    from farc_jax.envs.envpool_minigrid import record_views

    return record_views("MiniGrid-MultiRoom-N6-v0", 4, 500, seed=0)


def test_table_counts_equal_an_exact_dict(trajectory):
    rep = counts.collision_report(trajectory, size=1 << 14, probe=8, batch=4)
    assert rep["visits"] == 2000
    assert 50 < rep["distinct"] < 2000  # revisits exist
    assert rep["fingerprint_clashes"] == 0 and rep["evictions"] == 0
    assert rep["collision_rate"] == 0.0
    np.testing.assert_array_equal(rep["table_counts"], rep["exact_counts"])
    # Keyed by the MD5 of the view (the paper's key) the counts are the same.
    assert rep["md5_distinct"] == rep["distinct"]
    assert rep["table_vs_md5_wrong_visits"] == rep["md5_vs_exact_wrong_visits"] == 0


def test_collision_rate_reports_the_errors_of_a_small_table(trajectory):
    rep = counts.collision_report(trajectory, size=64, probe=4, batch=4)
    assert rep["distinct"] > 64 and rep["evictions"] > 0
    wrong = rep["table_counts"] != rep["exact_counts"]
    assert rep["wrong_visits"] == int(wrong.sum()) > 0
    assert rep["table_vs_md5_wrong_visits"] == rep["wrong_visits"] and rep["load"] == rep["distinct"] / 64
    assert rep["collision_rate"] == pytest.approx(wrong.mean())
    # Without fingerprint clashes nothing merges: an eviction only ever loses counts.
    assert rep["fingerprint_clashes"] == 0
    assert np.all(rep["table_counts"] <= rep["exact_counts"])


def _as_obs(keys):
    """Small integer keys as 2-byte observations."""
    keys = np.asarray(keys, np.int64)
    return np.stack([keys % 256, keys // 256], axis=-1).astype(np.uint8)


@pytest.mark.parametrize("gamma", [0.9, 0.999, 1.0])
def test_lazy_decay_equals_eager_decay(gamma):
    rng = np.random.default_rng(1)
    ticks, batch, n_keys = 60, 5, 12
    # Uneven key frequencies and ticks with no visits of a key: gaps of many ticks get decayed.
    visits = rng.choice(n_keys, size=(ticks, batch), p=np.arange(1, n_keys + 1) / np.sum(np.arange(1, n_keys + 1)))
    eager = counts.eager_counts([list(v) for v in visits], gamma)

    table = counts.init(256, 2, gamma=gamma, probe=4)

    def run(tab, xs):
        return jax.lax.scan(lambda tab, x: counts.visit(tab, x[0], x[1])[:2], tab, xs)

    table, got = jax.jit(run)(table, (jnp.asarray(_as_obs(visits)), jnp.arange(ticks, dtype=jnp.int32)))
    got = np.asarray(got)
    for t in range(ticks):
        for j, k in enumerate(visits[t]):
            # A key's last visit in a tick sees the eager count after the tick; earlier ones fewer visits.
            later = int(np.sum(visits[t, j + 1 :] == k))
            np.testing.assert_allclose(got[t, j], eager[t][k] - later, rtol=1e-5)
    # Read-only lookups at a later tick decay every count, seen or not since.
    final = counts.eager_counts([list(v) for v in visits] + [[]] * 25, gamma)[-1]
    looked = np.asarray(counts.lookup(table, jnp.asarray(_as_obs(np.arange(n_keys + 3))), ticks + 24))
    want = np.array([final.get(k, 0.0) for k in range(n_keys + 3)])
    np.testing.assert_allclose(looked, want, rtol=1e-5)
    assert np.all(looked[n_keys:] == 0)


def test_decay_raises_the_reward_of_an_early_observation():
    """The first observation, visited often early then never again, looks novel again under decay."""
    first = _as_obs([0])
    others = _as_obs(np.arange(1, 201))
    out = {}
    for gamma in (0.999, 1.0):
        tab = counts.init(1024, 2, gamma=gamma)
        tab, c, _ = counts.visit(tab, jnp.asarray(np.repeat(first, 50, axis=0)), 0)
        assert float(c[-1]) == pytest.approx(50.0)
        tab, _, _ = counts.visit(tab, jnp.asarray(others), 1)
        out[gamma] = float(counts.peek_reward(tab, jnp.asarray(first), 3000)[0])
    assert out[1.0] == pytest.approx(1 / np.sqrt(51))
    assert out[0.999] == pytest.approx(1 / np.sqrt(50 * 0.999**3000 + 1), rel=1e-4)
    assert out[0.999] > 3 * out[1.0]


def test_mask_reward_hash_and_vmap_over_seeds():
    obs = jnp.asarray(_as_obs([3, 3, 4, 5]))
    tab = counts.init(64, 2)
    tab, c, ev = counts.visit(tab, obs, 0, mask=jnp.array([True, True, False, True]))
    np.testing.assert_allclose(np.asarray(c), [1, 2, 0, 1])
    np.testing.assert_allclose(np.asarray(counts.reward(c)), [1, 1 / np.sqrt(2), 1, 1], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(counts.lookup(tab, obs, 5)), [2, 2, 0, 1])
    assert not np.asarray(ev).any()

    # The hash depends on the bytes only, not on the batch layout.
    img = jnp.asarray(np.random.default_rng(0).integers(0, 11, size=(2, 3, 7, 7, 3), dtype=np.uint8))
    coef = counts.init(64, 147).coef
    h_a, f_a = counts.hash_obs(coef, img)
    h_b, f_b = counts.hash_obs(coef, img.reshape(6, 7, 7, 3))
    np.testing.assert_array_equal(np.asarray(h_a).reshape(-1), np.asarray(h_b))
    np.testing.assert_array_equal(np.asarray(f_a).reshape(-1), np.asarray(f_b))
    assert len(set(np.asarray(f_b).tolist())) == 6 and np.all(np.asarray(f_b) != 0)

    # Packed seeds: one table per seed, vmapped.
    tabs = jax.vmap(lambda _: counts.init(64, 2, gamma=0.5))(jnp.arange(2))
    both = jnp.stack([jnp.asarray(_as_obs([1, 1])), jnp.asarray(_as_obs([1, 2]))])
    tabs, c, _ = jax.jit(jax.vmap(lambda t, o: counts.visit(t, o, 0)))(tabs, both)
    np.testing.assert_allclose(np.asarray(c), [[1, 2], [1, 1]])


def test_bad_tables_are_refused():
    with pytest.raises(ValueError, match="smaller than the probe"):
        counts.init(4, 2, probe=8)
    with pytest.raises(ValueError, match="gamma must be in"):
        counts.init(64, 2, gamma=1.5)


def test_command_line_report(capsys):
    """`farc count-collisions`: one JSON line per table size; a size that is no power of two stops."""
    import json

    from farc_jax.commands import count_collisions

    assert count_collisions.main(["--env", "MiniGrid-MultiRoom-N2-S4-v0", "--envs", "2", "--steps", "100", "--size", "256"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["visits"] == 200 and rep["size"] == 256 and 0 <= rep["collision_rate"] < 1
    assert count_collisions.main(["--size", "100"]) == 2
    assert "power of two" in capsys.readouterr().err


@pytest.mark.slow
def test_command_line_report_on_a_runs_policy(tmp_path, capsys):
    """`--run`: the views every env of a MiniGrid run's seed 0 sees under its checkpoint's policy."""
    import json

    from farc_jax import run
    from farc_jax.commands import count_collisions
    from farc_jax.config import replace
    from farc_jax.presets import preset

    cfg = replace(preset("minigrid-test"), run_dir=str(tmp_path), name="mg")
    run.train(cfg, "test", log=lambda *a: None)
    assert count_collisions.main(["--run", str(tmp_path / "mg"), "--steps", "20", "--size", "1024"]) == 0
    rep = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rep["views"].startswith("policy of") and rep["visits"] == 20 * cfg.env.num_envs
    assert rep["md5_distinct"] == rep["distinct"] and rep["table_vs_md5_wrong_visits"] == 0


def test_visits_update_a_large_table_in_place():
    """A visit costs about the same in a 2^20-slot table as in a 2^10 one (no whole-table copy)."""
    import time

    obs = jnp.asarray(np.random.default_rng(0).integers(0, 11, size=(100, 16, 7, 7, 3), dtype=np.uint8))
    xs = (obs, jnp.arange(100, dtype=jnp.int32))
    took = {}
    for size in (1 << 10, 1 << 20):
        tab = counts.init(size, 147, gamma=0.999)
        f = jax.jit(lambda tab, xs: jax.lax.scan(lambda tb, x: counts.visit(tb, x[0], x[1])[:2], tab, xs))
        jax.block_until_ready(f(tab, xs))
        t0 = time.perf_counter()
        jax.block_until_ready(f(tab, xs))
        took[size] = time.perf_counter() - t0
    # Copying 12 MiB per visit would make the large table ~100x slower.
    assert took[1 << 20] < 10 * took[1 << 10] + 0.05, took
