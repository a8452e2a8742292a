"""`farc bench` / `make bench`: trainer throughput against the environment ceiling, FAR's overhead
over RND, the LTM's cost against capacity and number of envs, compile time and peak memory.

Everything runs in one process on one config, so the ratios compare like with like on a noisy
machine. Results: `results/bench/bench.json` and `results/bench/bench.md`.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import resource
import sys
import time
from pathlib import Path
from typing import Literal

import jax
import numpy as np
import tyro

from . import bench_ltm
from ..config import ConfigError, EnvConfig, FARConfig, PPOConfig, RNDConfig, TrainConfig, check_range
from ..envs import atari


@dataclasses.dataclass(frozen=True)
class BenchConfig:
    game: str = "Riverraid"
    """Atari game."""
    num_envs: int = 8
    """Envs of the benchmarked config."""
    rollout_len: int = 128
    """Steps per env per iteration."""
    policy: str = "cnn"
    """Policy network (cnn | lstm)."""
    full_nets: bool = False
    """Full-size RND nets (conv 32/64/64, width 512) and policy width 512 (the paper's; an LTM of 800
    full predictors with Adam state takes 21 GB, too much for a 24 GB CPU box). Default: the small
    preset's sizes (conv 16/32/32, width 256)."""
    capacity: int = 800
    """LTM capacity of the FAR run."""
    far_storage_dtype: Literal["float32", "bfloat16"] = "float32"
    """LTM storage of the FAR run (`far.storage_dtype`); bfloat16 halves the LTM's memory."""
    methods: tuple[str, ...] = ("ppo", "rnd", "far")
    """Methods timed: ppo, rnd, far, and far-start (FAR with `far.rescore_after_event` False: the
    start module scores the whole rollout, as the trainer did before the option)."""
    far_rho: float = 10.0
    """FAR's fragmentation threshold in the benchmark (a low one, e.g. 1, makes events fire in
    nearly every rollout: the cost of scoring again after events)."""
    far_cos_skip: float = 0.75
    """FAR's cosine skip in the benchmark (1.0: never skip)."""
    far_warmup: int = 25
    """FAR's warm-up samples per module in the benchmark."""
    iterations: int = 4
    """Timed iterations per method (after one warm-up call that compiles)."""
    env_steps: int = 512
    """Random-action steps per env for the environment ceiling."""
    ltm_capacities: tuple[int, ...] = (100, 400, 800, 1600)
    """Capacities of the LTM cost sweep (small MLP modules, far.decide and far.train_modules)."""
    ltm_envs: tuple[int, ...] = (8, 32)
    """Env counts of the LTM cost sweep."""
    out_dir: str = "results/bench"
    """Where bench.json and bench.md are written."""

    def validate(self) -> "BenchConfig":
        for name in ("num_envs", "rollout_len", "capacity", "iterations", "env_steps"):
            check_range(name, getattr(self, name), 1)
        for name in ("ltm_capacities", "ltm_envs"):
            for v in getattr(self, name):
                check_range(name, v, 1)
        if self.policy not in ("cnn", "lstm"):
            raise ConfigError(f"policy must be cnn or lstm, got {self.policy!r}.")
        for m in self.methods:
            if m not in ("ppo", "rnd", "far", "far-start"):
                raise ConfigError(f"methods must be among ppo, rnd, far and far-start, got {m!r}.")
            train_config(self, m)
        return self


def train_config(cfg: BenchConfig, method: str) -> TrainConfig:
    width = 512 if cfg.full_nets else 256
    channels = (32, 64, 64) if cfg.full_nets else (16, 32, 32)
    return TrainConfig(
        method="far" if method == "far-start" else method,
        env=EnvConfig(game=cfg.game, num_envs=cfg.num_envs),
        ppo=PPOConfig(policy=cfg.policy, hidden=width),
        rnd=RNDConfig(channels=channels, width=width, init_norm_rollouts=1),  # the warm-up is not timed
        far=FARConfig(capacity=cfg.capacity, storage_dtype=cfg.far_storage_dtype, rho=cfg.far_rho,
                      cos_skip=cfg.far_cos_skip, warmup=cfg.far_warmup, rescore_after_event=method != "far-start"),
        rollout_len=cfg.rollout_len,
        total_frames=10**9,
        iters_per_call=1,
    ).validate()


