"""The phase shift across two MinAtar games (`farc shift --suite minatar`, docs/minatar.md): the suite's
config (all 6 actions, both games padded to one channel count, a constant learning rate), its
refusals, the command end to end on two packed seeds, and a run cut inside B (whose env state is
another game's pytree than A's) resumed as the uncut run."""

import csv
import json

import numpy as np
import pytest

from farc_jax import cli, schedule, shift, shift_bench
from farc_jax.envs import minatar
from farc_jax.config import ConfigError, replace
from farc_jax.presets import preset

from resume_runs import assert_same_state, cut_and_resume, final_state, lines

TINY = ("env.num_envs=4", "rollout_len=8", "iters_per_call=1", "log_every=1", "checkpoint_every=1", "ppo.hidden=16",
        "ppo.num_minibatches=2", "ppo.num_epochs=1", "rnd.width=16", "rnd.channels=[4,4,4]", "rnd.init_norm_rollouts=1",
        "far.capacity=8", "far.rho=1.0", "far.psi=0.5", "far.cos_skip=1.0", "far.warmup=4")
"""`minatar`'s nets and pool at test size (32 steps per call), FAR set to fragment within a few calls."""


def _args(tmp_path, **kw):
    return shift_bench.resolved(shift_bench.ShiftArgs(suite="minatar", phases=("A:64", "B:64", "A:64"), seeds=2,
                                                      probe_size=24, window=64, set=TINY, out=str(tmp_path), **kw))


def test_the_suite_pads_both_games_to_six_channels_with_all_six_actions(tmp_path):
    args = _args(tmp_path, methods=("rnd", "far"))
    assert (args.game, args.b, args.rhos) == ("Breakout-MinAtar", ("game=SpaceInvaders-MinAtar",), (5.0,))
    cfg = shift_bench.run_config(args, "far", None)
    assert cfg.env.full_action_space and cfg.env.minatar_channels == 6 and cfg.ppo.lr_anneal_frames == 0
    assert cfg.method == "far" and cfg.num_seeds == 2
    a, b = shift.phase_env(cfg, "A"), shift.phase_env(cfg, "B")
    assert (a.game, b.game) == ("Breakout-MinAtar", "SpaceInvaders-MinAtar")
    assert shift.obs_spec(a) == shift.obs_spec(b) == ((10, 10, 6), "MinAtar's 6 actions")
    assert [(p.label, p.start_step, p.end_step) for p in shift.schedule(cfg)] == [("A1", 0, 64), ("B1", 64, 128),
                                                                                 ("A2", 128, 192)]
    # One game throughout (B changes something else): the game's own channels.
    same = shift_bench.run_config(_args(tmp_path, b=("max_episode_steps=50",), methods=("rnd",)), "rnd", None)
    assert same.env.minatar_channels == 0


def test_the_schedule_s_channel_table_is_gymnax_s():
    assert set(schedule.MINATAR_CHANNELS) == set(minatar.GAMES)
    assert {g: minatar.game_channels(g) for g in minatar.GAMES} == schedule.MINATAR_CHANNELS


def test_two_minatar_games_without_the_padding_or_the_full_action_set_are_refused():
    base = preset("minatar-test")

    def shifted(**env):
        return replace(base, env=replace(base.env, **env), total_frames=128,
                       shift=replace(base.shift, phases=("A:64", "B:64"), b=("game=SpaceInvaders-MinAtar",)))

    with pytest.raises(ConfigError, match="env.minatar_channels to the larger game's channel count"):
        shifted(full_action_space=True).validate()
    with pytest.raises(ConfigError, match="set env.full_action_space true so that both have the same 6 actions"):
        shifted(minatar_channels=6).validate()
    shifted(full_action_space=True, minatar_channels=6).validate()


def test_an_unknown_game_for_b_ends_in_one_sentence(capsys):
    code = cli.main(["shift", "--suite", "minatar", "--b", "game=Pong-MinAtar", "--gather-only", "--out", "/nonexistent"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "unknown MinAtar game 'Pong-MinAtar'" in err and len(err.splitlines()) == 1, err


@pytest.fixture(scope="module")
def shift_out(tmp_path_factory):
    """`farc shift --suite minatar` at the test size, rnd and far on two packed seeds: its output folder."""
    out = tmp_path_factory.mktemp("minatar_shift") / "shift"
    code = cli.main(["shift", "--suite", "minatar", "--phases", "A:64", "B:64", "A:64", "--methods", "rnd", "far",
                     "--rhos", "--seeds", "2", "--probe-size", "24", "--window", "64", "--out", str(out), "--set", *TINY])
    assert code == 0
    return out


@pytest.mark.slow
def test_the_command_switches_games_and_summarizes_each_seed(shift_out):
    out = shift_out
    for label in ("rnd", "far"):
        d = out / "runs" / label
        events = (d / "events.log").read_text()
        assert "A1 -> B1 (SpaceInvaders-MinAtar)" in events and "B1 -> A2 (Breakout-MinAtar)" in events, events
        probe = np.load(d / "probes" / "A1.npz")
        assert probe["obs"].shape == (2, 24, 10, 10, 6)
        assert not probe["obs"][..., 4:].any()  # Breakout's 4 channels, then the zero padding
        assert np.load(d / "probes" / "B1.npz")["obs"][..., 4:].any()  # SpaceInvaders' own 6
        conf = json.loads((d / "config.json").read_text())
        assert conf["env"]["minatar_channels"] == 6 and conf["env"]["full_action_space"] and conf["preset"] == "minatar"
    with open(out / "curves.csv") as f:
        rows = list(csv.DictReader(f))
    assert {(r["label"], r["seed"]) for r in rows} == {(m, s) for m in ("rnd", "far") for s in ("0", "1")}
    assert [r["phase"] for r in rows if r["label"] == "rnd" and r["seed"] == "0"] == ["A1"] * 2 + ["B1"] * 2 + ["A2"] * 2
    with open(out / "summary.csv") as f:
        summary = list(csv.DictReader(f))
    assert {(r["label"], r["seed"]) for r in summary if r["seed"] != "iqm"} >= {("rnd", "0"), ("rnd", "1"), ("far", "0"),
                                                                                 ("far", "1")}


@pytest.mark.slow
def test_a_run_cut_inside_b_resumes_as_the_uncut_run(shift_out, tmp_path, monkeypatch):
    """Cut after call 3 (inside B: the checkpoint holds SpaceInvaders' env state, a pytree unlike
    Breakout's) and resumed: its lines, probe sets and final state are those of the command's far
    run, which ran the same config uncut (only its folder differs)."""
    cfg = replace(shift_bench.run_config(_args(tmp_path, methods=("far",)), "far", None), run_dir=str(tmp_path / "runs"))
    uncut = shift_out / "runs" / "far"
    cut = cut_and_resume(cfg, "cut", monkeypatch, k=3)
    assert lines(cut) == lines(uncut)
    for label in ("A1", "B1"):
        a, b = (np.load(d / "probes" / f"{label}.npz") for d in (uncut, cut))
        assert all(np.array_equal(a[f], b[f]) for f in a.files)
    assert_same_state(final_state(uncut, cfg)[1], final_state(cut, cfg)[1])
