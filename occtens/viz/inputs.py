"""What ``occtens render`` can draw, and :func:`render_path`, the Python API behind it.

Inputs (decided by what ``path`` is):

* a label file ``labels.npz`` (Occ3D keys, or Occ3D-Waymo keys) -> one frame;
* a forecast file (contract 6, an npz with ``pred``) -> a GT-vs-prediction panel or animation;
* a scene index JSON (``occtens index`` output) with ``scene`` -> that scene's frames;
* an Occ3D scene folder ``gts/<scene>/`` (frames ordered by ``ROOT/annotations.json`` when it is
  there, by folder name otherwise) or one frame folder ``gts/<scene>/<token>/``.

The output type follows the suffix of ``out``: ``.png`` (one frame, or a forecast panel),
``.gif`` / ``.mp4`` (a sequence).
"""

from __future__ import annotations

import json
import sys
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from occtens.data.forecast_file import is_forecast_file, load_forecast
from occtens.data.index import SceneIndex
from occtens.data.labels import load_labels
from occtens.grid import OCC3D_NUSCENES, OCC3D_WAYMO, GridSpec
from occtens.viz.animate import save_animation, save_png
from occtens.viz.panels import classes_present, compose_grid, forecast_frames, forecast_panel, render_view
from occtens.viz.render import IsoCamera

__all__ = ["FrameItem", "OUTPUT_SUFFIXES", "MASKS", "load_label_file", "frames_from_index", "frames_from_folder",
           "parse_frames", "render_path"]

OUTPUT_SUFFIXES = (".png", ".gif", ".mp4")
MASKS = ("none", "camera", "lidar")


@dataclass
class FrameItem:
    """One frame to draw: labels, optional visibility masks and a caption."""

    semantics: np.ndarray  # (X, Y, Z) uint8
    mask_camera: np.ndarray | None
    mask_lidar: np.ndarray | None
    title: str


def _npz_keys(path: Path) -> list[str]:
    try:
        with zipfile.ZipFile(path) as z:
            return [n[:-4] if n.endswith(".npy") else n for n in z.namelist()]
    except (zipfile.BadZipFile, OSError) as e:
        raise ValueError(f"{path}: not a readable npz file ({type(e).__name__}: {e})") from None


def _load_labels(path: Path, label_format: str, grid: GridSpec):
    """Decode through the data layer's reader (contract 2): one decoder, one set of errors."""
    return load_labels(path, label_format, grid)


def load_label_file(path: str | Path, label_format: str | None = None, grid: GridSpec | None = None) -> FrameItem:
    """Read one label npz; the format (Occ3D or Waymo keys) is detected when not given."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: label file not found")
    if label_format is None:
        keys = _npz_keys(path)
        if "semantics" in keys:
            label_format, grid = "occ3d", grid or OCC3D_NUSCENES
        elif "voxel_label" in keys:
            label_format, grid = "waymo", grid or OCC3D_WAYMO
        else:
            raise ValueError(
                f"{path}: neither an Occ3D label file (key 'semantics'), an Occ3D-Waymo one ('voxel_label') "
                f"nor a forecast file ('pred'); keys: {sorted(keys)}"
            )
    lf = _load_labels(path, label_format, grid or OCC3D_NUSCENES)
    return FrameItem(lf.semantics, lf.mask_camera, lf.mask_lidar, path.parent.name if path.name == "labels.npz" else path.name)


def parse_frames(spec: str | None, n: int, where: str) -> range:
    """``A:B`` (Python slice, either side optional) or ``A`` (one frame) -> frame indices."""
    if spec is None:
        return range(n)
    try:
        if ":" in spec:
            a, b = spec.split(":", 1)
            sl = slice(int(a) if a.strip() else None, int(b) if b.strip() else None)
        else:
            i = int(spec)
            sl = slice(i, i + 1 if i != -1 else None)
    except ValueError:
        raise ValueError(f"--frames {spec!r}: expected A:B, A: , :B or A (integers)") from None
    r = range(n)[sl]
    if len(r) == 0:
        raise ValueError(f"{where}: --frames {spec} selects no frame (the scene has {n} frames)")
    return r


def frames_from_index(index_path: str | Path, scene: str | None, frames: str | None) -> tuple[list[FrameItem], GridSpec]:
    """Frames of one scene of a scene index (``scene`` may be omitted when there is one)."""

    index_path = Path(index_path)
    idx = SceneIndex.load(index_path)
    if scene is None:
        if len(idx.scenes) != 1:
            names = [s.name for s in idx.scenes[:8]]
            raise ValueError(f"{index_path}: holds {len(idx.scenes)} scenes; pick one with --scene (e.g. {names})")
        sc = idx.scenes[0]
    else:
        try:
            sc = idx.scene(scene)
        except KeyError:
            names = [s.name for s in idx.scenes[:8]]
            raise ValueError(f"{index_path}: no scene {scene!r} (scenes include {names})") from None
    out = []
    for i in parse_frames(frames, len(sc.frames), f"{index_path} scene {sc.name}"):
        f = sc.frames[i]
        lf = _load_labels(idx.label_file(f), idx.label_format, idx.grid)
        out.append(FrameItem(lf.semantics, lf.mask_camera, lf.mask_lidar, f"{sc.name}  frame {i}/{len(sc.frames)}"))
    return out, idx.grid


def _folder_order(folder: Path, tokens: list[str]) -> list[str]:
    """Time order of a scene folder's tokens from ``ROOT/annotations.json`` when available."""
    ann = folder.parent.parent / "annotations.json"
    if ann.is_file():
        try:
            infos = json.loads(ann.read_text())["scene_infos"][folder.name]
            ordered = sorted(infos, key=lambda t: int(infos[t]["timestamp"]))
            known = [t for t in ordered if t in set(tokens)]
            if len(known) == len(tokens):
                return known
        except (OSError, ValueError, KeyError, TypeError):
            pass
    print(f"occtens render: note: no usable {ann}; frames of {folder} in folder-name order", file=sys.stderr)
    return sorted(tokens)


