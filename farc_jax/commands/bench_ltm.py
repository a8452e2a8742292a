"""`farc bench-ltm` (`make bench-ltm`): the cost of FARCuriosity's LTM on this machine, measured by
`farc_jax.ltm_bench` (the decision scan, module updates and scoring against a plain RND update; the
LTM's memory at the Atari predictor's size; what bfloat16 storage costs). Writes
results/bench/ltm.json and results/bench/ltm.md."""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import jax
import tyro

from ..log import save_config
from ..ltm_bench import BenchLTMConfig, atari_memory, bf16_costs, time_costs, write_markdown


def main(argv: list[str] | None = None) -> int:
    cfg = tyro.cli(BenchLTMConfig, args=argv, description=__doc__.split("\n")[0]).validate()
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    load0 = os.getloadavg()[0]
    print(f"LTM benchmark: N={cfg.num_envs}, T={cfg.rollout_len}, capacity {cfg.capacity}, nets {', '.join(cfg.nets)}", flush=True)
    costs = []
    for net in cfg.nets:
        print(f"timing with predictor {net}", flush=True)
        costs.append(time_costs(cfg, net))
        print(json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in costs[-1].items()}, indent=1), flush=True)
    mem = atari_memory(cfg)
    print(json.dumps(mem, indent=1), flush=True)
    b16 = bf16_costs(cfg, cfg.nets[0], costs[0])
    print(json.dumps(b16, indent=1), flush=True)
    res = {
        "load_average_1min_at_start_and_end": [load0, os.getloadavg()[0]],
        "cpu_count": os.cpu_count(),
        "platform": jax.devices()[0].platform,
        "device": str(jax.devices()[0].device_kind),
        "jax_version": jax.__version__,
        "costs": costs,
        "atari_memory": mem,
        "bf16": b16,
        "wall_seconds": round(time.perf_counter() - t0, 1),
    }
    (out / "ltm.json").write_text(json.dumps(res, indent=2) + "\n")
    write_markdown(out / "ltm.md", res, cfg)
    save_config(out / "ltm_config", cfg)
    print(f"wrote {out}/ltm.json and {out}/ltm.md ({res['wall_seconds']} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
