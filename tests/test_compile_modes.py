"""tests/conftest.py's switch: tests compile without most of XLA's optimizations, those marked
`optimized` with them, and the CLI subprocesses a test starts inherit its choice."""

import os
import subprocess
import sys

import jax
import pytest

from conftest import OPTIMIZE_ALL, QUICK_FLAG

CHILD = "import jax; print(jax.config.values['jax_disable_most_optimizations'])"


def _child() -> str:
    return subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True, check=True).stdout.strip()


def test_an_unmarked_test_compiles_without_most_optimizations():
    quick = not OPTIMIZE_ALL
    assert jax.config.values["jax_disable_most_optimizations"] is quick
    assert os.environ["JAX_DISABLE_MOST_OPTIMIZATIONS"] == ("1" if quick else "0")
    assert _child() == str(quick)


@pytest.mark.optimized
def test_a_marked_test_and_its_subprocesses_compile_as_users_runs_do():
    assert jax.config.values["jax_disable_most_optimizations"] is False
    assert _child() == "False"


def _child_flags() -> str:
    return subprocess.run([sys.executable, "-c", "import os; print(os.environ.get('XLA_FLAGS', ''))"],
                          capture_output=True, text=True, check=True).stdout


def test_a_quick_compile_leaves_out_the_fusion_emitters_here_and_in_its_subprocesses():
    """XLA_FLAGS here (read when the session's CPU client started) and in a child, with no option
    override on a compile (XLA's default everywhere under FARC_TEST_OPTIMIZE=1)."""
    from jax._src import compiler

    quick = not OPTIMIZE_ALL
    assert "xla_cpu_use_fusion_emitters" not in dict(compiler.get_compile_options(1, 1).env_option_overrides)
    assert (QUICK_FLAG in os.environ["XLA_FLAGS"]) is quick and (QUICK_FLAG in _child_flags()) is quick


@pytest.mark.optimized
def test_a_marked_test_compiles_with_the_fusion_emitters_here_and_in_its_subprocesses():
    from jax._src import compiler

    overrides = dict(compiler.get_compile_options(1, 1).env_option_overrides)
    assert overrides.get("xla_cpu_use_fusion_emitters") is (True if not OPTIMIZE_ALL else None), overrides
    assert QUICK_FLAG not in _child_flags()


def test_the_setting_reaches_the_compiler():
    """What the compiler reads (jax._src.compiler's flag), not only jax.config's record of it."""
    from jax._src import compiler

    assert compiler._DISABLE_MOST_OPTIMIZATIONS.value is (not OPTIMIZE_ALL)
