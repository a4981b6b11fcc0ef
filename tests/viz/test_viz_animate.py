"""GIF round trip (frame count, size, timing, exact colours) and the MP4 extra's clear failure."""

from __future__ import annotations

import builtins
import importlib.util

import numpy as np
import pytest
from PIL import Image

from occtens.viz.animate import MissingExtraError, save_animation, save_gif, save_mp4, save_png


def _frames(n=3, h=24, w=40):
    out = []
    for i in range(n):
        f = np.full((h, w, 3), 255, np.uint8)
        f[:, : (i + 1) * 8] = (30 * i, 200 - 40 * i, 90)
        out.append(f)
    return out


def test_gif_round_trip(tmp_path):
    frames = _frames(4)
    p = save_gif(tmp_path / "a.gif", frames, fps=4)
    with Image.open(p) as im:
        assert im.n_frames == 4
        assert im.size == (40, 24)
        assert im.info["duration"] == 250
        for i in range(4):
            im.seek(i)
            np.testing.assert_array_equal(np.asarray(im.convert("RGB")), frames[i])
    assert not [q for q in tmp_path.iterdir() if q.name.startswith(".")]  # no temp file left


def test_gif_pads_frames_of_different_sizes(tmp_path):
    frames = [np.zeros((10, 12, 3), np.uint8), np.zeros((16, 8, 3), np.uint8)]
    p = save_animation(tmp_path / "b.gif", frames, fps=2)
    with Image.open(p) as im:
        assert im.size == (12, 16) and im.n_frames == 2


def test_png_and_bad_inputs(tmp_path):
    f = _frames(1)[0]
    p = save_png(tmp_path / "x.png", f)
    np.testing.assert_array_equal(np.asarray(Image.open(p).convert("RGB")), f)
    with pytest.raises(ValueError, match="no frames"):
        save_gif(tmp_path / "e.gif", [])
    with pytest.raises(ValueError, match="uint8"):
        save_gif(tmp_path / "e.gif", [f.astype(np.float32)])
    with pytest.raises(ValueError, match="suffix"):
        save_animation(tmp_path / "e.avi", [f])


def test_mp4_without_extra_says_how_to_install(tmp_path, monkeypatch):
    real_import = builtins.__import__

    def fake_import(name, *a, **k):
        if name == "imageio_ffmpeg":
            raise ImportError("no module")
        return real_import(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", fake_import)
    with pytest.raises(MissingExtraError, match=r"occtens\[video\]"):
        save_mp4(tmp_path / "v.mp4", _frames(2))
    assert not (tmp_path / "v.mp4").exists()


@pytest.mark.skipif(importlib.util.find_spec("imageio_ffmpeg") is None, reason="video extra (imageio-ffmpeg) not installed")
def test_mp4_round_trip(tmp_path):
    import imageio.v2 as iio

    frames = _frames(5, h=25, w=41)  # odd sizes get padded to even
    p = save_animation(tmp_path / "v.mp4", frames, fps=5)
    r = iio.get_reader(p, format="FFMPEG")
    got = [f for f in r]
    r.close()
    assert len(got) == 5
    assert got[0].shape == (26, 42, 3)
