"""The trainer benchmark's measurements (`farc bench` is its command): the env ceiling through the
trainer's env step, the matmul peak, the methods' iterations timed round robin in worker processes
with their ratios per round, each phase of an iteration timed and counted (the roofline), the LTM's
cost against capacity and envs, and bench.md. docs/perf.md says what each figure means.
"""

from __future__ import annotations

import dataclasses
import math
import os
import resource
import time
from pathlib import Path
from typing import Literal

import jax
import numpy as np

from . import ltm_bench
from .config import ConfigError, EnvConfig, FARConfig, PPOConfig, RNDConfig, TrainConfig, check_range
from .envs import atari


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
    iterations: int = 1
    """Timed iterations per method in each round (after one warm-up call that compiles)."""
    rounds: int = 5
    """Rounds of the round robin (every method runs `iterations` calls per round)."""
    phase_methods: tuple[str, ...] = ("ppo", "rnd")
    """Methods whose iteration is also split into phases, each timed and counted on its own (the
    roofline). FAR is left out by default: jitted alone, a phase cannot update the LTM in place, so
    at 800 slots its copies of the LTM exceed a 24 GB machine (add far with a smaller --capacity)."""
    env_steps: int = 512
    """Random-action steps per env for the environment ceiling."""
    ltm_capacities: tuple[int, ...] = (100, 400, 800, 1600)
    """Capacities of the LTM cost sweep (small MLP modules, far.decide and far.train_modules)."""
    ltm_envs: tuple[int, ...] = (8, 32)
    """Env counts of the LTM cost sweep."""
    out_dir: str = "results/bench"
    """Where bench.json and bench.md are written."""

    def validate(self) -> "BenchConfig":
        for name in ("num_envs", "rollout_len", "capacity", "iterations", "rounds", "env_steps"):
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


def matmul_peak(n: int = 2048, repeats: int = 5) -> dict:
    """GFLOP/s of an n x n float32 matrix product under XLA on this device (best of `repeats`): the
    roofline's compute ceiling, measured in the same process as the trainers."""
    import jax.numpy as jnp

    a = jax.random.normal(jax.random.PRNGKey(0), (n, n), jnp.float32)
    f = jax.jit(lambda x: x @ x)
    jax.block_until_ready(f(a))
    best = math.inf
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(f(a))
        best = min(best, time.perf_counter() - t)
    return {"n": n, "gflop_per_s": 2 * n**3 / best / 1e9}


def compiled_flops(compiled) -> float:
    """XLA's FLOP count of a compiled program (each loop body counted once); NaN when XLA gives no
    cost analysis."""
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    return math.nan if cost is None else float(cost.get("flops", 0.0))  # no "flops": nothing to count


def _time_and_flops(fn, arg, repeats: int) -> tuple[float, float, object]:
    """Compile `fn(arg)` once; its median time over `repeats` calls (after a first one), XLA's FLOP
    count of the compiled program (each loop body counted once) and the first call's result."""
    compiled = jax.jit(fn).lower(arg).compile()
    flops = compiled_flops(compiled)
    out = jax.block_until_ready(compiled(arg))
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(compiled(arg))
        times.append(time.perf_counter() - t)
    return float(np.median(times)), flops, out


def phase_split(trainer, holder: list, repeats: int = 2) -> dict:
    """Time and FLOPs of each phase of one iteration, each phase jitted on its own: the rollout,
    then `Trainer.learn_phases` (target features, score, advantages, PPO epochs, curiosity update).

    FLOPs are XLA's cost analysis of the phase times the trip count of its main loop, because the
    analysis counts a loop body once: the rollout x T steps, the PPO epochs and the curiosity update x
    epochs x minibatches. Smaller loops are counted once (GAE's scan, FAR's decision scan, an LSTM's
    scan over time inside a minibatch: so the lstm policy's FLOPs are undercounted).

    `holder` is a one-element list with the train state: it is taken out, so that the state's
    memory (a FAR agent's LTM) is freed once the rollout has its successor."""
    import jax.numpy as jnp

    state = holder.pop()
    cfg = trainer.cfg
    loops = cfg.ppo.num_epochs * cfg.ppo.num_minibatches
    trips = {"rollout": trainer.T, "ppo epochs": loops, "curiosity update": loops}
    seconds, flops, (agent, env, handle, traj, start_carry) = _time_and_flops(trainer.rollout, state, repeats)
    out = {"rollout": {"s": seconds, "gflop": flops * trainer.T / 1e9}}
    iteration = jnp.broadcast_to(state.iteration, (trainer.S,))
    del state
    c = dict(agent=agent, traj=traj, start_carry=start_carry, last_obs=trainer.per_seed(env.obs),
             last_first=trainer.per_seed(env.first), iteration=iteration)
    del agent
    for name, phase in trainer.learn_phases():
        seconds, flops, new = _time_and_flops(_new_values(trainer.over_seeds(phase)), c, repeats)
        out[name] = {"s": seconds, "gflop": flops * trips.get(name, 1) / 1e9}
        c = {**c, **new}
        if "cstate" in c and name == "score":
            # The scored curiosity state replaces the agent's (whose LTM would otherwise be held twice);
            # no later phase reads the agent's own curiosity state.
            c["agent"] = c["agent"].replace(curiosity=c["cstate"])
    return out


