"""The analysis of a PPO vs RND vs FARCuriosity comparison whose every configuration is one packed-
seed run under `<out>/runs/<label>/` (`farc minigrid-far`, `farc minatar`): the runs found
(`collect`), the per-configuration summary with final-return IQMs, bootstrap CIs and P(FAR > RND),
P(FAR > PPO) over seeds (`summarize`, `write_summary`, `improvement_lines`), FAR's fragmentation
test per window of training (`gate_windows`), and the figure in the form of the paper's Fig. 5
(`plot`)."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np

from . import experiment
from .experiment import ordered
from .log import read_jsonl
from .report.stats import aggregates, probability_of_improvement, relative_improvement

CURVE_FIELDS = ("label", "method", "rho", "seed", "step", "episodic_return", "first_obs_intrinsic", "n_modules",
                "fragmentations", "recalls", "frag_tested", "frag_fired", "frag_cos_blocked", "frag_stat_max")
TAIL = 0.1
"""Final return: the mean episodic return over the last 10% of a run's steps."""
LATE = 0.25
"""The first observation's normalized reward is summarized over the last quarter of training."""


# ----------------------------------------------------------------------------------------------
# Gathering results
# ----------------------------------------------------------------------------------------------


def collect(out: Path) -> tuple[list[dict], dict]:
    """Rows of curves.csv and per-run info (config, wall time) of every run under `out/runs/`."""
    rows, runs = [], {}
    folder = out / "runs"
    if not folder.is_dir():
        return rows, runs
    for run_dir in sorted(folder.iterdir()):
        if not (run_dir / "metrics.jsonl").exists() or not (run_dir / "config.json").exists():
            continue
        cfg = json.loads((run_dir / "config.json").read_text())
        method, rho = cfg["method"], cfg["far"]["rho"] if cfg["method"] == "far" else None
        done = run_dir / "done.json"
        info = json.loads(done.read_text()) if done.exists() else {}
        metrics = read_jsonl(run_dir / "metrics.jsonl")
        if not metrics:
            continue
        runs[run_dir.name] = {"run_dir": str(run_dir), "method": method, "rho": rho, "finished": done.exists(),
                              "wall_s": info.get("wall_s"), "steps": max(r["step"] for r in metrics), "metrics": metrics}
        for r in metrics:
            rows.append({"label": run_dir.name, "method": method, "rho": rho, **{k: r.get(k) for k in CURVE_FIELDS[3:]}})
    return rows, runs


def summarize(runs: dict, reps: int = 2000, seed: int = 0) -> list[dict]:
    """One row per configuration: final returns per seed, their mean and IQM with a 95% bootstrap
    CI (seeds resampled), the first observation's reward over the last quarter divided by its mean
    over training (mean over seeds), FAR's events, FAR's relative improvement over RND, and for FAR
    rows P(FAR > RND) and P(FAR > PPO): the probability that a random seed's final return is above a
    random seed's of the other (ties count one half) with its 95% CI (NaN for the other rows, or
    without that run; NaN bounds with one seed)."""
    rows, finals_of = [], {}
    for name in ordered(runs):
        info = runs[name]
        metrics = info["metrics"]
        finals, _ = experiment.tail_returns(metrics, TAIL)
        # How soon it learned: the return averaged over the metric lines (equal steps each), the area
        # under the return curve over the run's length.
        whole = [float(np.mean([r["episodic_return"] for r in metrics if r["seed"] == sd and r["episodes"]] or [np.nan]))
                 for sd in sorted({r["seed"] for r in metrics})]
        finite = [v for v in finals if math.isfinite(v)]
        finals_of[name] = finite
        iqm = aggregates({"env": finite}, ("iqm",), reps=reps, seed=seed)["iqm"]
        late = []
        top = info["steps"]
        for sd in sorted({r["seed"] for r in metrics}):
            v = np.asarray([r["first_obs_intrinsic"] for r in metrics if r["seed"] == sd and r["first_obs_intrinsic"] is not None])
            s = np.asarray([r["step"] for r in metrics if r["seed"] == sd and r["first_obs_intrinsic"] is not None])
            if len(v) and np.mean(v) > 0:
                late.append(float(np.mean(v[s > (1 - LATE) * top]) / np.mean(v)))
        per_seed = lambda key: [sum(r.get(key) or 0 for r in metrics if r["seed"] == sd)  # noqa: E731
                                for sd in sorted({r["seed"] for r in metrics})]
        gated = info["method"] == "far" and any(r.get("frag_fired") is not None for r in metrics)
        last_modules = {}
        for r in metrics:
            if r["n_modules"] is not None:
                last_modules[r["seed"]] = r["n_modules"]
        rows.append({
            "label": name, "method": info["method"], "rho": info["rho"], "seeds": len(finals), "steps_per_seed": top,
            "finished": info["finished"], "wall_s": None if info["wall_s"] is None else round(info["wall_s"]),
            "final_return_mean": float(np.mean(finite)) if finite else math.nan,
            "final_return_iqm": iqm.point, "iqm_ci_low": iqm.low, "iqm_ci_high": iqm.high,
            "final_return_per_seed": " ".join(f"{v:.4f}" for v in finals),
            "return_over_training": float(np.nanmean(whole)),
            "return_over_training_per_seed": " ".join(f"{v:.4f}" for v in whole),
            "first_obs_late_over_mean": float(np.mean(late)) if late else math.nan,
            "fragmentations_per_seed": " ".join(f"{v:g}" for v in per_seed("fragmentations")) if info["method"] == "far" else "",
            "recalls_per_seed": " ".join(f"{v:g}" for v in per_seed("recalls")) if info["method"] == "far" else "",
            "live_modules_per_seed": " ".join(f"{last_modules[k]:g}" for k in sorted(last_modules)) if info["method"] == "far" else "",
            # The fragmentation test's gates (runs logged before they existed: empty).
            "fired_per_seed": " ".join(f"{v:g}" for v in per_seed("frag_fired")) if gated else "",
            "cos_blocked_per_seed": " ".join(f"{v:g}" for v in per_seed("frag_cos_blocked")) if gated else "",
        })
    rnd = next((r for r in rows if r["label"] == "rnd"), None)
    for r in rows:
        r["relative_improvement_over_rnd"] = (relative_improvement(r["final_return_mean"], rnd["final_return_mean"])
                                              if r["method"] == "far" and rnd else math.nan)
        for other in ("rnd", "ppo"):
            est = math.nan, math.nan, math.nan
            if r["method"] == "far" and finals_of.get(other):
                p, _ = probability_of_improvement({"env": finals_of[r["label"]]}, {"env": finals_of[other]}, reps=reps, seed=seed)
                est = p.point, p.low, p.high
            r[f"p_above_{other}"], r[f"p_above_{other}_low"], r[f"p_above_{other}_high"] = est
    return rows


