"""Whole-trainer A/B of two checkouts of this repository, the bench's config (docs/perf.md section 11).

    python experiments/perf/ab_checkouts.py DIR_A DIR_B [--method rnd] [--full-nets] [--rounds 5]
        [--calls 2] [--preset NAME [--game GAME]] [--out results/perf_ab/ab.json]

Each checkout's trainer is built in its own worker process that imports `farc_jax` from that
directory (`git worktree add /tmp/a REV` makes one; two envpool pools in one process have hung
here); both must have `farc_jax.benchmark` (checkouts from before it: an older copy of this script). Both are compiled first, one after the other, then `--rounds` rounds of `--calls` timed calls
each, the order alternating. Prints and writes the per-checkout median and range of the seconds per
iteration and the median over rounds of the B/A ratio of the round medians. `--preset` times a
preset's trainer (e.g. `minigrid`, on `--game`'s level) instead of the bench's Atari config.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np


def _config(method: str, full: bool, preset_name: str, game: str):
    from farc_jax import benchmark as bench
    from farc_jax.config import replace
    from farc_jax.presets import preset

    if not preset_name:
        return bench.train_config(bench.BenchConfig(full_nets=full), method)
    cfg = replace(preset(preset_name), method=method)
    return replace(cfg, env=replace(cfg.env, game=game)) if game else cfg


def _worker(conn, root: str, method: str, full: bool, preset_name: str, game: str) -> None:
    sys.path.insert(0, root)
    from farc_jax.trainer import make_train

    import farc_jax

    assert Path(farc_jax.__file__).resolve().is_relative_to(Path(root).resolve()), farc_jax.__file__
    trainer = make_train(_config(method, full, preset_name, game))
    state = trainer.init()
    state, _ = trainer.step(state)
    conn.send("ready")
    while (msg := conn.recv()) is not None:
        times = []
        for _ in range(msg):
            t = time.perf_counter()
            state, _ = trainer.step(state)
            times.append(time.perf_counter() - t)
        conn.send(times)
    trainer.close()


def _rev(root: str) -> str:
    try:
        return subprocess.run(["git", "-C", root, "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    except OSError:
        return "?"


def main() -> None:
    args = sys.argv[1:]

    def opt(flag, default):
        return type(default)(args[args.index(flag) + 1]) if flag in args else default

    roots = [a for a in args if not a.startswith("--") and Path(a, "farc_jax").is_dir()]
    if len(roots) != 2:
        sys.exit("give two checkout directories (each with a farc_jax/ folder)")
    method, rounds, calls, full = opt("--method", "rnd"), opt("--rounds", 5), opt("--calls", 2), "--full-nets" in args
    preset_name, game = opt("--preset", ""), opt("--game", "")
    out_path = Path(opt("--out", "results/perf_ab/ab.json"))
    ctx = mp.get_context("spawn")
    workers = []
    for root in roots:  # compiled one after the other, not side by side
        parent, child = ctx.Pipe()
        proc = ctx.Process(target=_worker, args=(child, root, method, full, preset_name, game), daemon=True)
        proc.start()
        if parent.recv() != "ready":
            sys.exit(f"worker for {root} failed")
        workers.append((proc, parent))
    times, ratios = [[], []], []
    for r in range(rounds):
        med = [0.0, 0.0]
        for i in ((0, 1) if r % 2 == 0 else (1, 0)):
            workers[i][1].send(calls)
            t = workers[i][1].recv()
            times[i] += t
            med[i] = float(np.median(t))
        ratios.append(med[1] / med[0])
        print(f"round {r + 1}: A {med[0]:.3f} s, B {med[1]:.3f} s, B/A {ratios[-1]:.3f}", flush=True)
    for proc, conn in workers:
        conn.send(None)
        proc.join(timeout=60)
    out = {"command": "python experiments/perf/ab_checkouts.py " + " ".join(args), "method": method, "full_nets": full,
           "preset": preset_name or None, "game": game or None,
           "load_avg_after": os.getloadavg(),
           "checkouts": [{"dir": r, "rev": _rev(r), "s_per_iteration": {"median": float(np.median(t)), "min": float(min(t)),
                                                                          "max": float(max(t))}}
                         for r, t in zip(roots, times)],
           "b_over_a": {"median": float(np.median(ratios)), "min": float(min(ratios)), "max": float(max(ratios)), "rounds": ratios}}
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(json.dumps(out, indent=2) + "\n")
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
