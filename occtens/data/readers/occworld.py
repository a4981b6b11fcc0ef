"""OccWorld / VAD nuScenes info pickles -> SceneIndex (docs/architecture.md: Data).

Two variants, both read through :mod:`occtens.data.safe_pickle` (numpy + builtins only):

- **dict** (``nuscenes_infos_{train,val}_temporal_v3_scene.pkl``): ``infos`` maps scene name ->
  time-ordered list of frame dicts;
- **flat list** (e.g. the fixture ``nuscenes_mini_infos_val.pkl``): ``infos`` is one list of frame
  dicts, grouped here by ``scene_token`` (order of first appearance, frames in list order). The
  scene name comes from ``occ_path`` (``./data/nuscenes/gts/scene-0103/<token>`` -> ``scene-0103``),
  else ``scene_name``, else the ``scene_token``.

Per frame: ``token``, ``timestamp`` (microseconds), ``ego2global`` from ``ego2global_translation`` /
``ego2global_rotation`` (w, x, y, z), and the label path ``<occ_path>/labels.npz`` relative to
``data_root`` (``occ_path`` normalised: leading ``./`` dropped, backslashes -> ``/``). When
``data_root`` holds a ``gts/`` folder but not the ``occ_path`` prefix (``./data/nuscenes/``), the
label path is taken from ``gts/`` on (so ``--data-root`` may be either the project folder that
``occ_path`` is relative to or the Occ3D folder itself). Without ``occ_path`` it is
``gts/<scene>/<token>/labels.npz``.

Agent boxes (``gt_boxes`` + ``gt_names``), convention found on the real fixture:

- ``gt_boxes`` (N, 7+) are in the **lidar frame** of the sample: ``(x, y, z, w, l, h, theta)`` with
  ``(x, y, z)`` the box centre, ``w`` the width, ``l`` the length (a car reads w=2.0, l=4.7) and
  ``theta`` the mmdet3d-v0.x lidar angle, i.e. the heading in the lidar frame is
  ``yaw_lidar = -theta - pi/2``. Evidence: ``gt_agent_lcf_feat[:, 2]`` equals ``-theta - pi/2``
  exactly, and for moving vehicles (speed > 3 m/s) the heading of ``gt_velocity`` matches
  ``-theta - pi/2`` (median 0.018 rad) but not ``theta`` (median 1.6 rad).
- The box is moved to the global frame with ``ego2global @ lidar2ego`` (the heading vector is
  rotated, so the sensor's small tilt is handled), and ``size`` becomes (length, width, height).
- ``gt_names`` map to Occ3D class ids (car 4, truck 10, bus 3, trailer 9, construction_vehicle 5,
  pedestrian 7, motorcycle 6, bicycle 2, traffic_cone 8, barrier 1); other names (e.g.
  ``static_object.bicycle_rack``) are dropped and counted in the index's ``source``. All boxes are
  kept regardless of ``valid_flag`` (the collision metric wants every agent).
"""

from __future__ import annotations

import math
import re
from collections import Counter
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np

from occtens.data.index import AgentBox, Frame, Scene, SceneIndex, parse_timestamp
from occtens.data.poses import pose_matrix
from occtens.data.readers.common import finish_index, time_order_problems
from occtens.data.safe_pickle import load_pickle
from occtens.grid import OCC3D_NUSCENES, GridSpec

__all__ = ["read_occworld_pkl", "NUSCENES_NAME_TO_OCC3D", "boxes_lidar_to_global", "split_from_filename", "OccWorldError"]

NUSCENES_NAME_TO_OCC3D: dict[str, int] = {
    "car": 4,
    "truck": 10,
    "bus": 3,
    "trailer": 9,
    "construction_vehicle": 5,
    "pedestrian": 7,
    "motorcycle": 6,
    "bicycle": 2,
    "traffic_cone": 8,
    "barrier": 1,
}


class OccWorldError(ValueError):
    """An info pickle whose content does not fit the OccWorld/VAD layout (message names the file)."""


def split_from_filename(path: str | Path) -> str:
    """'nuscenes_mini_infos_val.pkl' -> 'val'; 'nuscenes_infos_train_temporal_v3_scene.pkl' -> 'train'."""
    words = re.split(r"[_\-.]+", Path(path).stem.lower())
    for w in ("train", "val", "test"):
        if w in words:
            return w
    raise OccWorldError(f"{path}: cannot tell the split from the file name; pass --split NAME")


