"""FARCuriosity's departures from the paper under the MiniGrid phase shift, in one table beside the
paper-rule rows (docs/shift.md, "Repairs").

Every configuration is a `farc shift` run's curves (`curves.csv`: one row per metric line and
seed); its per-seed numbers are recomputed here with `farc shift`'s own `seed_summary`, so runs of
earlier sessions (kept as docs/shift/*_curves.csv) and new ones are summarized alike. Per
configuration: the IQM over seeds [95% stratified bootstrap CI] of the routed forgetting, of the
forgetting of A's module (the one active when A1's probe set was saved) and of the reward on return,
P(forgetting < RND's) over seeds, the routing accuracy of A1's set at the end of B1 and early in A2,
the return of A2 and its regain, and which of the four targets it meets:

1. A's module forgetting <= 1.10 (IQM);
2. routed forgetting below RND's (IQM);
3. routing accuracy >= 0.9 on A1's set early in A2 (IQM);
4. reward on A1's set at the return below RND's (IQM of the reward-on-return ratio).

    python experiments/shift_options.py --out docs/shift/options \\
        rnd=docs/shift/minigrid_curves.csv:rnd paper=docs/shift/minigrid_curves.csv:far \\
        join=results/shift/minigrid_join/curves.csv:far ...
"""

from __future__ import annotations

import argparse
import csv
import json
import math
from pathlib import Path

import numpy as np

from farc_jax import shift
from farc_jax import shift_bench
from farc_jax.config import TrainConfig, from_dict
from farc_jax.report.stats import aggregates, probability_of_improvement

TARGETS = ("A's module forgetting <= 1.10", "routed forgetting < RND's", "routing accuracy >= 0.9 early in A2",
           "reward on return < RND's")


def _value(text: str):
    if text in ("", "None"):
        return None
    try:
        return float(text)
    except ValueError:
        return text


def read_curves(path: Path, label: str) -> dict[int, list[dict]]:
    """seed -> metric lines (sorted by step) of the configuration `label` in a curves.csv."""
    seeds: dict[int, list[dict]] = {}
    with open(path) as f:
        for row in csv.DictReader(f):
            if row["label"] != label:
                continue
            r = {k: _value(v) for k, v in row.items()}
            r["step"] = int(r["step"])
            seeds.setdefault(int(r["seed"]), []).append(r)
    if not seeds:
        raise SystemExit(f"{path} has no rows of configuration {label!r}.")
    return {s: sorted(rs, key=lambda r: r["step"]) for s, rs in sorted(seeds.items())}


def summarize(name: str, path: Path, label: str, phases, window: int) -> dict:
    method = "rnd" if label == "rnd" else "far"
    per_seed = [shift_bench.seed_summary(rows, phases, method, window) for rows in read_curves(path, label).values()]
    if method == "far":
        per_seed = [s | shift_bench.routing_summary(rows, phases, window)
                    for s, rows in zip(per_seed, read_curves(path, label).values())]
    return {"name": name, "source": f"{path}:{label}", "method": method, "per_seed": per_seed}


def _finite(values) -> list[float]:
    return [float(v) for v in values if v is not None and math.isfinite(float(v))]


def iqm_ci(values, reps: int) -> tuple[float, float, float]:
    v = _finite(values)
    if not v:
        return math.nan, math.nan, math.nan
    est = aggregates({"env": v}, ("iqm",), reps=reps, seed=0)["iqm"]
    return est.point, est.low, est.high


FRONTIER = ("final_rooms_reached_A1", "rooms_reached_A2", "rooms_reached_regain_steps", "cells_visited_regain_steps")
"""The frontier columns of `--frontier` (runs on the JAX MultiRoom): A1's final rooms reached, A2's
mean, and the steps A2 needs to regain A1's final rooms reached and cells visited."""


