"""Same-session A/B of farc_jax's RND against CleanRL's PyTorch PPO+RND (docs/perf.md section 13).

    git clone https://github.com/vwxyzjn/cleanrl /tmp/cleanrl
    python3 -m venv /tmp/torch-venv
    /tmp/torch-venv/bin/pip install torch envpool==1.2.5 gymnasium tyro tensorboard
    python experiments/perf/cleanrl_ab.py --cleanrl /tmp/cleanrl/cleanrl/ppo_rnd_envpool.py \\
        --torch-python /tmp/torch-venv/bin/python [--pairs 3] [--iterations 15] [--out results/perf_cleanrl]

CleanRL's script is read from the given path and adapted in memory to the envpool and gymnasium of
this repository (`ADAPTATIONS`: exact replacements, each with its reason; a replacement that does
not apply stops the run naming it). The adapted copy is written under `--out`, never into the
repository. Then `--pairs` pairs run one after the other, the order within a pair alternating:

* CleanRL on Riverraid-v5, 8 envs x 128 steps, 4 epochs x 4 minibatches (its defaults), on the CPU,
  `--iterations` iterations after one rollout of observation-normalization warm-up; its training
  steps/s is taken over iterations 2..N from its own `SPS:` lines (the first iteration is left out,
  as the bench leaves out its compiling call);
* `farc bench --full-nets --methods rnd --phase-methods rnd --rounds 3 --iterations 2
  --ltm-capacities` (the same envs, steps, epochs and minibatches; full-size nets): median steps/s
  of its 6 timed calls, its FLOPs per iteration and the matmul peak in the same process.

Writes `ab.json` and `ab.md` (every pair's ratio, the load average around each run).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

# (old text, new text, why): each applied exactly once (no two overlap, so their order is free).
ENVPOOL_ADAPTATIONS: list[tuple[str, str, str]] = [
    ("import gym\n", "import gymnasium as gym\n",
     "envpool 1.2.5 builds gymnasium pools only (env_type 'gym' is gone)"),
    ('env_type="gym"', 'env_type="gymnasium"', "envpool 1.2.5's env_type for those pools is 'gymnasium'"),
    ("observations = super().reset(**kwargs)", "observations, _ = super().reset(**kwargs)",
     "gymnasium's reset returns (obs, info)"),
    ("observations, rewards, dones, infos = super().step(action)",
     "observations, rewards, terminated, truncated, infos = super().step(action)\n"
     "        dones = terminated | truncated",
     "gymnasium's step returns terminated and truncated apart (info['terminated'], which the "
     "wrapper reads, is still there)"),
    ("    envs.num_envs = args.num_envs\n    envs.single_action_space = envs.action_space\n"
     "    envs.single_observation_space = envs.observation_space\n", "",
     "envpool 1.2.5's pool has num_envs, single_action_space and single_observation_space as "
     "read-only properties of its own"),
    ('        self.num_envs = getattr(env, "num_envs", 1)\n',
     '        self.num_envs = getattr(env, "num_envs", 1)\n'
     "        self.single_action_space = env.single_action_space\n"
     "        self.single_observation_space = env.single_observation_space\n",
     "a gymnasium 1.x wrapper does not pass other attributes through, so the episode-statistics "
     "wrapper copies the two spaces the script reads"),
]
"""What every CleanRL envpool script needs on this repository's envpool 1.2.5 and gymnasium 1.x
(`ppo_rnd_envpool.py` here, `ppo_atari_envpool.py` in experiments/learning/cleanrl_learning.py)."""

ADAPTATIONS: list[tuple[str, str, str]] = ENVPOOL_ADAPTATIONS + [
    ("from gym.wrappers.normalize import RunningMeanStd", "from gymnasium.wrappers.utils import RunningMeanStd",
     "gymnasium 1.x keeps RunningMeanStd in wrappers.utils"),
    ('print("End to initialize...")', 'print("End to initialize...")\n    start_time = time.time()',
     "steps/s counts training only: the clock starts after the observation-normalization warm-up"),
]
"""The RND script's: the envpool ones, then its own two."""

SPS = re.compile(r"^SPS: (\d+)", re.M)


def _conv_out(size: int, k: int, s: int) -> int:
    return (size - k) // s + 1


def torso_macs(in_channels: int, channels=(32, 64, 64)) -> tuple[int, int, int]:
    """(multiply-adds of the Nature conv stack on one 84 x 84 frame, those of its first layer,
    the flattened size)."""
    size, c_in, total, first = 84, in_channels, 0, 0
    for c, k, s in zip(channels, (8, 4, 3), (4, 2, 1)):
        size = _conv_out(size, k, s)
        macs = size * size * k * k * c_in * c
        total, first, c_in = total + macs, first or macs, c
    return total, first, size * size * c_in


