"""A folder of occupancy predicted by another model (from cameras) -> SceneIndex (the "-F" input).

Camera occupancy networks (FB-OCC, BEVDet-Occ, ...) write one Occ3D-layout file per frame and
nothing else: no timestamps, no poses, no splits. So a predicted folder is indexed against the
ground-truth index whose frames it predicts (``reference``): each reference frame is looked up as

    ROOT/<scene>/<token>/labels.npz     (the Occ3D release layout, per scene)
    ROOT/<token>.npz                    (the common flat layout: ``semantics`` only)

and the index keeps the reference's scenes, tokens, timestamps, poses and boxes with the label path
of the predicted file. Frames without a predicted file are left out (and counted); scenes left
without any frame are dropped. Nothing absent is invented: the files' own members decide whether
masks exist (``source["masks"]``), and ``occtens eval --input-data`` reads only ``semantics`` from
this index (targets and masks always come from ``--data``).
"""

from __future__ import annotations

import zipfile
from pathlib import Path

from occtens.data.index import Frame, Scene, SceneIndex
from occtens.data.readers.common import finish_index

__all__ = ["read_predicted", "PredictedError", "PREDICTED_LAYOUTS"]

# layout name -> the label path of (scene, token) relative to the predicted folder
PREDICTED_LAYOUTS = {
    "scene/token/labels.npz": lambda scene, token: f"{scene}/{token}/labels.npz",
    "token.npz": lambda scene, token: f"{token}.npz",
}


class PredictedError(ValueError):
    """A predicted-occupancy folder that matches no frame of its reference index (message names both)."""


def _members(path: Path) -> set[str]:
    """The array names of an npz (no data is decompressed); empty for a file zipfile cannot open
    (the label decoder then names the problem when the frame is read)."""
    try:
        with zipfile.ZipFile(path) as zf:
            return {n[:-4] if n.endswith(".npy") else n for n in zf.namelist()}
    except (OSError, zipfile.BadZipFile):
        return set()


def read_predicted(root: str | Path, reference: SceneIndex, reference_where: str = "reference index",
                   problems: list[str] | None = None) -> SceneIndex:
    """Index the predicted files under ``root`` for the frames of ``reference`` (module docstring).

    ``source`` records the layout(s) found, how many reference frames have a file
    (``frames_found`` of ``frames_reference``) and ``masks``: True only when every file checked
    (the first of each layout) holds ``mask_camera`` and ``mask_lidar``.
    """
    root = Path(root).resolve()
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: predicted-occupancy folder not found")
    scenes: list[Scene] = []
    layouts: dict[str, Path] = {}  # layout -> its first file
    total = 0
    for s in reference.scenes:
        kept: list[Frame] = []
        for f in s.frames:
            total += 1
            for layout, rel_of in PREDICTED_LAYOUTS.items():
                rel = rel_of(s.name, f.token)
                if (root / rel).is_file():
                    layouts.setdefault(layout, root / rel)
                    kept.append(Frame(token=f.token, timestamp=f.timestamp, label_path=rel,
                                      ego2global=f.ego2global, agents=f.agents))
                    break
        if kept:
            scenes.append(Scene(name=s.name, frames=kept))
    found = sum(len(s) for s in scenes)
    if not found:
        expected = " or ".join(str(root / rel_of("<scene>", "<token>")) for rel_of in PREDICTED_LAYOUTS.values())
        first = reference.scenes[0].frames[0] if reference.scenes and reference.scenes[0].frames else None
        example = f" (e.g. scene {reference.scenes[0].name} token {first.token})" if first is not None else ""
        raise PredictedError(f"{root}: no predicted file for any frame of {reference_where}{example}; "
                             f"expected {expected}")
    masks = all({"mask_camera", "mask_lidar"} <= _members(p) for p in layouts.values())
    kept_names = {s.name for s in scenes}
    idx = SceneIndex(
        grid=reference.grid,
        label_format="occ3d",
        root=str(root),
        scenes=scenes,
        splits={k: [n for n in v if n in kept_names] for k, v in reference.splits.items()},
        source={"reader": "predicted", "reference": reference_where, "layouts": sorted(layouts),
                "frames_found": found, "frames_reference": total, "masks": masks},
        keyframe_stride=reference.keyframe_stride,
    )
    return finish_index(idx, [], problems, PredictedError, str(root))
