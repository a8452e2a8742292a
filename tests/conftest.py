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

# Importing the package first applies its XLA CPU settings before any test touches JAX.
importlib.import_module("farc_jax")

import jax  # noqa: E402 - after the package's settings
import pytest  # noqa: E402
from jax._src import compiler as _compiler  # noqa: E402

# A quick compile also writes fusions with XLA:CPU's older LLVM IR emitters instead of its fusion
# emitters (its MLIR code generator, XLA's default), which take most of the backend's compile time of
# the trainer's programs: without them the test preset's rnd train call compiles 2.2-2.9x faster,
# its far call 1.4-1.6x, the wiring tests' compiles 1.6x (docs/tests.md). The programs they write
# run slower (the grid toy's 400k steps took 3x as long), so tests marked `optimized` keep XLA's
# default. The switch changes how XLA writes a fusion's machine code, not the program. It is in
# XLA_FLAGS, which XLA parses once, when its CPU client starts (here, before any test runs, and in
# each subprocess a quick test starts), so that this process and its children compile a quick
# program under the same options and share it through the compilation cache; an optimized test
# turns the emitters back on per compile (the option override `jax.jit(compiler_options=...)`
# passes) and starts its subprocesses without the flag.
QUICK_FLAG = "--xla_cpu_use_fusion_emitters=false"


def _xla_flags(quick: bool) -> str:
    flags = [f for f in os.environ.get("XLA_FLAGS", "").split() if not f.startswith("--xla_cpu_use_fusion_emitters")]
    return " ".join(flags + [QUICK_FLAG] if quick else flags)


os.environ["XLA_FLAGS"] = _xla_flags(not OPTIMIZE_ALL)
jax.jit(lambda x: x + 1).lower(1).compile()  # the CPU client starts and parses XLA_FLAGS now
_real_compile_options = _compiler.get_compile_options


def _compile_options(*args, env_options_overrides=None, **kwargs):
    if not OPTIMIZE_ALL and not _compiler._DISABLE_MOST_OPTIMIZATIONS.value:
        env_options_overrides = {**(env_options_overrides or {}), "xla_cpu_use_fusion_emitters": True}
    return _real_compile_options(*args, env_options_overrides=env_options_overrides, **kwargs)


_compiler.get_compile_options = _compile_options


def compile_quick(quick: bool) -> None:
    """Compile without most of XLA's optimizations and without the fusion emitters (`quick`) or as
    users' runs do, here and in the subprocesses started from now on."""
    jax.config.update("jax_disable_most_optimizations", quick)
    os.environ["JAX_DISABLE_MOST_OPTIMIZATIONS"] = "1" if quick else "0"
    os.environ["XLA_FLAGS"] = _xla_flags(quick)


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