def _new_values(f):
    """`f(c)` that returns only the entries it added or replaced, so that a jitted phase does not
    copy every input it passes through (a FAR agent's LTM) into its outputs."""

    def g(c):
        out = f(c)
        return {k: v for k, v in out.items() if k not in c or v is not c[k]}

    return g


def _worker(conn, cfg: BenchConfig, method: str) -> None:
    """One method's trainer in its own process: compile, then run the parent's requests.

    Requests: ("step", n) times n calls; ("phases", repeats) gives `phase_split`; ("close",) ends.
    Each method lives in its own process because several envpool pools open in one process have hung
    here; an idle worker waits in `recv` and takes no CPU. An exception in the worker is sent to
    the parent as {"error": its traceback} before the worker exits, so the parent's error quotes it."""
    try:
        _serve(conn, cfg, method)
    except BaseException:
        import traceback

        conn.send({"error": traceback.format_exc()})
        raise


def _serve(conn, cfg: BenchConfig, method: str) -> None:
    from .trainer import make_train

    trainer = make_train(train_config(cfg, method))
    state = trainer.init()
    t0 = time.perf_counter()
    state, _ = trainer.step(state)
    conn.send({"first_call_s": time.perf_counter() - t0})
    while True:
        msg = conn.recv()
        if msg[0] == "step":
            times, cpu, events = [], [], {"fragmentations": 0.0, "recalls": 0.0}
            for _ in range(msg[1]):
                t, c = time.perf_counter(), time.process_time()
                state, metrics = trainer.step(state)
                times.append(time.perf_counter() - t)
                cpu.append(time.process_time() - c)
                for k in events:
                    events[k] += float(np.nansum(metrics[k]))
            conn.send({"times": times, "cpu": cpu, **events})
        elif msg[0] == "phases":  # the last request before "close": the state goes to phase_split
            holder = [state]
            del state
            conn.send(phase_split(trainer, holder, msg[1]))
        else:
            trainer.close()
            conn.send({"peak_rss_gb": peak_rss_gb()})
            return


def _recv(proc, conn, method: str):
    """The worker's next message; stops with a clear error if the worker failed or died instead of
    waiting for ever: the worker's own last error line where it sent one, else how it ended."""
    while not conn.poll(5.0):
        if not proc.is_alive():
            if conn.poll(0):  # its error, sent just before it exited
                break
            raise RuntimeError(death_message(method, proc.exitcode))
    msg = conn.recv()
    if "error" in msg:
        proc.join(timeout=10)
        raise RuntimeError(error_message(method, msg["error"]))
    return msg


def error_message(method: str, tb: str) -> str:
    """The sentence for a worker that raised: its traceback's last line, quoted."""
    lines = [line for line in tb.strip().splitlines() if line.strip()]
    last = lines[-1].strip() if lines else "(no traceback)"
    return f"bench: the {method} worker failed: {last} (its traceback is printed above)."


def death_message(method: str, exitcode: int | None) -> str:
    """The sentence for a worker that ended without sending an error (a signal, a hard exit)."""
    if exitcode is not None and exitcode < 0:
        import signal

        name = signal.Signals(-exitcode).name if -exitcode in signal.valid_signals() else f"signal {-exitcode}"
        why = " (the kernel's out-of-memory killer sends SIGKILL: a smaller --capacity may fit)" if exitcode == -9 else ""
        return f"bench: the {method} worker was killed by {name}{why}."
    return f"bench: the {method} worker exited with code {exitcode} without an error message (its output is above)."


def _round_ratio(rounds: list[dict], num: str, den: str) -> dict:
    """num/den of each round's median iteration time, then the median and range over rounds."""
    r = [float(np.median(x[num]["times"]) / np.median(x[den]["times"])) for x in rounds]
    return {"median": float(np.median(r)), "min": min(r), "max": max(r), "per_round": r}


