"""``occtens forecast``: forecast one scene with a trained world model and write what it generated.

From ``--start K`` (default 0) the model's ``history`` frames of ``--scene`` are the input; it
generates ``--steps`` frames (its own poses, or the per-step motions of ``--trajectory FILE``:
pose control). Written under ``--out DIR``::

    DIR/annotations.json + DIR/gts/<scene>/<token>/labels.npz   the forecast in the Occ3D layout
                         (readable by `occtens index --source occ3d`; ego poses from the
                         generated / commanded motion, masks all ones)
    DIR/forecast.npz     the forecast file (history, prediction, GT future where the scene has it,
                         trajectories) that `occtens render` draws
    DIR/forecast.png / forecast.gif   GT-vs-prediction panel and animation (BEV)
    DIR/.occtens-output.json          marks DIR as a forecast output, which a later forecast may replace

``DIR`` must be new, empty or an earlier forecast output, and outside the data the index points
to; it is written whole under a temporary name beside it and renamed when complete.

A trajectory file is JSON ``{"motion": [[dx, dy, dtheta], ...]}`` (metres / radians, each step
in the previous frame's ego frame) or a real-valued ``.npy`` array of shape (steps, 3). A
commanded value outside the motion tokenizer's range is refused with the range; with
``--clip-commands`` it is clipped to it, and the forecast file's meta says which values, by how
much, with ``"poses": "commanded (clipped)"``. ``--steps`` is at most 10 x the model's context
(:data:`occtens.world.predictor.MAX_ROLLOUT_CONTEXTS`).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from occtens.data.forecast_file import load_forecast, save_forecast
from occtens.data.index import SceneIndex, input_folders
from occtens.data.poses import motion_to_matrix, yaw_of
from occtens.io import (atomic_save_npz, atomic_write_json, check_output_folder, holds_only, printable,
                        replace_folder, safe_component)
from occtens.viz.animate import save_animation, save_png
from occtens.viz.panels import forecast_frames, forecast_panel
from occtens.world.predictor import load_predictor

__all__ = ["register", "cmd_forecast", "read_trajectory", "FORECAST_LAYOUT"]

# what a forecast folder written before the output marker existed holds (required, allowed): such a
# folder is replaced like a marked one; a folder with anything else in it is the user's
FORECAST_LAYOUT = (frozenset({"forecast.npz"}),
                   frozenset({"annotations.json", "gts", "forecast.npz", "forecast.png", "forecast.gif"}))


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("forecast", help="forecast a scene with a trained world model (Occ3D files, renders, GIF)",
                       description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", required=True, metavar="RUN_DIR", help="a world-model run (occtens train world)")
    p.add_argument("--data", required=True, metavar="INDEX.json", help="scene index (occtens index ...)")
    p.add_argument("--scene", required=True, help="scene name in the index")
    p.add_argument("--start", type=int, default=0, help="first history frame (default 0)")
    p.add_argument("--keep-exact", action=argparse.BooleanOptionalAction, default=None,
                   help="keep the last history frame, exactly re-rendered from each generated pose, wherever the "
                        "decoded frame equals the decoded warp prior (not in the paper; docs/evaluation.md). "
                        "Default: the model's own (on for weights/cpu)")
    p.add_argument("--steps", type=int, default=6, help="frames to generate (default 6 = 3 s)")
    p.add_argument("--trajectory", metavar="FILE", help="commanded per-step motions (pose control): .json or .npy")
    p.add_argument("--clip-commands", action="store_true",
                   help="clip commanded motions to the motion tokenizer's range (recorded in forecast.npz's meta) "
                        "instead of refusing them")
    p.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N (default cpu)")
    p.add_argument("--temperature", type=float, default=0.0, help="0 = greedy (default); > 0 samples")
    p.add_argument("--top-k", type=int, default=None)
    p.add_argument("--top-p", type=float, default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.set_defaults(func=cmd_forecast)


def read_trajectory(path: str | Path, steps: int) -> np.ndarray:
    """(steps, 3) float64 commanded motions from a .json / .npy file; refuses a wrong length,
    non-finite values, and anything but real numbers (a complex array would lose its imaginary part
    in the cast, strings and booleans would be read as numbers)."""
    path = Path(path)
    try:
        if path.suffix.lower() == ".npy":
            m = np.load(path, allow_pickle=False)
        else:
            d = json.loads(path.read_text())
            if not isinstance(d, dict) or "motion" not in d:
                raise ValueError('expected a JSON object {"motion": [[dx, dy, dtheta], ...]}')
            rows = d["motion"]
            if not isinstance(rows, list) or not all(
                    isinstance(r, list) and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in r)
                    for r in rows):
                raise ValueError('"motion" must be a list of [dx, dy, dtheta] lists of numbers')
            m = np.asarray(rows, dtype=np.float64)
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: trajectory file not found") from None
    except (OSError, ValueError, TypeError, OverflowError) as e:
        raise ValueError(f"{path}: unreadable trajectory ({e})") from None
    if not isinstance(m, np.ndarray) or m.dtype.kind not in "iuf":
        raise ValueError(f"{path}: trajectory of dtype {getattr(m, 'dtype', type(m).__name__)}, expected real "
                         "numbers (integer or float): a complex value would lose its imaginary part")
    m = np.asarray(m, dtype=np.float64)
    if m.shape != (steps, 3):
        raise ValueError(f"{path}: trajectory of shape {m.shape}, expected ({steps}, 3) for --steps {steps}")
    if not np.all(np.isfinite(m)):
        raise ValueError(f"{path}: trajectory holds NaN or inf")
    return m


def _yaw_quaternion(yaw: float) -> list[float]:
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def _write_occ3d(out: Path, scene_name: str, res: dict[str, Any], dt_us: int) -> None:
    """The forecast frames as an Occ3D-nuScenes release (annotations.json + gts/)."""
    infos: dict[str, Any] = {}
    pose = res["pose0"].copy()
    t0 = res["frames"][len(res["history"]) - 1].timestamp
    safe = safe_component(scene_name)
    tokens = [f"{safe}-forecast-{k:02d}" for k in range(len(res["pred"]))]
    for k, (tok, sem) in enumerate(zip(tokens, res["pred"])):
        pose = pose @ motion_to_matrix(*res["motion"][k])
        rel = f"gts/{safe}/{tok}/labels.npz"
        ones = np.ones_like(sem)
        atomic_save_npz(out / rel, semantics=sem, mask_lidar=ones, mask_camera=ones)
        infos[tok] = {"timestamp": int(t0 + (k + 1) * dt_us),
                      "ego_pose": {"translation": pose[:3, 3].tolist(),
                                   "rotation": _yaw_quaternion(yaw_of(pose))},
                      "gt_path": rel, "prev": tokens[k - 1] if k else "", "next": tokens[k + 1] if k + 1 < len(tokens) else "",
                      "camera_sensor": {}}
    atomic_write_json(out / "annotations.json", {"train_split": [], "val_split": [scene_name],
                                                 "scene_infos": {scene_name: infos}})


def cmd_forecast(args: argparse.Namespace) -> int:
    if args.steps < 1:
        raise ValueError(f"--steps must be >= 1, got {args.steps}")
    out = Path(args.out)
    motion = read_trajectory(args.trajectory, args.steps) if args.trajectory else None
    # the data the index points to is the user's: never the output, never inside or under it;
    # an earlier forecast folder is replaced whole at the end (written beside it, then renamed)
    check_output_folder(out, "forecast", inputs=(args.data, args.checkpoint, args.trajectory),
                        folders=input_folders(args.data), legacy=lambda p: holds_only(p, *FORECAST_LAYOUT))
    index = SceneIndex.load(args.data)
    sampling = {"temperature": args.temperature, "top_k": args.top_k, "top_p": args.top_p, "seed": args.seed}
    predictor = load_predictor(args.checkpoint, index.grid, device=args.device, sampling=sampling,
                               keep_exact=args.keep_exact)
    predictor.check_steps(args.steps, "--steps")
    clipped: list[dict[str, Any]] = []
    if motion is not None:  # the tokenizer would clamp an out-of-range command without a word
        motion, clipped = predictor.motion.check_commands(motion, str(args.trajectory), clip=args.clip_commands)
        for c in clipped:
            print(f"note: {args.trajectory}: step {c['step']} {c['component']} {c['commanded']:g} clipped to "
                  f"{c['clipped_to']:.3g} (--clip-commands)", file=sys.stderr)
    res = predictor.forecast_scene(index, args.scene, args.start, args.steps, motion)
    if "motion" not in res:
        raise ValueError(f"{args.checkpoint}: this world model has no pose token; occtens forecast writes "
                         "ego poses from the generated motion")
    frames = res["frames"]
    dt_us = int(np.median(np.diff([f.timestamp for f in frames]))) if len(frames) > 1 else 500_000
    poses = "predicted" if motion is None else "commanded (clipped)" if clipped else "commanded"
    with replace_folder(out, "forecast") as tmp:
        _write_occ3d(tmp, args.scene, res, dt_us)
        fc_path = save_forecast(tmp / "forecast.npz", res["pred"], gt=res["gt"], history=res["history"],
                                grid=index.grid, traj_pred=res["traj"], traj_gt=res["gt_traj"],
                                meta={"model": predictor.name, "scene": args.scene, "start": args.start,
                                      "dt": dt_us / 1e6, "poses": poses,
                                      **({"clipped_commands": clipped} if clipped else {})})
        fc = load_forecast(fc_path)
        save_png(tmp / "forecast.png", forecast_panel(fc, view="bev"))
        save_animation(tmp / "forecast.gif", forecast_frames(fc, view="bev"))
    print(f"forecast {args.steps} frames of {printable(args.scene)} from frame {args.start} into {out} "
          f"(annotations.json + gts/, forecast.npz, forecast.png, forecast.gif)")
    return 0
