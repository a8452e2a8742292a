"""`farc train`: PPO, RND or FARCuriosity on an Atari game, or PPO with decaying visit counts on
MiniGrid, into a run directory (`run.train`). Every field of `config.TrainConfig` is a flag."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

from .. import run
from ..config import ConfigError, TrainConfig
from ..presets import preset


def parse_args(argv: list[str]) -> tuple[TrainConfig, str, Path | None]:
    """(config, preset name, resume dir). `--preset` and `--resume` are read here, the rest by tyro.
    With `--resume`, the saved config gives the defaults and only `run.RESUMABLE_CHANGES` may differ."""
    import tyro

    name, resume, rest = "small", None, []
    it = iter(argv)
    for a in it:
        if a == "--preset" or a == "--resume":
            val = next(it, None)
            if val is None:
                raise ConfigError(f"{a} needs a value.")
            name, resume = (val, resume) if a == "--preset" else (name, Path(val))
        elif a.startswith("--preset="):
            name = a.split("=", 1)[1]
        elif a.startswith("--resume="):
            resume = Path(a.split("=", 1)[1])
        else:
            rest.append(a)
    if resume is None:
        default = preset(name)
    else:
        default, name = run.saved_config(resume)
    cfg = tyro.cli(
        TrainConfig,
        default=default,
        args=rest,
        prog="farc train",
        description="Train PPO, RND or FARCuriosity on an Atari game, or PPO with decaying visit counts on "
        "MiniGrid. Also: --preset small|paper|rnd|test|minigrid|minigrid-test "
        "(default small) picks the defaults below; --resume runs/NAME continues a run.",
    )
    if resume is not None:
        cfg = dataclasses.replace(cfg, run_dir=str(resume.parent), name=resume.name)
        change = run.config_change(default, cfg)
        if change:
            raise ConfigError(f"cannot resume {resume} with a different config: {change}.")
    return cfg, name, resume


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    stop = run.StopRequest().install()  # SIGTERM, SIGUSR2, Ctrl-C: checkpoint the last call and stop
    try:
        cfg, name, resume = parse_args(argv)
        run_dir = run.train(cfg, name, resume=resume is not None, progress=sys.stdout.isatty(), heartbeat_s=30.0,
                            stop=stop)
    except run.RunInterrupted as e:
        print(f"farc train: {e}", file=sys.stderr)
        return 128 + e.signum
    except ConfigError as e:
        print(f"farc train: {e}", file=sys.stderr)
        return 2
    except run.RunStopped as e:
        print(f"farc train: {e}", file=sys.stderr)
        return 1
    except run.RunWriteError as e:
        print(f"farc train: {e}", file=sys.stderr)
        return 1
    finally:
        stop.restore()
    print(f"run written to {run_dir}")
    return 0


__all__ = ["main", "parse_args"]
