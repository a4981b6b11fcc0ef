"""Per class, the shape of its labelled voxels: where a synthetic world differs from real frames.

`occtens data stats` compares whole frames. To close the tokenizer's real-frame transfer gap
(issue 33: barrier, manmade and vegetation reconstruct worst), this script compares one class at a
time. For each class in ``CLASSES`` it gives:

- ``share``: the class's voxels, % of the frame's occupied voxels;
- ``columns``: (x, y) columns holding the class, % of all columns;
- ``per_column``: mean voxels of the class per column that holds it (tall and thin, or low and
  spread out);
- ``level``: median z level of its voxels;
- ``solid``: % of its voxels with at least 3 same-class 6-neighbours (a solid body, not a shell
  or scattered fragments).

Each value is a mean over the frames that hold the class. Real label files (``--labels``) and an
index's frames (an even sample of ``--max-frames``) are printed side by side::

    python scripts/class_shapes.py --labels tests/fixtures/nuscenes/occ3d_frame_a_labels.npz \\
        tests/fixtures/nuscenes/occ3d_frame_b_labels.npz --index synth.json --max-frames 16
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from occtens.data.index import SceneIndex  # noqa: E402
from occtens.data.labels import load_labels  # noqa: E402
from occtens.data.stats import _OFFS6, _sample, _shifted  # noqa: E402  (the stats' own neighbours and sample)
from occtens.grid import OCC3D_NUSCENES, GridSpec  # noqa: E402

CLASSES = ("barrier", "car", "sidewalk", "terrain", "manmade", "vegetation")
FIELDS = ("share", "columns", "per_column", "level", "solid")


def class_shape(sem: np.ndarray, grid: GridSpec, name: str) -> dict[str, float] | None:
    """The five shape figures of class ``name`` in one (X, Y, Z) frame; None when it is absent."""
    m = sem == grid.class_id(name)
    n = int(m.sum())
    if n == 0:
        return None
    occupied = int((sem != grid.free_index).sum())
    held = m.any(-1)
    nbrs = sum(_shifted(m, off, False).astype(np.int8) for off in _OFFS6)  # outside the grid: not the class
    return {
        "share": 100.0 * n / occupied,
        "columns": 100.0 * held.mean(),
        "per_column": float(m.sum(-1)[held].mean()),
        "level": float(np.median(np.nonzero(m)[2])),
        "solid": 100.0 * float((m & (nbrs >= 3)).sum()) / n,
    }


def shapes(frames: list[np.ndarray], grid: GridSpec) -> dict[str, dict[str, float] | None]:
    """Per class, each figure's mean over the frames that hold the class (None: no frame does)."""
    out: dict[str, dict[str, float] | None] = {}
    for name in CLASSES:
        rows = [r for r in (class_shape(f, grid, name) for f in frames) if r is not None]
        out[name] = {k: float(np.mean([r[k] for r in rows])) for k in FIELDS} if rows else None
    return out


def _index_frames(path: str, max_frames: int) -> list[np.ndarray]:
    index = SceneIndex.load(path)
    frames = [f for _, _, f in index.iter_frames()]
    return [load_labels(index.label_file(frames[i]), index.label_format, index.grid).semantics
            for i in _sample(len(frames), max_frames)]


def table(columns: dict[str, dict[str, dict[str, float] | None]]) -> str:
    """Markdown: one row per (class, figure), one column per source."""
    lines = ["| class | figure | " + " | ".join(columns) + " |", "|---|---|" + "---|" * len(columns)]
    for name in CLASSES:
        for k in FIELDS:
            cells = ["-" if s[name] is None else f"{s[name][k]:.2f}" for s in columns.values()]
            lines.append(f"| {name} | {k} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--labels", nargs="*", default=[], help="label files (.npz) measured together as one column")
    ap.add_argument("--index", nargs="*", default=[], help="scene index JSONs, one column each")
    ap.add_argument("--max-frames", type=int, default=16, help="frames sampled evenly from each index (default 16)")
    args = ap.parse_args(argv)
    if not args.labels and not args.index:
        ap.error("nothing to measure: give --labels and/or --index")
    columns: dict[str, dict[str, dict[str, float] | None]] = {}
    if args.labels:
        frames = [load_labels(p, "occ3d", OCC3D_NUSCENES).semantics for p in args.labels]
        columns[f"{len(frames)} label files"] = shapes(frames, OCC3D_NUSCENES)
    for path in args.index:
        columns[path] = shapes(_index_frames(path, args.max_frames), SceneIndex.load(path).grid)
    print(table(columns))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
