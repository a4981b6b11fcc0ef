"""Occ3D-Waymo label folders -> SceneIndex (docs/architecture.md: Conventions, Data).

Labels: ``ROOT/<scene>/<frame>_04.npz`` (the 0.4 m release, e.g. ``voxel04/validation/000/012_04.npz``)
with keys ``voxel_label``, ``origin_voxel_state`` (lidar mask), ``final_voxel_state`` (camera mask),
``infov``; decoded by :func:`occtens.data.labels.load_labels` with ``label_format="waymo"`` (raw free
23 -> the grid's free index 15). Frames are ordered by their numeric frame name.

The label files carry no poses, so a **pose source** is required, one of:

1. ``infos=PATH``: a Waymo info pickle in the mmdet3d / Occ3D-Waymo style (read through the
   restricted unpickler): a list of frame dicts, or a dict holding one under ``infos`` or
   ``data_list``. Each frame needs ``pose`` ((4, 4) vehicle -> global; ``ego2global`` in the
   mmdet3d v2 infos under ``data_list``), ``timestamp``
   (microseconds) and its sample index, ``sample_idx`` or ``image['image_idx']``, an integer
   ``P SSS FFF`` (split prefix, scene number, frame number, as mmdet3d writes it). The scene folder
   is the scene number zero-padded to 3 digits, the frame file ``<FFF>_04.npz``.
2. otherwise a per-scene file ``ROOT/<scene>/poses.json`` (the project's own, simple format)::

       {"format": "occtens-waymo-poses", "version": 1,
        "frames": {"<frame name>": {"timestamp": int microseconds, "ego2global": [[4 x 4]]}}}

   where ``<frame name>`` is the label file name without the suffix (``012`` for ``012_04.npz``).

A label file without a pose is a problem (reported, or raised); poses of frames without a label
file are fine (counted in the index's ``source``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from occtens.data.index import Frame, Scene, SceneIndex, parse_timestamp
from occtens.data.readers.common import finish_index
from occtens.data.safe_pickle import load_pickle
from occtens.grid import OCC3D_WAYMO, GridSpec
from occtens.io import read_json

__all__ = ["read_waymo", "WaymoError", "POSES_FORMAT"]

POSES_FORMAT = "occtens-waymo-poses"


class WaymoError(ValueError):
    """A Waymo layout or pose source that cannot be read (message names the file)."""


def _split_from_root(root: Path) -> str:
    name = root.name.lower()
    if name.startswith("train"):
        return "train"
    if name.startswith("val"):
        return "val"
    if name.startswith("test"):
        return "test"
    return "all"


def _frame_key(name: str) -> tuple[int, str]:
    try:
        return (int(name), name)
    except ValueError:
        return (1 << 62, name)


def _poses_from_infos(path: Path) -> dict[tuple[str, str], tuple[int, np.ndarray]]:
    data = load_pickle(path)
    if isinstance(data, dict):
        data = data.get("infos", data.get("data_list"))
    if not isinstance(data, (list, tuple)):
        raise WaymoError(f"{path}: expected a list of frame dicts (or a dict with 'infos'/'data_list')")
    out: dict[tuple[str, str], tuple[int, np.ndarray]] = {}
    for i, info in enumerate(data):
        try:
            if "sample_idx" in info:
                sidx = int(info["sample_idx"])
            else:
                sidx = int(info["image"]["image_idx"])
            scene, frame = f"{(sidx // 1000) % 1000:03d}", f"{sidx % 1000:03d}"
            # mmdet3d < 1.1 writes the vehicle pose as "pose"; its v2 infos ("data_list") as "ego2global"
            pose = np.asarray(info["pose"] if "pose" in info else info["ego2global"], dtype=np.float64)
            ts = parse_timestamp(info["timestamp"])
        except (KeyError, TypeError, ValueError) as e:
            raise WaymoError(f"{path}: entry {i}: needs sample_idx (or image.image_idx), pose (or ego2global), "
                             f"timestamp ({type(e).__name__}: {e})") from None
        if pose.shape != (4, 4):
            raise WaymoError(f"{path}: entry {i}: pose has shape {pose.shape}, expected (4, 4)")
        out[(scene, frame)] = (ts, pose)
    return out


def _poses_from_json(path: Path) -> dict[str, tuple[int, np.ndarray]]:
    d = read_json(path, "poses file", WaymoError)
    if not isinstance(d, dict) or d.get("format") != POSES_FORMAT:
        raise WaymoError(f"{path}: not an {POSES_FORMAT} file")
    out: dict[str, tuple[int, np.ndarray]] = {}
    try:
        for name, fr in d["frames"].items():
            pose = np.asarray(fr["ego2global"], dtype=np.float64)
            if pose.shape != (4, 4):
                raise WaymoError(f"{path}: frame {name}: ego2global has shape {pose.shape}, expected (4, 4)")
            out[str(name)] = (parse_timestamp(fr["timestamp"]), pose)
    except WaymoError:
        raise
    except (KeyError, TypeError, AttributeError, ValueError) as e:
        raise WaymoError(f"{path}: malformed poses entry ({type(e).__name__}: {e})") from None
    return out


def read_waymo(
    root: str | Path,
    infos: str | Path | None = None,
    split: str | None = None,
    suffix: str = "_04.npz",
    grid: GridSpec = OCC3D_WAYMO,
    problems: list[str] | None = None,
) -> SceneIndex:
    """Index ``ROOT/<scene>/<frame><suffix>`` label files with poses from ``infos`` or per-scene poses.json."""
    root = Path(root).resolve()
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: Waymo label folder not found")
    split = split or _split_from_root(root)
    info_poses = _poses_from_infos(Path(infos)) if infos is not None else None
    collected: list[str] = []
    scenes: list[Scene] = []
    unlabelled = 0
    for scene_dir in sorted(p for p in root.iterdir() if p.is_dir()):
        files = sorted(scene_dir.glob(f"*{suffix}"), key=lambda p: _frame_key(p.name[: -len(suffix)]))
        if not files:
            continue
        scene = scene_dir.name
        if info_poses is None:
            pj = scene_dir / "poses.json"
            if not pj.is_file():
                collected.append(f"{pj}: no pose source for scene {scene} (give --infos or write poses.json)")
                continue
            scene_poses: dict[str, tuple[int, np.ndarray]] = _poses_from_json(pj)
        else:
            scene_poses = {fr: v for (sc, fr), v in info_poses.items() if sc == scene}
        frames: list[Frame] = []
        for f in files:
            name = f.name[: -len(suffix)]
            if name not in scene_poses:
                collected.append(f"{f}: no pose for frame {name} of scene {scene}")
                continue
            ts, pose = scene_poses[name]
            frames.append(Frame(token=f"{scene}/{name}", timestamp=ts, label_path=f"{scene}/{f.name}", ego2global=pose))
        have = {f.name[: -len(suffix)] for f in files}
        unlabelled += len(set(scene_poses) - have)  # poses may cover more frames than the labels: fine
        for i in range(1, len(frames)):
            a, b = frames[i - 1], frames[i]
            if b.timestamp == a.timestamp:
                collected.append(f"{scene_dir}: duplicated timestamp {b.timestamp} (frames {a.token}, {b.token})")
            elif b.timestamp < a.timestamp:
                collected.append(f"{scene_dir}: frame {b.token} has an earlier timestamp than {a.token} (broken time order)")
        if frames:
            scenes.append(Scene(name=scene, frames=frames))
    if not scenes and not collected:
        collected.append(f"{root}: no label files matching */*{suffix}")
    idx = SceneIndex(
        grid=grid,
        label_format="waymo",
        root=str(root),
        scenes=scenes,
        splits={split: [s.name for s in scenes]},
        source={"reader": "waymo", "infos": None if infos is None else str(Path(infos).resolve()), "suffix": suffix,
                "posed_frames_without_labels": unlabelled},
    )
    return finish_index(idx, collected, problems, WaymoError, str(root))
