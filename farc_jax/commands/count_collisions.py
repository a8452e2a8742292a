"""`farc count-collisions`: how often the count table's keys collide, on a random-policy trajectory
of envpool's MiniGrid views (one JSON line per table size)."""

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
    views = envpool_minigrid.record_views(a.env, a.envs, a.steps, a.seed)
    for size in a.size:
        t0 = time.perf_counter()
        rep = collision_report(views, size=size, probe=a.probe, batch=a.envs, seed=a.seed)
        rep = {k: v for k, v in rep.items() if not k.endswith("_counts")}
        print(json.dumps({"env": a.env, **rep, "seconds": round(time.perf_counter() - t0, 1)}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
