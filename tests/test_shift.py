"""The phase-shift benchmark (`shift.py`, `farc shift`): the schedule against a hand computation, a
resume across a switch, the probe's raw error against a NumPy recomputation under the frozen
statistics, FAR's routing on a probe set against tests/far_reference.py, the command end to end at
tiny scale, and bad phase specs."""

import csv
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import far_reference
from farc_jax import cli, run, shift
from farc_jax.analysis import RunCheckpoints
from farc_jax import shift_bench
from farc_jax.commands import shift as shift_cmd
from farc_jax.config import ConfigError, replace
from farc_jax.presets import preset
from farc_jax.log import read_jsonl

pytestmark = pytest.mark.slow  # trainers, commands or subprocesses: not in `make test-fast`

TINY = ("env.num_envs=4", "rollout_len=8", "iters_per_call=1", "log_every=1", "checkpoint_every=1", "ppo.hidden=16",
        "ppo.num_minibatches=2", "ppo.num_epochs=1", "ppo.int_adv_coef=0.2", "rnd.width=16", "rnd.init_norm_rollouts=1",
        "far.capacity=10", "far.rho=1.0", "far.psi=0.5", "far.cos_skip=1.0", "far.warmup=4")
"""The `minigrid-test` preset (32 steps per seed per call) with FAR settings that fragment and recall:
the trainers of tests/test_trainer_wiring.py's fixtures, so that the session's compilation cache
compiles each once."""
RND_SET = TINY + ("rnd.lr=1e-3", "rnd.sample_share=1.0")
COMMON = ["--game", "MiniGrid-MultiRoom-N2-S4-v0", "--levels", "64", "--phases", "A:64", "B:64", "A:64", "--seeds", "1",
          "--probe-size", "40", "--window", "64", "--rhos"]


def _cfg(**kw):
    cfg = preset("minigrid-test")
    return replace(cfg, shift=replace(cfg.shift, **kw))


# ----------------------------------------------------------------------------------------------
# The schedule
# ----------------------------------------------------------------------------------------------


def test_schedule_against_a_hand_computation():
    cfg = _cfg(phases=("A:100", "B:1k", "A:64"), b=("floor_colour=blue",))
    # minigrid-test: 4 envs x 8 steps x 1 iteration = 32 steps (= frames) per call.
    assert shift.steps_per_call(cfg) == 32
    got = [(p.name, p.label, p.start_call, p.end_call, p.start_step, p.end_step) for p in shift.schedule(cfg)]
    # 100 -> ceil(100 / 32) = 4 calls, 1000 -> 32 calls, 64 -> 2 calls.
    assert got == [("A", "A1", 0, 4, 0, 128), ("B", "B1", 4, 36, 128, 1152), ("A", "A2", 36, 38, 1152, 1216)]
    assert shift.schedule_frames(cfg) == 1216
    phases = shift.schedule(cfg)
    assert [shift.phase_at(phases, c) for c in (0, 3, 4, 35, 36, 37, 99)] == [0, 0, 1, 1, 2, 2, 2]
    assert shift.parse_length("3M") == 3_000_000 and shift.parse_length("500k") == 500_000
    assert shift.phase_env(cfg, "B").floor_colour == "blue" and shift.phase_env(cfg, "A") == cfg.env
    # Atari counts frames: 4 per agent step.
    atari = replace(preset("test"), env=replace(preset("test").env, full_action_space=True),
                    shift=replace(preset("test").shift, phases=("A:1k", "B:500"), b=("game=Jamesbond", "full_action_space=true")))
    assert [(p.start_call, p.end_call) for p in shift.schedule(atari)] == [(0, 8), (8, 12)]  # 128 frames per call
    replace(atari, total_frames=shift.schedule_frames(atari)).validate()


