"""Which backend the code builds its programs for: the one place that asks.

`name()` is `jax.default_backend()` ("cpu", "gpu", "tpu"), unless a `seen_as(platform)` block says
otherwise. Two things choose by it while a program is traced: the nets' convolutions (a real
convolution on an accelerator, patch matmuls on the CPU: `nets.PatchConv`) and envpool's step
(farc_jax's fixed-name targets on the CPU, envpool's own elsewhere: `envs.envpool_xla`). Lowering a
program for CUDA on a machine without a GPU (`Trainer.lower`, docs/gpu.md) traces it inside
`seen_as("gpu")`, so both take the side a GPU run takes.
"""

from __future__ import annotations

import contextlib
from typing import Iterator

import jax

_SEEN_AS: list[str] = []


def name() -> str:
    """The backend programs are built for: the innermost `seen_as`, else JAX's default backend."""
    return _SEEN_AS[-1] if _SEEN_AS else jax.default_backend()


def is_cpu() -> bool:
    return name() == "cpu"


@contextlib.contextmanager
def seen_as(platform: str) -> Iterator[None]:
    """Trace as if JAX's default backend were `platform` ("gpu", "cpu"). Only the choices above
    change; where programs run does not."""
    if platform not in ("cpu", "gpu", "tpu"):
        raise ValueError(f"seen_as takes cpu, gpu or tpu, not {platform!r}")
    _SEEN_AS.append(platform)
    try:
        yield
    finally:
        _SEEN_AS.pop()


__all__ = ["is_cpu", "name", "seen_as"]
