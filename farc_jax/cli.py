"""One command line: `farc <command> [options]`; `farc <command> --help` documents each option.

Each command lives in its own module of `farc_jax.commands` with a `main(argv)`; they are imported
only when used, so `farc report` does not pay for compiling a trainer.
"""

from __future__ import annotations

import importlib
import os
import sys

COMMANDS = {
    "train": ("farc_jax.commands.train", "train PPO, RND or FARCuriosity on an Atari game (or counts on MiniGrid)"),
    "toy": ("farc_jax.commands.toy", "grid-toy forgetting experiment (paper Fig. 2)"),
    "rooms": ("farc_jax.commands.rooms", "heterogeneous rooms toy: RND vs FARCuriosity forgetting and fragment quality"),
    "minigrid": ("farc_jax.commands.minigrid", "decaying visit counts on MiniGrid MultiRoom (paper Fig. 3)"),
    "minigrid-far": ("farc_jax.commands.minigrid_far", "PPO vs RND vs FARCuriosity on MiniGrid MultiRoom"),
    "minatar": ("farc_jax.commands.minatar", "PPO vs RND vs FARCuriosity on MinAtar's games (gymnax), 5 seeds each"),
    "shift": ("farc_jax.commands.shift", "phase-shift benchmark: does the curiosity forget A during B, does FAR recall it?"),
    "sweep": ("farc_jax.commands.sweep", "expand a sweep spec into runs and launch them locally or on SLURM"),
    "report": ("farc_jax.commands.report", "tables and figures of the paper from run directories"),
    "bench": ("farc_jax.commands.bench", "throughput, FAR overhead and LTM cost benchmarks"),
    "bench-ltm": ("farc_jax.commands.bench_ltm", "the LTM's memory and time against capacity and envs"),
    "count-collisions": ("farc_jax.commands.count_collisions", "collision rate of the count table's keys on MiniGrid views"),
    "heterogeneity": ("farc_jax.commands.heterogeneity", "the paper's heterogeneity of Atari games, beside its values"),
    "probe": ("farc_jax.commands.probe", "checkpoint probe: a fixed trajectory scored by each kept checkpoint's curiosity"),
    "video": ("farc_jax.commands.video", "an episode of a checkpoint's policy beside its curiosity's reward (MP4 + contact sheet)"),
}


def _usage() -> str:
    lines = ["usage: farc <command> [options]", "", "commands:"]
    lines += [f"  {name:<17} {doc}" for name, (_, doc) in COMMANDS.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"farc: unknown command {name!r}.\n\n{_usage()}", file=sys.stderr)
        return 2
    from .config import ConfigError

    module = importlib.import_module(COMMANDS[name][0])
    try:
        return int(module.main(rest) or 0)
    except ConfigError as e:  # bad input that a command did not catch itself: one sentence, exit 2
        print(f"farc {name}: {e}", file=sys.stderr)
        return 2
    except Exception as e:
        from .run import RunStopped, RunWriteError  # a run that stopped (a non-finite loss, a full disk): exit 1

        if not isinstance(e, (RunStopped, RunWriteError)):
            raise
        print(f"farc {name}: {e}", file=sys.stderr)
        return 1


def run() -> None:
    """The `farc` program: `main`, then exit with its status. A command that failed exits at once
    (`os._exit` after flushing): the threads and coroutines orbax leaves behind after a failed save
    or restore would otherwise print their tracebacks at interpreter shutdown, after the one
    sentence the command ended with."""
    code = main()
    if code:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    sys.exit(code)


if __name__ == "__main__":
    run()
