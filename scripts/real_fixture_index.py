"""Lay the two vendored real Occ3D-nuScenes frames out as a tiny Occ3D release folder.

The fixture pickle ``tests/fixtures/nuscenes/nuscenes_mini_infos_val.pkl`` indexes 81 frames whose
label files are not vendored (its index carries poses and boxes, no labels), and the two label
files ``occ3d_frame_{a,b}_labels.npz`` belong to none of those 81 frames. To evaluate on the two
real frames, this script writes the layout ``occtens index --source occ3d`` reads::

    OUT/annotations.json                   val_split: the two scenes; one frame each
    OUT/gts/<scene>/<token>/labels.npz     byte copies of the fixture files

Each frame is its own one-frame scene (the frames come from two different scenes, and nothing is
known of their poses or timestamps): ego pose = identity, timestamp 0. That is enough for
``occtens eval recon`` and ``occtens render``; it is not a sequence, so nothing that needs
history or a future (forecasting, planning) can run on it. Frame a keeps the sample token its
source names it by; frame b has none in its source and is named ``occ3d-frame-b``.

    python scripts/real_fixture_index.py --out /tmp/hr/real
    occtens index --source occ3d --root /tmp/hr/real --out /tmp/hr/real.json

``--index FILE.json`` runs the second step too. ``--fixtures DIR`` reads the two npz files from
elsewhere (default: ``tests/fixtures/nuscenes`` of this checkout, or ``$OCCTENS_FIXTURES``).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

# (file in the fixtures folder, scene name, sample token)
FRAMES = (
    ("occ3d_frame_a_labels.npz", "real-frame-a", "29796060110c4163b07f06eff4af0753"),
    ("occ3d_frame_b_labels.npz", "real-frame-b", "occ3d-frame-b"),
)
IDENTITY_POSE = {"translation": [0.0, 0.0, 0.0], "rotation": [1.0, 0.0, 0.0, 0.0]}  # (w, x, y, z)


def build(out: Path, fixtures: Path) -> Path:
    """Write ``out/annotations.json`` and ``out/gts/...``; return the annotations path."""
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        ann = out / "annotations.json"
        if not ann.is_file() or set(p.name for p in out.iterdir()) - {"annotations.json", "gts"}:
            raise SystemExit(f"{out}: exists and is not an earlier output of this script; choose another --out")
    scene_infos: dict[str, dict] = {}
    for name, scene, token in FRAMES:
        src = Path(fixtures) / name
        if not src.is_file():
            raise SystemExit(f"{src}: fixture not found (--fixtures names the folder that holds {name})")
        rel = Path("gts") / scene / token / "labels.npz"
        (out / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(src, out / rel)
        scene_infos[scene] = {token: {"timestamp": 0, "ego_pose": IDENTITY_POSE, "gt_path": rel.as_posix(),
                                      "source_file": name}}
    ann = {"val_split": [s for _, s, _ in FRAMES], "scene_infos": scene_infos}
    path = out / "annotations.json"
    path.write_text(json.dumps(ann, indent=1) + "\n")
    return path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, help="folder to write (new, or an earlier output of this script)")
    ap.add_argument("--fixtures", default=None, help="folder holding the two npz files (default: the checkout's)")
    ap.add_argument("--index", default=None, help="also write the scene index FILE.json (occtens index --source occ3d)")
    args = ap.parse_args(argv)
    if args.fixtures is None:
        from occtens.bench.fixtures import fixtures_dir

        fixtures = fixtures_dir()
    else:
        fixtures = Path(args.fixtures)
    ann = build(Path(args.out), fixtures)
    print(f"wrote {ann} and {len(FRAMES)} label files under {Path(args.out) / 'gts'}")
    if args.index:
        from occtens.cli import main as occtens_main

        return occtens_main(["index", "--source", "occ3d", "--root", str(args.out), "--out", str(args.index)])
    return 0


if __name__ == "__main__":
    sys.exit(main())
