"""Occ3D-nuScenes release layout -> SceneIndex (contract 1, docs/architecture.md: Data).

Layout::

    ROOT/annotations.json   {"train_split": [...], "val_split": [...],
                             "scene_infos": {scene: {token: {"timestamp", "ego_pose": {"translation",
                             "rotation" (w, x, y, z)}, "gt_path", "prev", "next", ...}}}}
    ROOT/gts/<scene>/<token>/labels.npz
    ROOT/agents.json        optional: {"format": "occtens-agents", "version": 1, "frame": "global",
                             "scenes": {scene: {token: [{"label", "center", "size", "yaw"}]}}}

Frame order comes from the **timestamps** (the listing order of ``scene_infos``, which the
release keeps in time order); ``prev``/``next`` are ignored because the release README documents
them swapped. A listing whose timestamps go backwards or repeat is reported, never silently
reordered, because it means the file is not what it claims to be. ``gt_path`` (when present) is
the label path relative to ROOT (a leading ``./`` dropped; when it carries a prefix such as
``./data/occ3d/gts/...`` that does not exist under ROOT, it is cut at ``gts/``); otherwise
``gts/<scene>/<token>/labels.npz``.

``read_occ3d(..., problems=list)`` collects problems instead of raising (used by ``check-data``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any


from occtens.data.index import AgentBox, Frame, Scene, SceneIndex, parse_timestamp
from occtens.data.poses import pose_matrix
from occtens.data.readers.common import finish_index, time_order_problems
from occtens.grid import OCC3D_NUSCENES, GridSpec
from occtens.io import read_json

__all__ = ["read_occ3d", "read_agents_file", "Occ3DError"]

AGENTS_FORMAT = "occtens-agents"


class Occ3DError(ValueError):
    """An Occ3D annotations or agents file that breaks the layout (message names the file)."""


def _read_json(path: Path, what: str) -> Any:
    return read_json(path, f"JSON {what}", Occ3DError, missing=FileNotFoundError, missing_msg=f"{what} not found")


def read_agents_file(path: str | Path, grid: GridSpec = OCC3D_NUSCENES) -> dict[str, dict[str, list[AgentBox]]]:
    """``agents.json`` -> {scene: {token: [AgentBox (global frame)]}}."""
    path = Path(path)
    d = _read_json(path, "agents file")
    if not isinstance(d, dict) or d.get("format") != AGENTS_FORMAT:
        raise Occ3DError(f"{path}: not an occtens agents file (format != {AGENTS_FORMAT!r})")
    if d.get("version") != 1:
        raise Occ3DError(f"{path}: agents file version {d.get('version')!r}, this code reads 1")
    if d.get("frame", "global") != "global":
        raise Occ3DError(f"{path}: agents must be in the global frame, file says {d.get('frame')!r}")
    out: dict[str, dict[str, list[AgentBox]]] = {}
    try:
        for scene, frames in d["scenes"].items():
            out[str(scene)] = {}
            for token, boxes in frames.items():
                parsed = [AgentBox.from_dict(b) for b in boxes]
                for b in parsed:
                    if not 0 <= b.label < grid.num_classes:
                        raise Occ3DError(f"{path}: scene {scene} token {token}: agent label {b.label} out of range")
                out[str(scene)][str(token)] = parsed
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        if isinstance(e, Occ3DError):
            raise
        raise Occ3DError(f"{path}: malformed agents entry ({type(e).__name__}: {e})") from None
    return out


def _norm_path(p: str) -> str:
    s = str(p).replace("\\", "/")
    while s.startswith("./"):
        s = s[2:]
    return s


def _gt_path(root: Path, gt_path: str | None, scene: str, token: str, strip: bool) -> str:
    if not gt_path:
        return f"gts/{scene}/{token}/labels.npz"
    s = _norm_path(gt_path)
    if strip and "gts/" in s:
        s = s[s.index("gts/") :]
    return s


def _agents_source(root: Path, agents: str | Path | None, grid: GridSpec) -> tuple[Path | None, dict | None]:
    """The agents file to use (the given one, else ``ROOT/agents.json`` when it exists) and its boxes."""
    agents_path: Path | None = Path(agents) if agents is not None else None
    if agents_path is None and (root / "agents.json").is_file():
        agents_path = root / "agents.json"
    agent_map = read_agents_file(agents_path, grid) if agents_path is not None else None
    return agents_path, agent_map


def _strip_gt_prefix(root: Path, scene_infos: dict[str, Any]) -> bool:
    """Whether ``gt_path`` values are cut at ``gts/``: decided once, from the first one.

    Some copies of the release store ``gt_path`` with a prefix (``./data/occ3d/gts/...``) that
    does not exist under ROOT (see :func:`_gt_path`).
    """
    first = next((i.get("gt_path") for fs in scene_infos.values() if isinstance(fs, dict)
                  for i in fs.values() if isinstance(i, dict) and i.get("gt_path")), None)
    if not first:
        return False
    norm = _norm_path(first)
    return not (root / norm).exists() and "gts/" in norm and not norm.startswith("gts/")


def _scene_frames(
    root: Path, ann_path: Path, scene_name: str, infos: dict[str, Any], strip: bool,
    agent_map: dict[str, dict[str, list[AgentBox]]] | None, collected: list[str],
) -> list[Frame]:
    """One scene's ``scene_infos`` entries -> Frames; a bad entry is reported in ``collected`` and skipped."""
    frames: list[Frame] = []
    for token, info in infos.items():
        try:
            ts = parse_timestamp(info["timestamp"])
            ep = info["ego_pose"]
            T = pose_matrix(ep["translation"], ep["rotation"])
        except (KeyError, TypeError, ValueError) as e:
            collected.append(f"{ann_path}: scene {scene_name} token {token}: bad frame entry ({type(e).__name__}: {e})")
            continue
        gt_path = _gt_path(root, info.get("gt_path"), scene_name, token, strip)
        boxes = None
        if agent_map is not None:
            boxes = agent_map.get(scene_name, {}).get(token)
        frames.append(Frame(token=str(token), timestamp=ts, label_path=str(gt_path), ego2global=T, agents=boxes))
    return frames