@pytest.mark.parametrize("phases, b, message", [
    (("A:64", "C:64"), (), "unknown phase name 'C'"),
    (("A:0", "B:64"), (), "positive"),
    (("A:-64", "B:64"), (), "positive"),
    (("A:lots",), (), "not a number"),
    (("B:64", "A:64"), (), "must start with phase A"),
    (("A:64", "B:64"), ("suite=atari",), "observations"),
    (("A:64", "B:64"), ("num_envs=8",), "num_envs"),
    (("A:64", "B:64"), ("colour=blue",), "no field"),
])
def test_bad_phase_specs_end_in_one_sentence(phases, b, message, capsys):
    code = cli.main(["shift", "--phases", *phases, *(["--b", *b] if b else []), "--gather-only", "--out", "/nonexistent"])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert message in err and len(err.splitlines()) == 1, err


def test_configs_that_cannot_shift_are_refused():
    with pytest.raises(ConfigError, match="full_action_space"):
        replace(preset("test"), shift=replace(preset("test").shift, phases=("A:128", "B:128"), b=("game=Jamesbond",)),
                total_frames=256).validate()
    with pytest.raises(ConfigError, match="set total_frames 128"):
        _cfg(phases=("A:64", "B:64")).validate()


# ----------------------------------------------------------------------------------------------
# End to end: `farc shift` at tiny scale, then its numbers against references
# ----------------------------------------------------------------------------------------------


def _rnd_cfg(out):
    """The config `farc shift` gives its RND run with `COMMON` and `RND_SET` under `out`."""
    args = shift_bench.resolved(shift_bench.ShiftArgs(methods=("rnd",), game="MiniGrid-MultiRoom-N2-S4-v0", levels=64,
                                                  phases=("A:64", "B:64", "A:64"), seeds=1, probe_size=40, window=64,
                                                  rhos=(), set=RND_SET, out=str(out)))
    return shift_bench.run_config(args, "rnd", None)


@pytest.fixture(scope="module")
def shift_out(tmp_path_factory):
    """`farc shift` for rnd and far at tiny scale. The RND run is first cut after call 3 (in B1, the
    phase switch behind it), so that the command resumes it across the switch."""
    out = tmp_path_factory.mktemp("shift")
    run.train(_rnd_cfg(out), progress=False, stop_after_calls=3)
    cut = out / "runs" / "rnd"
    assert not (cut / "done.json").exists() and (cut / "probes" / "A1.npz").exists()
    assert not (cut / "probes" / "B1.npz").exists()
    assert shift_cmd.main(["--methods", "rnd", "--out", str(out), *COMMON, "--set", *RND_SET]) == 0
    assert shift_cmd.main(["--methods", "far", "--out", str(out), *COMMON, "--set", *TINY]) == 0
    return out


def _np_one_hot(obs):
    from farc_jax.nets import GRID_CHANNELS

    parts = [np.eye(n)[obs[..., i]] for i, n in enumerate(GRID_CHANNELS)]
    x = np.concatenate(parts, axis=-1)
    return x.reshape(x.shape[:-3] + (-1,))


def _np_dense_net(params, x, hidden_acts):
    """A stack of flax Dense layers (Dense_0, Dense_1, ...) in float64, `hidden_acts` between them."""
    layers = params["params"] if "params" in params else params
    names = sorted(layers, key=lambda k: int(k.split("_")[-1]))
    for i, name in enumerate(names):
        x = x @ np.asarray(layers[name]["kernel"], np.float64) + np.asarray(layers[name]["bias"], np.float64)
        if i < len(names) - 1:
            x = hidden_acts[i](x)
    return x


def _leaky(x):
    return np.where(x >= 0, x, 0.01 * x)


def _relu(x):
    return np.maximum(x, 0)


