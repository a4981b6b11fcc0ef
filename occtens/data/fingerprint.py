"""Checksums that say which data a run or a token cache was made from.

Two SHA-256 checksums, both cheap enough to compute at every start of a command:

- :func:`index_sha256`: the index's content, canonical (the parsed index as :meth:`SceneIndex.to_dict`
  writes it, keys sorted, no whitespace), so re-saving or re-indenting the JSON keeps it and any
  change of a scene, pose, split, root or provenance field changes it.
- :func:`data_sha256`: the frames a command reads from some splits: per split its name and its
  scenes in order, per frame the token, timestamp, pose, label path, and the label file's size and
  modification time (``st_mtime_ns``), plus the grid, label format and keyframe stride. The label
  files are not read: a rewritten label file changes its mtime (and mostly its size), which
  catches a regenerated or replaced dataset at the cost of one ``stat`` per frame; a file touched
  or copied without ``cp -p`` counts as changed data (a false alarm the user overrides
  explicitly, never a silent reuse). A missing label file enters as ``null``.

A run folder records both (``run.json`` ``inputs``) and a token cache the per-split data checksum
(``manifest.json`` ``data_sha256``), so a resume or a reused cache on other data is refused
instead of training on the old tokens.
"""

from __future__ import annotations

import hashlib
import json
import os
from typing import Any, Iterable

import numpy as np

from occtens.data.index import Frame, SceneIndex

__all__ = ["FINGERPRINT_METHOD", "index_sha256", "split_sha256", "data_sha256", "input_checksums"]

# recorded beside the checksums: a later change of what they cover must not look like a data change
FINGERPRINT_METHOD = "sha256: index canonical JSON; frames (scene, token, timestamp, pose, label path, size, mtime_ns)"


def _canonical(obj: Any) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=True).encode()


def index_sha256(index: SceneIndex) -> str:
    """SHA-256 of the index's canonical JSON (module docstring)."""
    return hashlib.sha256(_canonical(index.to_dict())).hexdigest()


def _label_stat(index: SceneIndex, frame: Frame) -> list[int] | None:
    """[size, mtime_ns] of the frame's label file; None when it cannot be found (the readers say why later)."""
    try:
        st = os.stat(index.label_file(frame))
    except (OSError, ValueError):
        return None
    return [int(st.st_size), int(st.st_mtime_ns)]


def split_sha256(index: SceneIndex, split: str | None) -> str:
    """SHA-256 of the frames of one split (``None``: every scene) and their label files' size + mtime."""
    h = hashlib.sha256()
    h.update(_canonical({"split": split, "grid": index.grid.to_dict(), "label_format": index.label_format,
                         "keyframe_stride": index.keyframe_stride}))
    for scene in index.split_scenes(split):
        h.update(_canonical({"scene": scene.name}))
        for f in scene.frames:
            h.update(_canonical([f.token, int(f.timestamp), f.label_path, _label_stat(index, f),
                                 np.asarray(f.ego2global, dtype=np.float64).tolist()]))
    return h.hexdigest()


def data_sha256(per_split: dict[str, str]) -> str:
    """One checksum over several splits' checksums (:func:`split_sha256`), in the order given."""
    return hashlib.sha256(_canonical(list(per_split.items()))).hexdigest()


def input_checksums(index: SceneIndex, splits: Iterable[str | None]) -> dict[str, Any]:
    """What a run records of its data: the index checksum, each split's and the combined data checksum."""
    per_split = {str(s): split_sha256(index, s) for s in splits if s is not None}
    return {"index_sha256": index_sha256(index), "data_sha256": data_sha256(per_split), "splits": per_split,
            "method": FINGERPRINT_METHOD}
