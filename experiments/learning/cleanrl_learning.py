"""CleanRL's PyTorch PPO (or PPO + RND) on an Atari game, seed by seed, for the learning comparison
with farc (docs/learning.md).

    git clone https://github.com/vwxyzjn/cleanrl /tmp/cleanrl
    python3 -m venv /tmp/torch-venv
    /tmp/torch-venv/bin/pip install torch==2.13.0 envpool==1.2.5 gymnasium==1.4.0 tyro tensorboard
    python experiments/learning/cleanrl_learning.py --cleanrl /tmp/cleanrl/cleanrl/ppo_atari_envpool.py \\
        --torch-python /tmp/torch-venv/bin/python --seeds 1 2 3 --steps 500000 --out results/learning/cleanrl_ppo
    python experiments/learning/cleanrl_learning.py --cleanrl /tmp/cleanrl/cleanrl/ppo_rnd_envpool.py \\
        --torch-python /tmp/torch-venv/bin/python --seeds 1 2 3 --steps 300000 --out results/learning/cleanrl_rnd \\
        --extra --num-envs 8
    # ppo_rnd_envpool.py with its reward filter run per env over time, as farc's (`--per-env-filter`):
    python experiments/learning/cleanrl_learning.py --cleanrl /tmp/cleanrl/cleanrl/ppo_rnd_envpool.py \\
        --torch-python /tmp/torch-venv/bin/python --per-env-filter --seeds 1 --steps 300000 \\
        --out results/learning/cleanrl_rnd_per_env_filter --extra --num-envs 8
    # ppo_atari_envpool.py on the envpool 0.x and gym 0.23 it was written for (`--native`):
    python3 -m venv /tmp/old-venv
    /tmp/old-venv/bin/pip install torch==2.13.0 envpool==0.8.4 gym==0.23.1 numpy==1.24.4 tyro tensorboard
    python experiments/learning/cleanrl_learning.py --cleanrl /tmp/cleanrl/cleanrl/ppo_atari_envpool.py \\
        --torch-python /tmp/old-venv/bin/python --native --seeds 1 2 3 --steps 500000 --out results/learning/cleanrl_ppo_native

CleanRL's script is read from the given path and adapted in memory to this repository's envpool and
gymnasium (`SCRIPTS`: per script, exact replacements, each with its reason; one that does not apply
stops the run naming it); the adapted copy is written under `--out`, never into the repository. Each seed
runs with CleanRL's defaults (Breakout-v5, 8 envs x 128 steps, lr 2.5e-4 annealed over its 10M-step
run), on the CPU, and stops after `--steps` agent steps: the learning rate then falls as it does over
the first `--steps` of the 10M-step run (farc's `cleanrl-ppo` preset anneals the same way). The RND
script's defaults are MontezumaRevenge-v5 with 128 envs, lr 1e-4 annealed over 2B steps (farc's
`cleanrl-rnd`); `--extra --num-envs 8` runs it with 8. Per seed:

* `returns_s<seed>.csv`: global_step, episodic_return (every finished game: all lives, unclipped,
  CleanRL's `info["r"]` at `lives == 0`);
* `iterations_s<seed>.csv`: per iteration global_step, SPS and the losses of the iteration's last
  minibatch (CleanRL logs those): policy_loss, value_loss, entropy, approx_kl, clipfrac (the mean
  over the iteration's minibatches); the RND script's also the rollout's mean raw prediction error
  (intrinsic_error) and normalized intrinsic reward, the reward filter's variance, the predictor's
  loss and both value losses apart;
* `log_s<seed>.txt`: its whole output.

A seed whose `done_s<seed>.json` exists is skipped, so a cut session goes on where it stopped.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "perf"))
import cleanrl_ab  # noqa: E402  (experiments/perf/: the adaptations every CleanRL envpool script needs)

SPS_LINE = '        print("SPS:", int(global_step / (time.time() - start_time)))\n'
"""The line both scripts print at the end of an iteration; each prints its stats line after it."""


def _stop_after_steps(loop: str) -> tuple[str, str, str]:
    """The adaptation that ends the script's iteration loop (its header line `loop`) once
    FARC_STOP_STEPS agent steps are done."""
    return (loop, loop + "        if global_step >= int(os.environ['FARC_STOP_STEPS']):\n            break\n",
            "the run stops after FARC_STOP_STEPS agent steps, its learning rate annealed as the full run's")


def _stats_line(fields: str, why: str) -> tuple[str, str, str]:
    """The adaptation that prints `iteration_stats global_step=... <fields>` after the SPS line
    (`fields`: the f-string's `name={expression}` pairs)."""
    return (SPS_LINE, SPS_LINE + f'        print(f"iteration_stats global_step={{global_step}} {fields}", flush=True)\n', why)


# The envpool and gymnasium adaptations every CleanRL envpool script needs
# (experiments/perf/cleanrl_ab.py), then each script's own: (old text, new text, why), each once.
PPO_OWN: list[tuple[str, str, str]] = [
    _stop_after_steps("    for iteration in range(1, args.num_iterations + 1):\n"),
    _stats_line("policy_loss={pg_loss.item()} value_loss={v_loss.item()} entropy={entropy_loss.item()} "
                "approx_kl={approx_kl.item()} clipfrac={np.mean(clipfracs)} lr={optimizer.param_groups[0]['lr']}",
                "each iteration's losses printed as one line (CleanRL writes them to TensorBoard only)"),
]
"""`ppo_atari_envpool.py`'s own: the stop and the stats line."""

PPO_ADAPTATIONS: list[tuple[str, str, str]] = cleanrl_ab.ENVPOOL_ADAPTATIONS + PPO_OWN
"""`ppo_atari_envpool.py`'s on this repository's envpool and gymnasium."""

RND_ADAPTATIONS: list[tuple[str, str, str]] = cleanrl_ab.ADAPTATIONS + [
    _stop_after_steps("    for update in range(1, num_updates + 1):\n"),
    ("        curiosity_rewards /= np.sqrt(reward_rms.var)\n",
     "        farc_raw_error = curiosity_rewards.mean().item()\n"
     "        curiosity_rewards /= np.sqrt(reward_rms.var)\n"
     "        farc_norm_reward = curiosity_rewards.mean().item()\n",
     "the rollout's mean prediction error (the raw intrinsic reward) and its mean after the division "
     "by the filter's std, kept for the iteration's line"),
    _stats_line("intrinsic_error={farc_raw_error} intrinsic_reward={farc_norm_reward} "
                "reward_rms_var={float(reward_rms.var)} predictor_loss={forward_loss.item()} "
                "value_loss_ext={ext_v_loss.item()} value_loss_int={int_v_loss.item()} policy_loss={pg_loss.item()} "
                "entropy={entropy_loss.item()} approx_kl={approx_kl.item()} clipfrac={np.mean(clipfracs)} "
                "extrinsic_reward={rewards.mean().item()} lr={optimizer.param_groups[0]['lr']}",
                "each iteration's dynamics printed as one line (CleanRL writes some to TensorBoard and leaves "
                "the rest out): the raw and normalized intrinsic reward, the filter's variance, the last "
                "minibatch's losses, the clip fraction over all minibatches, the clipped reward's mean"),
]
"""`ppo_rnd_envpool.py`'s: the RND A/B's two (cleanrl_ab.ADAPTATIONS), then these."""

PER_ENV_FILTER: list[tuple[str, str, str]] = [
    ("[discounted_reward.update(reward_per_step) for reward_per_step in curiosity_rewards.cpu().data.numpy().T]",
     "[discounted_reward.update(reward_per_step) for reward_per_step in curiosity_rewards.cpu().data.numpy()]",
     "--per-env-filter: the intrinsic return's forward filter runs over time in each env (a state per env), as "
     "RND's paper and farc do; the script iterates `curiosity_rewards.T` ([envs, steps] of a [steps, envs] "
     "array), so its own filter runs across the envs with a state per step index"),
]
"""With `--per-env-filter` (the RND script only): its reward filter made farc's, to see what that
one difference does to the dynamics (docs/learning.md)."""

SCRIPTS = {"ppo_atari_envpool": PPO_ADAPTATIONS, "ppo_rnd_envpool": RND_ADAPTATIONS}
"""The CleanRL scripts this runs, by file name, with their adaptations."""

NATIVE = {"ppo_atari_envpool": PPO_OWN}
"""With `--native`: the script on the envpool 0.x and gym 0.23 it was written for (CleanRL pins
envpool 0.6.6 and gym 0.23.1; envpool 0.8.4 is the last 0.x release with a wheel for Python 3.11),
so only the stop and the stats line are adapted and its env code runs as CleanRL wrote it."""

RETURN = re.compile(r"^global_step=(\d+), episodic_return=\[?([-0-9.e]+)\]?", re.M)
STATS = re.compile(r"^iteration_stats (.*)$", re.M)
SPS = re.compile(r"^SPS: (\d+)", re.M)


def adaptations_for(script: Path, native: bool = False, per_env_filter: bool = False) -> list[tuple[str, str, str]]:
    """The adaptations of the CleanRL script at `script`, chosen by its file name (`native`: on
    the envpool and gym it was written for, `NATIVE`; `per_env_filter`: the RND script with
    `PER_ENV_FILTER` added)."""
    scripts = NATIVE if native else SCRIPTS
    if script.stem not in scripts:
        raise SystemExit(f"cleanrl_learning: {script.name} is not one of the scripts this runs"
                         f"{' with --native' if native else ''} ({', '.join(k + '.py' for k in scripts)}).")
    if per_env_filter:
        if script.stem != "ppo_rnd_envpool":
            raise SystemExit(f"cleanrl_learning: --per-env-filter changes ppo_rnd_envpool.py's reward filter; "
                             f"{script.name} has none.")
        return scripts[script.stem] + PER_ENV_FILTER
    return scripts[script.stem]


def adapt(source: str, script: Path, native: bool = False, per_env_filter: bool = False) -> str:
    return cleanrl_ab.adapt(source, adaptations_for(script, native, per_env_filter), "cleanrl_learning")


def parse(stdout: str) -> tuple[list[tuple[int, float]], list[dict]]:
    """(returns as (global_step, return), per-iteration stats with the iteration's SPS)."""
    returns = [(int(s), float(r)) for s, r in RETURN.findall(stdout)]
    sps = [int(s) for s in SPS.findall(stdout)]
    stats = []
    for i, m in enumerate(STATS.findall(stdout)):
        row = dict(kv.split("=", 1) for kv in m.split())
        stats.append({"global_step": int(row.pop("global_step")), "sps": sps[i] if i < len(sps) else "",
                      **{k: float(v) for k, v in row.items()}})
    return returns, stats


PROGRESS_EVERY = 50_000
"""Agent steps between two progress lines of a seed."""
ITERATION = re.compile(r"^iteration_stats global_step=(\d+)")


def run_seed(python: str, script: Path, seed: int, steps: int, out: Path, extra: list[str]) -> dict:
    cmd = [python, str(script), "--seed", str(seed), "--no-cuda", *extra]
    env = {**os.environ, "FARC_STOP_STEPS": str(steps)}
    load0, t0 = os.getloadavg()[0], time.time()
    progress_at, sps = 0, "?"
    text = []
    with open(out / f"log_s{seed}.txt", "w") as log:
        p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, cwd=out)
        for line in p.stdout:  # the log as it comes, and a progress line every PROGRESS_EVERY steps
            log.write(line)
            log.flush()
            text.append(line)
            m = SPS.match(line)
            sps = m.group(1) if m else sps
            m = ITERATION.match(line)
            if m and int(m.group(1)) // PROGRESS_EVERY > progress_at:
                progress_at = int(m.group(1)) // PROGRESS_EVERY
                print(f"seed {seed}: {int(m.group(1)):,} of {steps:,} steps, {sps} steps/s, {time.time() - t0:.0f} s",
                      flush=True)
        p.wait()
    if p.returncode != 0:
        raise SystemExit(f"cleanrl_learning: seed {seed} exited {p.returncode}; its output is in {out / f'log_s{seed}.txt'}.")
    returns, stats = parse("".join(text))
    with open(out / f"returns_s{seed}.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["global_step", "episodic_return"])
        w.writerows(returns)
    with open(out / f"iterations_s{seed}.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(stats[0]) if stats else ["global_step"])
        w.writeheader()
        w.writerows(stats)
    done = {"seed": seed, "steps": steps, "command": " ".join(cmd), "FARC_STOP_STEPS": steps,
            "wall_s": time.time() - t0, "load_before": load0, "load_after": os.getloadavg()[0],
            "episodes": len(returns), "iterations": len(stats)}
    (out / f"done_s{seed}.json").write_text(json.dumps(done, indent=2) + "\n")
    return done


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cleanrl", type=Path, required=True, help="CleanRL's cleanrl/ppo_atari_envpool.py")
    ap.add_argument("--torch-python", required=True, help="a Python with torch, envpool, gymnasium, tyro, tensorboard")
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--steps", type=int, default=500_000, help="agent steps per seed (of CleanRL's 10M-step run)")
    ap.add_argument("--out", type=Path, default=Path("results/learning/cleanrl_ppo"))
    ap.add_argument("--native", action="store_true",
                    help="the script on its own envpool 0.x and gym 0.23 (--torch-python has those): only the "
                         "stop and the stats line adapted")
    ap.add_argument("--per-env-filter", action="store_true",
                    help="ppo_rnd_envpool.py with its intrinsic reward filter run over time per env (farc's and "
                         "RND's paper's) instead of across the envs")
    ap.add_argument("--extra", nargs=argparse.REMAINDER, default=[], help="more arguments for CleanRL's script")
    a = ap.parse_args()
    if not a.cleanrl.is_file():
        raise SystemExit(f"cleanrl_learning: {a.cleanrl} is not a file (clone CleanRL and give its script).")
    a.out.mkdir(parents=True, exist_ok=True)
    script = a.out / f"{a.cleanrl.stem}_adapted.py"
    script.write_text(adapt(a.cleanrl.read_text(), a.cleanrl, a.native, a.per_env_filter))
    (a.out / "adaptations.md").write_text(
        "".join(f"- {why}\n" for _, _, why in adaptations_for(a.cleanrl, a.native, a.per_env_filter)))
    for seed in a.seeds:
        if (a.out / f"done_s{seed}.json").exists():
            print(f"seed {seed}: done already", flush=True)
            continue
        print(f"seed {seed}: running (load {os.getloadavg()[0]:.2f})", flush=True)
        d = run_seed(a.torch_python, script.resolve(), seed, a.steps, a.out, a.extra)
        print(f"seed {seed}: {d['episodes']} episodes, {d['iterations']} iterations in {d['wall_s']:.0f} s", flush=True)


if __name__ == "__main__":
    main()
