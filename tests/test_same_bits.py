"""Two runs of one config give identical lines and final state: `farc train` twice in fresh
processes with a cold and a warm compilation cache (MultiRoom and Atari, packed seeds), and the
one-seed Atari trainer twice in one process."""

import pytest

from farc_jax import run
from farc_jax.config import replace
from farc_jax.presets import preset
from resume_runs import CALL_STEPS, assert_same_state, final_state, lines

pytestmark = pytest.mark.slow  # trainers and runs: not in `make test-fast`


SAME_COMMAND = {
    "minigrid": ["--preset", "minigrid-test", "--method", "rnd", "--num-seeds", "2", "--env.num-levels", "16",
                 "--total-frames", str(3 * CALL_STEPS)],
    "atari": ["--preset", "test", "--method", "far", "--num-seeds", "2", "--total-frames", str(3 * 4 * 8 * 4)],
}


@pytest.mark.parametrize("suite", sorted(SAME_COMMAND))
def test_the_same_command_gives_the_same_bits_with_a_cold_and_a_warm_cache(suite, tmp_path):
    """`farc train` twice with one config (packed seeds) in fresh processes: the first compiles into
    an empty compilation cache, the second reads its programs from it (the init race of envpool's
    warm-up showed only then). Identical lines and final state."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": str(tmp_path / "cache")}
    dirs = []
    for name in ("cold", "warm"):
        args = SAME_COMMAND[suite] + ["--run-dir", str(tmp_path), "--name", name]
        out = subprocess.run([sys.executable, "-m", "farc_jax.cli", "train", *args], cwd=root, env=env,
                             capture_output=True, text=True, timeout=600)
        assert out.returncode == 0, out.stderr[-3000:]
        dirs.append(tmp_path / name)
        if name == "cold":
            assert any((tmp_path / "cache").iterdir())  # the first run filled the cache
    a, b = dirs
    assert lines(a) == lines(b) and len(lines(a)) == 3 * 2
    from farc_jax.log import saved_config

    cfg, _ = saved_config(a)
    assert_same_state(final_state(a, cfg)[1], final_state(b, cfg)[1])


def test_one_seed_run_twice_in_one_process_gives_the_same_bits(tmp_path):
    """The one-seed Atari trainer (no vmap over seeds), twice in one process (the second on the
    programs the first compiled)."""
    cfg = replace(preset("test"), method="rnd", total_frames=2 * 4 * 8 * 4, run_dir=str(tmp_path))
    a = run.train(replace(cfg, name="a"), "test", progress=False)
    b = run.train(replace(cfg, name="b"), "test", progress=False)
    assert lines(a) == lines(b)
    assert_same_state(final_state(a, cfg)[1], final_state(b, cfg)[1])