def peak_rss_gb() -> float:
    """Peak resident memory of this process so far (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def device_peak_gb() -> float | None:
    stats = jax.devices()[0].memory_stats() or {}
    peak = stats.get("peak_bytes_in_use")
    return None if peak is None else peak / 2**30


def env_ceiling(cfg: BenchConfig) -> dict:
    """envpool XLA random-action steps/s for the run's num_envs (no policy, no learning)."""
    pool = atari.make_pool(EnvConfig(game=cfg.game, num_envs=cfg.num_envs), cfg.num_envs, seed=0)
    handle, carry = pool.reset()
    n_actions = pool.num_actions

    @jax.jit
    def run(handle, carry, key):
        def body(c, k):
            h, ec = c
            a = jax.random.randint(k, (cfg.num_envs,), 0, n_actions)
            h, ec, _ = pool.step(h, ec, a)
            return (h, ec), None

        (handle, carry), _ = jax.lax.scan(body, (handle, carry), jax.random.split(key, cfg.env_steps))
        return handle, carry

    handle, carry = run(handle, carry, jax.random.PRNGKey(0))
    jax.block_until_ready(carry)
    t0 = time.perf_counter()
    handle, carry = run(handle, carry, jax.random.PRNGKey(1))
    jax.block_until_ready(carry)
    seconds = time.perf_counter() - t0
    pool.env.close()
    return {"steps_per_s": cfg.num_envs * cfg.env_steps / seconds, "seconds": seconds}


def time_trainers(cfg: BenchConfig) -> dict:
    """Per method: build and compile its trainer, time `iterations` calls, close its env pool.

    One trainer at a time, so that only one envpool pool is open at once (several open pools in
    one process have hung here). The load is printed beside the figures: run on a quiet machine.
    """
    from ..trainer import make_train

    res = {}
    for m in cfg.methods:
        print(f"bench: {m} trainer", flush=True)
        trainer = make_train(train_config(cfg, m))
        state = trainer.init()
        t0 = time.perf_counter()
        state, _ = trainer.step(state)  # compiles
        first = time.perf_counter() - t0
        times, cpu, events = [], [], {"fragmentations": 0.0, "recalls": 0.0}
        for _ in range(cfg.iterations):
            t, c = time.perf_counter(), time.process_time()
            state, metrics = trainer.step(state)
            times.append(time.perf_counter() - t)
            cpu.append(time.process_time() - c)
            for k in events:
                events[k] += float(np.nansum(metrics[k]))
        trainer.close()
        per_iter = float(np.median(times))
        res[m] = {
            "iteration_s": per_iter,
            "iteration_s_all": times,
            # CPU seconds of this process per iteration (all its threads): less sensitive than wall
            # time to other jobs sharing the cores.
            "iteration_cpu_s": float(np.median(cpu)),
            "steps_per_s": cfg.num_envs * cfg.rollout_len / per_iter,
            "compile_s": first - per_iter,
            # FAR's events during the timed calls (its cost depends on them; NaN-free 0 for ppo/rnd).
            **events,
            "peak_rss_gb": peak_rss_gb(),
            "load_average": round(os.getloadavg()[0], 2),
        }
        print(f"  {res[m]['steps_per_s']:.1f} steps/s, {per_iter:.2f} s/iteration ({res[m]['iteration_cpu_s']:.2f} CPU s), "
              f"compile {first - per_iter:.1f} s, load {res[m]['load_average']}", flush=True)
    return res


def ltm_scaling(cfg: BenchConfig) -> list[dict]:
    rows = []
    for n in cfg.ltm_envs:
        for c in cfg.ltm_capacities:
            if c < n:
                continue
            bcfg = bench_ltm.BenchLTMConfig(num_envs=n, rollout_len=cfg.rollout_len, capacity=c, repeats=3, nets=("mlp",))
            r = bench_ltm.time_costs(bcfg, "mlp")
            rows.append({"num_envs": n, "capacity": c, **{k: r[k] for k in (
                "rnd_update_s", "far_decide_no_event_s", "far_decide_all_fragment_s", "far_train_modules_s")}})
    return rows


