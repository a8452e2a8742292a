"""The bottom of the package: `ConfigError` (bad input, one sentence for the user) and `override`
(a config dataclass with one dotted field set). It imports no farc_jax module, so every layer,
`config.py` and `schedule.py` included, can refuse bad input without climbing; `config.py`
re-exports both, and `farc_jax.config.ConfigError` is this class."""

from __future__ import annotations

import dataclasses
from typing import Any


class ConfigError(ValueError):
    """A configuration value that cannot work; the message is one sentence for the user."""


def override(cfg: Any, key: str, value: Any) -> Any:
    """`cfg` with the dotted field `key` set to `value` (`far.rho`, `env.num-envs`: dashes or
    underscores, as the command line spells them). An unknown field or a value of the wrong type
    stops with one sentence naming the field (and the nearest known name)."""
    import difflib

    head, _, rest = key.replace("-", "_").partition(".")
    fields = {f.name: f for f in dataclasses.fields(cfg)}
    if head not in fields:
        close = difflib.get_close_matches(head, fields, n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise ConfigError(f"{type(cfg).__name__} has no field {head!r}{hint}.")
    old = getattr(cfg, head)
    if rest:
        if not dataclasses.is_dataclass(old):
            raise ConfigError(f"{head} is a value, not a group of fields, so {key!r} names nothing.")
        return dataclasses.replace(cfg, **{head: override(old, rest, value)})
    if dataclasses.is_dataclass(old):
        raise ConfigError(f"{head} is a group of fields; set one of them, e.g. {head}.{dataclasses.fields(old)[0].name}.")
    if isinstance(value, list):
        value = tuple(value)
    if isinstance(old, float) and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if type(value) is not type(old):
        kind = type(old).__name__
        raise ConfigError(f"{head} must be {'an' if kind[0] in 'aeiou' else 'a'} {kind}, got {value!r}.")
    return dataclasses.replace(cfg, **{head: value})


__all__ = ["ConfigError", "override"]