def boxes_lidar_to_global(gt_boxes_N7: np.ndarray, lidar2global: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """VAD ``gt_boxes`` (lidar frame, (x, y, z, w, l, h, theta)) -> global (centres (N,3), sizes lwh (N,3), yaw (N,))."""
    b = np.asarray(gt_boxes_N7, dtype=np.float64)
    if b.size == 0:
        b = b.reshape(0, 7)
    if b.ndim != 2 or b.shape[1] < 7:
        raise ValueError(f"gt_boxes must have >= 7 columns, got {b.shape}")
    R, t = lidar2global[:3, :3], lidar2global[:3, 3]
    centers = b[:, :3] @ R.T + t
    yaw_lidar = -b[:, 6] - math.pi / 2
    head = np.stack([np.cos(yaw_lidar), np.sin(yaw_lidar), np.zeros_like(yaw_lidar)], axis=1) @ R.T
    yaw = np.arctan2(head[:, 1], head[:, 0])
    sizes = np.stack([b[:, 4], b[:, 3], b[:, 5]], axis=1)  # (l, w, h)
    return centers, sizes, yaw


def _norm_occ_path(p: str) -> str:
    s = str(p).replace("\\", "/")
    while s.startswith("./"):
        s = s[2:]
    return s.rstrip("/")


def _scene_name(frame: dict[str, Any]) -> str:
    occ = frame.get("occ_path")
    if occ:
        parts = PurePosixPath(_norm_occ_path(occ)).parts
        if len(parts) >= 2:
            return parts[-2]
    if frame.get("scene_name"):
        return str(frame["scene_name"])
    if frame.get("scene_token"):
        return str(frame["scene_token"])
    raise KeyError("frame has neither occ_path, scene_name nor scene_token")


def _group_frames(infos: Any, where: str) -> tuple[str, dict[str, list[dict[str, Any]]]]:
    """``infos`` of either pickle variant -> (variant name, scene name -> frame dicts in order).

    The dict variant is already grouped by scene; the flat list is grouped here by
    ``scene_token`` (scene order of first appearance), named as :func:`_scene_name` says.
    """
    groups: dict[str, list[dict[str, Any]]] = {}
    if isinstance(infos, dict):
        for name, frames in infos.items():
            if not isinstance(frames, (list, tuple)):
                raise OccWorldError(f"{where}: infos[{name!r}] is not a list of frame dicts")
            groups[str(name)] = list(frames)
        return "dict", groups
    if isinstance(infos, (list, tuple)):
        by_token: dict[str, str] = {}
        for i, f in enumerate(infos):
            if not isinstance(f, dict):
                raise OccWorldError(f"{where}: infos[{i}] is not a frame dict")
            key = str(f.get("scene_token") or f.get("scene_name") or "")
            try:
                name = by_token.setdefault(key, _scene_name(f)) if key else _scene_name(f)
            except KeyError as e:
                raise OccWorldError(f"{where}: infos[{i}]: {e.args[0]}") from None
            groups.setdefault(name, []).append(f)
        return "list", groups
    raise OccWorldError(f"{where}: 'infos' is a {type(infos).__name__}, expected a dict or a list")


def _strip_to_gts(groups: dict[str, list[dict[str, Any]]], data_root: Path) -> bool:
    """Whether label paths are cut at ``gts/``: decided once, from the first ``occ_path``.

    True when that path does not exist under ``data_root`` but a ``gts/`` folder does, i.e.
    ``data_root`` is the Occ3D folder rather than the project folder (module docstring).
    """
    first_occ = next((f.get("occ_path") for fs in groups.values() for f in fs if f.get("occ_path")), None)
    if first_occ:
        occ = _norm_occ_path(first_occ)
        if not (data_root / occ).exists() and (data_root / "gts").is_dir() and "gts/" in occ:
            return True
    return False


def _label_path(f: dict[str, Any], scene: str, token: str, strip_to_gts: bool) -> str:
    """A frame's ``labels.npz`` path relative to ``data_root`` (from ``occ_path`` when it has one)."""
    if f.get("occ_path"):
        occ = _norm_occ_path(f["occ_path"])
        if strip_to_gts and "gts/" in occ:
            occ = occ[occ.index("gts/") :]
        return f"{occ}/labels.npz"
    return f"gts/{scene}/{token}/labels.npz"


def _frame_agents(f: dict[str, Any], ego2global: np.ndarray, dropped: Counter[str]) -> list[AgentBox]:
    """A frame's boxes of known classes in the global frame; other names are counted in ``dropped``."""
    L = pose_matrix(f["lidar2ego_translation"], f["lidar2ego_rotation"])
    names = [str(n) for n in np.asarray(f["gt_names"]).reshape(-1)]
    gb = np.asarray(f["gt_boxes"], dtype=np.float64).reshape(len(names), -1)
    keep = [k for k, n in enumerate(names) if n in NUSCENES_NAME_TO_OCC3D]
    dropped.update(n for n in names if n not in NUSCENES_NAME_TO_OCC3D)
    agents: list[AgentBox] = []
    if keep:
        c, s, y = boxes_lidar_to_global(gb[keep], ego2global @ L)
        for j, k in enumerate(keep):
            agents.append(
                AgentBox(
                    label=NUSCENES_NAME_TO_OCC3D[names[k]],
                    center=tuple(float(v) for v in c[j]),  # type: ignore[arg-type]
                    size=tuple(float(v) for v in s[j]),  # type: ignore[arg-type]
                    yaw=float(y[j]),
                )
            )
    return agents


def _scene_frames(
    name: str, frames_in: list[dict[str, Any]], where: str, strip_to_gts: bool, with_agents: bool,
    dropped: Counter[str], collected: list[str],
) -> list[Frame]:
    """One scene's frame dicts -> Frames; a bad entry is reported in ``collected`` and skipped."""
    frames: list[Frame] = []
    for i, f in enumerate(frames_in):
        token = str(f.get("token", f"#{i}"))
        try:
            ts = parse_timestamp(f["timestamp"])
            E = pose_matrix(f["ego2global_translation"], f["ego2global_rotation"])
            label_path = _label_path(f, name, token, strip_to_gts)
            agents = None
            if with_agents and "gt_boxes" in f and "gt_names" in f:
                agents = _frame_agents(f, E, dropped)
        except (KeyError, TypeError, ValueError) as e:
            collected.append(f"{where}: scene {name} frame {i} ({token}): bad frame entry ({type(e).__name__}: {e})")
            continue
        frames.append(Frame(token=token, timestamp=ts, label_path=label_path, ego2global=E, agents=agents))
    return frames


def read_occworld_pkl(
    pkl: str | Path,
    data_root: str | Path,
    split: str | None = None,
    grid: GridSpec = OCC3D_NUSCENES,
    with_agents: bool = True,
    problems: list[str] | None = None,
) -> SceneIndex:
    """Convert an OccWorld/VAD info pickle to a SceneIndex whose label paths are relative to ``data_root``.

    ``split``: the split name the scenes go to (default: from the file name). ``problems``: collect
    problems (time order, bad frames) instead of raising.
    """
    pkl = Path(pkl)
    where = str(pkl)
    data = load_pickle(pkl)
    if not isinstance(data, dict) or "infos" not in data:
        raise OccWorldError(f"{where}: expected a dict with an 'infos' entry (OccWorld/VAD info pickle)")
    split = split or split_from_filename(pkl)
    variant, groups = _group_frames(data["infos"], where)

    data_root = Path(data_root).resolve()
    collected: list[str] = []
    dropped: Counter[str] = Counter()
    strip_to_gts = _strip_to_gts(groups, data_root)

    scenes: list[Scene] = []
    for name, frames_in in groups.items():
        frames = _scene_frames(name, frames_in, where, strip_to_gts, with_agents, dropped, collected)
        collected.extend(time_order_problems(frames, f"{where}: scene {name}", "comes after"))
        scenes.append(Scene(name=name, frames=frames))

    idx = SceneIndex(
        grid=grid,
        label_format="occ3d",
        root=str(data_root),
        scenes=scenes,
        splits={split: [s.name for s in scenes]},
        source={
            "reader": "occworld-pkl",
            "pkl": str(pkl.resolve()),
            "variant": variant,
            "split": split,
            "label_paths": "from gts/" if strip_to_gts else "occ_path",
            "dropped_box_names": dict(dropped),
        },
    )
    return finish_index(idx, collected, problems, OccWorldError, where)
