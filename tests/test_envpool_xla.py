"""The Atari step's compiled program does not name its pool: pools of one shape share it through
the persistent compilation cache, in one process and in the next, and it steps as envpool's own."""

import json
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from farc_jax import backend
from farc_jax.config import EnvConfig
from farc_jax.envs import atari, envpool_xla

pytestmark = pytest.mark.slow  # builds pools and compiles: not in `make test-fast`

cpu_targets = pytest.mark.skipif(
    jax.default_backend() != "cpu",
    reason="farc_jax's fixed-name targets are registered for the CPU backend only; on an accelerator the pools step "
           "through envpool's own targets (test_on_a_gpu_the_pools_step_through_envpools_own_gpu_targets)")

CFG = EnvConfig(num_envs=2, max_episode_steps=50, episodic_life=False)
STEPS = 20


def rollout(step, num_actions: int):
    """`STEPS` random steps of `step(handle, actions)` in one jit; returns every output."""

    def run(handle, key):
        def body(handle, k):
            handle, (obs, reward, terminated, truncated, info) = step(handle, jax.random.randint(k, (2,), 0, num_actions))
            return handle, (obs, reward, terminated, truncated, info)

        return jax.lax.scan(body, handle, jax.random.split(key, STEPS))

    return jax.jit(run)


def compiled(pool):
    """Compile `pool`'s rollout; returns it and the compilation cache's hits and misses meanwhile."""
    events = []

    def listen(event, **_):
        events.append(event)

    jax.monitoring.register_event_listener(listen)
    try:
        fn = rollout(pool.xla_step, pool.num_actions).lower(pool.handle, jax.random.PRNGKey(0)).compile()
    finally:
        jax.monitoring.unregister_event_listener(listen)
    return fn, events.count("/jax/compilation_cache/cache_hits"), events.count("/jax/compilation_cache/cache_misses")


@pytest.fixture(scope="module")
def first():
    """A pool of seed 0 and its compiled rollout (a hit or a miss: earlier tests may have compiled it)."""
    pool = atari.make_pool(CFG, 2, seed=0)
    pool.reset()
    fn, _, _ = compiled(pool)
    yield pool, fn
    pool.close()


@cpu_targets
def test_two_pools_share_one_executable_and_step_their_own_envs(first):
    pool, fn = first
    other = atari.make_pool(CFG, 2, seed=1)
    other.reset()
    fn_other, hits, misses = compiled(other)
    assert hits >= 1 and misses == 0  # the second pool's program is the first's, read from the cache
    key = jax.random.PRNGKey(0)
    lowered = [rollout(p.xla_step, p.num_actions).lower(p.handle, key).as_text() for p in (pool, other)]
    assert lowered[0] == lowered[1]
    obs = [np.asarray(f(p.handle, key)[1][0]) for f, p in ((fn, pool), (fn_other, other))]
    assert obs[0].shape == (STEPS, 2, 4, 84, 84)
    assert not np.array_equal(obs[0], obs[1])  # each program stepped its own pool's envs
    other.close()


def test_envpools_own_step_names_its_pool():
    """The control: envpool's `env.xla()` step lowers to a different program for every pool."""
    import envpool

    settings = atari.envpool_settings(CFG, 2, 0)
    texts = []
    for _ in range(2):
        env = envpool.make(f"{CFG.game}-v5", **settings)
        handle, _recv, _send, step = env.xla()
        texts.append(rollout(step, int(env.action_space.n)).lower(handle, jax.random.PRNGKey(0)).as_text())
        env.close()
    assert texts[0] != texts[1]


CHILD = """
import json, sys
sys.path.insert(0, "tests")
import test_envpool_xla as t
from farc_jax.envs import atari, envpool_xla
pool = atari.make_pool(t.CFG, 2, seed=5)
pool.reset()
_, hits, misses = t.compiled(pool)
print(json.dumps([hits, misses]))
"""


@cpu_targets
def test_a_second_process_hits_the_cache(first):
    """The child (same cache folder: conftest sets it in the environment) compiles nothing."""
    root = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, "-c", CHILD], cwd=root, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    hits, misses = json.loads(out.stdout.strip().splitlines()[-1])
    assert hits >= 1 and misses == 0  # the rollout (and the child's PRNG programs) read from the cache


@cpu_targets
def test_the_step_is_envpools_own_bit_for_bit():
    """The same seed and actions through envpool's own XLA step: every output equal."""
    import envpool

    pool = atari.make_pool(CFG, 2, seed=3)
    pool.reset()
    env = envpool.make(f"{CFG.game}-v5", **atari.envpool_settings(CFG, 2, 3))
    handle, _recv, _send, step = env.xla()
    env.reset()
    key = jax.random.PRNGKey(1)
    ours = jax.tree.map(np.asarray, rollout(pool.xla_step, pool.num_actions)(pool.handle, key)[1])
    theirs = jax.tree.map(np.asarray, rollout(step, int(env.action_space.n))(handle, key)[1])
    assert jax.tree.structure(ours) == jax.tree.structure(theirs)
    for a, b in zip(jax.tree.leaves(ours), jax.tree.leaves(theirs)):
        assert a.dtype == b.dtype
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(ours[0][0], ours[0][-1])  # the envs moved
    pool.close()
    env.close()


