"""The census of every preset's train call lowered for CUDA (`farc_jax/gpu_program.py`), as a table
for docs/gpu.md: custom calls, whiles (FAR's decision scan among them), convolutions, dots, ops, the
program's size, and the checks' verdict. Runs on any machine; lowering needs no GPU.

    python experiments/gpu_census.py [--out docs/gpu]     # -> census.md, census.csv
"""

from __future__ import annotations

import argparse
import csv
import re
import sys
import time
import warnings
from pathlib import Path

import jax

from farc_jax import gpu_program
from farc_jax.config import METHODS, ConfigError, ToyConfig, replace
from farc_jax.presets import preset
from farc_jax.far import DECISION_SCOPE

PRESETS = ("test", "small", "paper", "rnd", "cleanrl-ppo", "minigrid", "minigrid-paper", "minigrid-test", "minigrid+envpool")
"""`minigrid+envpool`: the minigrid preset on envpool's MiniGrid (`env.minigrid_backend envpool`)."""


def config(name: str, method: str):
    base = preset(name.split("+")[0])
    if name.endswith("+envpool"):
        base = replace(base, env=replace(base.env, minigrid_backend="envpool"))
    return replace(base, method=method)


def rows() -> list[dict]:
    out = []
    for name in PRESETS:
        for method in METHODS:
            cfg = config(name, method)
            try:
                cfg.validate()
            except ConfigError as e:
                out.append({"preset": name, "method": method, "verdict": f"not allowed: {e}"})
                continue
            t0 = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                low, kind = gpu_program.lower_train_call(cfg)
            c = gpu_program.train_call_census(low)
            row = c.row()
            # envpool's target names carry the pool's id: the kind of call is what matters
            row["custom_calls"] = re.sub(r"_\d+_", "_<pool>_", row["custom_calls"])
            problems = gpu_program.problems(c)
            out.append({"preset": name, "method": method, "env step": kind.split(" (")[0], **row,
                        "lower s": round(time.perf_counter() - t0, 1),
                        "verdict": "; ".join(problems) if problems else "GPU program"})
            print(f"{name} {method}: {out[-1]['verdict']} ({out[-1]['lower s']} s)", flush=True)
    c = gpu_program.census(gpu_program.lower_grid_toy(ToyConfig()).as_text(), (DECISION_SCOPE,))
    problems = gpu_program.problems(c)
    out.append({"preset": "grid toy (farc toy)", "method": "rnd", "env step": "pure JAX", **c.row(),
                "verdict": "; ".join(problems) if problems else "GPU program"})
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="docs/gpu")
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    table = rows()
    cols = list(dict.fromkeys(k for r in table for k in r))
    with open(out / "census.csv", "w", newline="") as f:
        w = csv.DictWriter(f, cols)
        w.writeheader()
        w.writerows(table)
    lines = [f"Train calls lowered for CUDA on `{jax.devices()[0].device_kind}` (jax {jax.__version__}); "
             "`python experiments/gpu_census.py`.", "",
             "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(str(r.get(k, "")) for k in cols) + " |" for r in table]
    (out / "census.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {out}/census.md, census.csv")
    return 0


if __name__ == "__main__":
    sys.exit(main())
