"""The data layer's throughput figures in one command: synthetic generation and the loader.

1. synthetic world: frames/s of generation + write (``occtens synth`` at its default per-scene
   settings, fewer scenes), into a temporary folder;
2. loader: frames/s of npz decode + window assembly (``OccWindows``, 4 + 6 frames) over that
   same freshly written set, no cache, in one process and with DataLoader workers.

    python benchmarks/bench_data.py [--scenes 4] [--frames 40] [--workers 2] [--masks]

Targets on two cores: synth >= 25 frames/s, loader >= 150 frames/s. Prints figures,
asserts nothing; on a shared machine compare runs made back to back.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

from occtens.bench.loader import loader_throughput
from occtens.data.readers.occ3d import read_occ3d
from occtens.data.synthetic import SynthConfig, generate_dataset
from occtens.data.windows import OccWindows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=4, help="scenes to generate (split 3 train : 1 val)")
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--workers", type=int, default=2, help="synth processes and DataLoader workers")
    ap.add_argument("--masks", action="store_true", help="the loader also decodes mask_camera / mask_lidar")
    ap.add_argument("--max-windows", type=int, default=60)
    args = ap.parse_args()

    val = max(1, args.scenes // 4)
    with tempfile.TemporaryDirectory(prefix="occtens-bench-data-") as tmp:
        root = Path(tmp) / "synth"
        for workers in (1, args.workers):
            cfg = SynthConfig(train_scenes=args.scenes - val, val_scenes=val, frames=args.frames, seed=0,
                              workers=workers)
            t0 = time.perf_counter()
            generate_dataset(root, cfg)
            dt = time.perf_counter() - t0
            n = args.scenes * args.frames
            print(f"synth:  {n / dt:8.1f} frames/s  ({n} frames, generation + write, {workers} process(es))")
        ds = OccWindows(read_occ3d(root), None, history=4, future=6, load_masks=args.masks)
        for w in (0, args.workers):
            fps, n, cpu_fps = loader_throughput(ds, w, 2, args.max_windows)
            if cpu_fps is not None:
                print(f"loader: {cpu_fps:8.1f} frames per CPU-second (one process)")
            print(f"loader: {fps:8.1f} frames/s  ({n} windows of 10 frames, masks {'on' if args.masks else 'off'}, "
                  f"num_workers={w})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
