"""Follow a run's config from `run.train` through the library and count the modules it enters.

A tiny run is trained in this process under a profiler. Every function of `farc_jax` that is
called with a config in reach is on the walk, at its first call: a config (the run's, one made from
it such as a phase's, or one of its parts such as `cfg.far`) as an argument, or as an attribute of
an argument (a trainer's `self.cfg`). The walk is those functions in the order of their first calls.

* a **room** is a module; a **stay** is a stretch of the walk in one room;
* a **return** is a stay in a room the walk had already left (stays - rooms);
* a **climb** is a step from a room to one above it: to a module that imports the one just left,
  directly or through others (every `import` of the package's source that runs counts, lazy ones
  inside functions too; those under `if TYPE_CHECKING:` do not).

Two walks: a plain run (`default`) and a phase-shift run (`shift`, A:B:A with the env changed in
B), both on the `minigrid-test` preset by default, or on the Atari `test` preset
(`--suite atari`, B = Jamesbond). The source is the checkout `farc_jax` is imported from, so a
checkout of another commit on `PYTHONPATH` gives that commit's walk:

    python experiments/walk.py --out docs/structure/walk.json
    git worktree add /tmp/old <commit> && PYTHONPATH=/tmp/old python experiments/walk.py
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
import tempfile
import threading
from collections import Counter
from pathlib import Path

import farc_jax
from farc_jax import config, run
from farc_jax.config import replace
from farc_jax.presets import preset

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from test_layout import imported_modules, modules  # noqa: E402 - the layout rules' reading of the imports

PACKAGE = Path(farc_jax.__file__).resolve().parent


CONFIGS = tuple(c for c in vars(config).values() if isinstance(c, type) and dataclasses.is_dataclass(c)
                and c.__module__ == config.__name__)
"""The config's classes: the run's config and what is made from it (a phase's config, `cfg.far`) are
their instances."""


def _in_reach(frame) -> bool:
    code = frame.f_code
    for name in code.co_varnames[:code.co_argcount + code.co_kwonlyargcount]:
        v = frame.f_locals.get(name)
        if isinstance(v, CONFIGS):
            return True
        attrs = getattr(v, "__dict__", None)
        if isinstance(attrs, dict) and any(isinstance(a, CONFIGS) for a in attrs.values()):
            return True
    return False


def _caller(frame, root: str) -> str:
    f = frame.f_back
    while f is not None and not f.f_code.co_filename.startswith(root):
        f = f.f_back
    return f.f_globals.get("__name__", "?") if f is not None else "-"


def walk(cfg) -> list[tuple[str, str, str]]:
    """(module, function, the calling package module) of every package function called with a config
    in reach, in first-call order."""
    seen, order = set(), []
    root = str(PACKAGE)

    def profile(frame, event, arg):
        if event != "call":
            return
        code = frame.f_code
        if code in seen or not code.co_filename.startswith(root):
            return
        if _in_reach(frame):
            seen.add(code)
            order.append((frame.f_globals.get("__name__", "?"), code.co_qualname, _caller(frame, root)))

    sys.setprofile(profile)
    threading.setprofile(profile)
    try:
        run.train(cfg, progress=False, log=lambda *a, **k: None)
    finally:
        sys.setprofile(None)
        threading.setprofile(None)
    return order


def imports() -> dict[str, set[str]]:
    """Each package module's imports of other package modules: every import that runs, lazy ones
    inside functions too, read as the layout rules read them (`tests/test_layout.py`)."""
    mods = modules(PACKAGE)
    known = set(mods)
    return {name: imported_modules(name, path, known, top_level_only=False) for name, path in mods.items()}


def below(graph: dict[str, set[str]]) -> dict[str, set[str]]:
    """Each module's imports, directly or through others."""
    out = {}
    for m in graph:
        seen, todo = set(), list(graph[m])
        while todo:
            i = todo.pop()
            if i not in seen:
                seen.add(i)
                todo += graph.get(i, ())
        out[m] = seen
    return out


def count(order: list[tuple[str, str, str]], under: dict[str, set[str]]) -> dict:
    stays = [m for i, (m, _, _) in enumerate(order) if i == 0 or order[i - 1][0] != m]
    up_calls = [(c, m, f) for m, f, c in order if c != m and c in under.get(m, ()) and m not in under.get(c, ())]
    cross = [(c, m, f) for m, f, c in order if c != m and c in under.get(m, ()) and m in under.get(c, ())]
    climbs = [(a, b) for a, b in zip(stays, stays[1:]) if a in under.get(b, ())]
    entered = Counter(stays)
    return {"functions": len(order), "stays": len(stays), "rooms": len(entered), "returns": len(stays) - len(entered),
            "climbs": len(climbs), "entered": dict(entered.most_common()),
            "climbs_from_to": [f"{a} -> {b}" for a, b in climbs],
            "calls_up": [f"{c} -> {m}:{f}" for c, m, f in up_calls], "calls_in_cycle": [f"{c} -> {m}:{f}" for c, m, f in cross],
            "walk": [f"{m}:{f} <- {c}" for m, f, c in order]}


def source_commit() -> str:
    """The commit of the checkout `farc_jax` comes from, "+changes" where its files differ from it."""
    git = ["git", "-C", str(PACKAGE.parent)]
    try:
        head = subprocess.run(git + ["rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True).stdout.strip()
        dirty = subprocess.run(git + ["status", "--porcelain", "--", "farc_jax"], capture_output=True, text=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head + ("+changes" if dirty else "")


def configs(suite: str, run_dir: str):
    if suite == "atari":
        cfg = preset("test")
        cfg = replace(cfg, method="far", total_frames=6 * 4 * 8 * 4, run_dir=run_dir,
                      env=replace(cfg.env, full_action_space=True))  # two games: the same 18 actions
        b = ("game=Jamesbond",)
        per = 2 * 4 * 8 * 4  # two calls a phase (4 envs x 8 steps x frame skip 4)
    else:
        cfg = replace(preset("minigrid-test"), method="far", total_frames=6 * 32, run_dir=run_dir)
        b = ("floor_colour=blue",)
        per = 64  # two calls a phase (4 envs x 8 steps)
    default = replace(cfg, name="default")
    shifted = replace(cfg, name="shift", shift=replace(cfg.shift, phases=(f"A:{per}", f"B:{per}", f"A:{per}"), b=b,
                                                       probe_size=32, probe_every=2))
    return {"default": default, "shift": shifted}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--suite", choices=("minigrid", "atari"), default="minigrid")
    ap.add_argument("--out", type=Path, help="write the walks and their counts here (JSON)")
    args = ap.parse_args(argv)
    under = below(imports())
    result = {"source": str(PACKAGE), "commit": source_commit(), "suite": args.suite}
    with tempfile.TemporaryDirectory() as tmp:
        for name, cfg in configs(args.suite, tmp).items():
            c = count(walk(cfg), under)
            result[name] = c
            print(f"{name}: {c['functions']} functions, {c['stays']} stays in {c['rooms']} rooms, "
                  f"{c['returns']} returns, {c['climbs']} climbs; entered most: "
                  + ", ".join(f"{m} {n}" for m, n in list(c["entered"].items())[:4]))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
