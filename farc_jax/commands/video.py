"""`farc video RUN_DIR`: one episode of a checkpoint's policy beside its curiosity's reward (the
paper's Fig. 4 as a video, `farc_jax.video`), as an MP4 (a GIF without ffmpeg) and a PNG contact
sheet. The rewards are `farc probe`'s scores of the same steps."""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import tyro

from ..config import ConfigError


@dataclass(frozen=True)
class VideoArgs:
    run_dir: tyro.conf.Positional[str]
    """A run directory of `farc train` (rnd or far: a curiosity to show)."""
    checkpoint: str = "latest"
    """latest, or a checkpoint: a kept checkpoint's frames (--checkpoint-keep-at) or a call number."""
    steps: int = 0
    """Steps to play (0: one episode, at most --max-steps)."""
    max_steps: int = 2000
    """The longest episode shown."""
    out: str = ""
    """The video's path (.mp4 or .gif); default RUN_DIR/video.mp4. The contact sheet goes beside it (.png)."""
    compare: str = ""
    """A second run directory whose curiosity (its newest checkpoint) scores the same frames, e.g. the same
    configuration trained longer (the paper's RND@20M against RND@100M)."""
    fps: int = 30
    """Frames per second of the video."""

    def validate(self) -> "VideoArgs":
        if not (Path(self.run_dir) / "config.json").exists():
            raise ConfigError(f"{self.run_dir} is not a run directory (no config.json).")
        if self.checkpoint != "latest" and not self.checkpoint.isdigit():
            raise ConfigError(f"--checkpoint takes latest or a number, got {self.checkpoint!r}.")
        if self.steps < 0 or self.max_steps < 1 or self.fps < 1:
            raise ConfigError("--steps must be >= 0, --max-steps and --fps >= 1.")
        return self


def main(argv: list[str] | None = None) -> int:
    a = tyro.cli(VideoArgs, args=sys.argv[1:] if argv is None else list(argv), prog="farc video",
                 description=__doc__.split("\n\n")[0]).validate()
    from .. import video
    from ..lock import RunLock

    run_dir = Path(a.run_dir)
    ckpts = [p for d in ("checkpoints", "kept") for p in (run_dir / d).glob("*") if p.name.isdigit()]
    if not ckpts:
        raise ConfigError(f"{run_dir} has no checkpoint to play: train it first (farc train).")
    out = Path(a.out) if a.out else run_dir / "video.mp4"
    with RunLock(run_dir):  # it writes into the run directory: not beside its trainer (lock.py)
        ep = video.play(run_dir, None if a.checkpoint == "latest" else int(a.checkpoint), a.steps or None, a.max_steps,
                        a.compare or None)
        path = video.render(ep, out, a.fps)
        sheet = video.contact_sheet(ep, out.with_suffix(".png"))
        from ..wandb_sink import log_files

        if path.resolve().is_relative_to(run_dir.resolve()):
            log_files(run_dir, [path, sheet])  # to the run's W&B run when it has one
    print(f"wrote {path} ({len(ep.intrinsic)} steps) and {sheet}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
