"""``check-data``: every problem of a dataset, as a list, in one run.

A dataset that fails half-way through a multi-hour training run is the expensive way to find a
corrupt file, so :func:`check_path` looks at everything up front and keeps going after each
problem: the index structure (time order, duplicated timestamps, poses, splits), gaps in time
(a step longer than ``gap_factor`` x the dataset's median step), scenes too short for a window,
ego jumps faster than 70 m/s, label files used twice, and every label file (missing, unreadable or corrupt npz, missing keys,
wrong shapes or dtypes, out-of-range class ids). Each message names the file it is about.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
from tqdm import tqdm

from occtens.data.index import MAX_EGO_SPEED, IndexError_, SceneIndex, pose_sanity_problems
from occtens.data.labels import LabelError, label_header_problems, label_problems
from occtens.data.readers.occ3d import read_occ3d
from occtens.io import UnsafePathError, read_json

__all__ = ["check_index", "check_path", "check_split_headers", "load_index_unvalidated"]


def load_index_unvalidated(path: str | Path) -> SceneIndex:
    """Read an index JSON *without* :meth:`SceneIndex.validate`, so its problems can be listed."""
    d = read_json(path, "JSON index", IndexError_, missing=FileNotFoundError, missing_msg="index file not found")
    return SceneIndex.from_dict(d, str(path), validate=False)


def _time_problems(
    idx: SceneIndex, where: str, gap_factor: float, min_frames: int, max_speed: float = MAX_EGO_SPEED
) -> list[str]:
    # ego jumps: the step part of the pose check eval runs too (the per-pose part is in idx.problems())
    out = [f"{where}: {p}" for p in pose_sanity_problems(idx, poses=False, max_speed=max_speed)]
    steps = [b.timestamp - a.timestamp for s in idx.scenes for a, b in zip(s.frames, s.frames[1:])]
    pos = [d for d in steps if d > 0]
    median = float(np.median(pos)) if pos else 0.0
    for s in idx.scenes:
        if len(s) < min_frames:
            out.append(f"{where}: scene {s.name}: too short ({len(s)} frames, a window needs {min_frames})")
        if median > 0:
            for i, (a, b) in enumerate(zip(s.frames, s.frames[1:])):
                dt = b.timestamp - a.timestamp
                if dt > gap_factor * median:
                    out.append(
                        f"{where}: scene {s.name} frame {i + 1} ({b.token}): gap in time of {dt / 1e6:.3f} s "
                        f"(median step {median / 1e6:.3f} s)"
                    )
    return out


def check_index(
    idx: SceneIndex,
    where: str = "index",
    min_frames: int = 10,
    gap_factor: float = 1.5,
    masks: bool = True,
    workers: int = 2,
    progress: bool = True,
    structure: bool = True,
) -> list[str]:
    """All problems of ``idx`` and its label files. ``structure=False`` skips ``idx.problems()``."""
    out: list[str] = []
    if structure:
        out.extend(f"{where}: {p}" for p in idx.problems())
    out.extend(_time_problems(idx, where, gap_factor, min_frames))
    users: dict[str, list[str]] = {}
    paths: list[Path] = []
    for s, _, f in idx.iter_frames(None):
        try:
            p = idx.label_file(f)
        except UnsafePathError:
            continue  # reported by idx.problems(); never read

        key = str(p)
        if key not in users:
            paths.append(p)
        users.setdefault(key, []).append(f"{s.name}/{f.token}")
    for key, who in users.items():
        if len(who) > 1:
            out.append(f"{key}: label file used by {len(who)} frames ({', '.join(who[:3])})")
    if idx.label_format not in ("occ3d", "waymo"):
        return out  # label files cannot be decoded; already reported by idx.problems()

    def one(p: Path) -> list[str]:
        return label_problems(p, idx.label_format, idx.grid, masks=masks)

    bar = None
    if progress and len(paths) >= 50:

        bar = tqdm(total=len(paths), desc="check-data", unit="file", leave=False)
    with ThreadPoolExecutor(max_workers=max(1, workers)) as pool:  # zlib releases the GIL
        for probs in pool.map(one, paths):
            out.extend(probs)
            if bar is not None:
                bar.update(1)
    if bar is not None:
        bar.close()
    return out


def check_path(
    path: str | Path,
    annotations: str = "annotations.json",
    min_frames: int = 10,
    gap_factor: float = 1.5,
    masks: bool = True,
    workers: int = 2,
    progress: bool = True,
) -> tuple[SceneIndex | None, list[str]]:
    """Check an index JSON or an Occ3D root (a folder with ``annotations``); returns (index, problems)."""
    path = Path(path)
    if path.is_dir():
        if not (path / annotations).is_file():
            raise FileNotFoundError(f"{path}: folder has no {annotations} (give an index JSON or an Occ3D root)")
        problems: list[str] = []
        idx = read_occ3d(path, annotations=annotations, problems=problems)
        # the reader already reported time order / duplicated timestamps with the annotations file
        structural = [p for p in idx.problems() if "timestamp" not in p]
        problems.extend(f"{path / annotations}: {p}" for p in structural)
        problems.extend(
            check_index(idx, str(path / annotations), min_frames, gap_factor, masks, workers, progress, structure=False)
        )
        return idx, problems
    idx = load_index_unvalidated(path)
    return idx, check_index(idx, str(path), min_frames, gap_factor, masks, workers, progress)


def check_split_headers(idx: SceneIndex, split: str | None, where: str = "index", masks: bool = False,
                        shown: int = 5) -> int:
    """Before a long run: every label file of ``split`` exists and has the right sizes and headers.

    Reads only zip directories and ``.npy`` headers (no voxel is decompressed), so a bad file is
    found at start-up rather than at the step that first loads it. Raises LabelError naming the
    first ``shown`` bad files and how many there are; returns the number of files checked.
    """
    paths = sorted({idx.label_file(f) for _, _, f in idx.iter_frames(split)})
    bad = [p for path in paths for p in label_header_problems(path, idx.label_format, idx.grid, masks=masks)]
    if bad:
        raise LabelError(f"{where}: {len(bad)} of {len(paths)} label files of split {split!r} are unusable: "
                         + "; ".join(bad[:shown]) + ("; ..." if len(bad) > shown else ""))
    return len(paths)