def time_trainers(cfg: BenchConfig) -> dict:
    """Round robin: every method's trainer compiles in its own worker process, then `rounds` rounds
    each time `iterations` calls of every method in turn (the order rotates every round), so a
    change in the machine's load falls on all methods alike. Per method: median and min-max of all
    timed iterations; per pair of methods: the ratio in each round, then its median (`ratios`)."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    methods = list(cfg.methods)
    workers = {}
    try:
        for m in methods:  # one compile at a time
            print(f"bench: {m} trainer (compiling)", flush=True)
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=_worker, args=(child, cfg, m), daemon=True)
            proc.start()
            workers[m] = (proc, parent)
            first = _recv(proc, parent, m)
            workers[m] += (first["first_call_s"],)
        rounds = []
        for r in range(cfg.rounds):
            order = methods[r % len(methods):] + methods[: r % len(methods)]
            got = {}
            for m in order:
                workers[m][1].send(("step", cfg.iterations))
                got[m] = _recv(workers[m][0], workers[m][1], m)
            rounds.append(got)
            print(f"  round {r + 1}/{cfg.rounds}: " + ", ".join(
                f"{m} {np.median(got[m]['times']):.2f} s" for m in methods) + f"  (load {os.getloadavg()[0]:.2f})", flush=True)
        phases = {}
        if cfg.phase_methods:
            for m in [m for m in methods if m in cfg.phase_methods]:
                print(f"bench: {m} phases", flush=True)
                workers[m][1].send(("phases", 2))
                phases[m] = _recv(workers[m][0], workers[m][1], m)
        for m in methods:
            workers[m][1].send(("close",))
            workers[m] += (_recv(workers[m][0], workers[m][1], m)["peak_rss_gb"],)
    finally:
        for w in workers.values():
            w[0].join(timeout=60)
            if w[0].is_alive():
                w[0].kill()
    res = {}
    for m in methods:
        times = [t for x in rounds for t in x[m]["times"]]
        cpu = [t for x in rounds for t in x[m]["cpu"]]
        per_iter = float(np.median(times))
        res[m] = {
            "iteration_s": per_iter,
            "iteration_s_min": min(times),
            "iteration_s_max": max(times),
            "iteration_s_all": times,
            # CPU seconds of the worker per iteration (all its threads): less sensitive than wall
            # time to other jobs sharing the cores.
            "iteration_cpu_s": float(np.median(cpu)),
            "steps_per_s": cfg.num_envs * cfg.rollout_len / per_iter,
            "compile_s": workers[m][2] - per_iter,
            # FAR's events during the timed calls (its cost depends on them; 0 for ppo/rnd).
            "fragmentations": sum(x[m]["fragmentations"] for x in rounds),
            "recalls": sum(x[m]["recalls"] for x in rounds),
            "peak_rss_gb": workers[m][3],
        }
        if m in phases:
            res[m]["phases"] = phases[m]
    pairs = [("far", "rnd"), ("rnd", "ppo"), ("far", "far-start")]
    ratios = {f"{a}/{b}": _round_ratio(rounds, a, b) for a, b in pairs if a in methods and b in methods}
    return {"methods": res, "ratios": ratios, "load_average_end": round(os.getloadavg()[0], 2)}


def ltm_scaling(cfg: BenchConfig) -> list[dict]:
    rows = []
    for n in cfg.ltm_envs:
        for c in cfg.ltm_capacities:
            if c < n:
                continue
            bcfg = ltm_bench.BenchLTMConfig(num_envs=n, rollout_len=cfg.rollout_len, capacity=c, repeats=3, nets=("mlp",))
            r = ltm_bench.time_costs(bcfg, "mlp")
            rows.append({"num_envs": n, "capacity": c, **{k: r[k] for k in (
                "rnd_update_s", "far_decide_no_event_s", "far_decide_all_fragment_s", "far_train_modules_s")}})
    return rows


def roofline(res: dict) -> None:
    """Add to each method with a phase split: GFLOP per iteration (sum of its phases), GFLOP/s at
    the round robin's median iteration time, and the share of the measured matmul peak."""
    peak = res["matmul"]["gflop_per_s"]
    for r in res["trainer"]["methods"].values():
        if "phases" in r:
            gflop = sum(p["gflop"] for p in r["phases"].values())
            r["gflop_per_iteration"] = gflop
            r["gflop_per_s"] = gflop / r["iteration_s"]
            r["share_of_matmul_peak"] = r["gflop_per_s"] / peak


