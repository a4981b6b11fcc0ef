"""Loader throughput: npz decode + window assembly, in frames per second (prints figures, no asserts).

    python benchmarks/bench_loader.py                      # generated set in a temp dir
    python benchmarks/bench_loader.py --path INDEX.json    # or an Occ3D root / a synthetic set
    python benchmarks/bench_loader.py --workers 2 --masks

Without ``--path`` it writes an Occ3D layout of plausible frames: the real fixture frames
(``occ3d_frame_{a,b}_labels.npz`` of :mod:`occtens.bench.fixtures`: ``tests/fixtures/nuscenes`` or
``$OCCTENS_FIXTURES``; a missing one is an error) shifted by a different offset per frame (same
compressibility as real labels, distinct files), or with ``--procedural`` a procedural street
(road, sidewalks, blocks of buildings, trees, free space above).

The figures are :func:`occtens.bench.loader.loader_throughput`'s: with workers, timing starts at the
first batch (worker start-up excluded). A "frame" is one decoded label frame delivered inside a
window (a window of H + F frames counts H + F), the unit the >= 150 frames/s target on two cores is
stated in.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from pathlib import Path

import numpy as np

from occtens.bench.fixtures import fixture
from occtens.bench.loader import loader_throughput
from occtens.data.check import load_index_unvalidated
from occtens.data.readers import read_occ3d
from occtens.data.windows import OccWindows
from occtens.io import atomic_save_npz


def _procedural(rng: np.random.Generator) -> dict[str, np.ndarray]:
    X, Y, Z = 200, 200, 16
    sem = np.full((X, Y, Z), 17, np.uint8)
    sem[:, :, 0] = 14
    sem[:, 85:115, 0] = 11
    sem[:, 75:85, 0:2] = 13
    sem[:, 115:125, 0:2] = 13
    for _ in range(12):
        x0, y0 = rng.integers(0, 190), rng.choice([rng.integers(0, 70), rng.integers(130, 190)])
        h = rng.integers(3, 15)
        sem[x0 : x0 + rng.integers(5, 20), y0 : y0 + rng.integers(5, 12), 1:h] = 15
    for _ in range(20):
        x0, y0 = rng.integers(0, 196), rng.integers(125, 196)
        sem[x0 : x0 + 3, y0 : y0 + 3, 2 : rng.integers(5, 10)] = 16
    for _ in range(8):
        x0, y0 = rng.integers(0, 188), rng.integers(87, 110)
        sem[x0 : x0 + 11, y0 : y0 + 5, 1:4] = 4
    vis = (rng.random((X, Y, Z)) < 0.6).astype(np.uint8)
    return {"semantics": sem, "mask_lidar": vis, "mask_camera": np.maximum(vis, sem[..., :] != 17).astype(np.uint8)}


def generate(root: Path, scenes: int, frames: int, procedural: bool = False, seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    bases = []
    for n in ([] if procedural else ["a", "b"]):
        with np.load(fixture(f"occ3d_frame_{n}_labels.npz")) as d:
            bases.append({k: d[k].copy() for k in ("semantics", "mask_lidar", "mask_camera")})
    source = "real fixture frames, shifted" if bases else "procedural street"
    infos: dict = {}
    for s in range(scenes):
        name = f"scene-{s:04d}"
        infos[name] = {}
        base = bases[s % len(bases)] if bases else _procedural(rng)
        x = y = yaw = 0.0
        for t in range(frames):
            tok = f"{name}-{t:03d}"
            shift = int(rng.integers(-3, 4)) + t  # ego moving forward: the world slides back in x
            arrs = {k: np.roll(v, -shift, axis=0) for k, v in base.items()}
            gt = f"gts/{name}/{tok}/labels.npz"
            atomic_save_npz(root / gt, **arrs)
            x, y, yaw = x + 4 * math.cos(yaw), y + 4 * math.sin(yaw), yaw + 0.02
            infos[name][tok] = {
                "timestamp": 1_500_000_000_000_000 + s * 10**8 + t * 500_000,
                "ego_pose": {"translation": [x, y, 0.0], "rotation": [math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)]},
                "gt_path": gt,
                "prev": "",
                "next": "",
                "camera_sensor": {},
            }
    ann = {"train_split": list(infos), "val_split": [], "scene_infos": infos}
    (root / "annotations.json").write_text(json.dumps(ann))
    print(f"generated {scenes} scenes x {frames} frames in {root} ({source})")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--path", help="an index JSON or an Occ3D root (default: generate a set in a temp dir)")
    ap.add_argument("--scenes", type=int, default=4)
    ap.add_argument("--frames", type=int, default=25)
    ap.add_argument("--history", type=int, default=4)
    ap.add_argument("--future", type=int, default=6)
    ap.add_argument("--workers", type=int, nargs="*", default=[0, 2], help="DataLoader worker counts to time")
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--max-windows", type=int, default=60)
    ap.add_argument("--masks", action="store_true", help="also decode mask_camera / mask_lidar")
    ap.add_argument("--procedural", action="store_true", help="generate a procedural street, not the fixture frames")
    args = ap.parse_args()

    with tempfile.TemporaryDirectory(prefix="occtens-bench-") as tmp:
        if args.path:
            p = Path(args.path)
            idx = read_occ3d(p) if p.is_dir() else load_index_unvalidated(p)
        else:
            root = Path(tmp) / "occ3d"
            generate(root, args.scenes, args.frames, args.procedural)
            idx = read_occ3d(root)
        ds = OccWindows(idx, None, history=args.history, future=args.future, load_masks=args.masks)
        print(f"{len(ds)} windows of {args.history}+{args.future} frames; masks={'on' if args.masks else 'off'}")
        for w in args.workers:
            ds._src._cache = None  # never cached: every frame is decoded
            fps, n, cpu_fps = loader_throughput(ds, w, args.batch, args.max_windows)
            if cpu_fps is not None:  # CPU seconds of this process: the figure other load on the machine does not move
                print(f"loader: {cpu_fps:8.1f} frames per CPU-second (one process)")
            print(f"loader: {fps:8.1f} frames/s  ({n} windows, num_workers={w})")
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except FileNotFoundError as e:  # a missing fixture: one line that names where it looked
        sys.exit(f"bench_loader: error: {e}")
