"""Evaluation throughput: windows/s of ``occtens eval forecast`` with the copy-last baseline.

Builds a temporary Occ3D-layout scene of full-size (200 x 200 x 16) frames (the real fixture
frame ``occ3d_frame_a_labels.npz`` of :mod:`occtens.bench.fixtures` moved forward a voxel per frame;
a missing fixture is an error; ``--synthetic``: a structured random world instead), then times the whole evaluation (npz decoding, windows, prediction, per-step confusion
matrices) at history 4 / future 6. Two-core settings: the main process with 1 torch thread plus
one DataLoader worker decoding labels, and for comparison everything in one process.

    python benchmarks/bench_eval.py [--frames 40] [--repeats 2] [--data INDEX.json] [--synthetic]

The best of ``--repeats`` runs (:func:`occtens.eval.latency.time_stages`, no warm-up: the first
run's file reads are part of an evaluation). Prints figures only; nothing is asserted.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from occtens.bench.fixtures import fixture
from occtens.data.index import Frame, Scene, SceneIndex
from occtens.eval.baselines import CopyLast
from occtens.eval.forecast import evaluate_forecast
from occtens.eval.latency import time_stages
from occtens.eval.loop import EvalConfig, make_windows
from occtens.eval.metrics import SemanticIoU
from occtens.grid import OCC3D_NUSCENES

def _base_frame(rng: np.random.Generator, synthetic: bool) -> np.ndarray:
    """The fixture frame's labels, or (``synthetic``) a structured random world drawn from ``rng``."""
    if not synthetic:
        with np.load(fixture("occ3d_frame_a_labels.npz")) as z:
            return z["semantics"]
    lab = np.full(OCC3D_NUSCENES.shape, 17, dtype=np.uint8)
    lab[:, :, 0] = 11
    blocks = rng.integers(0, 17, size=(25, 25)).repeat(8, 0).repeat(8, 1)
    h = rng.integers(1, 8, size=(25, 25)).repeat(8, 0).repeat(8, 1)
    for z in range(1, 16):
        lab[:, :, z][h > z] = blocks[h > z]
    return lab


def build(root: Path, frames: int, synthetic: bool) -> Path:
    rng = np.random.default_rng(0)
    base = _base_frame(rng, synthetic)
    fr = []
    for t in range(frames):
        lab = np.full_like(base, 17)
        lab[: 200 - t] = base[t:]  # the ego drives 0.4 m per frame
        rel = f"gts/bench/{t:04d}/labels.npz"
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(root / rel, semantics=lab, mask_lidar=np.ones_like(lab), mask_camera=np.ones_like(lab))
        T = np.eye(4)
        T[0, 3] = 0.4 * t
        fr.append(Frame(token=f"b{t}", timestamp=500_000 * t, label_path=rel, ego2global=T))
    idx = SceneIndex(grid=OCC3D_NUSCENES, label_format="occ3d", root=str(root), scenes=[Scene("bench", fr)],
                     splits={"val": ["bench"]})
    path = root / "index.json"
    idx.save(path)
    return path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--data", default=None, help="time on this scene index's val split instead (e.g. a synth set)")
    ap.add_argument("--synthetic", action="store_true", help="a structured random world instead of the fixture frame")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        index = SceneIndex.load(args.data if args.data else build(Path(tmp), args.frames, args.synthetic))
        grid = index.grid
        for threads, workers, bs in ((1, 1, 1), (1, 1, 4), (1, 0, 1), (2, 0, 1)):
            torch.set_num_threads(threads)
            cfg = EvalConfig(history=4, future=6, batch_size=bs, num_workers=workers)
            ds = make_windows(index, "val", cfg)
            runs = time_stages([("eval", lambda _: evaluate_forecast(CopyLast(grid), ds, grid, cfg, progress=False))],
                               None, warmup=0, repeats=args.repeats)["runs_s"]["eval"]
            best = min(runs)
            print(f"copy-last forecast eval: {len(ds) / best:7.1f} windows/s  "
                  f"(torch threads {threads}, loader workers {workers}, batch {bs}, {len(ds)} windows, "
                  f"best of {args.repeats})")
        # the metric alone, on in-memory tensors
        torch.set_num_threads(1)
        pred = torch.from_numpy(np.stack([_base_frame(np.random.default_rng(1), args.synthetic)] * 6))[None]
        gt = pred.roll(1, dims=2)
        acc = SemanticIoU(grid.num_classes, grid.free_index, steps=6)
        t0 = time.perf_counter()
        n = 20
        for _ in range(n):
            acc.update_steps(pred, gt)
        dt = time.perf_counter() - t0
        print(f"SemanticIoU.update_steps alone: {n / dt:7.1f} windows/s (6 x 200 x 200 x 16 voxels, 1 thread)")


if __name__ == "__main__":
    try:
        main()
    except FileNotFoundError as e:  # a missing fixture: one line that names where it looked
        sys.exit(f"bench_eval: error: {e}")
