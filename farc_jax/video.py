"""What the agent and its curiosity see (`farc video`, the paper's Fig. 4 as a video).

`play(run_dir, checkpoint, steps)` plays a checkpoint's policy on env 0 of seed 0 of the run's own
envs (`analysis.RunCheckpoints.steps`: the trainer's jitted rollout, as `farc probe` plays it): one
episode, or `steps` steps. Its curiosity scores every observation through the probe's own path
(`analysis.score_observations`: RND by its predictor / the reward std; FAR by the module the
recall rule routes to, with that module's reward std), so a video's strip and `farc probe` agree
step for step. For FAR it also keeps the routed module of each step and whether a stored key
routed it (`analysis.module_scores`); `compare` scores the same observations with a second run's
curiosity (RND@20M against RND@100M, the paper's reading).

`render(ep, path)` writes the video: each frame is the game beside a strip chart of the intrinsic
reward up to that step (FAR: one colour per module, a mark where a key routed the step). Atari
shows the emulator's 210 x 160 colour screen (`atari_colour`: a fresh colour env of env 0's seed
replaying its actions, checked frame by frame against a grey twin; the agent's own 84 x 84 view if
that check fails), MiniGrid the agent's 7 x 7 view drawn from its cells. An .mp4 needs imageio with its ffmpeg wheel (the `video`
extra); otherwise, or for a .gif path, a GIF through Pillow. `contact_sheet(ep, path)` writes a
PNG of every k-th frame with its reward, for docs and readers without a video player.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from .config import ConfigError


@dataclasses.dataclass
class Episode:
    """One played stretch of a run: per step t (of T)."""

    run_dir: str
    checkpoint: int | None
    """The checkpoint played (a kept checkpoint's frames, a call number, or None: the newest)."""
    suite: str
    obs: np.ndarray
    """[T, *obs] the agent's observations."""
    first: np.ndarray
    """[T] the observation starts an episode."""
    extrinsic: np.ndarray
    """[T] the game's reward for the step's action (clipped as in training)."""
    intrinsic: np.ndarray
    """[T] the curiosity's score of the observation (`analysis.score_observations`)."""
    slot: np.ndarray | None = None
    """FAR: [T] the module the rule routes the observation to."""
    by_key: np.ndarray | None = None
    """FAR: [T] a stored key within psi routed it (what a recall would pick)."""
    compare: np.ndarray | None = None
    """[T] a second run's curiosity's score of the same observations."""
    compare_dir: str = ""
    colour: np.ndarray | None = None
    """Atari: [T, 210, 160, 3] the emulator's colour screens of the same steps (None: not in step)."""
    colour_note: str = ""
    """Why `colour` is None, if it is."""


def play(run_dir: str | Path, checkpoint: int | None = None, steps: int | None = None, max_steps: int = 2000,
         compare: str | Path | None = None) -> Episode:
    """Play and score (module docstring). `steps` None: one episode, at most `max_steps` steps."""
    from . import analysis

    run_dir = Path(run_dir)
    if not (run_dir / "config.json").exists():
        raise ConfigError(f"{run_dir} is not a run directory (no config.json).")
    with analysis.RunCheckpoints(run_dir) as ck:
        state = ck.state(checkpoint)
        if ck.cfg.env.suite == "atari":
            state = ck.fresh_envs(state)  # env 0 as a fresh env of its seed: the colour replay matches it
        got = ck.steps(state, steps or max_steps)
        if steps is None:  # one episode: up to the next episode's first observation
            later = np.flatnonzero(got["first"][1:])
            if later.size:
                got = {k: v[: later[0] + 1] for k, v in got.items()}
        scores = ck.score(state, got["obs"])
        mods = ck.modules(state, got["obs"], required=False)
        suite, psi = ck.cfg.env.suite, ck.cfg.far.psi
    ep = Episode(str(run_dir), checkpoint, suite, got["obs"], got["first"], got["reward"], scores)
    if suite == "atari":
        ep.colour, ep.colour_note = atari_colour(ck.cfg, got["obs"], got["action"])
    if mods is not None:
        ep.slot, ep.by_key = mods["chosen"], mods["similarity"] >= psi
    if compare is not None:
        compare = Path(compare)
        if not (compare / "config.json").exists():
            raise ConfigError(f"{compare} is not a run directory (no config.json).")
        with analysis.RunCheckpoints(compare) as other:
            if other.cfg.env.suite != suite or tuple(other.trainer.pool.obs_shape) != tuple(ep.obs.shape[1:]):
                raise ConfigError(f"{compare} sees other observations than {run_dir}; it cannot score the same frames.")
            ep.compare, ep.compare_dir = other.score(other.state(None), ep.obs), str(compare)
    return ep


def atari_colour(cfg, obs: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray | None, str]:
    """The 210 x 160 colour screens of env 0's steps: a fresh one-env pool of its seed in colour,
    and one in the agent's grey 84 x 84 stack beside it as a check, both stepped with env 0's
    actions. The grey one must reproduce every observation exactly (the same seed, settings and
    actions); if it does not, no colour frames (and the note says at which step they parted)."""
    import envpool

    from .envs.atari import envpool_settings

    e = cfg.env
    common = envpool_settings(e, 1, cfg.seed)  # one env seeded as env 0 of the trainer's pool
    colour = envpool.make(f"{e.game}-v5", **{**common, "stack_num": 1}, img_height=210, img_width=160, gray_scale=False)
    grey = envpool.make(f"{e.game}-v5", **common)
    try:
        c, _ = colour.reset()
        g, _ = grey.reset()
        out = []
        for t in range(len(obs)):
            if not np.array_equal(g[0], obs[t]):
                return None, f"the colour replay left the agent's env at step {t}"
            out.append(np.moveaxis(c[0], 0, -1)[..., -3:])  # [3, 210, 160] -> [210, 160, 3]
            a = np.asarray([actions[t]], np.int32)
            c = colour.step(a)[0]
            g = grey.step(a)[0]
        return np.stack(out), ""
    finally:
        colour.close()
        grey.close()


# ----------------------------------------------------------------------------------------------
# Drawing
# ----------------------------------------------------------------------------------------------

COLOURS = {0: (255, 0, 0), 1: (0, 255, 0), 2: (0, 0, 255), 3: (112, 39, 195), 4: (255, 255, 0), 5: (100, 100, 100)}
"""MiniGrid's colours by index (red, green, blue, purple, yellow, grey)."""
CELL = 24


def minigrid_view(view: np.ndarray) -> np.ndarray:
    """The agent's 7 x 7 view [x, y, (object, colour, state)] drawn as an RGB image (the agent, a red
    triangle, at the bottom middle looking up): unseen cells dark, walls grey, floors their colour
    halved, doors their colour (closed: with a dark handle; open: a frame), the goal green with a
    white cross."""
    w, h = view.shape[:2]
    img = np.zeros((h * CELL, w * CELL, 3), np.uint8)
    for x in range(w):
        for y in range(h):
            obj, col, st = (int(v) for v in view[x, y])
            c = np.asarray(COLOURS.get(col, (100, 100, 100)), np.float32)
            tile = np.full((CELL, CELL, 3), 12 if obj == 0 else 0, np.float32)
            if obj == 2:  # wall
                tile[:] = c
            elif obj == 3:  # floor
                tile[1:-1, 1:-1] = c * 0.5
            elif obj == 4:  # door: open, a coloured frame; closed, coloured with a dark handle
                if st == 0:
                    tile[:] = c
                    tile[3:-3, 3:-3] = 0
                else:
                    tile[1:-1, 1:-1] = c
                    tile[CELL // 2 - 1:CELL // 2 + 1, CELL // 2:-3] = 0
            elif obj == 8:  # goal: green with a white cross
                tile[1:-1, 1:-1] = (0, 255, 0)
                i = np.arange(4, CELL - 4)
                tile[i, i] = tile[i, CELL - 1 - i] = 255
            tile[0, :] = tile[:, 0] = np.maximum(tile[0, :], 40)  # grid lines
            img[y * CELL:(y + 1) * CELL, x * CELL:(x + 1) * CELL] = tile.astype(np.uint8)
    ax, ay = w // 2, h - 1
    for r in range(CELL // 2):  # the agent: a triangle pointing up
        lo, hi = CELL // 2 - r // 2 - 1, CELL // 2 + r // 2 + 1
        img[ay * CELL + 4 + r, ax * CELL + lo:ax * CELL + hi] = (255, 0, 0)
    return img


def game_image(ep: Episode, t: int) -> np.ndarray:
    """The frame shown at step t (RGB uint8)."""
    o = ep.obs[t]
    if ep.suite == "minigrid":
        return minigrid_view(o)
    if ep.colour is not None:
        return ep.colour[t]
    g = np.asarray(o[-1], np.uint8)  # the last frame of the stack
    g = g.repeat(2, 0).repeat(2, 1)
    return np.stack([g] * 3, -1)


def _figure(ep: Episode):
    from .report.figures import pyplot

    plt = pyplot()
    fig, (a_img, a_strip) = plt.subplots(1, 2, figsize=(9, 3.6), gridspec_kw={"width_ratios": [1, 1.6]})
    a_img.axis("off")
    im = a_img.imshow(game_image(ep, 0))
    T = len(ep.intrinsic)
    top = float(np.nanmax(np.concatenate([ep.intrinsic] + ([ep.compare] if ep.compare is not None else [])))) * 1.1 or 1.0
    a_strip.set_xlim(0, max(T - 1, 1))
    a_strip.set_ylim(0, top if math.isfinite(top) and top > 0 else 1.0)
    a_strip.set_xlabel("step")
    a_strip.set_ylabel("intrinsic reward")
    for t in np.flatnonzero(ep.first)[1:]:
        a_strip.axvline(t, color="grey", lw=0.5, ls=":")
    return plt, fig, im, a_strip


def _strip(ep: Episode, a_strip, upto: int):
    """Draw the strip up to step `upto` (inclusive) on a fresh axis."""
    x = np.arange(upto + 1)
    artists = []
    if ep.slot is None:
        artists += a_strip.plot(x, ep.intrinsic[: upto + 1], color="tab:blue", lw=1, label="reward")
    else:
        import matplotlib

        cmap = matplotlib.colormaps["tab10"]
        s = ep.slot[: upto + 1]
        artists.append(a_strip.scatter(x, ep.intrinsic[: upto + 1], c=[cmap(int(k) % 10) for k in s], s=4))
        keyed = np.flatnonzero(ep.by_key[: upto + 1])
        if keyed.size:
            artists.append(a_strip.scatter(keyed, np.full(keyed.size, a_strip.get_ylim()[1] * 0.97), marker="v", s=8,
                                           color="black"))
    if ep.compare is not None:
        artists += a_strip.plot(x, ep.compare[: upto + 1], color="grey", lw=1, ls="--", label="compare")
    return artists


def frames(ep: Episode, every: int = 1):
    """RGB frames of the video (one per `every` steps)."""
    plt, fig, im, a_strip = _figure(ep)
    title = Path(ep.run_dir).name + (f" vs {Path(ep.compare_dir).name}" if ep.compare is not None else "")
    try:
        for t in range(0, len(ep.intrinsic), every):
            im.set_data(game_image(ep, t))
            artists = _strip(ep, a_strip, t)
            a_strip.set_title(f"{title}: step {t}, reward {ep.intrinsic[t]:.3g}" +
                              (f", module {int(ep.slot[t])}" if ep.slot is not None else ""), fontsize=9)
            fig.canvas.draw()
            yield np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
            for a in artists:
                a.remove()
    finally:
        plt.close(fig)


def render(ep: Episode, path: str | Path, fps: int = 30) -> Path:
    """Write the video: MP4 through imageio's ffmpeg when `path` ends in .mp4 and it is installed,
    else a GIF through Pillow (the path's suffix then becomes .gif). Returns the path written."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".mp4":
        try:
            import imageio.v2 as imageio
            import imageio_ffmpeg  # noqa: F401  (the ffmpeg binary imageio needs)
        except ImportError:
            path = path.with_suffix(".gif")
        else:
            with imageio.get_writer(path, fps=fps, codec="libx264", quality=7, macro_block_size=1) as w:
                for f in frames(ep):
                    w.append_data(f)
            return path
    from PIL import Image

    imgs = [Image.fromarray(f) for f in frames(ep)]
    imgs[0].save(path, save_all=True, append_images=imgs[1:], duration=int(1000 / fps), loop=0)
    return path


def contact_sheet(ep: Episode, path: str | Path, count: int = 12) -> Path:
    """A PNG of `count` frames evenly spaced over the episode, each titled with its step and reward,
    above the whole episode's reward strip."""
    from .report.figures import pyplot

    plt = pyplot()
    T = len(ep.intrinsic)
    picks = np.unique(np.linspace(0, T - 1, min(count, T)).round().astype(int))
    cols = min(6, len(picks))
    rows = math.ceil(len(picks) / cols)
    fig = plt.figure(figsize=(2.2 * cols, 2.5 * rows + 2.4))
    grid = fig.add_gridspec(rows + 1, cols, height_ratios=[2.5] * rows + [2.0])
    for i, t in enumerate(picks):
        ax = fig.add_subplot(grid[i // cols, i % cols])
        ax.axis("off")
        ax.imshow(game_image(ep, int(t)))
        extra = f", m{int(ep.slot[t])}" if ep.slot is not None else ""
        ax.set_title(f"t {t}: {ep.intrinsic[t]:.3g}{extra}", fontsize=8)
    strip = fig.add_subplot(grid[rows, :])  # the whole episode's reward, the frames above marked
    strip.set_xlim(0, max(T - 1, 1))
    top = float(np.nanmax(ep.intrinsic)) * 1.15 if T else 1.0
    strip.set_ylim(0, top if math.isfinite(top) and top > 0 else 1.0)
    _strip(ep, strip, T - 1)
    for t in picks:
        strip.axvline(t, color="grey", lw=0.5, ls=":")
    strip.set_xlabel("step")
    strip.set_ylabel("intrinsic reward")
    fig.suptitle(f"{Path(ep.run_dir).name}: intrinsic reward along {T} steps"
                 + (" (colour: the routed module; v: routed by a stored key)" if ep.slot is not None else ""), fontsize=10)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


__all__ = ["Episode", "contact_sheet", "frames", "game_image", "minigrid_view", "play", "render"]