def table(configs: list[dict], reps: int, frontier: bool = False) -> tuple[list[str], list[dict]]:
    """summary lines and one CSV row per configuration."""
    rnd = next((c for c in configs if c["method"] == "rnd"), None)
    stats = ("forgetting", "forgetting_saved", "reward_on_return", "route_acc_end_between", "route_acc_early",
             "regain_steps", "return_A2") + (FRONTIER if frontier else ())
    rows = []
    for c in configs:
        row = {"config": c["name"], "source": c["source"], "seeds": len(c["per_seed"])}
        for k in stats:
            vals = [s.get(k) for s in c["per_seed"]]
            row[k], row[k + "_low"], row[k + "_high"] = iqm_ci(vals, reps)
            row[k + "_per_seed"] = " ".join("–" if v is None or not math.isfinite(float(v)) else f"{float(v):.2f}"
                                            for v in vals)
        for k in ("joins", "recalls_early", "frags_after_B1"):
            row[k] = " ".join("–" if s.get(k) is None else f"{float(s[k]):.0f}" for s in c["per_seed"])
        if rnd is not None and c is not rnd:
            est, _ = probability_of_improvement({"env": _finite(s.get("forgetting") for s in rnd["per_seed"])},
                                                {"env": _finite(s.get("forgetting") for s in c["per_seed"])},
                                                reps=reps, seed=0)
            row["p_below_rnd"], row["p_below_rnd_low"], row["p_below_rnd_high"] = est.point, est.low, est.high
        rows.append(row)
    base = next((r for r in rows if rnd is not None and r["config"] == rnd["name"]), None)
    for r in rows:
        if r is base or c_method(configs, r["config"]) != "far":
            r["targets"] = ""
            continue
        met = [r["forgetting_saved"] <= 1.10,
               base is not None and r["forgetting"] < base["forgetting"],
               r["route_acc_early"] >= 0.9,
               base is not None and r["reward_on_return"] < base["reward_on_return"]]
        r["targets"] = " ".join(str(i + 1) for i, ok in enumerate(met) if ok) or "none"
    fmt = lambda r, k, d=2: "–" if not math.isfinite(r[k]) else (  # noqa: E731
        f"{r[k]:.{d}f} [{r[k + '_low']:.{d}f}, {r[k + '_high']:.{d}f}]" if math.isfinite(r[k + "_low"]) else f"{r[k]:.{d}f}")
    lines = ["| config | seeds | routed forgetting | per seed | A's module forgetting | per seed | reward on return | "
             "P(forgetting < RND's) | routing accuracy, end of B1 | routing accuracy, early A2 | per seed | "
             "return A2 | regain steps | fragmentations, start of B1 | recalls, start of A2 | joins | targets met |"
             + (" final rooms A1 | rooms A2 | rooms regain steps | per seed | cells regain steps | per seed |" if frontier else ""),
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|" + ("---|" * 6 if frontier else "")]
    for r in rows:
        p = "–" if not math.isfinite(r.get("p_below_rnd", math.nan)) else (
            f"{r['p_below_rnd']:.2f} [{r['p_below_rnd_low']:.2f}, {r['p_below_rnd_high']:.2f}]"
            if math.isfinite(r["p_below_rnd_low"]) else f"{r['p_below_rnd']:.2f} [n/a: one seed]")
        lines.append(f"| {r['config']} | {r['seeds']} | {fmt(r, 'forgetting')} | {r['forgetting_per_seed']} | "
                     f"{fmt(r, 'forgetting_saved')} | {r['forgetting_saved_per_seed']} | {fmt(r, 'reward_on_return')} | "
                     f"{p} | {fmt(r, 'route_acc_end_between')} | {fmt(r, 'route_acc_early')} | "
                     f"{r['route_acc_early_per_seed']} | {fmt(r, 'return_A2', 3)} | {fmt(r, 'regain_steps', 0)} | "
                     f"{r['frags_after_B1']} | {r['recalls_early']} | {r['joins']} | {r['targets']} |"
                     + (f" {fmt(r, 'final_rooms_reached_A1')} | {fmt(r, 'rooms_reached_A2')} | "
                        f"{fmt(r, 'rooms_reached_regain_steps', 0)} | {per_seed_steps(r, 'rooms_reached_regain_steps')} | "
                        f"{fmt(r, 'cells_visited_regain_steps', 0)} | {per_seed_steps(r, 'cells_visited_regain_steps')} |"
                        if frontier else ""))
    return lines, rows


def per_seed_steps(r: dict, k: str) -> str:
    return " ".join(v if v == "–" else f"{float(v):,.0f}" for v in r[k + "_per_seed"].split())


def c_method(configs: list[dict], name: str) -> str:
    return next(c["method"] for c in configs if c["name"] == name)


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("configs", nargs="+", help="NAME=CURVES.csv:LABEL (LABEL: the curves' label column, e.g. rnd, far)")
    ap.add_argument("--window", type=int, default=100_000, help="steps after a switch that count as its start")
    ap.add_argument("--reps", type=int, default=2000, help="bootstrap replicates")
    ap.add_argument("--out", default="", help="write OUT.md and OUT.csv")
    ap.add_argument("--frontier", action="store_true", help="add the exploration frontier's columns (rooms reached, "
                    "cells visited: the JAX MultiRoom's runs)")
    ap.add_argument("--config", default="", help="a run's config.json whose schedule the curves follow (default: "
                    "`farc shift`'s MiniGrid schedule)")
    args = ap.parse_args(argv)
    if args.config:
        raw = json.loads(Path(args.config).read_text())
        raw.pop("preset", None)
        cfg = from_dict(TrainConfig, raw)
    else:
        cfg = shift_bench.run_config(shift_bench.resolved(shift_bench.ShiftArgs(methods=("far",))), "far", None)
    phases = shift.schedule(cfg)
    configs = []
    for item in args.configs:
        name, _, rest = item.partition("=")
        path, _, label = rest.rpartition(":")
        configs.append(summarize(name, Path(path), label, phases, args.window))
    lines, rows = table(configs, args.reps, args.frontier)
    legend = ["Targets: " + "; ".join(f"{i + 1}. {t}" for i, t in enumerate(TARGETS)) + ". Each number: IQM over seeds "
              "[95% stratified bootstrap CI], recomputed from each run's curves by `farc shift`'s own summary; "
              "P(forgetting < RND's): rliable's probability of improvement over seeds.", ""]
    text = "\n".join(legend + lines) + "\n"
    print(text)
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.with_suffix(".md").write_text(text)
        with open(out.with_suffix(".csv"), "w", newline="") as f:
            fields = sorted({k for r in rows for k in r}, key=lambda k: (k not in ("config", "source", "seeds"), k))
            w = csv.DictWriter(f, fieldnames=fields)
            w.writeheader()
            w.writerows(rows)
    return rows


if __name__ == "__main__":
    np.seterr(all="ignore")
    main()