def write_markdown(path: Path, res: dict) -> None:
    c = res["config"]
    lines = [
        "# farc bench",
        "",
        f"Command: `{res['command']}`  ",
        f"Machine: {res['machine']}; JAX {res['jax']} on {res['platform']}; load average at start {res['load_average']}.",
        f"Config: {c['game']}, {c['num_envs']} envs x {c['rollout_len']} steps, {c['policy']} policy, "
        f"{'full-size' if c['full_nets'] else 'small'} nets, LTM capacity {c['capacity']} "
        f"({c.get('far_storage_dtype', 'float32')} storage).",
        "",
        "Trainer iterations: median of the timed calls after the compiling one; one method at a time.",
        "",
        "| what | steps/s | ratio to env ceiling | s / iteration | CPU s / iteration | compile s | load |",
        "|---|---|---|---|---|---|---|",
        f"| env only (random actions) | {res['env']['steps_per_s']:.0f} | 1.00 | | | | |",
    ]
    for m, r in res["trainer"].items():
        lines.append(f"| {m} | {r['steps_per_s']:.1f} | {r['steps_per_s'] / res['env']['steps_per_s']:.3f} | "
                     f"{r['iteration_s']:.2f} | {r.get('iteration_cpu_s', float('nan')):.2f} | {r['compile_s']:.1f} | "
                     f"{r['load_average']} |")
    if "far_over_far_start" in res:
        fs = res["trainer"]["far-start"]
        lines += ["", f"far / far-start (scoring again after events / the start module scores the rollout): "
                  f"**{res['far_over_far_start']:.3f}**; far-start's timed iterations had "
                  f"{fs.get('fragmentations', float('nan')):.0f} fragmentations and {fs.get('recalls', float('nan')):.0f} recalls."]
    if "far_over_rnd" in res:
        far = res["trainer"]["far"]
        lines += ["", f"far_over_rnd (FAR / RND wall time per iteration): **{res['far_over_rnd']:.3f}** "
                  f"(by CPU time: {res['far_over_rnd_cpu']:.3f}); FAR's timed iterations had "
                  f"{far.get('fragmentations', float('nan')):.0f} fragmentations and {far.get('recalls', float('nan')):.0f} recalls."]
    lines += ["", f"Peak host memory: {res['peak_rss_gb']:.2f} GB" + (
        f"; peak device memory {res['device_peak_gb']:.2f} GB" if res.get("device_peak_gb") else ""), ""]
    if res.get("ltm"):
        lines += ["## LTM cost against capacity and envs (MLP modules, one rollout)", "",
                  "| envs | capacity | RND update s | decide s (no event) | decide s (all fragment) | train_modules s |",
                  "|---|---|---|---|---|---|"]
        for r in res["ltm"]:
            lines.append(f"| {r['num_envs']} | {r['capacity']} | {r['rnd_update_s']:.4f} | {r['far_decide_no_event_s']:.4f} | "
                         f"{r['far_decide_all_fragment_s']:.4f} | {r['far_train_modules_s']:.4f} |")
    path.write_text("\n".join(lines) + "\n")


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
    res["trainer"] = time_trainers(cfg)
    if "far" in res["trainer"] and "rnd" in res["trainer"]:
        res["far_over_rnd"] = res["trainer"]["far"]["iteration_s"] / res["trainer"]["rnd"]["iteration_s"]
        res["far_over_rnd_cpu"] = res["trainer"]["far"]["iteration_cpu_s"] / res["trainer"]["rnd"]["iteration_cpu_s"]
    if "far" in res["trainer"] and "far-start" in res["trainer"]:
        res["far_over_far_start"] = res["trainer"]["far"]["iteration_s"] / res["trainer"]["far-start"]["iteration_s"]
    if cfg.ltm_capacities:
        print("bench: LTM cost against capacity and envs", flush=True)
        res["ltm"] = ltm_scaling(cfg)
    res["peak_rss_gb"] = peak_rss_gb()
    res["device_peak_gb"] = device_peak_gb()
    (out / "bench.json").write_text(json.dumps(res, indent=2) + "\n")
    write_markdown(out / "bench.md", res)
    print((out / "bench.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
