"""farc's training steps/s on MinAtar per method, beside PureJaxRL's `ppo.py` in the same session
(docs/perf.md, docs/minatar.md).

    python experiments/perf/minatar_sps.py [--game Breakout-MinAtar] [--calls 4] [--rounds 2] \\
        [--purejaxrl /tmp/purejaxrl --pjrl-python /tmp/pjrl-venv/bin/python] [--out results/perf_minatar]

Each configuration runs in a fresh process of its own (`--one NAME`): the trainer of the `minatar`
preset is built and initialized, its first call (which compiles) is left out, then `--calls` calls
are timed; steps/s = agent steps of those calls / their wall time. The configurations:

* `ppo-mlp`: PPO with PureJaxRL's network (`--ppo.policy minatar-mlp --ppo.hidden 64`): the same
  nets, envs (64 x 128), epochs and minibatches as the PureJaxRL run;
* `ppo`, `rnd`, `far`: the preset's conv policy (the MinAtar paper's) without and with curiosity;
* `purejaxrl` (with `--purejaxrl`): `experiments/perf/purejaxrl_minatar.py`, PureJaxRL's `ppo.py`
  unchanged at its MinAtar notebook's settings, 1M steps, compile timed apart.

`--rounds` rounds run every configuration in turn, the order rotating, so that a change in the
box's load falls on all alike; per configuration the median over rounds, per round the ratio to
PureJaxRL's (or to ppo-mlp's). Writes `sps.json` and `sps.md` under `--out`, with the load average
around every run and XLA's matmul peak measured here.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

CONFIGS = {
    "ppo-mlp": {"method": "ppo", "ppo.policy": "minatar-mlp", "ppo.hidden": 64},
    "ppo": {"method": "ppo"},
    "rnd": {"method": "rnd"},
    "far": {"method": "far"},
}


def one(name: str, game: str, calls: int) -> dict:
    """Time `calls` calls of one configuration's trainer in this process (after its compiling call)."""
    import jax

    from farc_jax import trainer
    from farc_jax.config import override
    from farc_jax.presets import preset

    cfg = override(preset("minatar"), "env.game", game)
    for key, value in CONFIGS[name].items():
        cfg = override(cfg, key, value)
    cfg = cfg.validate()
    tr = trainer.make_train(cfg)
    try:
        state = tr.init()
        t0 = time.perf_counter()
        state, _ = tr.step(state)
        jax.block_until_ready(state)
        first = time.perf_counter() - t0
        t1 = time.perf_counter()
        for _ in range(calls):
            state, _ = tr.step(state)
        jax.block_until_ready(state)
        seconds = time.perf_counter() - t1
    finally:
        tr.close()
    steps = calls * cfg.iters_per_call * cfg.rollout_len * cfg.env.num_envs * cfg.num_seeds
    return {"steps_per_s": steps / seconds, "seconds": seconds, "steps": steps, "first_call_s": first}


def run_child(cmd: list[str]) -> tuple[dict, float, float]:
    load0 = os.getloadavg()[0]
    p = subprocess.run(cmd, capture_output=True, text=True)
    if p.returncode != 0:
        raise SystemExit(f"minatar_sps: {' '.join(cmd)} exited {p.returncode}:\n{p.stderr[-3000:]}")
    return json.loads(p.stdout.strip().splitlines()[-1]), load0, os.getloadavg()[0]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--game", default="Breakout-MinAtar")
    ap.add_argument("--calls", type=int, default=4)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--configs", nargs="+", default=list(CONFIGS))
    ap.add_argument("--purejaxrl", type=Path, help="a checkout of luchris429/purejaxrl")
    ap.add_argument("--pjrl-python", default=sys.executable, help="a Python with gymnax 0.0.9 and distrax")
    ap.add_argument("--pjrl-steps", type=float, default=1e6)
    ap.add_argument("--out", type=Path, default=Path("results/perf_minatar"))
    ap.add_argument("--one", help=argparse.SUPPRESS)
    ap.add_argument("--markdown-only", action="store_true", help="rewrite sps.md from the sps.json under --out")
    a = ap.parse_args()
    if a.one:
        print(json.dumps(one(a.one, a.game, a.calls)))
        return 0
    if a.markdown_only:
        res = json.loads((a.out / "sps.json").read_text())
        write_markdown(a.out, res, list(res["rounds"][0]))
        return 0
    from farc_jax.benchmark import matmul_peak

    a.out.mkdir(parents=True, exist_ok=True)
    names = list(a.configs) + (["purejaxrl"] if a.purejaxrl else [])
    res = {"game": a.game, "calls": a.calls, "rounds": [], "matmul": matmul_peak(), "cpus": os.cpu_count()}
    for r in range(a.rounds):
        order = names[r % len(names):] + names[: r % len(names)]
        got = {}
        for name in order:
            if name == "purejaxrl":
                out = a.out / f"purejaxrl_r{r}.json"
                cmd = [a.pjrl_python, str(Path(__file__).with_name("purejaxrl_minatar.py")), "--purejaxrl",
                       str(a.purejaxrl), "--game", a.game, "--steps", str(a.pjrl_steps), "--out", str(out)]
                load0 = os.getloadavg()[0]
                p = subprocess.run(cmd, capture_output=True, text=True)
                if p.returncode != 0:
                    raise SystemExit(f"minatar_sps: PureJaxRL exited {p.returncode}:\n{p.stderr[-3000:]}")
                seed = json.loads(out.read_text())["seeds"][0]
                got[name] = {"steps_per_s": seed["steps_per_s"], "seconds": seed["run_s"], "steps": seed["steps"],
                             "first_call_s": seed["compile_s"], "load": [load0, os.getloadavg()[0]],
                             "final_return": seed["final_return"]}
            else:
                d, l0, l1 = run_child([sys.executable, __file__, "--one", name, "--game", a.game, "--calls", str(a.calls)])
                got[name] = {**d, "load": [l0, l1]}
            print(f"round {r + 1}: {name} {got[name]['steps_per_s']:,.0f} steps/s (load {got[name]['load'][1]:.2f})",
                  flush=True)
        res["rounds"].append(got)
        (a.out / "sps.json").write_text(json.dumps(res, indent=2) + "\n")
    write_markdown(a.out, res, names)
    return 0


def write_markdown(out: Path, res: dict, names: list[str]) -> None:
    base = "purejaxrl" if "purejaxrl" in names else "ppo-mlp"
    lines = [f"# farc on {res['game']} beside PureJaxRL", "",
             f"XLA matmul peak {res['matmul']['gflop_per_s']:.0f} GFLOP/s, {res['cpus']} CPUs; {len(res['rounds'])} rounds, "
             f"the order rotating; farc: {res['calls']} calls of 8 iterations x 64 envs x 128 steps after the compiling one.", "",
             f"| config | steps/s (median over rounds) | per round | ratio to {base} (per round) |", "|---|---|---|---|"]
    for name in names:
        sps = [rd[name]["steps_per_s"] for rd in res["rounds"]]
        ratios = [rd[name]["steps_per_s"] / rd[base]["steps_per_s"] for rd in res["rounds"]]
        med = statistics.median(sps)
        lines.append(f"| {name} | {med:,.0f} | {', '.join(f'{s:,.0f}' for s in sps)} | "
                     f"{', '.join(f'{x:.2f}' for x in ratios)} |")
    (out / "sps.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    raise SystemExit(main())
