"""Animations of frame sequences: GIF through Pillow, MP4 through the optional ``video`` extra.

GIF needs nothing beyond the base install, so it is the default everywhere (demo, reports).
MP4 needs ``imageio-ffmpeg`` (``pip install 'occtens[video]'``); without it the writer raises
:class:`MissingExtraError` with that instruction instead of an import traceback.
Both are written atomically: a crash never leaves a half-written animation behind.
"""

from __future__ import annotations

import io
import os
import tempfile
from pathlib import Path
from typing import Sequence

import numpy as np

from occtens.io import atomic_write_bytes

__all__ = ["MissingExtraError", "save_gif", "save_mp4", "save_animation", "save_png", "ANIMATION_SUFFIXES"]

ANIMATION_SUFFIXES = (".gif", ".mp4")


class MissingExtraError(ImportError):
    """An optional dependency group is not installed; the message says how to install it."""


def _frames_uint8(frames: Sequence[np.ndarray], what: str) -> list[np.ndarray]:
    """Check frames are (H, W, 3) uint8 and pad them to one size (largest H and W, white)."""
    out = [np.asarray(f) for f in frames]
    if not out:
        raise ValueError(f"{what}: no frames to write")
    for i, f in enumerate(out):
        if f.ndim != 3 or f.shape[2] != 3 or f.dtype != np.uint8:
            raise ValueError(f"{what}: frame {i} must be (H, W, 3) uint8, got {f.shape} {f.dtype}")
    H = max(f.shape[0] for f in out)
    W = max(f.shape[1] for f in out)
    padded = []
    for f in out:
        if f.shape[:2] != (H, W):
            g = np.full((H, W, 3), 255, np.uint8)
            g[: f.shape[0], : f.shape[1]] = f
            f = g
        padded.append(f)
    return padded


def save_png(path: str | Path, image: np.ndarray) -> Path:
    """Write one (H, W, 3) uint8 image as PNG, atomically."""
    from PIL import Image

    (img,) = _frames_uint8([image], str(path))
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG", optimize=False)
    return atomic_write_bytes(path, buf.getvalue())


def save_gif(path: str | Path, frames: Sequence[np.ndarray], fps: float = 2.0, loop: int = 0) -> Path:
    """Write frames as an animated GIF (``fps`` frames per second, looping forever by default).

    Renders use few distinct colours (palette x shades), so a per-frame adaptive palette keeps
    them exact in practice.
    """
    from PIL import Image

    if fps <= 0:
        raise ValueError(f"{path}: fps must be > 0, got {fps}")
    imgs = [Image.fromarray(f) for f in _frames_uint8(frames, str(path))]
    pal = [im.quantize(colors=256, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE) for im in imgs]
    buf = io.BytesIO()
    pal[0].save(
        buf,
        format="GIF",
        save_all=True,
        append_images=pal[1:],
        duration=int(round(1000.0 / fps)),
        loop=loop,
        disposal=1,
        optimize=False,
    )
    return atomic_write_bytes(path, buf.getvalue())


def _imageio_ffmpeg():
    try:
        import imageio_ffmpeg  # noqa: F401
    except ImportError:
        raise MissingExtraError(
            "writing .mp4 needs the optional 'video' extra (imageio-ffmpeg): "
            "pip install 'occtens[video]' (or write a .gif instead)"
        ) from None
    return imageio_ffmpeg


def save_mp4(path: str | Path, frames: Sequence[np.ndarray], fps: float = 2.0) -> Path:
    """Write frames as H.264 MP4 (needs the ``video`` extra). Frames are padded to even sizes."""
    _imageio_ffmpeg()
    import imageio.v2 as iio

    path = Path(path)
    if fps <= 0:
        raise ValueError(f"{path}: fps must be > 0, got {fps}")
    fr = _frames_uint8(frames, str(path))
    H, W = fr[0].shape[:2]
    H2, W2 = H + (H % 2), W + (W % 2)  # yuv420p needs even sizes
    if (H2, W2) != (H, W):
        fr = [np.pad(f, ((0, H2 - H), (0, W2 - W), (0, 0)), constant_values=255) for f in fr]
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".mp4", dir=path.parent)
    os.close(fd)
    try:
        w = iio.get_writer(tmp, format="FFMPEG", fps=fps, codec="libx264", pixelformat="yuv420p", macro_block_size=1)
        try:
            for f in fr:
                w.append_data(f)
        finally:
            w.close()
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def save_animation(path: str | Path, frames: Sequence[np.ndarray], fps: float = 2.0) -> Path:
    """Write ``frames`` as ``.gif`` or ``.mp4``, chosen by the suffix of ``path``."""
    suffix = Path(path).suffix.lower()
    if suffix == ".gif":
        return save_gif(path, frames, fps)
    if suffix == ".mp4":
        return save_mp4(path, frames, fps)
    raise ValueError(f"{path}: animation suffix must be one of {ANIMATION_SUFFIXES}, got {suffix or 'none'!r}")