def _splits(ann: dict[str, Any], known: set[str], ann_path: Path, collected: list[str]) -> dict[str, list[str]]:
    """The ``*_split`` lists, keeping only scenes that ``scene_infos`` has (the others are reported)."""
    splits: dict[str, list[str]] = {}
    for key, split in (("train_split", "train"), ("val_split", "val"), ("test_split", "test")):
        if key in ann:
            members = [str(s) for s in ann[key]]
            missing = [m for m in members if m not in known]
            if missing:
                collected.append(f"{ann_path}: {key} names {len(missing)} scene(s) not in scene_infos: {missing[:5]}")
            splits[split] = [m for m in members if m in known]
    return splits


def read_occ3d(
    root: str | Path,
    annotations: str | Path = "annotations.json",
    agents: str | Path | None = None,
    grid: GridSpec = OCC3D_NUSCENES,
    problems: list[str] | None = None,
) -> SceneIndex:
    """Read an Occ3D-nuScenes release (or the synthetic world's copy of its layout).

    ``annotations`` is relative to ``root`` unless absolute. ``agents``: an agents file; ``None``
    uses ``ROOT/agents.json`` when it exists (frames without an entry there get ``agents=None``).
    ``problems``: when a list is given, layout problems (time order, duplicated timestamps, bad
    entries) are appended to it and the (unvalidated) index is returned instead of raising.
    """
    root = Path(root).resolve()
    ann_path = Path(annotations)
    if not ann_path.is_absolute():
        ann_path = root / ann_path
    ann = _read_json(ann_path, "Occ3D annotations file")
    collected: list[str] = []
    if not isinstance(ann, dict) or not isinstance(ann.get("scene_infos"), dict):
        raise Occ3DError(f"{ann_path}: no 'scene_infos' mapping; not an Occ3D annotations.json")
    agents_path, agent_map = _agents_source(root, agents, grid)
    strip = _strip_gt_prefix(root, ann["scene_infos"])

    scenes: list[Scene] = []
    for scene_name, infos in ann["scene_infos"].items():
        if not isinstance(infos, dict):
            collected.append(f"{ann_path}: scene {scene_name}: scene_infos entry is not a mapping")
            continue
        frames = _scene_frames(root, ann_path, scene_name, infos, strip, agent_map, collected)
        collected.extend(time_order_problems(frames, f"{ann_path}: scene {scene_name}", "is listed after"))
        scenes.append(Scene(name=str(scene_name), frames=frames))
    splits = _splits(ann, {s.name for s in scenes}, ann_path, collected)

    idx = SceneIndex(
        grid=grid,
        label_format="occ3d",
        root=str(root),
        scenes=scenes,
        splits=splits,
        source={
            "reader": "occ3d",
            "annotations": str(ann_path),
            "agents": None if agents_path is None else str(agents_path),
        },
    )
    return finish_index(idx, collected, problems, Occ3DError, str(ann_path))
