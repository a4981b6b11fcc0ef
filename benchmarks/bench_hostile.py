"""Peak memory of ``check-data`` and ``index`` on hostile files, in one command.

Writes into a temporary folder an Occ3D root (real grid, 12 frames copied from the fixture
frame) in which one label file is a 1 MB npz holding a 1 GiB member and another has an npz
header of shape (1e23, 2), and three tiny pickle bombs (``bytearray(2.2e9)`` in 36 bytes,
``set(range(10**11))``, numpy ``_reconstruct`` of 800 GB); then runs each command under
``/usr/bin/time -v`` and prints its exit status and peak resident memory, next to the same
figure for ``occtens --version`` (the interpreter and imports alone).

    python benchmarks/bench_hostile.py [--fixtures tests/fixtures/nuscenes]

The fixture frame and pickle come from ``--fixtures`` (default :func:`occtens.bench.fixtures.fixtures_dir`:
``tests/fixtures/nuscenes`` or ``$OCCTENS_FIXTURES``); a missing one is an error naming the path.

Target: every command under 300 MB. Needs ``/usr/bin/time`` (Debian package ``time``).
"""

from __future__ import annotations

import argparse
import json
import shutil
import struct
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path

from occtens.bench.fixtures import fixture, fixtures_dir


def _npy_header(shape_text: str) -> bytes:
    h = ("{'descr': '|u1', 'fortran_order': False, 'shape': %s, }" % shape_text).encode()
    h += b" " * (-(len(h) + 11) % 64) + b"\n"
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(h)) + h


def _bomb(path: Path, header: bytes, payload: int, masks: dict[str, bytes]) -> None:
    """An npz whose semantics member is ``header`` + ``payload`` zero bytes (deflated: ~1/1000)."""
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as zf:
        with zf.open("semantics.npy", "w", force_zip64=True) as f:
            f.write(header)
            chunk = bytes(1 << 24)
            for _ in range(payload // len(chunk)):
                f.write(chunk)
        for name, blob in masks.items():
            zf.writestr(name, blob)


def write_hostile(out: Path, fixtures: Path) -> dict[str, Path]:
    frame = fixture("occ3d_frame_a_labels.npz", fixtures)
    root = out / "bomb"
    infos = {}
    for t in range(12):
        tok = f"tok{t:02d}"
        gt = f"gts/scene-0001/{tok}/labels.npz"
        (root / gt).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(frame, root / gt)
        infos[tok] = {"timestamp": 1_000_000 + 500_000 * t, "gt_path": gt,
                      "ego_pose": {"translation": [2.0 * t, 0, 0], "rotation": [1, 0, 0, 0]}}
    (root / "annotations.json").write_text(json.dumps({"train_split": ["scene-0001"], "val_split": [],
                                                       "scene_infos": {"scene-0001": infos}}))
    with zipfile.ZipFile(frame) as src:
        masks = {n: src.read(n) for n in ("mask_lidar.npy", "mask_camera.npy")}
    _bomb(root / "gts/scene-0001/tok03/labels.npz", _npy_header("(1073741824,)"), 1 << 30, masks)
    _bomb(root / "gts/scene-0001/tok07/labels.npz", _npy_header("(100000000000000000000000, 2)"), 0, masks)
    pickles = {
        "bytearray": b"cbuiltins\nbytearray\n(I2200000000\ntR.",
        "set-range": b"cbuiltins\nset\n(cbuiltins\nrange\n(I100000000000\ntRtR.",
        "reconstruct": b"cnumpy.core.multiarray\n_reconstruct\n(cnumpy\nndarray\n(I100000000000\ntS'f8'\ntR.",
    }
    paths = {"root": root}
    for name, blob in pickles.items():
        paths[name] = out / f"{name}_val.pkl"
        paths[name].write_bytes(blob)
    return paths


def peak_kb(argv: list[str]) -> tuple[int, int]:
    """(exit status, peak resident kB) of ``occtens argv`` under /usr/bin/time -v."""
    cmd = ["/usr/bin/time", "-v", sys.executable, "-m", "occtens.cli", *argv]
    res = subprocess.run(cmd, capture_output=True, text=True)
    line = next(ln for ln in res.stderr.splitlines() if "Maximum resident set size" in ln)
    return res.returncode, int(line.split()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fixtures", type=Path, default=fixtures_dir(), help="folder of the real fixtures")
    args = ap.parse_args()
    pkl = fixture("nuscenes_mini_infos_val.pkl", args.fixtures)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        p = write_hostile(tmp, args.fixtures)
        runs = {
            "occtens --version (baseline)": ["--version"],
            "check-data ROOT (1 GiB member, 1e23 shape)": ["check-data", str(p["root"]), "--quiet", "--min-frames", "1"],
            "index --source occ3d ROOT": ["index", "--source", "occ3d", "--root", str(p["root"]),
                                          "--out", str(tmp / "index.json")],
            "check-data INDEX --json": ["check-data", str(tmp / "index.json"), "--quiet", "--min-frames", "1",
                                        "--json", str(tmp / "problems.json")],
            **{f"index --source occworld-pkl ({k} pickle)": ["index", "--source", "occworld-pkl", "--pkl", str(p[k]),
                                                             "--data-root", str(tmp), "--out", str(tmp / f"{k}.json")]
               for k in ("bytearray", "set-range", "reconstruct")},
            "index --source occworld-pkl (the real fixture pickle)": [
                "index", "--source", "occworld-pkl", "--pkl", str(pkl),
                "--data-root", str(tmp), "--out", str(tmp / "fixture.json")],
        }
        for what, argv in runs.items():
            rc, kb = peak_kb(argv)
            print(f"{what:58s} exit {rc}  peak {kb / 1024:6.1f} MiB")


if __name__ == "__main__":
    try:
        main()
    except FileNotFoundError as e:  # a missing fixture: one line that names where it looked
        sys.exit(f"bench_hostile: error: {e}")
