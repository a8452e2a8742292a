"""envpool's XLA step as a program that does not depend on the pool it steps.

envpool 1.2.5's `env.xla()` registers an FFI target per pool, named after the Python object's id,
and passes the pool's pointer as an attribute (`handle`) that its C++ handler reads
(`CustomCall::ResolveHandle` in envpool/core/xla_template.h): the compiled program names one pool,
so the persistent compilation cache never reuses it for another pool, in this process or the next.

`native_step` steps the pool through two targets of fixed names, `farc_envpool_send` and
`farc_envpool_recv` (envpool_ffi.cc, built once per source and jaxlib with the machine's C++
compiler and kept in the user's cache folder). They carry no attribute; the pool travels as
operand 0, envpool's handle (the pool's pointer as 8 bytes), which the trainer already threads
through jit. The handlers look the pointer up in a registry of this process's pools and call
envpool's own handler of that pool's class with the same buffers, so the step is envpool's
native code, bit for bit, with no Python on its path.

Where the targets cannot serve (no C++ compiler, a backend other than the CPU, as on a GPU, where
envpool's own step runs its GPU handlers; an envpool whose `_xla()` does not have 1.2.5's layout or
raises), `native_step` returns envpool's own step and warns once, in one sentence that names the
step. Where envpool has no XLA step at all (`env.xla()` raises: its XLA import failed), it stops
with `EnvStepUnavailable`, one sentence. `EnvStep.kind` says which step a pool uses; a run writes it
to events.log.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
import warnings
import weakref
from pathlib import Path
from typing import Any, Callable, NamedTuple

import jax
import numpy as np

from .. import backend
from ..fields import ConfigError

_SOURCE = Path(__file__).with_name("envpool_ffi.cc")
SEND, RECV = "farc_envpool_send", "farc_envpool_recv"
CPU_ONLY_TARGETS = (SEND, RECV)
"""The targets this module registers, for the CPU backend only: a GPU program must not name them."""
FIXED = "farc_jax's fixed-name targets (envpool's native CPU step; one program for every pool of a shape)"
OWN = "envpool's own XLA step"


class EnvStepUnavailable(ConfigError):
    """envpool gives no XLA step at all (`env.xla()` raised: its XLA import failed, or its jaxlib does
    not match): the trainer cannot step the pool inside jit."""


class EnvStep(NamedTuple):
    """A pool's XLA step: its handle, `step(handle, action)`, and which step it is (`FIXED`, or `OWN`
    with the reason)."""

    handle: np.ndarray
    step: Callable
    kind: str


def cache_dir() -> Path:
    """Where the built library is kept: `$FARC_CACHE_DIR`, else `$XDG_CACHE_HOME/farc_jax`, else
    `~/.cache/farc_jax`."""
    if os.environ.get("FARC_CACHE_DIR"):
        return Path(os.environ["FARC_CACHE_DIR"])
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "farc_jax"


def _build() -> Path:
    """The shared library for this source and these FFI headers, compiled unless already there."""
    include = Path(jax.ffi.include_dir())
    key = hashlib.sha256(_SOURCE.read_bytes() + (include / "xla/ffi/api/c_api.h").read_bytes()).hexdigest()[:16]
    lib = cache_dir() / f"envpool_ffi-{key}.so"
    if lib.exists():
        return lib
    cxx = os.environ.get("CXX") or shutil.which("g++") or shutil.which("c++")
    if cxx is None:
        raise OSError("no C++ compiler (g++, c++ or $CXX)")
    lib.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=lib.parent)
    os.close(fd)
    try:
        cmd = [cxx, "-O2", "-std=c++17", "-shared", "-fPIC", f"-I{include}", str(_SOURCE), "-o", tmp]
        done = subprocess.run(cmd, capture_output=True, text=True)
        if done.returncode != 0:
            raise OSError(f"{' '.join(cmd)} failed: {done.stderr.strip()[-500:]}")
        os.replace(tmp, lib)  # atomic: processes building at once each see a whole library
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return lib


@functools.cache
def library() -> ctypes.CDLL:
    """The loaded library, its two targets registered with XLA's CPU backend (once per process)."""
    lib = ctypes.CDLL(str(_build()))
    lib.farc_envpool_add.argtypes = [ctypes.c_uint64, ctypes.c_void_p, ctypes.c_void_p]
    lib.farc_envpool_add.restype = None
    lib.farc_envpool_remove.argtypes = [ctypes.c_uint64]
    lib.farc_envpool_remove.restype = None
    lib.farc_envpool_count.restype = ctypes.c_int
    for name in (SEND, RECV):
        jax.ffi.register_ffi_target(name, jax.ffi.pycapsule(getattr(lib, name)), platform="cpu")
    return lib


