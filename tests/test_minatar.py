"""The gymnax MinAtar suite (envs/minatar.py): its pool against gymnax's own step for the same keys,
packed seeds, the game's scores and lengths, channel padding, bad input, the trainer on it, and a
cut run resumed bit for bit."""

import jax
import numpy as np
import pytest

from farc_jax import curiosity, envs, nets, run, trainer
from farc_jax.config import ConfigError, EnvConfig, replace
from farc_jax.presets import preset
from farc_jax.envs import minatar
import experiment_scripts
from resume_runs import assert_cut_run_is_the_uncut_run
from trainer_runs import run_calls

pytestmark = pytest.mark.slow  # trainers, commands or subprocesses: not in `make test-fast`


def pool_of(game, num_envs, seed=0, per_seed=None, channels=0, limit=None):
    cfg = EnvConfig(suite="minatar", game=game, num_envs=per_seed or num_envs, minatar_channels=channels)
    pool = minatar.make_pool(cfg, num_envs, seed)
    if limit is not None:  # a short time limit, so that truncations come within a short test
        pool.params = pool.params.replace(max_steps_in_episode=limit)
    return pool


class Reference:
    """One env played by gymnax's own `env.reset` / `env.step` (auto-reset), from the key the pool
    gives that env, advanced only by the steps whose action takes effect."""

    def __init__(self, pool, e, step):
        self.env, self.params, self._step = pool.env, pool.params, step
        self.key, k = jax.random.split(pool.env_keys(0)[e])
        obs, self.state = self.env.reset(k, self.params)
        self.obs = np.asarray(obs).astype(np.uint8)

    @staticmethod
    def stepper(env):
        """gymnax's `env.step`, and the observation of its `step_env` before the auto-reset, jitted."""
        def step(key, state, action, params):
            final = env.step_env(jax.random.split(key)[0], state, action, params)[0]
            return env.step(key, state, action, params), final

        return jax.jit(step)

    def step(self, action):
        """(the step's final observation, reward, done); `self.obs` becomes gymnax's returned one."""
        self.key, k = jax.random.split(self.key)
        (obs, self.state, reward, done, _), final = self._step(k, self.state, action, self.params)
        self.obs = np.asarray(obs).astype(np.uint8)
        return np.asarray(final).astype(np.uint8), float(reward), bool(done)


@pytest.mark.parametrize("game", minatar.GAMES)
def test_the_pool_steps_as_gymnax_steps_with_the_same_keys(game):
    """Every real step equals gymnax's `env.step` (observation, reward, done); the done step shows
    the episode's final observation and the reset step after it gymnax's auto-reset observation;
    a done at the time limit without the game's end is a truncation; each game's score and length
    are reported when it ends."""
    limit, n, steps = 30, 3, 75
    pool = pool_of(game, n, seed=4, limit=limit)
    ref_step = Reference.stepper(pool.env)
    refs = [Reference(pool, e, ref_step) for e in range(n)]
    step = jax.jit(pool.step)
    handle, carry = pool.reset()
    np.testing.assert_array_equal(np.asarray(carry.obs), np.stack([r.obs for r in refs]))
    rng = np.random.default_rng(0)
    score, length = np.zeros(n), np.zeros(n, int)
    seen = {"terminated": 0, "truncated": 0, "reset": 0}
    for t in range(steps):
        actions = rng.integers(0, pool.num_actions, n)
        was_reset = np.asarray(carry.reset_step)
        handle, carry, out = step(handle, carry, jax.numpy.asarray(actions))
        o = jax.tree.map(np.asarray, out)
        for e, ref in enumerate(refs):
            where = f"{game} step {t} env {e}"
            if was_reset[e]:  # the reset step: gymnax's auto-reset observation, no reward, no effect
                assert not o.valid[e] and not o.done[e] and o.reward[e] == 0.0, where
                np.testing.assert_array_equal(o.obs[e], ref.obs, err_msg=where)
                assert o.next_game_start[e], where
                seen["reset"] += 1
                continue
            final, reward, done = ref.step(int(actions[e]))
            assert o.valid[e] and o.reward[e] == reward and o.done[e] == done, where
            np.testing.assert_array_equal(o.obs[e], final, err_msg=where)
            score[e] += reward
            length[e] += 1
            truncated = bool(o.done[e] and not o.terminated[e])
            assert not truncated or length[e] == limit, where
            assert o.game_over[e] == done, where
            if done:
                assert o.game_score[e] == score[e] and o.game_length[e] == length[e], where
                seen["truncated" if truncated else "terminated"] += 1
                score[e], length[e] = 0.0, 0
            else:
                assert o.game_score[e] == 0.0 and o.game_length[e] == 0, where
    assert seen["reset"] == seen["terminated"] + seen["truncated"] - int(np.asarray(carry.reset_step).sum())
    # Random play: Breakout's games end within 30 steps, Asterix's and Freeway's (which has no end of
    # its own) run into the limit, SpaceInvaders' do both.
    want = {"Breakout-MinAtar": "terminated", "Asterix-MinAtar": "truncated", "Freeway-MinAtar": "truncated"}
    for kind in ("terminated", "truncated"):
        assert seen[kind] >= (1 if want.get(game, kind) == kind else 0), (game, seen)