def improvement_lines(rows: list[dict]) -> list[str]:
    """summary.md's opening lines: P(FAR > RND) and P(FAR > PPO) of every FAR configuration."""
    out = []
    for r in rows:
        parts = []
        for other in ("rnd", "ppo"):
            p, lo, hi = r.get(f"p_above_{other}", math.nan), r.get(f"p_above_{other}_low"), r.get(f"p_above_{other}_high")
            if math.isfinite(p):
                ci = f"95% CI [{lo:.2f}, {hi:.2f}]" if math.isfinite(lo) else "CI n/a: a run has one seed"
                parts.append(f"P({r['label']} > {other}) = **{p:.2f}** ({ci})")
        if parts:
            out.append("- " + "; ".join(parts))
    if not out:
        return []
    return ["The probability that a FAR seed's final return is above a seed's of RND or PPO (rliable's probability of "
            "improvement over seeds; ties count one half, 0.5: no difference):", ""] + out + [""]


GATE_FIELDS = ("label", "rho", "window", "steps_from", "steps_to", "seeds", "tested", "fired", "cos_blocked",
               "fragmentations", "recalls", "stat_max")


def gate_windows(runs: dict, edges: tuple[int, ...]) -> list[dict]:
    """FAR's fragmentation test per window of training, summed over seeds: samples tested, fired
    (passed rho), held by the cosine gate, fragmentations, recalls, and the largest statistic. A
    metric line counts in the window holding its step (the events since the previous line). Lines
    logged before the gates existed are left out, and so are windows without a gated line."""
    out = []
    for name in ordered(runs):
        info = runs[name]
        metrics = [r for r in info["metrics"] if r.get("frag_tested") is not None]
        if info["method"] != "far" or not metrics:
            continue
        bounds = [0, *sorted(e for e in edges if e < info["steps"]), info["steps"]]
        for i, (lo, hi) in enumerate(zip(bounds[:-1], bounds[1:])):
            rs = [r for r in metrics if lo < r["step"] <= hi]
            if not rs:  # nothing logged with gates here (a run resumed after they existed)
                continue
            stats = [r["frag_stat_max"] for r in rs if r.get("frag_stat_max") is not None]
            out.append({"label": name, "rho": info["rho"], "window": i, "steps_from": lo, "steps_to": hi,
                        "seeds": len({r["seed"] for r in rs}),
                        **{k: sum(r.get(f) or 0 for r in rs) for k, f in (
                            ("tested", "frag_tested"), ("fired", "frag_fired"), ("cos_blocked", "frag_cos_blocked"),
                            ("fragmentations", "fragmentations"), ("recalls", "recalls"))},
                        "stat_max": max(stats) if stats else math.nan})
    return out


