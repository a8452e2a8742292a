"""`farc bench` / `make bench`: trainer throughput against the environment ceiling, the methods
timed round robin with their ratios per round, a roofline (FLOPs per iteration against this
machine's matmul peak) and the time of each phase of an iteration, the LTM's cost against capacity
and number of envs, compile time and peak memory.

One config for every method, run in turns, so the ratios compare like with like on a noisy machine.
Results: `results/bench/bench.json` and `results/bench/bench.md`.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import sys
from pathlib import Path

import jax
import tyro

from ..benchmark import (BenchConfig, device_peak_gb, env_ceiling, ltm_scaling, matmul_peak, peak_rss_gb, roofline,
                         time_trainers, write_markdown)


def main(argv: list[str] | None = None) -> int:
    cfg = tyro.cli(BenchConfig, args=argv, description=__doc__.split("\n")[0]).validate()
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    res: dict = {
        "command": "farc bench " + " ".join(argv if argv is not None else sys.argv[1:]),
        "config": dataclasses.asdict(cfg),
        "jax": jax.__version__,
        "platform": jax.devices()[0].platform,
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, {jax.devices()[0].device_kind}",
        "load_average": round(os.getloadavg()[0], 2),
    }
    print(f"bench: env ceiling, {cfg.num_envs} envs", flush=True)
    res["env"] = env_ceiling(cfg)
    res["matmul"] = matmul_peak()
    print(f"bench: matmul peak {res['matmul']['gflop_per_s']:.0f} GFLOP/s", flush=True)
    res["trainer"] = time_trainers(cfg)
    ratios = res["trainer"]["ratios"]
    if "far/rnd" in ratios:
        res["far_over_rnd"] = ratios["far/rnd"]["median"]
    if "far/far-start" in ratios:
        res["far_over_far_start"] = ratios["far/far-start"]["median"]
    roofline(res)
    if cfg.ltm_capacities:
        print("bench: LTM cost against capacity and envs", flush=True)
        res["ltm"] = ltm_scaling(cfg)
    res["peak_rss_gb"] = max([peak_rss_gb()] + [r["peak_rss_gb"] for r in res["trainer"]["methods"].values()])
    res["device_peak_gb"] = device_peak_gb()
    (out / "bench.json").write_text(json.dumps(res, indent=2) + "\n")
    write_markdown(out / "bench.md", res)
    print((out / "bench.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
