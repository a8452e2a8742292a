"""The trainer on MiniGrid with decaying visit counts (method `count`), on the default JAX MultiRoom
(envpool's backend where said): the intrinsic rewards equal an exact dict of eagerly decayed counts, decay raises the first
observation's intrinsic reward, and `farc minigrid` writes its results."""

import csv
import json

import jax
import numpy as np
import pytest

from farc_jax import curiosity, trainer
from farc_jax.commands import minigrid
from farc_jax.config import ConfigError, replace
from farc_jax.presets import preset

# Trainers, commands or subprocesses: not in `make test-fast`. The one that trains to a learning
# threshold, long enough that the program's speed matters, compiles optimized (tests/conftest.py);
# the others run a few calls, where the quick compile wins.
pytestmark = pytest.mark.slow


def _cfg(**kw):
    return replace(preset("minigrid-test"), **kw)


def test_count_rewards_equal_an_eager_dict_over_iterations():
    """CountCuriosity.score visits a rollout's next observations in step order with the iteration as
    the clock; the rewards equal 1/sqrt(N) of an exact dict with the decay applied every tick."""
    gamma = 0.9
    cfg = _cfg(count=replace(preset("minigrid-test").count, gamma=gamma))
    cur = curiosity.CountCuriosity(cfg, (7, 7, 3))
    state = cur.init(jax.random.PRNGKey(0), None, None, None)
    rng = np.random.default_rng(0)
    # A few distinct views, repeated often, so counts grow and decay.
    views = rng.integers(0, 11, size=(5, 7, 7, 3), dtype=np.uint8)
    T, N = 6, 3
    picks = [rng.integers(0, 5, size=(T, N)) for _ in range(4)]
    ticks = [0, 1, 1, 4]  # the clock may repeat (same iteration) or jump (idle iterations)
    score = jax.jit(cur.score)
    got = []
    for p, t in zip(picks, ticks):
        ctx = curiosity.Context(next_obs=views[p], iteration=np.int32(t))
        z = np.zeros((T, N), np.float32)
        state, _, scored = score(state, z, z, np.zeros(N, np.float32), jax.random.PRNGKey(1), ctx)
        got.append(np.asarray(scored.reward))
    # Reference: one exact dict, eager decay N <- gamma N at every tick, visits in step order.
    table, clock = {}, 0
    for p, t, g in zip(picks, ticks, got):
        while clock < t:
            table = {k: v * gamma for k, v in table.items()}
            clock += 1
        ref = np.zeros((T, N))
        for i in range(T):
            for n in range(N):
                k = int(p[i, n])
                table[k] = table.get(k, 0.0) + 1.0
                ref[i, n] = 1.0 / np.sqrt(table[k])
        np.testing.assert_allclose(g, ref, rtol=1e-5)


def _first_obs_intrinsic(gamma, iterations=24):
    base = preset("minigrid-test")
    # Few levels, so that the first views recur as in every MultiRoom (the start room looks alike).
    cfg = _cfg(rollout_len=20, env=replace(base.env, num_levels=8), count=replace(base.count, gamma=gamma))
    tr = trainer.make_train(cfg)
    state = tr.init()
    vals = []
    for _ in range(iterations):
        state, m = tr.step(state)
        if m["first_count"][0] > 0:
            vals.append(m["first_int"][0] / m["first_count"][0])
        for k in ("policy_loss", "value_loss_ext", "value_loss_int", "intrinsic_reward"):
            assert np.all(np.isfinite(m[k])), k
    tr.close()
    return np.asarray(vals)


def test_decay_keeps_the_first_observation_rewarding():
    """The first view of an episode is seen in every episode: with gamma = 1 its count only grows,
    with a decay per iteration it saturates, so its intrinsic reward stays higher."""
    no_decay = _first_obs_intrinsic(1.0)
    decay = _first_obs_intrinsic(0.8)
    half = len(no_decay) // 2
    assert len(no_decay) >= 8 and len(decay) >= 8
    assert decay[half:].mean() > 1.5 * no_decay[half:].mean()
    assert no_decay[-1] < no_decay[0]  # without decay the first view gets boring


def test_minigrid_config_errors():
    with pytest.raises(ConfigError, match="count.gamma"):
        _cfg(count=replace(preset("minigrid-test").count, gamma=1.5)).validate()
    bad = replace(preset("minigrid-test").env, game="MiniGrid-MultiRom-N6-v0")
    with pytest.raises(ConfigError, match="runs MultiRoom only"):
        trainer.make_train(_cfg(env=bad))
    with pytest.raises(ConfigError, match="unknown MiniGrid env"):
        trainer.make_train(_cfg(env=replace(bad, minigrid_backend="envpool")))
    with pytest.raises(ConfigError, match="minigrid_backend"):
        _cfg(env=replace(bad, minigrid_backend="gym")).validate()
    with pytest.raises(ConfigError, match="--gamma"):
        minigrid.parse_gamma("0")
    assert minigrid.parse_gamma("1") == "1.0" and minigrid.parse_gamma("PPO") == "ppo"
    tuned = minigrid.run_config(minigrid.MinigridArgs(set=("ppo.ent_coef=0.001", "env.num_levels=100")), "0.999")
    assert tuned.ppo.ent_coef == 0.001 and tuned.env.num_levels == 100 and tuned.count.gamma == 0.999
    with pytest.raises(ConfigError, match="no field"):
        minigrid.run_config(minigrid.MinigridArgs(set=("ppo.entcoef=0.001",)), "ppo")


