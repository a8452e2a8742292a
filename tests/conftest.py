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

# Importing the package first applies its XLA CPU settings before any test touches JAX.
importlib.import_module("farc_jax")
