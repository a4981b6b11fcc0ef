"""Synthetic-world throughput: frames/s of generation + write at the default scene settings.

Default settings (40 frames per scene at 2 Hz, default class mix) at a reduced scene count, into
a temporary folder. Prints frames/s single-process and with ``--workers`` processes, plus a
per-stage breakdown of one scene (world + traffic, lidar sweeps, labels, masks, npz encode + atomic
write).

    python benchmarks/bench_synth.py [--scenes 4] [--workers 2] [--perception-noise]
"""

from __future__ import annotations

import argparse
import resource
import tempfile
import time
from pathlib import Path

import numpy as np

from occtens.data.synthetic import SynthConfig, generate_dataset
from occtens.data.synthetic.frames import FrameRenderer
from occtens.data.synthetic.generate import WINDOW_MARGIN, npz_bytes
from occtens.data.synthetic.lidar import Scanner, scan_scene
from occtens.data.synthetic.network import make_network
from occtens.data.synthetic.traffic import simulate_world
from occtens.data.synthetic.world import paint_world
from occtens.grid import OCC3D_NUSCENES
from occtens.io import atomic_write_bytes


def _cpu_seconds() -> float:
    """User + system CPU time of this process and its finished children (the worker processes)."""
    a, b = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return a.ru_utime + a.ru_stime + b.ru_utime + b.ru_stime


def _stages(frames: int, tmp: Path, sweeps: int) -> None:
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    net = make_network(rng)
    traj, statics, facts = simulate_world(net, rng, frames, 0.5)
    t1 = time.perf_counter()
    xy = traj.xy[0]
    world = paint_world(net, rng, xy.min(0) - WINDOW_MARGIN, xy.max(0) + WINDOW_MARGIN, statics, facts["zones"])
    t2 = time.perf_counter()
    hits = scan_scene(Scanner(world, OCC3D_NUSCENES), rng, traj.labels, traj.sizes, traj.xy, traj.yaw, sweeps)
    t3 = time.perf_counter()
    R = FrameRenderer(OCC3D_NUSCENES)
    static = R.static_codes(world, hits.static)
    ts = {"labels": 0.0, "masks": 0.0, "write": 0.0}
    for f in range(frames):
        a = time.perf_counter()
        sem, g = R.observed(world, static, hits.agents, float(xy[f, 0]), float(xy[f, 1]), float(traj.yaw[0, f]), [])
        b = time.perf_counter()
        ml, mc = R.masks(sem, g)
        c = time.perf_counter()
        atomic_write_bytes(tmp / f"{f}.npz", npz_bytes({"semantics": sem, "mask_lidar": ml, "mask_camera": mc}, 1))
        d = time.perf_counter()
        ts["labels"] += b - a
        ts["masks"] += c - b
        ts["write"] += d - c
    n_sweeps = (frames - 1) * sweeps + 1
    print(
        f"  per scene: network + traffic {1e3 * (t1 - t0):.0f} ms, world raster {1e3 * (t2 - t1):.0f} ms, "
        f"lidar {n_sweeps} sweeps {1e3 * (t3 - t2):.0f} ms ({1e3 * (t3 - t2) / n_sweeps:.1f} ms/sweep)"
    )
    print("  per frame: " + ", ".join(f"{k} {1e3 * v / frames:.1f} ms" for k, v in ts.items()) + " (static world only)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=4, help="scenes (train + val) per measurement")
    ap.add_argument("--frames", type=int, default=SynthConfig().frames)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--perception-noise", action="store_true")
    args = ap.parse_args()
    n_val = max(1, args.scenes // 4)
    with tempfile.TemporaryDirectory() as tmp:
        for workers in sorted({1, args.workers}):
            cfg = SynthConfig(
                train_scenes=args.scenes - n_val, val_scenes=n_val, frames=args.frames, workers=workers,
                perception_noise=args.perception_noise,
            )
            c0 = _cpu_seconds()
            s = generate_dataset(Path(tmp) / f"w{workers}", cfg)
            cpu = _cpu_seconds() - c0
            print(
                f"synth: {s.frames} frames ({args.scenes} scenes x {args.frames}) in {s.seconds:.2f} s = "
                f"{s.frames_per_s:.1f} frames/s (generation + write, workers={workers}"
                f"{', +perception copy' if args.perception_noise else ''}); "
                f"CPU {1e3 * cpu / s.frames:.1f} ms/frame -> {workers / (cpu / s.frames):.1f} frames/s "
                f"on {workers} idle core(s)"
            )
        print("stage breakdown (one scene, one process):")
        (Path(tmp) / "stages").mkdir()
        _stages(args.frames, Path(tmp) / "stages", SynthConfig().lidar_sweeps)


if __name__ == "__main__":
    main()