def hand_count_gflop(envs: int = 8, steps: int = 128, epochs: int = 4, sample_share: float = 0.25,
                     hidden: int = 512, width: int = 512, actions: int = 18) -> dict[str, float]:
    """FLOPs of one RND iteration of the bench's full-size config, by hand: 2 per multiply-add of
    every convolution and dense layer (nonlinearities, optimizers and losses left out). A backward
    pass costs two forward passes (kernel and input gradients), less the first layer's input
    gradient, which nothing needs."""
    frames = envs * steps
    conv, conv1, flat = torso_macs(4)
    policy = conv + flat * hidden + hidden * (actions + 2)  # actor logits, extrinsic and intrinsic values
    rconv, rconv1, rflat = torso_macs(1)
    target = rconv + rflat * width
    predictor = target + 2 * width * width

    def train(fwd: int, first: int) -> int:
        return 3 * fwd - first

    g = {
        "rollout": 2 * frames * policy,
        "target features": 2 * frames * target,
        "score": 2 * frames * predictor,
        "ppo epochs": 2 * epochs * frames * train(policy, conv1),
        "curiosity update": 2 * epochs * round(sample_share * frames) * train(predictor, rconv1),
    }
    return {k: v / 1e9 for k, v in g.items()}


def adapt(source: str, adaptations: list[tuple[str, str, str]] = ADAPTATIONS, who: str = "cleanrl_ab") -> str:
    """CleanRL's script with each adaptation applied; one that does not match exactly once stops
    the run naming it (`who`: the script that asked)."""
    for old, new, why in adaptations:
        n = source.count(old)
        if n != 1:
            raise SystemExit(f"{who}: the adaptation for '{why}' expects {old!r} once in CleanRL's "
                             f"script, found it {n} times (another CleanRL version?).")
        source = source.replace(old, new)
    return source


def training_sps(sps: list[int], steps_per_iteration: int) -> float:
    """Steps/s over iterations 2..N from CleanRL's cumulative `SPS:` prints (iteration k printed
    k * steps / elapsed_k): (N - 1) * steps / (elapsed_N - elapsed_1)."""
    if len(sps) < 2:
        raise SystemExit(f"cleanrl_ab: CleanRL printed {len(sps)} SPS lines; at least 2 are needed.")
    elapsed = [(k + 1) * steps_per_iteration / s for k, s in enumerate(sps)]
    return (len(sps) - 1) * steps_per_iteration / (elapsed[-1] - elapsed[0])


def _timed_run(cmd: list[str], log: Path, who: str, cwd: Path | None = None) -> tuple[str, dict]:
    """Run `cmd`, its output kept in `log`; stop naming `who` when it fails. Returns its stdout and
    its wall seconds with the load average before and after."""
    load0, t0 = os.getloadavg()[0], time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True, cwd=cwd)
    log.write_text(p.stdout + p.stderr)
    if p.returncode != 0:
        raise SystemExit(f"cleanrl_ab: {who} exited {p.returncode}; its output is in {log}.")
    return p.stdout, {"wall_s": time.perf_counter() - t0, "load_before": load0, "load_after": os.getloadavg()[0]}


def run_cleanrl(python: str, script: Path, iterations: int, seed: int, log: Path) -> dict:
    envs, steps = 8, 128
    cmd = [python, str(script), "--env-id", "Riverraid-v5", "--num-envs", str(envs), "--num-steps", str(steps),
           "--total-timesteps", str(envs * steps * iterations), "--num-iterations-obs-norm-init", "1",
           "--no-cuda", "--seed", str(seed)]
    stdout, timing = _timed_run(cmd, log, "CleanRL", cwd=log.parent)
    sps = [int(s) for s in SPS.findall(stdout)]
    return {"sps_lines": sps, "steps_per_s": training_sps(sps, envs * steps), **timing, "command": " ".join(cmd)}


def run_farc(out: Path) -> dict:
    cmd = [sys.executable, "-m", "farc_jax.cli", "bench", "--full-nets", "--methods", "rnd", "--phase-methods", "rnd",
           "--rounds", "3", "--iterations", "2", "--ltm-capacities", "--out-dir", str(out)]
    out.mkdir(parents=True, exist_ok=True)
    _, timing = _timed_run(cmd, out / "bench.log", "farc bench")
    res = json.loads((out / "bench.json").read_text())
    rnd = res["trainer"]["methods"]["rnd"]
    return {"steps_per_s": rnd["steps_per_s"], "iteration_s": rnd["iteration_s"],
            "iteration_s_all": rnd["iteration_s_all"], "gflop_per_iteration": rnd.get("gflop_per_iteration"),
            "share_of_matmul_peak": rnd.get("share_of_matmul_peak"), "matmul_gflop_per_s": res["matmul"]["gflop_per_s"],
            **timing, "command": " ".join(cmd[1:])}