@cpu_targets
def test_a_handle_of_no_open_pool_is_refused():
    """A handle the registry does not hold (a freed pool, another process's) fails the step."""
    pool = atari.make_pool(CFG, 2, seed=0)
    fn = rollout(pool.xla_step, pool.num_actions)
    stranger = np.frombuffer((12345).to_bytes(8, sys.byteorder), dtype=np.uint8)
    with pytest.raises(Exception, match="names no open envpool pool"):
        jax.block_until_ready(fn(stranger, jax.random.PRNGKey(0)))
    pool.reset()
    obs = jax.block_until_ready(fn(pool.handle, jax.random.PRNGKey(0))[1][0])  # the pool steps on
    assert obs.shape == (STEPS, 2, 4, 84, 84)
    jax.effects_barrier()  # nothing of the refused call is left in JAX's runtime tokens
    pool.close()


@cpu_targets
def test_without_the_library_the_pool_steps_through_envpools_own_targets(monkeypatch):
    """No C++ compiler (or another backend): one warning, and envpool's own per-pool step."""

    def no_compiler():
        raise OSError("no C++ compiler (g++, c++ or $CXX)")

    monkeypatch.setattr(envpool_xla, "library", no_compiler)
    envpool_xla._warn_once.cache_clear()
    with pytest.warns(RuntimeWarning, match="no C.. compiler.*does not reuse them"):
        pool = atari.make_pool(CFG, 2, seed=0)
    pool.reset()
    fn = rollout(pool.xla_step, pool.num_actions)
    assert "AtariGymnasiumEnvPool_" in fn.lower(pool.handle, jax.random.PRNGKey(0)).as_text()
    assert np.asarray(fn(pool.handle, jax.random.PRNGKey(0))[1][0]).shape == (STEPS, 2, 4, 84, 84)
    pool.close()


@cpu_targets
def test_envpool_minigrid_pools_lower_to_one_program():
    from farc_jax.envs import envpool_minigrid

    pools = [envpool_minigrid.make_pool("MiniGrid-MultiRoom-N2-S4-v0", 2, seed) for seed in (0, 1)]
    texts = [rollout(p.xla_step, p.num_actions).lower(p.handle, jax.random.PRNGKey(0)).as_text() for p in pools]
    assert texts[0] == texts[1] and envpool_xla.RECV in texts[0]
    for p in pools:
        p.close()


def test_on_a_gpu_the_pools_step_through_envpools_own_gpu_targets(monkeypatch):
    """With the backend seen as a GPU: one warning that names envpool's own step, the fixed-name
    library never built or loaded, envpool's `_xla()` hands GPU capsules for the send and recv it
    registers, and a rollout lowered for CUDA calls envpool's per-pool targets, none of ours."""

    def not_on_a_gpu():
        raise AssertionError("envpool_xla.library() was called for a GPU pool")

    monkeypatch.setattr(envpool_xla, "library", not_on_a_gpu)
    envpool_xla._warn_once.cache_clear()
    with backend.seen_as("gpu"):
        with pytest.warns(RuntimeWarning, match="envpool's own XLA step is used .the gpu backend"):
            pool = atari.make_pool(CFG, 2, seed=0)
        text = rollout(pool.xla_step, pool.num_actions).trace(pool.handle, jax.random.PRNGKey(0)) \
            .lower(lowering_platforms=("cuda",)).as_text()
    assert pool.env_step.startswith(envpool_xla.OWN) and "gpu backend" in pool.env_step
    for name, (_, _, (cpu_capsule, gpu_capsule)) in pool.env._xla():
        assert gpu_capsule is not None and type(gpu_capsule).__name__ == "PyCapsule", name
    assert f"AtariGymnasiumEnvPool_{id(pool.env)}_send" in text and f"AtariGymnasiumEnvPool_{id(pool.env)}_recv" in text
    assert envpool_xla.SEND not in text and envpool_xla.RECV not in text
    pool.close()


def _raising(exc):
    def f(*_a, **_k):
        raise exc

    return f


def test_an_envpool_whose_xla_import_failed_stops_with_one_sentence():
    """envpool raises RuntimeError from `_xla()` and `xla()` when its XLA support failed to import:
    no step at all, so the pool cannot be built; the error says why in one sentence (a ConfigError:
    the command ends with it, exit 2), whichever backend."""
    import envpool

    for side in ("cpu", "gpu"):
        env = envpool.make(f"{CFG.game}-v5", **atari.envpool_settings(CFG, 2, 0))
        env._xla = _raising(RuntimeError("XLA is not available"))
        env.xla = _raising(RuntimeError("XLA is not available"))
        with backend.seen_as(side), pytest.raises(envpool_xla.EnvStepUnavailable, match=r"gives no XLA step .*XLA is "
                                                                                      r"not available.*needs envpool's XLA support"):
            envpool_xla.native_step(env)
        assert issubclass(envpool_xla.EnvStepUnavailable, envpool_xla.ConfigError)
        env.close()


def test_a_failing_xla_layout_falls_back_to_envpools_own_step():
    """`_xla()` raising RuntimeError while `xla()` works: envpool's own step, with the warning."""
    import envpool

    env = envpool.make(f"{CFG.game}-v5", **atari.envpool_settings(CFG, 2, 0))
    real = env._xla
    calls = {"n": 0}

    def first_call_fails():
        calls["n"] += 1
        if calls["n"] == 1:
            raise RuntimeError("layout")
        return real()

    env._xla = first_call_fails
    envpool_xla._warn_once.cache_clear()
    with pytest.warns(RuntimeWarning, match="RuntimeError: layout"):
        step = envpool_xla.native_step(env)
    assert step.kind.startswith(envpool_xla.OWN)
    text = rollout(step.step, int(env.action_space.n)).lower(step.handle, jax.random.PRNGKey(0)).as_text()
    assert "AtariGymnasiumEnvPool_" in text and envpool_xla.SEND not in text
    env.close()