def write_markdown(path: Path, res: dict) -> None:
    c, tr = res["config"], res["trainer"]
    env_sps = res["env"]["steps_per_s"]
    lines = [
        "# farc bench",
        "",
        f"Command: `{res['command']}`  ",
        f"Machine: {res['machine']}; JAX {res['jax']} on {res['platform']}; load average at start "
        f"{res['load_average']}, at the end {tr['load_average_end']}.",
        f"Config: {c['game']}, {c['num_envs']} envs x {c['rollout_len']} steps, {c['policy']} policy, "
        f"{'full-size' if c['full_nets'] else 'small'} nets, LTM capacity {c['capacity']} "
        f"({c.get('far_storage_dtype', 'float32')} storage).",
        f"Matmul peak ({res['matmul']['n']}x{res['matmul']['n']} float32, same process): "
        f"**{res['matmul']['gflop_per_s']:.0f} GFLOP/s**.",
        "",
        f"Trainer iterations: round robin, {c['rounds']} rounds x {c['iterations']} calls of every method "
        "(each in its own process, the order rotating); median and range of all timed calls.",
        "",
        "| what | steps/s | ratio to env ceiling | s / iteration (min-max) | CPU s / iteration | compile s | "
        "GFLOP / iteration | GFLOP/s | share of matmul peak | events (frag / recall) |",
        "|---|---|---|---|---|---|---|---|---|---|",
        f"| env only (random actions) | {env_sps:.0f} | 1.00 | | | | | | | |",
    ]
    for m, r in tr["methods"].items():
        g = (f"{r['gflop_per_iteration']:.1f} | {r['gflop_per_s']:.1f} | {r['share_of_matmul_peak']:.0%}"
             if "gflop_per_iteration" in r else " | | ")
        lines.append(f"| {m} | {r['steps_per_s']:.1f} | {r['steps_per_s'] / env_sps:.3f} | {r['iteration_s']:.2f} "
                     f"({r['iteration_s_min']:.2f}-{r['iteration_s_max']:.2f}) | {r['iteration_cpu_s']:.2f} | "
                     f"{r['compile_s']:.1f} | {g} | {r['fragmentations']:.0f} / {r['recalls']:.0f} |")
    if tr["ratios"]:
        lines += ["", "Ratios of iteration times: in each round, then the median over rounds.", "",
                  "| ratio | median | min-max over rounds |", "|---|---|---|"]
        for k, v in tr["ratios"].items():
            lines.append(f"| {k} | **{v['median']:.3f}** | {v['min']:.3f}-{v['max']:.3f} |")
    with_phases = {m: r["phases"] for m, r in tr["methods"].items() if "phases" in r}
    if with_phases:
        lines += ["", "## Where an iteration's time goes (each phase jitted on its own, median of 2)", "",
                  "FLOPs: XLA's cost analysis times the trip count of the phase's main loop (phase_split's "
                  "docstring says which loops are counted once).", "",
                  "| method | phase | s | share | GFLOP | GFLOP/s |", "|---|---|---|---|---|---|"]
        for m, ph in with_phases.items():
            total = sum(p["s"] for p in ph.values())
            for name, p in ph.items():
                lines.append(f"| {m} | {name} | {p['s']:.3f} | {p['s'] / total:.0%} | {p['gflop']:.2f} | "
                             f"{p['gflop'] / p['s']:.1f} |")
            lines.append(f"| {m} | sum of phases (whole iteration: {tr['methods'][m]['iteration_s']:.2f}) | "
                         f"{total:.3f} | | {sum(p['gflop'] for p in ph.values()):.2f} | |")
    lines += ["", f"Peak host memory (largest worker): {res['peak_rss_gb']:.2f} GB" + (
        f"; peak device memory {res['device_peak_gb']:.2f} GB" if res.get("device_peak_gb") else ""), ""]
    if res.get("ltm"):
        lines += ["## LTM cost against capacity and envs (MLP modules, one rollout)", "",
                  "| envs | capacity | RND update s | decide s (no event) | decide s (all fragment) | train_modules s |",
                  "|---|---|---|---|---|---|"]
        for r in res["ltm"]:
            lines.append(f"| {r['num_envs']} | {r['capacity']} | {r['rnd_update_s']:.4f} | {r['far_decide_no_event_s']:.4f} | "
                         f"{r['far_decide_all_fragment_s']:.4f} | {r['far_train_modules_s']:.4f} |")
    path.write_text("\n".join(lines) + "\n")