def test_farc_minigrid_writes_curves_figure_and_config(tmp_path, capsys):
    args = ["--steps", "256", "--seeds", "2", "--num-envs", "4", "--env-id", "MiniGrid-MultiRoom-N2-S4-v0",
            "--out", str(tmp_path), "--no-ceiling", "--set", "rollout_len=8", "count.table_size=4096", "iters_per_call=2"]
    assert minigrid.main(args + ["--gamma", "0.999"]) == 0
    assert minigrid.main(args + ["--gamma", "ppo"]) == 0
    # A finished configuration is reused, not retrained.
    assert minigrid.main(args + ["--gamma", "ppo"]) == 0
    assert "ppo: already done" in capsys.readouterr().out
    with open(tmp_path / "curves.csv") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == ["gamma", "seed", "step", "episodic_return", "first_obs_intrinsic"]
    assert {r["gamma"] for r in rows} == {"0.999", "ppo"}
    assert {r["seed"] for r in rows} == {"0", "1"}
    assert all(r["first_obs_intrinsic"] == "" for r in rows if r["gamma"] == "ppo")
    assert (tmp_path / "fig3.png").stat().st_size > 10_000
    conf = json.loads((tmp_path / "config.json").read_text())
    assert set(conf["runs"]) == {"0.999", "ppo"} and conf["runs"]["ppo"]["finished"]
    run_conf = json.loads((tmp_path / "runs" / "count_g0.999" / "config.json").read_text())
    assert run_conf["count"]["gamma"] == 0.999 and run_conf["method"] == "count"
    assert run_conf["rollout_len"] == 8 and conf["set"][0] == "rollout_len=8"
    # Other settings for an existing run are refused rather than mixed.
    assert minigrid.main([a if a != "4" else "8" for a in args] + ["--gamma", "ppo"]) == 2
    assert "other settings" in capsys.readouterr().err


def test_search_table_scores_each_configuration_by_its_last_tenth(tmp_path):
    """search.csv / search.md: per seed the episode-weighted return over the last 10% of the steps,
    then the mean over seeds; settings that differ get a column; best configuration first."""
    from farc_jax.config import to_dict

    def fake(name, cfg, lines):
        d = tmp_path / name
        d.mkdir()
        (d / "config.json").write_text(json.dumps(to_dict(cfg)))
        with open(d / "metrics.jsonl", "w") as f:
            for seed, step, ret, eps in lines:
                f.write(json.dumps({"seed": seed, "step": step, "episodic_return": ret, "episodes": eps}) + "\n")

    base = preset("minigrid")
    steps = [100 * i for i in range(1, 21)]  # the last 10%: steps 1900 and 2000
    lines = [(s, t, 0.0, 4) for s in (0, 1) for t in steps[:-2]]
    fake("a", base, lines + [(0, 1900, 0.5, 2), (0, 2000, 0.2, 6), (1, 1900, 0.0, 0), (1, 2000, 0.1, 1)])
    fake("b", replace(base, ppo=replace(base.ppo, lr=3e-4)), lines + [(0, 2000, 0.9, 1), (1, 2000, 0.0, 3)])
    md = minigrid.write_search_table(tmp_path)
    with open(tmp_path / "search.csv") as f:
        rows = {r["name"]: r for r in csv.DictReader(f)}
    a = (0.5 * 2 + 0.2 * 6) / 8, 0.1  # seed 1's line at 1900 has no episodes
    assert float(rows["a"]["return_tail"]) == pytest.approx(np.mean(a))
    assert float(rows["b"]["return_tail"]) == pytest.approx(0.45)
    assert rows["a"]["goal_return_sum_per_seed"] == "2.2 0.1"
    text = md.read_text()
    assert "| name | ppo.lr |" in text and text.index("| b |") < text.index("| a |")
    with pytest.raises(ConfigError, match="no run directories"):
        minigrid.write_search_table(tmp_path / "a")


def _goal_return(method, steps=400_000):
    """Extrinsic return collected over training on N4-S5 (4 rooms of size <= 5), per seed."""
    base = preset("minigrid")
    cfg = replace(
        base,
        method=method,
        env=replace(base.env, game="MiniGrid-MultiRoom-N4-S5-v0", num_levels=2000),
        count=replace(base.count, table_size=1 << 19),
        num_seeds=2,
        total_frames=steps,
    )
    tr = trainer.make_train(cfg)
    state = tr.init()
    total = np.zeros(cfg.num_seeds)
    for _ in range(tr.num_calls):
        state, m = tr.step(state)
        total += np.asarray(m["score_sum"])
    tr.close()
    return total


@pytest.mark.optimized
def test_counts_beat_ppo_on_a_small_multiroom():
    """gamma = 1 against plain PPO, same preset, 400k steps per seed (25 calls: 409,600) on N4-S5:
    the goal is three rooms away and 120 steps allow little detour. PPO never reaches it; the count
    agent does, on every seed. The size, measured on 5 fresh seeds (base seed 100, packed in one
    pool; `experiments/test_margins.py counts` at 450k steps): PPO collected 0 on every seed at
    every call; the count agent's first goals came at 164-295k steps, and by 410k steps it had
    collected 20.6 23.9 7.4 38.5 32.6, so the assertion (more than 1 and 3x PPO's best) held on all
    five from 311k steps on, and at this size with its weakest seed 7.4x over the bar."""
    curious = _goal_return("count")
    plain = _goal_return("ppo")
    print(f"return collected over training, count gamma=1: {curious}, PPO: {plain}")
    assert curious.min() > max(1.0, 3.0 * plain.max()), (curious, plain)