def frames_from_folder(folder: str | Path, frames: str | None) -> tuple[list[FrameItem], GridSpec]:
    """An Occ3D scene folder ``gts/<scene>/`` (or a single ``<token>/`` folder)."""
    folder = Path(folder)
    if (folder / "labels.npz").is_file():
        item = load_label_file(folder / "labels.npz", "occ3d", OCC3D_NUSCENES)
        return [item], OCC3D_NUSCENES
    tokens = [p.name for p in folder.iterdir() if (p / "labels.npz").is_file()] if folder.is_dir() else []
    if not tokens:
        raise ValueError(f"{folder}: not an Occ3D scene folder (no <token>/labels.npz inside)")
    order = _folder_order(folder, tokens)
    out = []
    for i in parse_frames(frames, len(order), str(folder)):
        it = load_label_file(folder / order[i] / "labels.npz", "occ3d", OCC3D_NUSCENES)
        it.title = f"{folder.name}  frame {i}/{len(order)}"
        out.append(it)
    return out, OCC3D_NUSCENES


def _mask_of(item: FrameItem, mask: str, where: str) -> np.ndarray | None:
    if mask == "none":
        return None
    m = item.mask_camera if mask == "camera" else item.mask_lidar
    if m is None:
        raise ValueError(f"{where}: --mask {mask}: the labels carry no {mask} mask")
    return m


def render_path(
    path: str | Path,
    out: str | Path,
    view: str | None = None,
    scene: str | None = None,
    frames: str | None = None,
    fps: float = 2.0,
    mask: str = "none",
    camera: IsoCamera | None = None,
) -> Path:
    """Render ``path`` (frame, forecast, scene index + scene, or scene folder) to ``out``."""
    path, out = Path(path), Path(out)
    suffix = out.suffix.lower()
    if suffix not in OUTPUT_SUFFIXES:
        raise ValueError(f"{out}: output suffix must be one of {OUTPUT_SUFFIXES}, got {suffix or 'none'!r}")
    if mask not in MASKS:
        raise ValueError(f"mask must be one of {MASKS}, got {mask!r}")
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file or folder")

    if scene is not None and not (path.is_file() and path.suffix.lower() == ".json"):
        raise ValueError(f"{path}: --scene applies to a scene index .json only")
    if path.is_file() and path.suffix.lower() == ".npz" and is_forecast_file(path):
        if frames is not None or mask != "none":
            raise ValueError(f"{path}: a forecast file takes neither --frames nor --mask")
        fc = load_forecast(path)
        v = view or "bev"
        if suffix == ".png":
            return save_png(out, forecast_panel(fc, view=v))
        return save_animation(out, forecast_frames(fc, view=v), fps)

    if path.is_dir():
        items, grid = frames_from_folder(path, frames)
    elif path.suffix.lower() == ".json":
        items, grid = frames_from_index(path, scene, frames)
    elif path.suffix.lower() == ".npz":
        item = load_label_file(path)
        grid = OCC3D_WAYMO if "voxel_label" in _npz_keys(path) else OCC3D_NUSCENES
        items = [item]
    else:
        raise ValueError(f"{path}: expected a labels/forecast .npz, a scene index .json or an Occ3D scene folder")

    v = view or "both"
    cam = camera or IsoCamera()
    if suffix == ".png" and len(items) != 1:
        raise ValueError(
            f"{out}: {len(items)} frames selected but a .png holds one; use .gif/.mp4 or pick one with --frames A"
        )
    present = classes_present([it.semantics for it in items], grid)
    images = []
    for it in items:
        im = render_view(it.semantics, grid, v, camera=cam, mask_XYZ=_mask_of(it, mask, str(path)))
        header = it.title + (f"  (mask: {mask})" if mask != "none" else "")
        images.append(compose_grid([[im]], header=header, legend=grid, legend_classes=present))
    if suffix == ".png":
        return save_png(out, images[0])
    return save_animation(out, images, fps)