def write_summary(out: Path, rows: list[dict], env_id: str, gates: list[dict] = ()) -> Path:
    with open(out / "summary.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)

    def num(v, d=4):
        return "–" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.{d}f}"

    lines = [f"# PPO vs RND vs FARCuriosity on {env_id}", "", *improvement_lines(rows),
             f"Final return: mean episodic return over the last {TAIL:.0%} of the steps, per seed. IQM over seeds with a 95% "
             "percentile bootstrap CI (seeds resampled). First obs.: the first observation's intrinsic reward over the last "
             f"{LATE:.0%} of training divided by its mean over training (mean over seeds; above 1: it rose, the curiosity "
             "forgot the start). Over training: the return averaged over the metric lines, i.e. over the steps (the area "
             "under the return curve over its length: how soon it learned), mean over seeds. Relative improvement: (R_FAR - R_RND) / R_RND of the mean final returns.", "",
             "Test fired: samples whose fragmentation test passed rho; of them, held by the cosine gate: those whose "
             "features were within cos_skip of a stored key (no fragmentation).", "",
             "| run | seeds x steps | final return, mean | IQM [95% CI] | per seed | over training | first obs. late / mean | "
             "fragmentations per seed | recalls per seed | live modules | test fired per seed | held by cosine gate | "
             "vs RND | wall s |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        rel = r["relative_improvement_over_rnd"]
        lines.append(
            f"| {r['label']} | {r['seeds']} x {r['steps_per_seed']:,} | {num(r['final_return_mean'])} | "
            f"{num(r['final_return_iqm'])} [{num(r['iqm_ci_low'])}, {num(r['iqm_ci_high'])}] | {r['final_return_per_seed']} | "
            f"{num(r['return_over_training'])} | "
            f"{num(r['first_obs_late_over_mean'], 2)} | {r['fragmentations_per_seed']} | {r['recalls_per_seed']} | "
            f"{r['live_modules_per_seed']} | {r['fired_per_seed']} | {r['cos_blocked_per_seed']} | "
            f"{num(rel * 100, 1) + '%' if math.isfinite(rel) else '–'} | "
            f"{'' if r['wall_s'] is None else r['wall_s']} |")
    if gates:
        with open(out / "gates.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=GATE_FIELDS)
            w.writeheader()
            w.writerows(gates)
        lines += ["", "FAR's fragmentation test per window of training, all seeds summed (gates.csv): samples tested, "
                  "fired (statistic >= rho), of those held by the cosine gate (cos_skip), fragmentations, recalls, and "
                  "the largest statistic of a tested sample.", "",
                  "| run | steps | tested | fired | held by cosine gate | fragmentations | recalls | largest statistic |",
                  "|---|---|---|---|---|---|---|---|"]
        for g in gates:
            lines.append(f"| {g['label']} | {g['steps_from']:,}-{g['steps_to']:,} | {g['tested']:,.0f} | {g['fired']:,.0f} | "
                         f"{g['cos_blocked']:,.0f} | {g['fragmentations']:,.0f} | {g['recalls']:,.0f} | {num(g['stat_max'], 1)} |")
    md = out / "summary.md"
    md.write_text("\n".join(lines) + "\n")
    return md


def plot(path: Path, rows: list[dict], env_id: str, smooth: int = 5) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = ordered({r["label"] for r in rows})
    base = {"ppo": "tab:gray", "rnd": "tab:red", "far": "tab:blue"}
    others = iter(["tab:green", "tab:purple", "tab:olive", "tab:cyan", "tab:brown"])
    colors = {lb: base.get(lb) or next(others, "k") for lb in labels}
    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    for lb in labels:
        method = next(r["method"] for r in rows if r["label"] == lb)
        c = colors[lb]
        panels = [(axes[1], "episodic_return", False)]
        if method != "ppo":
            panels.append((axes[0], "first_obs_intrinsic", True))
        for ax, key, scale in panels:
            x, m, lo, hi = experiment.series(rows, lb, key, smooth, by="label", scale_by_mean=scale)
            ax.plot(x, m, color=c, label=lb)
            ax.fill_between(x, lo, hi, color=c, alpha=0.2, linewidth=0)
        if method == "far":
            x, m, lo, hi = experiment.series(rows, lb, "n_modules", 1, by="label")
            axes[2].plot(x, m, color=c, label=f"{lb}: live modules")
            steps = sorted({r["step"] for r in rows if r["label"] == lb})
            rec = np.asarray([np.mean([r["recalls"] or 0 for r in rows if r["label"] == lb and r["step"] == s]) for s in steps])
            axes[2].plot(steps, np.cumsum(rec), color=c, linestyle="--", label=f"{lb}: recalls (cumulative)")
    axes[0].set_title("intrinsic reward of the first observation / its mean")
    axes[0].axhline(1.0, color="k", linewidth=0.5)
    axes[1].set_title(f"extrinsic return, {env_id}")
    axes[2].set_title("FARCuriosity: modules and recalls (mean over seeds)")
    axes[2].set_yscale("symlog")
    for ax in axes:
        ax.set_xlabel("env steps per seed")
        ax.grid(alpha=0.3)
        if ax.lines:
            ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


__all__ = ["CURVE_FIELDS", "GATE_FIELDS", "LATE", "TAIL", "collect", "gate_windows", "improvement_lines", "plot",
           "summarize", "write_summary"]
