import importlib

import pytest

from farc_jax import cli


@pytest.mark.parametrize("name", sorted(cli.COMMANDS))
def test_every_listed_command_has_a_main(name):
    module = importlib.import_module(cli.COMMANDS[name][0])
    assert callable(module.main)


def test_usage_and_unknown_command(capsys):
    assert cli.main([]) == 0
    assert "commands:" in capsys.readouterr().out
    assert cli.main(["nope"]) == 2
    assert "unknown command 'nope'" in capsys.readouterr().err


BAD_INPUTS = [
    (["train", "--far.rho", "-1"], "far.rho must be > 0.0, got -1.0"),
    (["train", "--far.psi", "1.5"], "far.psi must be in (0.0, 1.0], got 1.5"),
    (["train", "--far.cos-skip", "2"], "far.cos_skip must be in [-1.0, 1.0], got 2.0"),
    (["train", "--far.capacity", "0"], "LTM capacity 0 is smaller than num_envs=8"),
    (["train", "--far.warmup", "-3"], "far.warmup must be at least 0, got -3"),
    (["train", "--ppo.gamma-ext", "0"], "ppo.gamma_ext must be in (0.0, 1.0], got 0.0"),
    (["train", "--ppo.gae-lambda", "1.5"], "ppo.gae_lambda must be in [0.0, 1.0], got 1.5"),
    (["train", "--ppo.lr", "0"], "ppo.lr must be > 0.0, got 0.0"),
    (["train", "--ppo.clip-eps", "-0.1"], "ppo.clip_eps must be > 0.0, got -0.1"),
    (["train", "--rnd.sample-share", "0"], "sample_share must be in (0, 1], got 0.0"),
    (["train", "--env.num-envs", "0"], "num_envs must be positive, got 0"),
    (["train", "--env.noop-max", "0"], "env.noop_max must be at least 1 (envpool runs 1 to noop_max no-ops), got 0"),
    (["train", "--env.sticky-actions", "1"], "sticky_actions must be in [0, 1), got 1.0"),
    (["train", "--total-frames", "0"], "total_frames must be positive, got 0"),
    (["train", "--checkpoint-every", "0"], "checkpoint_every must be at least 1, got 0"),
    (["train", "--ppo.num-minibatches", "0"], "ppo.num_minibatches must be positive, got 0"),
    (["train", "--far.test", "zscore", "--far.min-std", "-1"], "far.min_std must be at least 0.0, got -1.0"),
    (["train", "--preset", "minigrid-test", "--count.gamma", "1.5"], "count.gamma must be in (0, 1], got 1.5"),
    (["toy", "--steps", "-5"], "steps must be positive, got -5"),
    (["rooms", "--rooms", "1"], "rooms must be at least 2"),
    (["minigrid", "--gamma", "2"], "--gamma must be in (0, 1] or 'ppo', got 2"),
    (["bench", "--iterations", "0"], "iterations must be at least 1, got 0"),
    (["bench", "--methods", "count"], "methods must be among ppo, rnd, far and far-start, got 'count'"),
    (["bench-ltm", "--capacity", "0"], "capacity must be at least 1, got 0"),
    (["count-collisions", "--size", "100"], "every size must be a power of two >= 16, got 100"),
    (["sweep", "no/such/spec.toml", "--dry-run"], "spec file no/such/spec.toml does not exist"),
    (["report", "no/such/runs"], "no/such/runs is not a folder"),
    (["heterogeneity", "--steps", "1"], "steps must be at least 2, got 1"),
    (["heterogeneity", "--runs", "no/such/run"], "no/such/run is not a run directory"),
    (["probe", "no/such/run"], "no/such/run is not a run directory"),
    (["train", "--hang-floor-s", "0"], "hang_floor_s must be > 0.0, got 0.0"),
    (["train", "--checkpoint-keep-at", "0"], "checkpoint_keep_at[0] must be at least 1, got 0"),
    (["train", "--far.query-window", "0"], "far.query_window must be at least 1, got 0"),
    (["train", "--ppo.minibatch", "samples"], "ppo.minibatch samples needs a feed-forward policy (cnn, cleanrl-rnd or grid)"),
    (["train", "--ppo.lr-anneal-frames", "-1"], "ppo.lr_anneal_frames must be at least 0, got -1"),
    (["shift", "--set", "far.held_fire=always"], "far.held_fire must be 'skip' or 'join', got 'always'"),
    (["train", "--env.suite", "minatar", "--env.game", "Breakout-MinAtar"],
     "MinAtar needs ppo.policy minatar or minatar-mlp, got 'lstm'."),
    (["train", "--preset", "minatar-test", "--env.game", "Pong-MinAtar"],
     "unknown MinAtar game 'Pong-MinAtar'; choose one of Asterix-MinAtar, Breakout-MinAtar, Freeway-MinAtar, "
     "SpaceInvaders-MinAtar."),
    (["train", "--preset", "minatar-test", "--env.minatar-channels", "2"],
     "env.minatar_channels 2 is fewer than Breakout-MinAtar's 4 channels"),
]


@pytest.mark.parametrize("argv, message", BAD_INPUTS, ids=[" ".join(a) for a, _ in BAD_INPUTS])
def test_bad_input_ends_in_one_sentence_and_exit_2(argv, message, capsys, tmp_path, monkeypatch):
    """Every command refuses bad input with one sentence naming it, exit status 2, no traceback, and
    before anything is trained or written."""
    monkeypatch.chdir(tmp_path)
    if argv[0] == "train":
        argv = argv + ["--run-dir", str(tmp_path / "runs")]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err
    assert err.count("\n") == 0, err
    assert err.startswith(f"farc {argv[0]}: ") and message in err, err
    assert not (tmp_path / "runs").exists()
