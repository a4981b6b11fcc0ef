"""``occtens synth``: write a synthetic driving dataset in the Occ3D-nuScenes layout."""

from __future__ import annotations

import argparse
from pathlib import Path

from .config import STYLES, SynthConfig

__all__ = ["register", "cmd_synth", "SYNTH_LAYOUT"]

# what a synth output written before the output marker existed holds (required, allowed names)
SYNTH_LAYOUT = (frozenset({"annotations.json", "agents.json", "gts"}),
                frozenset({"annotations.json", "agents.json", "gts", "perception"}))


def _earlier_synth(folder: Path) -> bool:
    """A synth output written before the marker existed: nothing but synth's files, and every scene
    folder named as synth names them (``synth-s<seed>-...``), which no real release does."""
    from occtens.io import holds_only

    if not holds_only(folder, *SYNTH_LAYOUT) or not (folder / "gts").is_dir():
        return False
    scenes = [p.name for p in (folder / "gts").iterdir()]
    return bool(scenes) and all(n.startswith("synth-s") for n in scenes)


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
    p.add_argument("--out", required=True, help="output folder (created if missing; new, empty, or an earlier synth output with --force)")
    p.add_argument("--force", action="store_true",
                   help="replace an earlier synth output in --out whole (its old files go); any other "
                        "non-empty folder is refused")
    p.add_argument("--train-scenes", type=int, default=None,
                   help=f"train scenes (default {d.train_scenes}; 0 with --unseen)")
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
    p.add_argument("--unseen", action="store_true",
                   help="val scenes only, from the seed branch no training set of any seed draws from "
                        "(scenes synth-s<seed>-unseen-<i>); the standard unseen-worlds set: "
                        "--unseen --val-scenes 12 (configs/unseen_worlds.yaml)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_synth)


def cmd_synth(args: argparse.Namespace) -> int:
    from occtens.io import check_output_folder, replace_folder

    from .generate import generate_dataset

    cfg = SynthConfig(
        train_scenes=(0 if args.unseen else SynthConfig.train_scenes) if args.train_scenes is None else args.train_scenes,
        val_scenes=args.val_scenes,
        frames=args.frames,
        seed=args.seed,
        style=args.style,
        lidar_sweeps=args.lidar_sweeps,
        perception_noise=bool(args.perception_noise),
        workers=args.workers,
        compress_level=args.compress_level,
        unseen=bool(args.unseen),
    ).validate()
    # --force replaces only a folder an earlier synth wrote (its marker, or nothing but its files);
    # the new set is written beside it and renamed when complete, so a failed run leaves no tree
    check_output_folder(args.out, "synth", force=args.force, legacy=_earlier_synth)
    with replace_folder(args.out, "synth") as tmp:
        s = generate_dataset(tmp, cfg, progress=not args.quiet)
    s.out_dir = str(args.out)
    present = s.classes_present()
    print(
        f"wrote {len(s.scenes['train'])} train + {len(s.scenes['val'])} val scenes, {s.frames} frames to {s.out_dir} "
        f"in {s.seconds:.1f} s ({s.frames_per_s:.1f} frames/s)"
    )
    print(f"classes present ({len(present)}/17): {', '.join(present)}")
    print(f"ego speed mean {s.ego_speed_mean:.1f} m/s, stopped {100 * s.ego_stopped_fraction:.0f}% of frames")
    return 0