def write_markdown(path: Path, res: dict) -> None:
    lines = ["# farc RND against CleanRL's PyTorch PPO+RND, same session", "",
             f"Riverraid, 8 envs x 128 steps, 4 epochs x 4 minibatches; CleanRL {res['iterations']} iterations "
             "(steps/s over iterations 2..N), farc `bench --full-nets` (median of 6 timed calls).", "",
             "| pair | order | CleanRL steps/s | farc rnd steps/s (s/it) | farc / CleanRL | farc share of matmul peak "
             "(peak) | load before / after |", "|---|---|---|---|---|---|---|"]
    for i, p in enumerate(res["pairs"], 1):
        c, f = p["cleanrl"], p["farc"]
        share = f"{f['share_of_matmul_peak']:.0%} ({f['matmul_gflop_per_s']:.0f} GFLOP/s)" if f["share_of_matmul_peak"] else ""
        lines.append(f"| {i} | {p['order']} | {c['steps_per_s']:.1f} | {f['steps_per_s']:.1f} ({f['iteration_s']:.2f}) | "
                     f"**{p['ratio']:.2f}** | {share} | {min(c['load_before'], f['load_before']):.2f} / "
                     f"{max(c['load_after'], f['load_after']):.2f} |")
    hand = hand_count_gflop()
    total = sum(hand.values())
    lines += ["", f"FLOPs per farc iteration by hand ({hand_count_gflop.__name__}: every convolution and dense layer): "
              + ", ".join(f"{k} {v:.1f}" for k, v in hand.items()) + f"; **{total:.1f} GFLOP** (XLA's cost analysis "
              f"in the bench: {res['pairs'][0]['farc']['gflop_per_iteration']:.1f}).", "",
              "| pair | GFLOP/s by hand | share of the matmul peak by hand |", "|---|---|---|"]
    for i, p in enumerate(res["pairs"], 1):
        f = p["farc"]
        lines.append(f"| {i} | {total / f['iteration_s']:.1f} | {total / f['iteration_s'] / f['matmul_gflop_per_s']:.0%} |")
    lines += ["", "Adaptations of CleanRL's script (exact replacements, applied in memory):", ""]
    lines += [f"- {why}" for _, _, why in ADAPTATIONS]
    path.write_text("\n".join(lines) + "\n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cleanrl", type=Path, help="CleanRL's cleanrl/ppo_rnd_envpool.py")
    ap.add_argument("--torch-python", help="a Python with torch, envpool, gymnasium, tyro, tensorboard")
    ap.add_argument("--pairs", type=int, default=3)
    ap.add_argument("--iterations", type=int, default=15)
    ap.add_argument("--out", type=Path, default=Path("results/perf_cleanrl"))
    ap.add_argument("--markdown-only", action="store_true", help="rewrite ab.md from the ab.json under --out")
    a = ap.parse_args()
    if a.markdown_only:
        write_markdown(a.out / "ab.md", json.loads((a.out / "ab.json").read_text()))
        print((a.out / "ab.md").read_text())
        return
    if a.cleanrl is None or a.torch_python is None:
        ap.error("--cleanrl and --torch-python are needed (unless --markdown-only)")
    if not a.cleanrl.is_file():
        raise SystemExit(f"cleanrl_ab: {a.cleanrl} is not a file (clone CleanRL and give its ppo_rnd_envpool.py).")
    a.out.mkdir(parents=True, exist_ok=True)
    script = a.out / "ppo_rnd_envpool_adapted.py"
    script.write_text(adapt(a.cleanrl.read_text()))
    res = {"iterations": a.iterations, "cleanrl_source": str(a.cleanrl), "pairs": []}
    for i in range(a.pairs):
        order = ("cleanrl", "farc") if i % 2 == 0 else ("farc", "cleanrl")
        got = {}
        for who in order:
            print(f"pair {i + 1}/{a.pairs}: {who} (load {os.getloadavg()[0]:.2f})", flush=True)
            got[who] = (run_cleanrl(a.torch_python, script.resolve(), a.iterations, i + 1, a.out / f"cleanrl_{i + 1}.log")
                        if who == "cleanrl" else run_farc(a.out / f"farc_{i + 1}"))
        ratio = got["farc"]["steps_per_s"] / got["cleanrl"]["steps_per_s"]
        res["pairs"].append({"order": " then ".join(order), "ratio": ratio, **got})
        print(f"pair {i + 1}: CleanRL {got['cleanrl']['steps_per_s']:.1f}, farc rnd {got['farc']['steps_per_s']:.1f} "
              f"steps/s: {ratio:.2f}x", flush=True)
        (a.out / "ab.json").write_text(json.dumps(res, indent=2) + "\n")
    write_markdown(a.out / "ab.md", res)
    print((a.out / "ab.md").read_text())


if __name__ == "__main__":
    main()
