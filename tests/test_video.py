"""`farc video`: the frames and their size, the strip's values against `farc probe`'s scores of
the same steps, FAR's modules and a comparison run, Atari's colour screens in step with the agent's
observations, the GIF fallback, the contact sheet, the MiniGrid view, and bad input in one sentence."""

import sys

import numpy as np
import pytest

from farc_jax import analysis, run, video
from farc_jax.commands import video as video_cmd
from farc_jax.config import replace
from farc_jax.presets import preset

pytestmark = pytest.mark.slow  # trainers, commands or subprocesses: not in `make test-fast`


@pytest.fixture(scope="module")
def far_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("video")
    cfg = replace(preset("test"), method="far", total_frames=2 * 8 * 4 * 4, checkpoint_every=1, run_dir=str(tmp),
                  name="far", hang_factor=0.0)
    return run.train(cfg, progress=False)


def test_the_strip_shows_the_probe_s_scores_and_far_s_modules(far_run):
    ep = video.play(far_run, steps=24, compare=far_run)
    assert ep.obs.shape[0] == len(ep.intrinsic) == len(ep.slot) == 24 and ep.first[0]
    # The emulator's colour screens, from a replay whose grey twin matched every observation.
    assert ep.colour is not None and ep.colour.shape == (24, 210, 160, 3) and ep.colour_note == ""
    assert video.game_image(ep, 3).shape == (210, 160, 3)
    with analysis.RunCheckpoints(far_run) as ck:  # farc probe's scoring of the same observations
        np.testing.assert_allclose(ep.intrinsic, ck.score(ck.state(None), ep.obs), rtol=1e-6)
        m = ck.modules(ck.state(None), ep.obs)
    np.testing.assert_array_equal(ep.slot, m["chosen"])
    np.testing.assert_allclose(ep.compare, ep.intrinsic, rtol=1e-6)  # the same run scores them alike
    plt, fig, im, ax = video._figure(ep)
    drawn = video._strip(ep, ax, 23)
    np.testing.assert_allclose(drawn[0].get_offsets()[:, 1], ep.intrinsic)  # what the strip draws
    plt.close(fig)


def test_the_video_has_a_frame_per_step_and_the_gif_fallback(far_run, tmp_path, monkeypatch, capsys):
    import imageio.v2 as imageio
    from PIL import Image

    assert video_cmd.main([str(far_run), "--steps", "12", "--out", str(tmp_path / "v.mp4")]) == 0
    assert "wrote" in capsys.readouterr().out
    frames = imageio.mimread(tmp_path / "v.mp4")
    assert len(frames) == 12 and frames[0].shape == (360, 900, 3)
    assert (tmp_path / "v.png").stat().st_size > 10_000  # the contact sheet
    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)  # no ffmpeg: a GIF through Pillow
    ep = video.play(far_run, steps=5)
    path = video.render(ep, tmp_path / "w.mp4")
    assert path.suffix == ".gif" and Image.open(path).n_frames == 5


def test_bad_input_is_one_sentence(tmp_path, capsys):
    from farc_jax import cli

    assert cli.main(["video", str(tmp_path / "nowhere")]) == 2
    err = capsys.readouterr().err.strip()
    assert "is not a run directory" in err and len(err.splitlines()) == 1
    (tmp_path / "r").mkdir()
    (tmp_path / "r" / "config.json").write_text("{}")
    assert cli.main(["video", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err.strip()
    assert "has no checkpoint to play" in err and len(err.splitlines()) == 1


def test_the_minigrid_view_draws_cells():
    view = np.zeros((7, 7, 3), np.uint8)
    view[..., 0] = 1  # empty
    view[0, 0] = (2, 5, 0)  # a grey wall
    view[3, 2] = (8, 1, 0)  # the goal
    img = video.minigrid_view(view)
    c = video.CELL
    assert img.shape == (7 * c, 7 * c, 3)
    assert tuple(img[c // 2, c // 2]) == (100, 100, 100)
    assert tuple(img[2 * c + 2, 3 * c + c // 2]) == (0, 255, 0) and tuple(img[2 * c + c // 2, 3 * c + c // 2]) == (255, 255, 255)
    assert tuple(img[6 * c + c // 2, 3 * c + c // 2]) == (255, 0, 0)  # the agent, bottom middle