def test_command_writes_every_output_and_switches_on_the_step_count(shift_out):
    for name in ("summary.md", "summary.csv", "curves.csv", "shift.png", "config.json"):
        assert (shift_out / name).stat().st_size > 0, name
    for label in ("rnd", "far"):
        run_dir = shift_out / "runs" / label
        rows = read_jsonl(run_dir / "metrics.jsonl")
        # 32 steps per call, phases of 2 calls: the hand schedule of every line.
        want = {32: "A1", 64: "A1", 96: "B1", 128: "B1", 160: "A2", 192: "A2"}
        assert [(r["seed"], r["step"], r["phase"]) for r in rows] == [(0, st, ph) for st, ph in want.items()]
        assert all("probe_A1_error" in r for r in rows if r["step"] >= 64)
        assert all("probe_B1_error" in r for r in rows if r["step"] >= 128)
        assert not any("probe_A1_error" in r for r in rows if r["step"] < 64)
        # The frontier fields of the JAX MultiRoom (null: no episode ends in a phase's 16 steps per env).
        assert all("rooms_reached" in r and "cells_visited" in r for r in rows)
        events = (run_dir / "events.log").read_text()
        assert "A1 -> B1" in events and "B1 -> A2" in events
        assert sorted(p.name for p in (run_dir / "probes").iterdir()) == ["A1.npz", "B1.npz"]
        probe = shift.ProbeSet.load(run_dir / "probes" / "A1.npz")
        assert probe.obs.shape == (1, 40, 7, 7, 3) and probe.step == 64
        b1 = shift.ProbeSet.load(run_dir / "probes" / "B1.npz")
        assert (b1.obs[..., 0] == 3).any() and not (probe.obs[..., 0] == 3).any()  # B's painted floor, A's none
    md = (shift_out / "summary.md").read_text()
    assert "| rnd | 1 |" in md and "| far | 1 |" in md and "recalls, start of A2" in md
    assert "P(FAR's forgetting < RND's) over seeds" in md and "far: **" in md and "(CI n/a: a run has one seed)" in md


def test_the_summary_carries_the_frontier_and_its_regain(shift_out, tmp_path):
    """The command's runs with a frontier written into their lines by hand (A1 climbs to 3 rooms,
    B1 and A2 start low): per-phase means, A1's final level and A2's regain steps, in summary.csv
    and summary.md."""
    runs = shift_bench.collect(shift_out)
    for info in runs.values():
        for r in info["metrics"]:
            r["rooms_reached"] = {32: 1.0, 64: 3.0, 96: 1.0, 128: 2.0, 160: 2.0, 192: 5.0}[r["step"]]
            r["cells_visited"] = 4.0 * r["rooms_reached"]
    rows, per_seed = shift_bench.summarize(runs, window=64, reps=200)
    for s in per_seed:
        assert s["rooms_reached_A1"] == 2.0 and s["rooms_reached_B1"] == 1.5 and s["final_rooms_reached_A1"] == 3.0
        # A2's lines: 2 (3-line mean 2), then 5 (mean 3.5 >= 3) at step 192, 64 steps into A2.
        assert s["rooms_reached_regain_steps"] == 64.0 and s["cells_visited_regain_steps"] == 64.0
    assert rows[0]["rooms_reached_regain_steps"] == 64.0
    md = shift_bench.write_summary(tmp_path, rows, per_seed, "t").read_text()
    assert "Exploration frontier, per episode" in md and "| rooms regain steps |" in md and "| 64 [n/a] | 64 |" in md
    shift_bench.plot(tmp_path / "shift.png", runs, "t")  # with the frontier's row of panels
    assert (tmp_path / "shift.png").stat().st_size > 10_000


