"""The train call as a GPU program, checked on any machine: lowering for CUDA needs no GPU.

`lower_train_call(cfg)` builds the trainer and traces its jitted train call with every backend
branch on its GPU side (`backend.seen_as("gpu")`: real convolutions in the nets, envpool's own XLA
step with its GPU handlers), on the state's shapes alone (`Trainer.abstract_state`: one host reset
of the envs, no warm-up, nothing compiled), and lowers it for CUDA. `census(text)` counts what the
StableHLO program holds; `problems(census)` lists what would make it no GPU program of this design:

* one of farc_jax's CPU-only env targets (`envpool_xla.CPU_ONLY_TARGETS`) in it;
* a host callback (a `jax.debug.callback`, `pure_callback` or `io_callback`: Python on the step's
  path) or a host transfer (send/recv, infeed/outfeed);
* a 64-bit float anywhere.

`lower_grid_toy(cfg)` does the same for the grid toy's one program (`toy.py`). The suite holds every
preset and method to it (tests/test_gpu_program.py); docs/gpu.md has the census per preset
(`python experiments/gpu_census.py`).
"""

from __future__ import annotations

import dataclasses
import re
from collections import Counter
from typing import Any

from . import backend
from .config import TrainConfig, ToyConfig
from .envs.envpool_xla import CPU_ONLY_TARGETS

HOST_CALLBACK = re.compile(r"callback", re.IGNORECASE)
"""Custom-call targets of JAX's host callbacks (xla_python_gpu_callback, xla_ffi_python_gpu_callback, ...)."""
_CUSTOM_CALL = re.compile(r"stablehlo\.custom_call @([A-Za-z0-9_.$-]+)")
_OP = re.compile(r"\b(stablehlo|chlo|mhlo)\.([a-z_]+)")
_F64 = re.compile(r"(?:\b|(?<=[0-9?]x))f64\b")
"""A 64-bit float in a type: scalar `tensor<f64>`, shaped `tensor<4x20x20x32xf64>` (where the `x`
before `f64` is a word character, so a word boundary alone misses it) or `complex<f64>`."""
HOST_TRANSFER_OPS = ("send", "recv", "infeed", "outfeed")


@dataclasses.dataclass(frozen=True)
class Census:
    """What one lowered program holds."""

    custom_calls: dict[str, int]
    """Custom-call targets and how often each is called."""
    whiles: int
    """`while` loops (every `lax.scan` and `while_loop` that was not unrolled)."""
    convolutions: int
    dots: int
    """`dot_general` ops (matmuls)."""
    ops: int
    """Ops of every kind."""
    chars: int
    """Size of the program's text."""
    float64: bool
    host_transfers: int
    """send/recv/infeed/outfeed ops."""
    scoped_whiles: dict[str, int] = dataclasses.field(default_factory=dict)
    """`while` loops made directly inside each name scope asked for (debug-info text only), e.g.
    FAR's decision scan (`far.DECISION_SCOPE`)."""

    @property
    def host_callbacks(self) -> list[str]:
        return sorted(t for t in self.custom_calls if HOST_CALLBACK.search(t))

    def row(self) -> dict[str, Any]:
        """The census as one flat row (a table's)."""
        return {"custom_calls": " ".join(f"{k} x{v}" for k, v in sorted(self.custom_calls.items())) or "none",
                "whiles": self.whiles, "convolutions": self.convolutions, "dots": self.dots, "ops": self.ops,
                "kchars": round(self.chars / 1000), "float64": self.float64,
                "host_callbacks": len(self.host_callbacks), "host_transfers": self.host_transfers,
                **{f"whiles in {k}": v for k, v in self.scoped_whiles.items()}}


def census(text: str, scopes: tuple[str, ...] = ()) -> Census:
    """The census of a lowered program's StableHLO text (`Lowered.as_text(debug_info=True)`; without
    debug info `scoped_whiles` finds nothing). Ops are counted in the program's body, not in its
    location table."""
    body = "\n".join(line for line in text.splitlines() if not line.startswith("#loc"))
    ops = Counter(m.group(2) for m in _OP.finditer(body))
    scoped = {sc: len(re.findall(r'loc\("(?:[^"]*/)?' + re.escape(sc) + r'/while"', text)) for sc in scopes}
    return Census(custom_calls=dict(Counter(_CUSTOM_CALL.findall(body))), whiles=ops["while"],
                  convolutions=ops["convolution"], dots=ops["dot_general"] + ops["dot"], ops=sum(ops.values()),
                  chars=len(body), float64=bool(_F64.search(body)),
                  host_transfers=sum(ops[k] for k in HOST_TRANSFER_OPS), scoped_whiles=scoped)


def train_call_census(lowered: Any) -> Census:
    """The census of a lowered train call, FAR's decision scan looked for."""
    from .far import DECISION_SCOPE

    return census(lowered.as_text(debug_info=True), (DECISION_SCOPE,))


def problems(c: Census) -> list[str]:
    """What makes the program no GPU program of this design (empty: none), one sentence each."""
    out = []
    cpu_only = sorted(t for t in c.custom_calls if t in CPU_ONLY_TARGETS)
    if cpu_only:
        out.append(f"it calls CPU-only targets {', '.join(cpu_only)} (envs.envpool_xla registers them for the CPU "
                   "alone); a GPU run must step envpool through its own XLA step")
    if c.host_callbacks:
        out.append(f"it calls back to the host ({', '.join(c.host_callbacks)}): Python on the step's path")
    if c.host_transfers:
        out.append(f"it has {c.host_transfers} host transfer op(s) (send/recv/infeed/outfeed)")
    if c.float64:
        out.append("it holds 64-bit floats (slow on GPUs; the design is float32 throughout)")
    return out


def lower_train_call(cfg: TrainConfig, platform: str = "cuda", seen_as: str = "gpu") -> tuple[Any, Any]:
    """(the trainer's train call lowered for `platform`, the trainer's env step kind), built and
    traced with the backend branches on `seen_as`'s side. The trainer is closed before returning."""
    from .trainer import make_train

    with backend.seen_as(seen_as):
        tr = make_train(cfg)
        try:
            return tr.lower(platform), tr.pool.env_step
        finally:
            tr.close()


def lower_grid_toy(cfg: ToyConfig, platform: str = "cuda", seen_as: str = "gpu") -> Any:
    """The grid toy's one program (every schedule x seed, `toy.compiled`) lowered for `platform`."""
    import jax

    from . import toy

    _, seeds, args = toy.run_arguments(cfg)
    spec = lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype)  # noqa: E731
    args = jax.tree.map(spec, (*args, *toy.init_networks(cfg, seeds)))
    with backend.seen_as(seen_as):
        return toy.compiled(cfg).trace(*args).lower(lowering_platforms=(platform,))


__all__ = ["Census", "HOST_CALLBACK", "census", "lower_grid_toy", "lower_train_call", "problems", "train_call_census"]
