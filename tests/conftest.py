import atexit
import importlib
import os
import shutil
import tempfile

# Many tests build the same small trainers; a compilation cache shared by the whole session (and by
# the CLI subprocesses it starts, which inherit the environment) lets XLA compile each program once.
# A fresh directory per session unless JAX_COMPILATION_CACHE_DIR is already set; set before JAX is
# imported, since JAX reads these variables at import.
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _cache = tempfile.mkdtemp(prefix="farc-test-xla-cache-")
    atexit.register(shutil.rmtree, _cache, ignore_errors=True)
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _cache
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")

# Most tests compile small programs and run them for a few iterations, where XLA's optimization
# passes cost more time than they save. Those compile with `jax_disable_most_optimizations`; tests
# marked `optimized` (they train for long enough that the program's speed matters) compile as every
# user's run does. FARC_TEST_OPTIMIZE=1 compiles every test as users' runs do. The switch is made
# per test below, and through the environment for the CLI subprocesses a test starts.
OPTIMIZE_ALL = os.environ.get("FARC_TEST_OPTIMIZE", "") not in ("", "0")

# Importing the package first applies its XLA CPU settings before any test touches JAX.
importlib.import_module("farc_jax")

import jax  # noqa: E402 - after the package's settings
import pytest  # noqa: E402


def compile_quick(quick: bool) -> None:
    """Compile without most of XLA's optimizations (`quick`) or with them, here and in the
    subprocesses started from now on."""
    jax.config.update("jax_disable_most_optimizations", quick)
    os.environ["JAX_DISABLE_MOST_OPTIMIZATIONS"] = "1" if quick else "0"


compile_quick(not OPTIMIZE_ALL)  # what is compiled before the first test (collection)


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_setup(item):
    """Before the test's fixtures (a module's fixtures are built at its first test's setup)."""
    compile_quick(not OPTIMIZE_ALL and item.get_closest_marker("optimized") is None)