def _pointer(capsule: Any) -> int:
    """The function pointer a pybind11 capsule holds."""
    get_name = ctypes.pythonapi.PyCapsule_GetName
    get_name.restype, get_name.argtypes = ctypes.c_char_p, [ctypes.py_object]
    get = ctypes.pythonapi.PyCapsule_GetPointer
    get.restype, get.argtypes = ctypes.c_void_p, [ctypes.py_object, ctypes.c_char_p]
    return get(capsule, get_name(capsule))


def _results(specs) -> tuple[jax.ShapeDtypeStruct, ...]:
    return tuple(jax.ShapeDtypeStruct(tuple(shape), jax.dtypes.canonicalize_dtype(dtype)) for dtype, shape in specs)


@functools.cache
def _warn_once(reason: str) -> None:
    warnings.warn(f"envpool's own XLA step is used ({reason}): its compiled programs name one pool, so the "
                  "compilation cache does not reuse them for another pool.", RuntimeWarning, stacklevel=3)


def _native(env: Any) -> tuple[bytes, Any, Any, Any, Any]:
    """The handle, the output specs of send and recv and their CPU capsules, from envpool's `_xla()`
    (envpool 1.2.5: `[(name, (handle bytes, (in specs, out specs), (cpu capsule, gpu capsule)))]`)."""
    try:
        native = dict(env._xla())
        handle, (_, send_out), (send_cpu, _) = native["send"]
        handle_recv, (_, recv_out), (recv_cpu, _) = native["recv"]
    except (AttributeError, KeyError, TypeError, ValueError, RuntimeError) as e:
        raise OSError(f"envpool's _xla() is not 1.2.5's ({type(e).__name__}: {e})") from e
    if handle != handle_recv or len(handle) != 8:
        raise OSError("envpool's _xla() is not 1.2.5's (send's and recv's handles differ or are not 8 bytes)")
    return handle, send_out, recv_out, send_cpu, recv_cpu


def _envpools_own(env: Any, reason: str) -> EnvStep:
    """envpool's `env.xla()` step (warned once), or `EnvStepUnavailable` when envpool has none."""
    try:
        handle, _recv, _send, step = env.xla()
    except (OSError, RuntimeError, AttributeError) as e:
        raise EnvStepUnavailable(
            f"envpool gives no XLA step for {type(env).__name__} ({type(e).__name__}: {e}); farc_jax steps its envs "
            "inside jit, so it needs envpool's XLA support (envpool 1.2.5 with a matching jax/jaxlib).") from e
    _warn_once(reason)
    return EnvStep(handle, step, f"{OWN} ({reason})")


def native_step(env: Any) -> EnvStep:
    """`(handle, step, kind)` of an envpool pool, as `env.xla()`'s handle and step: `step(handle,
    action)` returns `(handle, (obs, reward, terminated, truncated, info))`. On the CPU a native
    custom call pair whose compiled program is the same for every pool of one shape (`FIXED`);
    elsewhere, or where those targets cannot serve, envpool's own step (`OWN`)."""
    try:
        if not backend.is_cpu():
            raise OSError(f"the {backend.name()} backend: the fixed-name targets are CPU-only")
        handle_bytes, send_out, recv_out, send_cpu, recv_cpu = _native(env)
        lib = library()
    except OSError as e:
        return _envpools_own(env, str(e))
    pool = int.from_bytes(handle_bytes, sys.byteorder)
    lib.farc_envpool_add(pool, _pointer(send_cpu), _pointer(recv_cpu))
    weakref.finalize(env, lib.farc_envpool_remove, pool)  # a freed pool's pointer must not step
    send = jax.ffi.ffi_call(SEND, _results(send_out)[0], has_side_effect=True, input_output_aliases={0: 0})
    recv = jax.ffi.ffi_call(RECV, _results(recv_out), has_side_effect=True, input_output_aliases={0: 0})

    def step(handle: Any, action: Any, env_id: Any = None) -> Any:
        arrays = env._from(action, env_id)
        env._check_action(arrays)
        out = recv(send(handle, *arrays))
        return out[0], env._to(out[1:], reset=False, return_info=True)

    return EnvStep(np.frombuffer(handle_bytes, dtype=np.uint8), step, FIXED)


def open_pools() -> int:
    """How many pools the stable targets can step in this process."""
    return library().farc_envpool_count()


__all__ = ["CPU_ONLY_TARGETS", "FIXED", "OWN", "RECV", "SEND", "EnvStep", "EnvStepUnavailable", "cache_dir", "library",
           "native_step", "open_pools"]
