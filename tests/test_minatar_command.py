"""`farc minatar` (docs/minatar.md): its configs, P(FAR > RND) pooled over games against a hand
computation, a bad game's sentence, and the command end to end on two games at a tiny size."""

import csv
import json

import pytest

from farc_jax import cli
from farc_jax.commands import minatar

TINY = ("env.num_envs=4", "rollout_len=8", "iters_per_call=1", "log_every=1", "ppo.hidden=16", "ppo.num_minibatches=2",
        "ppo.num_epochs=1", "rnd.width=16", "rnd.channels=[4,4,4]", "rnd.init_norm_rollouts=1", "far.capacity=8")


def test_a_run_anneals_over_its_own_steps_on_its_game():
    args = minatar.MinatarArgs(steps=1_000_000, seeds=3, out="/tmp/x", set=("ppo.policy=minatar-mlp",))
    cfg = minatar.run_config(args, "SpaceInvaders-MinAtar", "far", 5.0)
    assert (cfg.env.game, cfg.method, cfg.far.rho, cfg.num_seeds) == ("SpaceInvaders-MinAtar", "far", 5.0, 3)
    assert cfg.total_frames == cfg.ppo.lr_anneal_frames == 1_000_000 and cfg.ppo.policy == "minatar-mlp"
    assert cfg.run_dir == "/tmp/x/SpaceInvaders-MinAtar/runs" and cfg.name == "far_rho5"


def _row(label, finals):
    return {"label": label, "final_return_per_seed": " ".join(f"{v:.4f}" for v in finals)}


def test_pooled_probability_is_the_mean_over_games():
    per_game = {
        "A": [_row("rnd", [1, 2, 3]), _row("far", [4, 5, 6])],  # every FAR seed above every RND seed: 1
        "B": [_row("rnd", [4, 5, 6]), _row("far", [1, 2, 3])],  # every one below: 0
        "C": [_row("rnd", [1, 2]), _row("far", [2, 3])],  # (0.5 + 1 + 1 + 1) / 4 = 0.875
    }
    (p,) = minatar.pooled(per_game, reps=200)
    assert (p["label"], p["other"], p["games"]) == ("far", "rnd", "A B C")
    assert p["p"] == pytest.approx((1 + 0 + 0.875) / 3)
    assert p["low"] <= p["p"] <= p["high"]


def test_an_unknown_game_ends_in_one_sentence(capsys):
    code = cli.main(["minatar", "--games", "Pong-MinAtar", "--gather-only", "--out", "/nonexistent"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "unknown MinAtar game 'Pong-MinAtar'" in err and len(err.splitlines()) == 1, err


@pytest.mark.slow
def test_the_command_writes_each_game_s_summary_and_the_pooled_one(tmp_path):
    out = tmp_path / "minatar"
    # 512 steps per seed (128 per env): Breakout's games end within that (a pooled P needs a final
    # return on a game; Asterix's random games often outlast the run's last 10%).
    code = cli.main(["minatar", "--games", "Breakout-MinAtar", "Asterix-MinAtar", "--methods", "rnd", "far",
                     "--steps", "512", "--seeds", "2", "--out", str(out), "--set", *TINY])
    assert code == 0
    for game in ("Breakout-MinAtar", "Asterix-MinAtar"):
        for label in ("rnd", "far"):
            assert (out / game / "runs" / label / "done.json").exists()
        assert (out / game / "summary.md").read_text().startswith(f"# PPO vs RND vs FARCuriosity on {game}")
        assert (out / game / "minatar.png").stat().st_size > 10_000
    md = (out / "summary.md").read_text()
    assert "P(far > rnd) pooled over" in md and "Breakout-MinAtar" in md.split("pooled over")[1].split(":")[0], md
    with open(out / "summary.csv") as f:
        rows = list(csv.DictReader(f))
    assert {(r["game"], r["label"]) for r in rows} == {(g, m) for g in ("Asterix-MinAtar", "Breakout-MinAtar")
                                                        for m in ("rnd", "far")}
    assert all(len(r["final_return_per_seed"].split()) == 2 for r in rows)
    assert all("nan" not in r["final_return_per_seed"] for r in rows if r["game"] == "Breakout-MinAtar")
    conf = json.loads((out / "config.json").read_text())
    assert conf["runs"]["Asterix-MinAtar"]["far"]["trainer_config"]["env"]["game"] == "Asterix-MinAtar"
    assert (out / "minatar.png").stat().st_size > 10_000
    # A second command reuses the finished runs.
    assert cli.main(["minatar", "--games", "Breakout-MinAtar", "--methods", "rnd", "--steps", "512", "--seeds", "2",
                     "--out", str(out), "--set", *TINY]) == 0
