"""``occtens render``: draw a label frame, a scene or a forecast to PNG / GIF / MP4."""

from __future__ import annotations

import argparse
import time

from occtens.io import check_output
from occtens.viz.animate import MissingExtraError
from occtens.viz.inputs import MASKS, render_path
from occtens.viz.panels import VIEWS
from occtens.viz.render import IsoCamera


def _size(s: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in s.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--size {s!r}: expected WIDTHxHEIGHT, e.g. 800x600") from None
    if not (16 <= w <= 8192 and 16 <= h <= 8192):
        raise argparse.ArgumentTypeError(f"--size {s!r}: each side must be 16..8192 pixels")
    return w, h


def register(sub: argparse._SubParsersAction) -> None:
    """Add this area's subcommands to the ``occtens`` parser."""
    p = sub.add_parser(
        "render",
        help="render a label frame, a scene or a forecast file to .png/.gif/.mp4",
        description=(
            "PATH may be a labels.npz frame (-> .png), a forecast .npz (-> GT-vs-prediction panel .png, or .gif/.mp4), "
            "a scene index .json with --scene (-> .gif/.mp4, or .png for one frame), or an Occ3D scene folder "
            "gts/<scene>/ (-> .gif/.mp4). The output type follows the suffix of --out."
        ),
    )
    p.add_argument("path", help="labels.npz, forecast .npz, scene index .json, or gts/<scene>/ folder")
    p.add_argument("--out", required=True, help="output file: .png, .gif or .mp4 (mp4 needs the 'video' extra)")
    p.add_argument("--view", choices=VIEWS, default=None, help="iso, bev or both (default: both; bev for forecasts)")
    p.add_argument("--scene", default=None, help="scene name inside a scene index")
    p.add_argument("--frames", default=None, metavar="A:B", help="frame range of the scene (Python slice) or one index")
    p.add_argument("--fps", type=float, default=2.0, help="animation frames per second (default 2: real time at 2 Hz)")
    p.add_argument("--mask", choices=MASKS, default="none", help="draw only camera- or lidar-visible voxels")
    p.add_argument("--azimuth", type=float, default=IsoCamera.azimuth, help="iso camera swing from behind the ego, degrees")
    p.add_argument("--elevation", type=float, default=IsoCamera.elevation, help="iso camera elevation, degrees")
    p.add_argument("--size", type=_size, default=(IsoCamera.width, IsoCamera.height), help="iso image WIDTHxHEIGHT")
    p.set_defaults(func=run_render)


def run_render(args: argparse.Namespace) -> int:
    from occtens.cli import CLIError
    from occtens.data.index import input_folders

    check_output(args.out, (args.path,), folders=input_folders(args.path))
    cam = IsoCamera(width=args.size[0], height=args.size[1], azimuth=args.azimuth, elevation=args.elevation)
    t0 = time.perf_counter()
    try:
        out = render_path(
            args.path, args.out, view=args.view, scene=args.scene, frames=args.frames, fps=args.fps,
            mask=args.mask, camera=cam,
        )
    except MissingExtraError as e:
        raise CLIError(str(e)) from None
    print(f"wrote {out} ({time.perf_counter() - t0:.1f} s)")
    return 0
