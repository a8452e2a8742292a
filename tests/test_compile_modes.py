"""tests/conftest.py's switch: tests compile without most of XLA's optimizations, those marked
`optimized` with them, and the CLI subprocesses a test starts inherit its choice."""

import os
import subprocess
import sys

import jax
import pytest

from conftest import OPTIMIZE_ALL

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


def test_the_fusion_emitter_switch_reaches_the_session_and_its_subprocesses():
    """conftest's XLA flag (the older LLVM IR emitters, which compile faster) is in this process's
    XLA_FLAGS, and a child started from a test sees it, except under FARC_TEST_OPTIMIZE=1."""
    child = subprocess.run([sys.executable, "-c", "import os; print(os.environ.get('XLA_FLAGS', ''))"],
                           capture_output=True, text=True, check=True).stdout
    for flags in (os.environ.get("XLA_FLAGS", ""), child):
        assert ("--xla_cpu_use_fusion_emitters=false" in flags) is (not OPTIMIZE_ALL), flags


def test_the_setting_reaches_the_compiler():
    """What the compiler reads (jax._src.compiler's flag), not only jax.config's record of it."""
    from jax._src import compiler

    assert compiler._DISABLE_MOST_OPTIMIZATIONS.value is (not OPTIMIZE_ALL)