def play(pool, steps, seed=0, actions_per_seed=None):
    """The observations [steps, E, ...] of `pool` under random actions (the same for every packed
    seed when `actions_per_seed` is its N)."""
    step = jax.jit(pool.step)
    handle, carry = pool.reset()
    rng = np.random.default_rng(seed)
    out = [np.asarray(carry.obs)]
    for _ in range(steps):
        n = actions_per_seed or pool.num_envs
        a = np.tile(rng.integers(0, pool.num_actions, n), pool.num_envs // n)
        handle, carry, _ = step(handle, carry, jax.numpy.asarray(a))
        out.append(np.asarray(carry.obs))
    return np.stack(out)


def test_packed_seeds_differ_and_each_is_its_single_seed_pool():
    n, steps = 3, 40
    packed = play(pool_of("Breakout-MinAtar", 2 * n, seed=7, per_seed=n), steps, actions_per_seed=n)
    for s in range(2):
        alone = play(pool_of("Breakout-MinAtar", n, seed=7 + s), steps, actions_per_seed=n)
        np.testing.assert_array_equal(packed[:, s * n:(s + 1) * n], alone)
    assert not np.array_equal(packed[:, :n], packed[:, n:])  # the seeds play other episodes
    assert not np.array_equal(packed[:, 0], packed[:, 1])  # and so do the envs of one seed
    pool = pool_of("Breakout-MinAtar", n, seed=7)
    first, second = (np.asarray(pool.reset()[0].key) for _ in range(2))
    assert pool.resets == 2 and not np.array_equal(first, second)  # each reset starts from other keys


def test_channel_padding_pads_zero_channels_and_shares_a_shape():
    plain = play(pool_of("Breakout-MinAtar", 2), 20)
    padded = play(pool_of("Breakout-MinAtar", 2, channels=7), 20)
    assert plain.shape[-3:] == (10, 10, 4) and padded.shape[-3:] == (10, 10, 7)
    assert plain.dtype == padded.dtype == np.uint8 and set(np.unique(plain)) <= {0, 1}
    np.testing.assert_array_equal(padded[..., :4], plain)
    assert not padded[..., 4:].any()
    assert pool_of("SpaceInvaders-MinAtar", 2, channels=7).obs_shape == pool_of("Freeway-MinAtar", 2).obs_shape
    cfg = replace(preset("minatar-test"), method="rnd", env=replace(preset("minatar-test").env, minatar_channels=7))
    assert curiosity.make(cfg, (10, 10, 7)).input_shape == (10, 10, 7)
    assert {g: minatar.game_channels(g) for g in minatar.GAMES} == {
        "Asterix-MinAtar": 4, "Breakout-MinAtar": 4, "Freeway-MinAtar": 7, "SpaceInvaders-MinAtar": 6}


def test_the_minatar_nets_have_the_paper_s_and_purejaxrl_s_layers():
    obs = jax.numpy.zeros((1, 2, 10, 10, 6), jax.numpy.uint8)
    first = jax.numpy.ones((1, 2), bool)

    def shapes(module, *args):
        params = module.init(jax.random.PRNGKey(0), *args)["params"]
        return {jax.tree_util.keystr(p): x.shape for p, x in jax.tree_util.tree_leaves_with_path(params)}

    paper = shapes(nets.make_policy("minatar", 4, 128), jax.numpy.zeros((2, 1)), obs, first)
    assert paper["['PatchConv_0']['kernel']"] == (3, 3, 6, 16)  # one 3x3 conv of 16: 10x10 -> 8x8x16
    assert paper["['Dense_0']['kernel']"] == (8 * 8 * 16, 128)
    assert sorted(v for k, v in paper.items() if k.startswith("['_Heads_0']") and k.endswith("['kernel']")) == [
        (128, 1), (128, 1), (128, 4)]
    mlp = shapes(nets.make_policy("minatar-mlp", 4, 64), jax.numpy.zeros((2, 1)), obs, first)
    assert [mlp[f"['Dense_{i}']['kernel']"] for i in range(7)] == [
        (600, 64), (64, 64), (64, 4), (600, 64), (64, 64), (64, 1), (64, 1)]  # actor; critic; intrinsic value
    policy, carry = nets.make_policy("minatar-mlp", 4, 64), jax.numpy.zeros((2, 1))
    out = policy.apply(policy.init(jax.random.PRNGKey(0), carry, obs, first), carry, obs, first)
    assert [o.shape for o in out[1:]] == [(1, 2, 4), (1, 2), (1, 2)]  # logits, v_ext, v_int
    x = jax.numpy.zeros((3, 10, 10, 6))
    target = shapes(nets.MinAtarTarget(16, 128), x)
    predictor = shapes(nets.MinAtarPredictor(16, 128), x)
    assert target["['MinAtarTorso_0']['PatchConv_0']['kernel']"] == (3, 3, 6, 16)
    assert target["['Dense_0']['kernel']"] == (1024, 128) and len(target) == 4
    assert [predictor[f"['Dense_{i}']['kernel']"] for i in range(3)] == [(1024, 128), (128, 128), (128, 128)]
    # The torso's PatchConv is the real 3x3 VALID convolution.
    conv = nets.PatchConv(16, 3, 1)
    xr = jax.random.uniform(jax.random.PRNGKey(1), (2, 10, 10, 6))
    params = conv.init(jax.random.PRNGKey(2), xr)
    want = jax.lax.conv_general_dilated(xr, params["params"]["kernel"], (1, 1), "VALID",
                                        dimension_numbers=("NHWC", "HWIO", "NHWC"))
    np.testing.assert_allclose(conv.apply(params, xr), want, rtol=1e-5, atol=1e-5)


def _env(**kw):
    return replace(preset("minatar-test").env, **kw)


BAD = [
    (dict(env=_env(game="Pong-MinAtar")), "unknown MinAtar game 'Pong-MinAtar'; choose one of Asterix-MinAtar, "
                                          "Breakout-MinAtar, Freeway-MinAtar, SpaceInvaders-MinAtar."),
    (dict(env=_env(game="Seaquest-MinAtar")), "MinAtar game 'Seaquest-MinAtar' is not available: gymnax 0.0.9"),
    (dict(env=_env(minatar_channels=3)), "env.minatar_channels 3 is fewer than Breakout-MinAtar's 4 channels"),
    (dict(env=_env(minatar_channels=-1)), "env.minatar_channels must be at least 0"),
    (dict(env=_env(sticky_actions=0.1)), "gymnax's MinAtar has no sticky actions"),
    (dict(ppo=replace(preset("minatar-test").ppo, policy="cnn")),
     "MinAtar needs ppo.policy minatar or minatar-mlp, got 'cnn'."),
]


@pytest.mark.parametrize("change, message", BAD, ids=[m[:30] for _, m in BAD])
def test_bad_minatar_input_stops_with_one_sentence_before_any_pool(change, message, monkeypatch):
    monkeypatch.setattr(envs, "make_pool", lambda *a: pytest.fail("a pool was built"))
    with pytest.raises(ConfigError) as err:
        trainer.make_train(replace(preset("minatar-test"), **change))
    assert message in str(err.value) and "\n" not in str(err.value)


def test_minatar_policies_need_the_minatar_suite():
    from farc_jax import config

    assert nets.MINATAR_POLICIES == config.MINATAR_POLICIES
    for policy in nets.MINATAR_POLICIES:
        with pytest.raises(ConfigError, match=f"ppo.policy {policy} is for MinAtar"):
            replace(preset("test"), ppo=replace(preset("test").ppo, policy=policy)).validate()
    with pytest.raises(ConfigError, match="env.minatar_channels is for MinAtar"):
        replace(preset("test"), env=replace(preset("test").env, minatar_channels=6)).validate()


FAR_SET = dict(capacity=10, rho=1.0, psi=0.5, cos_skip=1.0, warmup=4)
"""FAR settings that fragment and recall within a few calls (tests/test_resume.py's)."""


def minatar_cfg(method: str, calls: int, policy: str = "minatar", **kw):
    """`minatar-test` with 2 packed seeds for `calls` calls (one iteration of 4 envs x 8 steps each);
    the trainer and resume tests share it, so that they compile one program per method."""
    cfg = preset("minatar-test")
    return replace(cfg, method=method, num_seeds=2, total_frames=calls * 32, ppo=replace(cfg.ppo, policy=policy),
                   far=replace(cfg.far, **FAR_SET), **kw)


@pytest.mark.parametrize("method, policy", [("ppo", "minatar"), ("ppo", "minatar-mlp"), ("rnd", "minatar"),
                                            ("far", "minatar")])
def test_the_trainer_trains_on_minatar(method, policy):
    cfg = minatar_cfg(method, 3, policy)
    seen = []
    tr, state, metrics = run_calls(cfg, 3, on_init=lambda s: seen.append(jax.tree.map(np.asarray, s.agent.policy)))
    try:
        assert tr.pool.obs_shape == (10, 10, 4) and tr.pool.num_actions == 3
        for m in metrics:
            assert not tr.non_finite(m)
        episodes = sum(m["episodes"] for m in metrics)
        assert np.all(episodes >= 1)  # random Breakout ends a game within 24 steps in every seed
        assert np.all(sum(m["length"] for m in metrics) >= episodes)
        assert np.all(sum(m["score_sum"] for m in metrics) >= 0)
        moved = jax.tree.map(lambda a, b: not np.array_equal(a, np.asarray(b)), seen[0], state.agent.policy)
        # Every policy weight trained, but for plain PPO the intrinsic value head (kernel and bias).
        assert jax.tree.leaves(moved).count(False) == (2 if method == "ppo" else 0)
        if method != "ppo":
            assert np.all(np.isfinite(metrics[-1]["predictor_loss"]))
        if method == "far":
            assert np.all(sum(m["fragmentations"] for m in metrics) >= 1)  # the LTM moved
    finally:
        tr.close()


def test_the_minatar_preset_is_purejaxrl_s_ppo():
    """examples/brax_minatar.ipynb of PureJaxRL (commit 31756b1), its config cell."""
    cfg = preset("minatar").validate()
    p = cfg.ppo
    assert (cfg.env.suite, cfg.env.game, cfg.env.num_envs, cfg.rollout_len) == ("minatar", "Breakout-MinAtar", 64, 128)
    assert (p.lr, p.lr_anneal_frames, p.num_epochs, p.num_minibatches, p.minibatch) == (
        5e-3, cfg.total_frames, 4, 8, "samples")
    assert (p.gamma_ext, p.gae_lambda, p.clip_eps, p.ent_coef, p.vf_coef, p.max_grad_norm) == (
        0.99, 0.95, 0.2, 0.01, 0.5, 0.5)
    assert p.clip_vloss and not p.bootstrap_truncation and cfg.env.frames_per_step == 1


def test_a_cut_minatar_run_resumed_is_the_uncut_run_bit_for_bit(tmp_path, monkeypatch):
    """FAR (the most state: the LTM, the envs' gymnax states and keys, the policy) with 2 packed
    seeds, cut after call 2 by a stop signal and resumed (tests/resume_runs.py's check)."""
    a = assert_cut_run_is_the_uncut_run(minatar_cfg("far", 5, run_dir=str(tmp_path)), monkeypatch)
    assert "handle" in a


def _first_call(method, **rnd_set):
    cfg = minatar_cfg(method, 1)
    cfg = replace(cfg, far=replace(cfg.far, rho=1e9), rnd=replace(cfg.rnd, **rnd_set))  # FAR: no surprisal passes
    tr, state, (m,) = run_calls(cfg, 1)
    tr.close()
    return m, jax.tree.map(np.asarray, state.agent)


def _close(a, b, rtol, atol):
    return all(np.allclose(x, y, rtol=rtol, atol=atol) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def test_far_that_never_fragments_is_rnd_but_for_the_predictor_s_row_draw():
    """FAR whose module never fragments is RND but for the rows that train the predictor: FAR takes
    the same count per env (`far.training_rows`), RND by default draws them across the minibatch
    (`curiosity.minibatch_rows`). So with the same seeds the first rollout is the same, its raw
    prediction errors and normalized rewards agree up to float rounding, and so does the policy
    after the first update; the predictors differ, unless RND draws as FAR does (`rnd.row_draw
    per_env`), and then they agree too. A fault that gives FAR's single module another init, reward
    scale, key stream, loss, optimizer or policy input breaks this."""
    m_far, a_far = _first_call("far")
    assert np.all(m_far["fragmentations"] == 0) and np.all(m_far["n_modules"] == 1)
    far_module = jax.tree.map(lambda p: p[:, 0], a_far.curiosity.ltm.params)  # each seed's slot 0
    for row_draw in ("minibatch", "per_env"):
        m_rnd, a_rnd = _first_call("rnd", row_draw=row_draw)
        for k in ("episodes", "score_sum", "length", "extrinsic_reward"):
            np.testing.assert_array_equal(m_far[k], m_rnd[k], err_msg=k)
        for k in ("intrinsic_error", "intrinsic_reward"):
            np.testing.assert_allclose(m_far[k], m_rnd[k], rtol=1e-5, err_msg=k)
        assert _close(a_far.policy, a_rnd.policy, 1e-3, 1e-6), row_draw
        same_predictor = _close(far_module, a_rnd.curiosity.params, 1e-4, 1e-6)
        assert same_predictor == (row_draw == "per_env"), row_draw
        np.testing.assert_allclose(m_far["predictor_loss"], m_rnd["predictor_loss"],
                                   rtol=1e-5 if row_draw == "per_env" else 0.5)


def test_random_play_scores_the_games_it_ends():
    """experiments/minatar_random.py (random play's score in docs/minatar.md): games end and score."""
    r = experiment_scripts.load("minatar_random").random_play("Breakout-MinAtar", 4, 100, 0)
    assert r["games"] >= 4 and 0 <= r["mean_score"] < 5 and r["mean_length"] > 1
