"""Print render times per frame: iso (800x600), BEV (600x600) and the GIF writer.

    OMP_NUM_THREADS=1 python benchmarks/bench_render.py [--repeats 10] [--width 800 --height 600]

Uses the real fixture frames in ../shared/fixtures/nuscenes when present, else a synthetic
street-like grid. Prints the median over repeats after one warm-up (no asserts: a figure to read).
"""

from __future__ import annotations

import argparse
import io
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

from occtens.grid import OCC3D_NUSCENES as G
from occtens.viz.render import IsoCamera, render_bev, render_iso

FIX = Path(__file__).resolve().parents[1].parent / "shared" / "fixtures" / "nuscenes"


def _frames() -> dict[str, np.ndarray]:
    out = {}
    for w in "ab":
        p = FIX / f"occ3d_frame_{w}_labels.npz"
        if p.is_file():
            with np.load(p) as z:
                out[f"fixture_{w}"] = z["semantics"]
    if not out:
        sem = np.full(G.shape, G.free_index, np.uint8)
        sem[:, :, 0] = 11
        sem[:, :60, 0:8] = 15
        sem[:, 140:, 0:6] = 16
        out["synthetic"] = sem
    return out


def _time(fn, repeats: int) -> float:
    fn()
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--width", type=int, default=800)
    ap.add_argument("--height", type=int, default=600)
    a = ap.parse_args()
    cam = IsoCamera(width=a.width, height=a.height)
    for name, sem in _frames().items():
        occ = int((sem != G.free_index).sum())
        t_iso = _time(lambda: render_iso(sem, G, cam), a.repeats)
        t_bev = _time(lambda: render_bev(sem, G, scale=3), a.repeats)
        frames = [render_bev(sem, G, scale=3)] * 10
        t_gif = _time(lambda: _gif_bytes(frames), 3) / 10
        print(f"{name}: {occ} occupied voxels | iso {a.width}x{a.height}: {t_iso * 1000:.1f} ms/frame | "
              f"bev 600x600: {t_bev * 1000:.1f} ms/frame | gif encode 600x600: {t_gif * 1000:.1f} ms/frame")


def _gif_bytes(frames) -> int:
    from PIL import Image

    buf = io.BytesIO()
    imgs = [Image.fromarray(f).quantize(256) for f in frames]
    imgs[0].save(buf, format="GIF", save_all=True, append_images=imgs[1:], duration=500)
    return buf.tell()


if __name__ == "__main__":
    main()
