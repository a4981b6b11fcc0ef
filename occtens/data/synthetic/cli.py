"""``occtens synth``: write a synthetic driving dataset in the Occ3D-nuScenes layout."""

from __future__ import annotations

import argparse

from .config import STYLES, SynthConfig

__all__ = ["register", "cmd_synth"]


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``synth`` to the ``occtens`` parser."""
    d = SynthConfig()
    p = sub.add_parser(
        "synth",
        help="generate a synthetic driving dataset (Occ3D-nuScenes layout)",
        description=(
            "Procedural driving worlds written exactly in the Occ3D-nuScenes release layout "
            "(annotations.json, gts/<scene>/<token>/labels.npz) plus agents.json, so "
            "`occtens index --source occ3d` reads them like the real release. Deterministic for a seed."
        ),
    )
    p.add_argument("--out", required=True, help="output folder (created if missing; must be empty unless --force)")
    p.add_argument("--force", action="store_true", help="replace a non-empty --out folder whole (its old files go)")
    p.add_argument("--train-scenes", type=int, default=d.train_scenes, help=f"train scenes (default {d.train_scenes})")
    p.add_argument("--val-scenes", type=int, default=d.val_scenes, help=f"val scenes, other worlds (default {d.val_scenes})")
    p.add_argument("--frames", type=int, default=d.frames, help=f"keyframes per scene at 2 Hz (default {d.frames})")
    p.add_argument("--seed", type=int, default=d.seed, help=f"random seed (default {d.seed})")
    p.add_argument("--style", choices=STYLES, default=d.style,
                   help="lidar: label what a simulated lidar hit, as Occ3D (default); clean: the whole world")
    p.add_argument("--lidar-sweeps", type=int, default=d.lidar_sweeps,
                   help=f"lidar sweeps per keyframe interval (default {d.lidar_sweeps})")
    p.add_argument("--perception-noise", action="store_true", help="also write a perception-noised copy under OUT/perception/")
    p.add_argument("--workers", type=int, default=d.workers, help="parallel processes (output is identical for any value)")
    p.add_argument("--compress-level", type=int, default=d.compress_level, help="zlib level of the npz files, 0-9")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_synth)


def cmd_synth(args: argparse.Namespace) -> int:
    from occtens.io import prepare_output_folder

    from .generate import generate_dataset

    cfg = SynthConfig(
        train_scenes=args.train_scenes,
        val_scenes=args.val_scenes,
        frames=args.frames,
        seed=args.seed,
        style=args.style,
        lidar_sweeps=args.lidar_sweeps,
        perception_noise=bool(args.perception_noise),
        workers=args.workers,
        compress_level=args.compress_level,
    ).validate()
    prepare_output_folder(args.out, args.force)
    s = generate_dataset(args.out, cfg, progress=not args.quiet)
    present = s.classes_present()
    print(
        f"wrote {len(s.scenes['train'])} train + {len(s.scenes['val'])} val scenes, {s.frames} frames to {s.out_dir} "
        f"in {s.seconds:.1f} s ({s.frames_per_s:.1f} frames/s)"
    )
    print(f"classes present ({len(present)}/17): {', '.join(present)}")
    print(f"ego speed mean {s.ego_speed_mean:.1f} m/s, stopped {100 * s.ego_stopped_fraction:.0f}% of frames")
    return 0
