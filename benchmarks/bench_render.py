"""Print render times per frame: iso (800x600), BEV (600x600) and the GIF writer.

    OMP_NUM_THREADS=1 python benchmarks/bench_render.py [--repeats 10] [--width 800 --height 600] [--synthetic]

Renders the real fixture frames (``occ3d_frame_{a,b}_labels.npz`` of :mod:`occtens.bench.fixtures`:
``tests/fixtures/nuscenes`` or ``$OCCTENS_FIXTURES``; a missing one is an error), or with
``--synthetic`` a street-like grid instead. Prints the median over repeats after one warm-up
(:func:`occtens.eval.latency.time_call`; no asserts: a figure to read).
"""

from __future__ import annotations

import argparse
import io
import sys

import numpy as np

from occtens.bench.fixtures import fixture
from occtens.eval.latency import time_call
from occtens.grid import OCC3D_NUSCENES as G
from occtens.viz.render import IsoCamera, render_bev, render_iso


def _frames(synthetic: bool) -> dict[str, np.ndarray]:
    """The fixture frames by name, or (``synthetic``) one street-like grid."""
    if synthetic:
        sem = np.full(G.shape, G.free_index, np.uint8)
        sem[:, :, 0] = 11
        sem[:, :60, 0:8] = 15
        sem[:, 140:, 0:6] = 16
        return {"synthetic": sem}
    out = {}
    for w in "ab":
        with np.load(fixture(f"occ3d_frame_{w}_labels.npz")) as z:
            out[f"fixture_{w}"] = z["semantics"]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--width", type=int, default=800)
    ap.add_argument("--height", type=int, default=600)
    ap.add_argument("--synthetic", action="store_true", help="a street-like grid instead of the fixture frames")
    a = ap.parse_args()
    cam = IsoCamera(width=a.width, height=a.height)
    for name, sem in _frames(a.synthetic).items():
        occ = int((sem != G.free_index).sum())
        t_iso = time_call(lambda: render_iso(sem, G, cam), a.repeats)
        t_bev = time_call(lambda: render_bev(sem, G, scale=3), a.repeats)
        frames = [render_bev(sem, G, scale=3)] * 10
        t_gif = time_call(lambda: _gif_bytes(frames), 3) / 10
        print(f"{name}: {occ} occupied voxels | iso {a.width}x{a.height}: {t_iso * 1000:.1f} ms/frame | "
              f"bev 600x600: {t_bev * 1000:.1f} ms/frame | gif encode 600x600: {t_gif * 1000:.1f} ms/frame")


def _gif_bytes(frames) -> int:
    from PIL import Image

    buf = io.BytesIO()
    imgs = [Image.fromarray(f).quantize(256) for f in frames]
    imgs[0].save(buf, format="GIF", save_all=True, append_images=imgs[1:], duration=500)
    return buf.tell()


if __name__ == "__main__":
    try:
        main()
    except FileNotFoundError as e:  # a missing fixture: one line that names where it looked
        sys.exit(f"bench_render: error: {e}")