def _two_seed_runs():
    """Hand-made `collect` output: an rnd and a far run of two packed seeds (A1 B1 A2, 4 lines of 10
    steps each), their metric lines interleaved by step as a packed run logs them, every field
    different between the seeds. Forgetting, reward on return and regain are set by hand."""
    phases = [shift.Phase(n, lb, 4 * i, 4 * i + 4, 10, 1) for i, (n, lb) in enumerate([("A", "A1"), ("B", "B1"), ("A", "A2")])]
    hand = {0: {"ret": [1, 2, 3, 4, 0.5, 1, 1, 1, 1, 3, 5, 6], "err": (2.0, 3.0), "rew": (1.0, 2.0)},
            1: {"ret": [1, 2, 3, 5, 1.5, 1, 1, 2, 5, 6, 6, 7], "err": (1.0, 4.0), "rew": (2.0, 1.0)}}
    runs = {}
    for j, method in enumerate(("rnd", "far")):
        rngs = {sd: np.random.default_rng(100 * j + sd) for sd in (0, 1)}
        metrics = []
        for i in range(12):
            st = 10 * (i + 1)
            for sd in (0, 1):
                g, h = rngs[sd], hand[sd]
                r = {"seed": sd, "step": st, "phase": phases[i // 4].label, "episodic_return": h["ret"][i],
                     "intrinsic_reward": float(g.uniform(0.5, 2)), "rooms_reached": float(g.uniform(1, 4)),
                     "cells_visited": 1.0 if (sd, i) == (0, 8) else float(g.uniform(4, 20))}
                if st >= 40:
                    r |= {"probe_A1_error": {40: h["err"][0], 80: h["err"][1]}.get(st, float(g.uniform(1, 5))),
                          "probe_A1_reward": {40: h["rew"][0], 80: h["rew"][1]}.get(st, float(g.uniform(1, 5)))}
                if method == "far":
                    r |= {k: int(g.integers(0, 5)) + 10 * sd for k in ("fragmentations", "recalls", "joins",
                                                                     "frag_tested", "frag_fired", "frag_cos_blocked")}
                    r |= {"n_modules": int(g.integers(1, 5)) + 5 * sd, "frag_stat_max": float(g.uniform(0, 10)),
                          "probe_route_purity": float(g.uniform()), "probe_route_nmi": float(g.uniform())}
                    for lb in ("A1", "B1") if st >= 80 else ("A1",) if st >= 40 else ():
                        r |= {f"probe_{lb}_{k}": float(g.uniform(0.1, 1)) for k in (
                            "error_saved", "active_saved", "route_saved", "route_key", "key_drift")}
                        r[f"probe_{lb}_routes"] = shift.route_shares(g.integers(0, 4, size=8))
                metrics.append(r)
        runs[method] = {"run_dir": f"/runs/{method}", "method": method, "rho": 10.0 if method == "far" else None,
                        "finished": True, "wall_s": 12.0, "phases": phases, "metrics": metrics}
    return runs, phases


def test_a_packed_runs_summary_gives_each_seed_its_own_numbers(tmp_path):
    """Two packed seeds with different curves: every per-seed number of `summarize` (its per-seed rows
    and each configuration's `_per_seed` lists), of summary.csv and of summary.md's per-seed columns
    is the one of that seed's own lines, never another seed's."""
    runs, phases = _two_seed_runs()
    rows, per_seed = shift_bench.summarize(runs, window=20, reps=100)
    want = {(m, sd): {"label": m, "method": m, "rho": runs[m]["rho"], "seed": sd, **shift_bench.seed_summary(
        [r for r in runs[m]["metrics"] if r["seed"] == sd], phases, m, 20)} for m in runs for sd in (0, 1)}
    # By hand: forgetting err(80) / err(40), reward on return rew(80) / rew(40), regain (3-line mean
    # of A2 reaching A1's last line 4 / 5: steps 120 / 90, i.e. 40 / 10 into A2).
    for m in runs:
        assert [(want[m, sd]["forgetting"], want[m, sd]["reward_on_return"], want[m, sd]["regain_steps"],
                 want[m, sd]["return_A1"]) for sd in (0, 1)] == [(1.5, 2.0, 40.0, 2.5), (4.0, 0.5, 10.0, 2.75)]
    assert len(want["far", 0]) == 69  # every per-seed column; each differs between the seeds:
    same = lambda a, b: a == b or (isinstance(a, float) and isinstance(b, float) and np.isnan(a) and np.isnan(b))  # noqa: E731
    for m in runs:
        assert [k for k in want[m, 0] if k not in ("label", "method", "rho", "seed")
                and same(want[m, 0][k], want[m, 1][k])] == []

    def check(got, exp, where):
        assert same(got, exp), f"{where}: {got!r}, but that seed's own lines give {exp!r}"

    assert {(s["method"], s["seed"]) for s in per_seed} == set(want) and len(per_seed) == 4
    for s in per_seed:
        assert s.keys() == want[s["method"], s["seed"]].keys()
        for k, v in s.items():
            check(v, want[s["method"], s["seed"]][k], f"per-seed row {s['method']} seed {s['seed']}, {k}")
    per_seed_lists = 0
    for row in rows:
        assert row["seed_ids"] == [0, 1] and row["seeds"] == 2
        for k in (k for k in row if k.endswith("_per_seed")):
            per_seed_lists += 1
            for sd, v in zip(row["seed_ids"], row[k], strict=True):
                check(v, want[row["method"], sd].get(k[:-len("_per_seed")]), f"{row['label']} {k}[seed {sd}]")
    assert per_seed_lists == 89  # rnd: 24 (the IQM stats), far: 65 (those and FAR's, its routing's)
    assert rows[0]["forgetting"] == pytest.approx(2.75) and rows[0]["regain_steps"] == pytest.approx(25.0)  # 2 seeds: the mean
    md = shift_bench.write_summary(tmp_path, rows, per_seed, "t").read_text().splitlines()
    with open(tmp_path / "summary.csv") as f:
        table = list(csv.DictReader(f))
    assert len(table) == 4
    for r in table:
        exp = want[r["method"], int(r["seed"])]
        for k, v in r.items():
            check(v, "" if exp.get(k) is None else str(exp[k]), f"summary.csv {r['method']} seed {r['seed']}, {k}")
    # summary.md's per-seed columns, each cell the two seeds' own values in seed order.
    S = lambda m, k, d=3: shift_bench._seeds([want[m, sd].get(k) for sd in (0, 1)], d)  # noqa: E731
    for m in runs:
        main = next(ln for ln in md if ln.startswith(f"| {m} | 2 | "))
        for cell in (f" | {S(m, 'forgetting', 2)} | ", f" | {S(m, 'reward_on_return', 2)} | ",
                     f" | {S(m, 'regain_steps', 0)} | ", *(f" ({S(m, 'return_' + p.label)}) | " for p in phases),
                     f" ({S(m, 'final_return_A1')}) | "):
            assert cell in main, f"summary.md, {m}'s row lacks the per-seed cell {cell!r}: {main}"
        frontier = [ln for ln in md[md.index(next(h for h in md if h.startswith("| run | rooms "))):]
                    if ln.startswith(f"| {m} | ")]
        assert len(frontier) == 1 and all(f" | {S(m, k + '_regain_steps', 0)} |" in frontier[0]
                                          for k in shift_bench.FRONTIER), frontier
    trio = lambda k, d=2: " / ".join(S("far", f"{k}_{w}", d) for w in ("end_between", "early", "end"))  # noqa: E731
    lines = ["| far | " + " | ".join(S("far", f"frags_after_{lb}", 0) for lb in ("B1", "A2"))
             + f" | {S('far', 'recalls_early', 0)} | {S('far', 'recalls_return', 0)} | {S('far', 'forgetting_saved', 2)} | "
             + " / ".join(S("far", k, 2) for k in ("active_saved_end_between", "active_saved_early", "active_saved_end"))
             + f" | {S('far', 'modules_end', 0)} |",
             *(f"| far | {lb} | {S('far', f'tested_after_{lb}', 0)} | {S('far', f'fired_after_{lb}', 0)} | "
               f"{S('far', f'cos_blocked_after_{lb}', 0)} | {S('far', f'stat_max_after_{lb}', 1)} | "
               f"{S('far', f'frags_after_{lb}', 0)} |" for lb in ("B1", "A2")),
             f"| far | {trio('route_acc')} | {trio('route_key')} | {trio('purity')} | {trio('nmi')} | "
             f"{trio('key_drift', 3)} | {S('far', 'joins_after_B1', 0)} | {S('far', 'joins_after_A2', 0)} | "
             f"{S('far', 'joins', 0)} |",
             *(f"| far | {sd} | {want['far', sd]['routes_A1_early']} | {want['far', sd]['routes_B1_early']} |" for sd in (0, 1))]
    for ln in lines:
        assert ln in md, f"summary.md lacks the per-seed line {ln!r}"


def test_frontier_regain_by_hand():
    phase = shift.Phase("A", "A2", start_call=10, end_call=20, steps_per_call=10, frames_per_step=1)  # steps 100-200
    rows = [{"step": 100, "rooms_reached": 9.0}] + [{"step": 100 + 10 * i, "rooms_reached": v}
                                                    for i, v in enumerate([1.0, None, 2.0, 4.0, 3.0], start=1)]
    # 3-line means over the lines with episodes: 1, 1.5, 2.33, 3 (at step 150).
    assert shift_bench.regain_steps(rows, phase, 3.0, field="rooms_reached") == 50.0
    assert np.isnan(shift_bench.regain_steps(rows, phase, 3.5, field="rooms_reached"))


def test_probability_that_far_forgets_less_than_rnd_by_hand():
    rows = [{"label": "ppo", "method": "ppo", "forgetting_per_seed": [1.0, 1.0]},
            {"label": "rnd", "method": "rnd", "forgetting_per_seed": [2.0, 4.0, None]},
            # Below both RND seeds, below one and above one, equal to one: (1 + 1 + 1 + 0 + 0.5 + 0) / 6.
            {"label": "far", "method": "far", "forgetting_per_seed": [1.0, 3.0, 4.0]},
            {"label": "far_rho5", "method": "far", "forgetting_per_seed": [0.5, 1.5]}]
    shift_bench.forgetting_below_rnd(rows, reps=300)
    assert rows[2]["p_forgetting_below_rnd"] == pytest.approx(3.5 / 6)
    lo, hi = rows[2]["p_forgetting_below_rnd_ci"]
    assert 0.0 <= lo < 3.5 / 6 < hi <= 1.0
    assert rows[3]["p_forgetting_below_rnd"] == 1.0 and rows[3]["p_forgetting_below_rnd_ci"] == (1.0, 1.0)
    assert "p_forgetting_below_rnd" not in rows[0] and "p_forgetting_below_rnd" not in rows[1]
    line = shift_bench.forgetting_line(rows)
    assert f"far: **0.58** (95% CI [{lo:.2f}, {hi:.2f}]); far_rho5: **1.00** (95% CI [1.00, 1.00])." in line
    alone = [dict(r) for r in rows if r["label"] != "rnd"]
    shift_bench.forgetting_below_rnd(alone)
    assert np.isnan(alone[1]["p_forgetting_below_rnd"])
    assert shift_bench.forgetting_line(alone) == "P(FAR's forgetting < RND's): needs an rnd and a far run with forgetting ratios."


def test_rnd_probe_error_equals_numpy_under_the_frozen_statistics(shift_out):
    run_dir = shift_out / "runs" / "rnd"
    last = {r["seed"]: r for r in read_jsonl(run_dir / "metrics.jsonl") if r["step"] == 192}
    probe = shift.ProbeSet.load(run_dir / "probes" / "A1.npz")
    with RunCheckpoints(run_dir) as rc:
        state = jax.device_get(rc.state())
        clip = rc.cfg.rnd.obs_clip
    for s in (0,):
        x = _np_one_hot(probe.obs[s])
        ag = jax.tree.map(lambda v: v[s], state.agent)

        def err(mean, var):
            xn = np.clip((x - np.asarray(mean, np.float64)) / np.sqrt(np.asarray(var, np.float64) + 1e-8), -clip, clip)
            phi = _np_dense_net(ag.target, xn, [_leaky, _leaky])
            pred = _np_dense_net(ag.curiosity.params, xn, [_leaky, _leaky, _relu, _relu])
            return 0.5 * np.sum((pred - phi) ** 2, axis=-1)

        frozen = err(probe.rms_mean[s], probe.rms_var[s])
        np.testing.assert_allclose(last[s]["probe_A1_error"], frozen.mean(), rtol=2e-4)
        # The statistics moved during B and A2: under them the error is another number.
        drifted = err(ag.obs_rms.mean, ag.obs_rms.var)
        assert abs(drifted.mean() - frozen.mean()) > 1e-3 * frozen.mean()
        reward = drifted / np.sqrt(float(ag.curiosity.rew_rms.var) + 1e-8)
        np.testing.assert_allclose(last[s]["probe_A1_reward"], reward.mean(), rtol=2e-4)


def test_far_routing_on_the_probe_set_equals_the_reference(shift_out):
    run_dir = shift_out / "runs" / "far"
    last = {r["seed"]: r for r in read_jsonl(run_dir / "metrics.jsonl") if r["step"] == 192}
    with RunCheckpoints(run_dir) as rc:
        state = rc.state()
        scorer = shift.ProbeScorer(rc.trainer)
        psi = rc.cfg.far.psi
        routed = {}
        for label in ("A1", "B1"):
            probe = shift.ProbeSet.load(run_dir / "probes" / f"{label}.npz")
            obs = jnp.asarray(probe.obs)
            _, _, _, phic = scorer.feats(state.agent, obs, jnp.asarray(probe.rms_mean), jnp.asarray(probe.rms_var),
                                         jnp.asarray(probe.rms_count))
            env_index = jnp.broadcast_to(jnp.asarray(probe.env_index), probe.obs.shape[:2])
            chosen, by_key, _ = (np.asarray(v) for v in scorer.route(state.agent, phic, env_index))
            for s in (0,):
                mem = far_reference.from_ltm(jax.tree.map(lambda v: np.asarray(v[s]), state.agent.curiosity.ltm))
                slots_now = np.asarray(state.agent.curiosity.far.slot[s])
                want, want_key = [], []
                for p in range(probe.obs.shape[1]):
                    sim, slot, _ = far_reference.best_key(mem, np.asarray(phic[s, p], np.float64))
                    want_key.append(sim >= psi)
                    want.append(slot if sim >= psi else int(slots_now[probe.env_index[p]]))
                np.testing.assert_array_equal(chosen[s], want)
                np.testing.assert_array_equal(by_key[s], want_key)
                assert last[s][f"probe_{label}_route_key"] == pytest.approx(np.mean(want_key))
                assert last[s][f"probe_{label}_route_saved"] == pytest.approx(np.mean(np.asarray(want) == probe.active[s]))
                # A row of the confusion table: the share of the set routed to each module, by hand.
                shares = shift.parse_route_shares(last[s][f"probe_{label}_routes"])
                assert shares == {k: pytest.approx(want.count(k) / len(want), abs=5e-4) for k in set(want)}
                assert list(shares.values()) == sorted(shares.values(), reverse=True)
                routed[label] = want
                # Paper keys under the running statistics: the key of an observation drifts as they move.
                assert 0.0 < last[s][f"probe_{label}_key_drift"] < 1.0
        # Purity and NMI of the routed modules against the sets, by hand: 2 x M counts.
        both = routed["A1"] + routed["B1"]
        mods = sorted(set(both))
        table = np.array([[routed[k].count(m) for m in mods] for k in ("A1", "B1")], float)
        n = table.sum()
        purity = table.max(axis=0).sum() / n
        p, ps, pm = table / n, table.sum(1) / n, table.sum(0) / n
        nz = p > 0
        mi = (p[nz] * np.log(p[nz] / np.outer(ps, pm)[nz])).sum()
        h = lambda q: -(q[q > 0] * np.log(q[q > 0])).sum()  # noqa: E731
        assert last[0]["probe_route_purity"] == pytest.approx(purity)
        assert last[0]["probe_route_nmi"] == pytest.approx(2 * mi / (h(ps) + h(pm)) if h(ps) + h(pm) > 0 else 1.0)
    # The fixture's FAR settings make events, so that routing has modules to choose from.
    rows = read_jsonl(run_dir / "metrics.jsonl")
    assert sum(r["fragmentations"] for r in rows) > 0


def test_resume_across_a_switch_keeps_the_schedule(shift_out):
    run_dir = shift_out / "runs" / "rnd"  # cut after call 3, resumed by the command
    rows = read_jsonl(run_dir / "metrics.jsonl")
    assert [(r["step"], r["phase"]) for r in rows] == [(32, "A1"), (64, "A1"), (96, "B1"), (128, "B1"), (160, "A2"),
                                                       (192, "A2")]
    assert all("probe_A1_error" in r for r in rows[1:]) and all("probe_B1_error" in r for r in rows[3:])
    events = (run_dir / "events.log").read_text().splitlines()
    assert [e.split(" ", 1)[1].split(":")[0] for e in events] == [
        "env step", "phase switch at call 2 (step 64 per seed)", "env step", "resumed at iteration 3",
        "phase switch at call 4 (step 128 per seed)"]
    assert "resumed at iteration 3: envs and every RNG restored from the checkpoint (exact)" in events[3]
    assert json.loads((run_dir / "done.json").read_text())["step"] == 192
    # Resumed in B1: its trainer ran B's painted levels.
    assert (shift.ProbeSet.load(run_dir / "probes" / "B1.npz").obs[..., 0] == 3).any()


def test_floor_colour_paints_every_room_floor_one_colour():
    from farc_jax.envs import multiroom

    plain = multiroom.make_bank("MiniGrid-MultiRoom-N4-S5-v0", 8, 0)
    rooms = multiroom.make_bank("MiniGrid-MultiRoom-N4-S5-v0", 8, 0, room_colours=True)
    blue = multiroom.make_bank("MiniGrid-MultiRoom-N4-S5-v0", 8, 0, floor_colour="blue")
    # The cells `room_colours` paints (each room's floor, test_multiroom.py), all in blue (colour 2).
    floor = rooms.cells[..., 0] == multiroom.FLOOR
    assert floor.any()
    np.testing.assert_array_equal(blue.cells[..., 0] == multiroom.FLOOR, floor)
    assert (blue.cells[floor] == [multiroom.FLOOR, 2, 0]).all()
    np.testing.assert_array_equal(blue.cells[~floor], plain.cells[~floor])
    np.testing.assert_array_equal(blue.pos, plain.pos)
    with pytest.raises(ConfigError, match="floor_colour must be one of"):
        replace(preset("minigrid-test"), env=replace(preset("minigrid-test").env, floor_colour="pink")).validate()


def test_the_options_table_recomputes_each_configurations_summary_from_its_curves(shift_out, tmp_path):
    """experiments/shift_options.py on the command's own curves: the same per-seed numbers as
    summary.csv, P(forgetting < RND's) from them, and the targets column."""
    import csv

    import experiment_scripts

    mod = experiment_scripts.load("shift_options")
    curves = shift_out / "curves.csv"
    rows = mod.main([f"rnd={curves}:rnd", f"far={curves}:far", "--window", "64", "--reps", "50",
                     "--config", str(shift_out / "runs" / "far" / "config.json"), "--out", str(tmp_path / "options")])
    with open(shift_out / "summary.csv") as f:
        want = {r["label"]: r for r in csv.DictReader(f)}
    got = {r["config"]: r for r in rows}
    for label in ("rnd", "far"):
        assert got[label]["forgetting"] == pytest.approx(float(want[label]["forgetting"]))  # one seed: the IQM is it
    assert got["far"]["forgetting_saved"] == pytest.approx(float(want["far"]["forgetting_saved"]))
    assert got["far"]["route_acc_early"] == pytest.approx(float(want["far"]["route_acc_early"]))
    assert got["far"]["p_below_rnd"] == (float(want["far"]["forgetting"]) < float(want["rnd"]["forgetting"]))
    assert got["far"]["targets"] and got["rnd"]["targets"] == ""
    assert (tmp_path / "options.md").read_text().count("| far |") == 1
