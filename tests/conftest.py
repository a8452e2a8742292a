import atexit
import importlib
import json
import os
import shutil
import tempfile
from pathlib import Path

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

# XLA:CPU's fusion emitters (its MLIR code generator for fusions, on by default) take most of the
# backend's compile time of the trainer's programs; the older LLVM IR emitters compile the test
# preset's rnd train call 2.2-2.9x faster, its far call 1.4-1.6x, and the wiring tests' compiles
# 1.6x (docs/tests.md). The switch changes how XLA writes a fusion's machine code, not the program,
# and every test compiles the same way, so no comparison between two runs in the suite crosses it.
# Like the optimizations above, FARC_TEST_OPTIMIZE=1 keeps XLA's default. XLA reads XLA_FLAGS once,
# when its CPU client starts, so the choice is made here for the whole session and its subprocesses.
if not OPTIMIZE_ALL and "xla_cpu_use_fusion_emitters" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_cpu_use_fusion_emitters=false").strip()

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


# Whole files go to a worker (`--dist loadfile`), handed out in collection order (the Makefile turns
# xdist's own order, most tests first, off with `--no-loadscope-reorder`): the longest files first,
# so that no long file starts last and runs on alone while the other worker idles. The seconds are a
# file's share of a `make test ARGS=--durations=0` run (tests/file_seconds.json, docs/tests.md); a file
# missing from it counts as `NEW_FILE_S`. Within a file the order stays the file's own.
FILE_SECONDS = Path(__file__).with_name("file_seconds.json")
NEW_FILE_S = 20.0


def pytest_collection_modifyitems(config, items):
    try:
        seconds = json.loads(FILE_SECONDS.read_text())
    except (OSError, ValueError):
        return
    items.sort(key=lambda item: -seconds.get(item.path.name, NEW_FILE_S))
