"""`farc count-collisions`: how often the count table's keys collide, against exact counts and
against counts keyed by the MD5 of the view, on a random-policy trajectory of envpool's MiniGrid
views or on the views a trained run's policy sees (`--run`); one JSON line per table size."""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass

import tyro

from ..config import ConfigError


@dataclass(frozen=True)
class CollisionArgs:
    env: str = "MiniGrid-MultiRoom-N6-v0"
    """envpool MiniGrid id whose views are recorded."""
    envs: int = 16
    """Parallel envs, also the visits per clock tick."""
    steps: int = 12500
    """Random-policy steps per env."""
    size: tuple[int, ...] = (1 << 20, 1 << 16, 1 << 13)
    """Table sizes to report (powers of two)."""
    probe: int = 8
    """Slots an observation may occupy (bounded linear probe)."""
    seed: int = 0
    """Seed of the envs, the random policy and the hash."""
    run: str = ""
    """A MiniGrid run directory: record the views of all envs of its seed 0 under its newest
    checkpoint's policy (its own env settings; --env and --envs are then ignored)."""

    def validate(self) -> "CollisionArgs":
        for name in ("envs", "steps", "probe"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be at least 1, got {getattr(self, name)}.")
        for s in self.size:
            if s < 16 or s & (s - 1):
                raise ConfigError(f"every size must be a power of two >= 16, got {s}.")
        return self


def main(argv: list[str] | None = None) -> int:
    from ..counts import collision_report
    from ..envs import envpool_minigrid

    a = tyro.cli(CollisionArgs, args=sys.argv[1:] if argv is None else list(argv), prog="farc count-collisions",
                 description=__doc__.split("\n")[0])
    try:
        a.validate()
    except ConfigError as e:
        print(f"farc count-collisions: {e}", file=sys.stderr)
        return 2
    source, batch = f"random policy, {a.envs} envs", a.envs
    if a.run:
        from ..analysis import RunCheckpoints

        with RunCheckpoints(a.run) as rc:
            if rc.cfg.env.suite != "minigrid":
                print(f"farc count-collisions: {a.run} is not a MiniGrid run.", file=sys.stderr)
                return 2
            views = rc.trajectory(rc.state(), a.steps, all_envs=True)
            batch = views.shape[1]
            views = views.reshape((-1,) + views.shape[2:])
        source = f"policy of {a.run}, {batch} envs"
    else:
        views = envpool_minigrid.record_views(a.env, a.envs, a.steps, a.seed)
    for size in a.size:
        t0 = time.perf_counter()
        rep = collision_report(views, size=size, probe=a.probe, batch=batch, seed=a.seed)
        rep = {k: v for k, v in rep.items() if not k.endswith("_counts")}
        print(json.dumps({"views": source, **rep, "seconds": round(time.perf_counter() - t0, 1)}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
