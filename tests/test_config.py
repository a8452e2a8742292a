import dataclasses

import pytest

from farc_jax.config import ConfigError, ToyConfig, TrainConfig, from_dict, replace, to_dict
from farc_jax.presets import PRESETS, preset


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_presets_validate_and_round_trip(name):
    cfg = preset(name).validate()
    assert from_dict(TrainConfig, to_dict(cfg)) == cfg


def test_every_field_has_a_docstring():
    import ast
    import inspect

    from farc_jax import config

    tree = ast.parse(inspect.getsource(config))
    for node in tree.body:
        if isinstance(node, ast.ClassDef) and node.name.endswith("Config"):
            body = node.body
            for i, stmt in enumerate(body):
                if isinstance(stmt, ast.AnnAssign):
                    nxt = body[i + 1] if i + 1 < len(body) else None
                    assert isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant), (
                        f"{node.name}.{stmt.target.id} has no docstring"
                    )


def test_unknown_preset():
    with pytest.raises(ConfigError, match="unknown preset"):
        preset("nope")


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda c: replace(c, rollout_len=0), "rollout_len must be positive"),
        (lambda c: replace(c, env=replace(c.env, num_envs=6)), "not divisible by num_minibatches"),
        (lambda c: replace(c, far=replace(c.far, capacity=2)), "smaller than num_envs"),
        (lambda c: replace(c, env=replace(c.env, room_colours=True)), "room_colours is for MiniGrid"),
        (lambda c: replace(c, rnd=replace(c.rnd, row_draw="per_step")), "row_draw must be minibatch or per_env"),
        (lambda c: replace(c, method="far", rnd=replace(c.rnd, row_draw="per_env")),
         "row_draw per_env is for method rnd with its own optimizer"),
    ],
)
def test_bad_train_config(change, message):
    with pytest.raises(ConfigError, match=message):
        change(preset("small")).validate()


def test_room_colours_need_the_jax_minigrid_backend():
    cfg = preset("minigrid-test")
    replace(cfg, env=replace(cfg.env, room_colours=True)).validate()
    with pytest.raises(ConfigError, match="room_colours needs env.minigrid_backend jax"):
        replace(cfg, env=replace(cfg.env, room_colours=True, minigrid_backend="envpool")).validate()


def test_bad_toy_config():
    ToyConfig().validate()
    with pytest.raises(ConfigError, match="outside"):
        ToyConfig(start=(10, 0)).validate()
    with pytest.raises(ConfigError, match="multiple of unroll"):
        ToyConfig(fixed_len=205).validate()
    assert dataclasses.is_dataclass(ToyConfig)


def test_override_sets_nested_fields_and_names_unknown_ones():
    from farc_jax.config import override

    cfg = override(override(preset("test"), "far.rho", 5), "env.num-envs", 8)
    assert cfg.far.rho == 5.0 and isinstance(cfg.far.rho, float) and cfg.env.num_envs == 8
    assert override(cfg, "rnd.channels", [1, 2, 3]).rnd.channels == (1, 2, 3)
    with pytest.raises(ConfigError, match=r"EnvConfig has no field 'gmae' \(did you mean 'game'\?\)"):
        override(cfg, "env.gmae", "Pong")
    with pytest.raises(ConfigError, match="num_envs must be an int, got 2.5"):
        override(cfg, "env.num_envs", 2.5)
