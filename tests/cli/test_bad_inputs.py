"""Hostile and careless input, as a table: each bad input and the exact error it must give.

Every case runs the ``occtens`` command line on a fresh folder and checks that

- the plain run exits 1 with one line on stderr (argparse usage errors: exit 2), and with
  ``--debug`` raises exactly the expected exception class with the expected message;
- ``check-data`` cases list the expected problem (and keep listing the others);
- nothing outside the output folder was written or changed (the inputs included): the whole
  test folder, the working directory among it, is hashed before and after.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import pickle
import re
import struct
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import pytest

from occtens.cli import main
from occtens.data.index import IndexError_
from occtens.data.labels import LabelError
from occtens.data.readers import read_occ3d
from occtens.data.readers.waymo import WaymoError
from occtens.data.safe_pickle import ALLOWED_GLOBALS, UnsafePickleError, loads_pickle
from occtens.io import OutputError, UnsafePathError, safe_component, safe_relpath
from occtens.pretrained import CheckpointError

from ..data.conftest import TINY, write_occ3d_layout


# ------------------------------------------------------------------ expectations
@dataclass
class Raises:
    """The command fails with exactly this exception (under --debug) and its one-line message."""

    error: type[BaseException]
    match: str


@dataclass
class Lists:
    """``check-data`` exits 1 and lists a problem matching ``match`` (and every one of ``also``)."""

    match: str
    also: tuple[str, ...] = ()


@dataclass
class Usage:
    """argparse refuses the argument: exit 2, the message on stderr."""

    match: str


class Workspace:
    """A test folder: ``inp`` holds the inputs, ``out`` is the only place a command may write."""

    def __init__(self, base: Path) -> None:
        self.base, self.inp, self.out = base, base / "in", base / "out"
        self.inp.mkdir()
        self.out.mkdir()

    def layout(self, grid=TINY) -> Path:
        """A clean Occ3D layout (two 12-frame scenes, one in val) under in/ds."""
        root = self.inp / "ds"
        write_occ3d_layout(root, {"s1": 12, "s2": 12}, grid=grid, val=("s2",))
        return root

    def index(self, edit: Callable[[dict], None] | None = None, name: str = "index.json", grid=TINY) -> Path:
        """The layout's scene index as JSON, after ``edit`` of its dict (bypassing validation)."""
        d = read_occ3d(self.layout(grid), grid=grid).to_dict()
        if edit is not None:
            edit(d)
        path = self.inp / name
        path.write_text(json.dumps(d))
        return path

    def pickle_file(self, data: bytes) -> list[str]:
        """``index`` arguments reading ``data`` as an OccWorld info pickle."""
        p = self.inp / "infos_val.pkl"
        p.write_bytes(data)
        return ["index", "--source", "occworld-pkl", "--pkl", str(p), "--data-root", str(self.inp),
                "--out", str(self.out / "i.json")]

    def eval_forecast(self, data: Path, *extra: str) -> list[str]:
        return ["eval", "forecast", "--data", str(data), "--predictor", "copy-last", "--no-progress",
                "--out", str(self.out / "r.json"), *extra]

    def check(self, path: Path, *extra: str) -> list[str]:
        return ["check-data", str(path), "--quiet", *extra]

    def tokenizer_run(self) -> tuple[Path, Path]:
        """A saved tiny-preset tokenizer (in/run) and an index on its grid."""
        from occtens.presets import tiny
        from occtens.tokenizer.scene import SceneTokenizer, save_tokenizer

        cfg = tiny().tokenizer
        run = self.inp / "run"
        save_tokenizer(run, SceneTokenizer(cfg))
        return run, self.index(grid=cfg.grid_spec())

    def recon(self, run: Path, data: Path) -> list[str]:
        return ["eval", "recon", "--checkpoint", str(run), "--data", str(data), "--out", str(self.out / "r.json"),
                "--no-progress"]


def _frames(d: dict, scene: int = 0) -> list[dict]:
    return d["scenes"][scene]["frames"]


def _scale_rotation(d: dict, m: list[list[float]]) -> None:
    pose = np.asarray(_frames(d)[3]["ego2global"])
    pose[:3, :3] = pose[:3, :3] @ np.asarray(m)
    _frames(d)[3]["ego2global"] = pose.tolist()


def _npy(shape_text: str, descr: str = "|u1", data: bytes = b"", version: int = 1, hlen: int | None = None) -> bytes:
    """A hand-made .npy member: any header text, so shapes numpy would refuse to write can be tried."""
    header = ("{'descr': '%s', 'fortran_order': False, 'shape': %s, }" % (descr, shape_text)).encode("latin1")
    header += b" " * (-(len(header) + 11) % 64) + b"\n"
    size = struct.pack("<H" if version == 1 else "<I", len(header) if hlen is None else hlen)
    return b"\x93NUMPY" + bytes([version, 0]) + size + header + data


def _write_npz(path: Path, members: dict[str, bytes]) -> None:
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, blob in members.items():
            zf.writestr(name + ".npy", blob)


def _good_member(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr)
    return buf.getvalue()


def _label_case(ws: Workspace, semantics: bytes, match: str) -> tuple[list[str], Lists]:
    """Frame 2 of s1 gets ``semantics`` and frame 5 is truncated: both must be listed."""
    index = ws.index()
    files = sorted((ws.inp / "ds" / "gts" / "s1").glob("*/labels.npz"))
    mask = _good_member(np.ones(TINY.shape, np.uint8))
    _write_npz(files[2], {"semantics": semantics, "mask_lidar": mask, "mask_camera": mask})
    files[5].write_bytes(files[5].read_bytes()[:40])
    return ws.check(index), Lists(f"{files[2].parent.name}/labels.npz: {match}",
                                 also=(f"{files[5].parent.name}/labels.npz: not a valid npz",))


def _not_json(ws: Workspace) -> list[str]:
    (ws.inp / "x.json").write_text("{nope")
    return ws.check(ws.inp / "x.json")


def _synth_into_non_empty(ws: Workspace) -> list[str]:
    (ws.inp / "old.txt").write_text("keep")
    return ["synth", "--out", str(ws.inp), "--train-scenes", "1"]


def _pretrained_case(ws: Workspace, edit: Callable[[dict], None]) -> list[str]:
    run, data = ws.tokenizer_run()
    meta = json.loads((run / "config.json").read_text())
    edit(meta)
    (run / "config.json").write_text(json.dumps(meta))
    return ws.recon(run, data)


def _hardlink_json(ws: Workspace) -> list[str]:
    idx = ws.index()
    os.link(idx, ws.inp / "link.json")
    return ws.check(idx, "--json", str(ws.inp / "link.json"))


def _truncated_train_label(ws: Workspace) -> list[str]:
    from occtens.presets import tiny

    data = ws.index(grid=tiny().tokenizer.grid_spec())
    bad = sorted((ws.inp / "ds" / "gts" / "s1").glob("*/labels.npz"))[4]
    bad.write_bytes(bad.read_bytes()[:100])
    return ["train", "tokenizer", "--preset", "tiny", "--data", str(data), "--out", str(ws.out / "run"),
            "--max-steps", "1", "--no-progress", "--no-tensorboard"]


def _waymo_3x3(ws: Workspace) -> list[str]:
    scene = ws.inp / "waymo" / "000"
    scene.mkdir(parents=True)
    (scene / "000_04.npz").write_bytes(b"")
    (scene / "poses.json").write_text(json.dumps(
        {"format": "occtens-waymo-poses", "version": 1,
         "frames": {"000": {"timestamp": 0, "ego2global": np.eye(3).tolist()}}}))
    return ["index", "--source", "waymo", "--root", str(ws.inp / "waymo"), "--out", str(ws.out / "i.json")]


def _occ3d_gt_path_outside(ws: Workspace) -> list[str]:
    root = ws.layout()
    ann = json.loads((root / "annotations.json").read_text())
    first = next(iter(ann["scene_infos"]["s1"].values()))
    first["gt_path"] = "../../../etc/passwd"
    (root / "annotations.json").write_text(json.dumps(ann))
    return ["index", "--source", "occ3d", "--root", str(root), "--out", str(ws.out / "i.json")]


# the protocol-0 text of hand-written pickles: "c<module>\n<name>\n" pushes a global
def _call(module: str, name: str, args: bytes = b"(S'x'\nt") -> bytes:
    return f"c{module}\n{name}\n".encode() + args + b"R."


Case = Callable[[Workspace], tuple[list[str], "Raises | Lists | Usage"]]

# what a crafted info pickle would call to run code: each is refused by name
DANGEROUS_GLOBALS = [("os", "system"), ("posix", "system"), ("subprocess", "Popen"), ("builtins", "getattr"),
                     ("builtins", "eval"), ("builtins", "exec"), ("builtins", "__import__"), ("numpy", "load")]


def _refused_global(module: str, name: str) -> Case:
    return lambda ws: (ws.pickle_file(_call(module, name)),
                       Raises(UnsafePickleError, rf"global {re.escape(module)}\.{re.escape(name)} "))

CASES: dict[str, Case] = {
    # ---- names built from data, label paths outside the root
    "scene name escapes the output folder": lambda ws: (
        ws.eval_forecast(ws.index(lambda d: d["scenes"][0].update(name="../../somewhere/evil")), "--save-examples", "2"),
        Raises(IndexError_, r"would name files outside an output folder.*\.\./\.\./somewhere/evil")),
    "check-data names the escaping scene": lambda ws: (
        ws.check(ws.index(lambda d: d["scenes"][0].update(name="../../somewhere/evil"))),
        Lists(r"would name files outside an output folder.*somewhere/evil")),
    "label path climbs out of the root": lambda ws: (
        ws.eval_forecast(ws.index(lambda d: _frames(d)[0].update(label_path="../../../etc/passwd"))),
        Raises(IndexError_, r"point outside root .*'\.\./\.\./\.\./etc/passwd'")),
    "absolute label path": lambda ws: (
        ws.check(ws.index(lambda d: _frames(d)[0].update(label_path="/etc/passwd"))),
        Lists(r"point outside root .*'/etc/passwd'")),
    "occ3d gt_path outside the root": lambda ws: (_occ3d_gt_path_outside(ws), Raises(IndexError_, r"point outside root")),
    # ---- poses that are not rigid
    "rotation scaled by 3": lambda ws: (
        ws.eval_forecast(ws.index(lambda d: _scale_rotation(d, 3 * np.eye(3)))),
        Raises(IndexError_, r"s1 frame 3 .*not a rotation .*det R = 27")),
    "sheared rotation": lambda ws: (
        ws.check(ws.index(lambda d: _scale_rotation(d, [[1, 0.2, 0], [0, 1, 0], [0, 0, 1]]))),
        Lists(r"s1 frame 3 .*not a rotation")),
    "mirrored rotation (det -1)": lambda ws: (
        ws.eval_forecast(ws.index(lambda d: _scale_rotation(d, np.diag([1.0, -1.0, 1.0])))),
        Raises(IndexError_, r"not a rotation .*det R = -1")),
    "3x3 pose in check-data": lambda ws: (
        ws.check(ws.index(lambda d: _frames(d)[2].update(ego2global=np.eye(3).tolist()))),
        Lists(r"s1 frame 2 .*not a finite 4x4 matrix \(shape \(3, 3\)\)")),
    "3x3 pose in a waymo poses.json": lambda ws: (_waymo_3x3(ws), Raises(WaymoError, r"poses\.json: frame 000: .*\(3, 3\)")),
    # ---- what check-data and every other command must refuse alike
    "index version 2": lambda ws: (ws.check(ws.index(lambda d: d.update(version=2))),
                                   Raises(IndexError_, r"index version 2, this code reads 1")),
    "index with no scenes": lambda ws: (
        ws.eval_forecast(ws.index(lambda d: d.update(scenes=[], splits={}))), Raises(IndexError_, r"index has no scenes")),
    "index from an empty infos list": lambda ws: (ws.pickle_file(pickle.dumps({"infos": []})),
                                                  Raises(IndexError_, r"index has no scenes")),
    "token repeated across scenes": lambda ws: (
        ws.eval_forecast(ws.index(lambda d: _frames(d, 1)[0].update(token=_frames(d, 0)[5]["token"]))),
        Raises(IndexError_, r"frame tokens used more than once: \['s1-tok005'\]")),
    "negative box size": lambda ws: (
        ws.eval_forecast(ws.index(lambda d: _frames(d)[1].update(
            agents=[{"label": 4, "center": [0, 0, 0], "size": [4.0, -1.9, 1.6], "yaw": 0.0}]))),
        Raises(IndexError_, r"s1 frame 1 .*negative size \[4\.0, -1\.9, 1\.6\]")),
    "fractional timestamp": lambda ws: (
        ws.eval_forecast(ws.index(lambda d: _frames(d)[1].update(timestamp=_frames(d)[1]["timestamp"] + 0.5))),
        Raises(IndexError_, r"timestamp 1000500000\.5 is not a whole number")),
    "not JSON": lambda ws: (_not_json(ws), Raises(IndexError_, r"x\.json: not a readable JSON index")),
    # ---- outputs that are inputs, not writable, or not empty
    "index --out is the annotations it reads": lambda ws: (
        ["index", "--source", "occ3d", "--root", str(ws.layout()), "--out", str(ws.inp / "ds" / "annotations.json")],
        Raises(OutputError, r"annotations\.json: is the input")),
    "check-data --json is the index": lambda ws: (
        (lambda p: ws.check(p, "--json", str(p)))(ws.index()), Raises(OutputError, r"--json .*is the input")),
    "check-data --json is a hard link of the index": lambda ws: (_hardlink_json(ws), Raises(OutputError, r"is the input")),
    "eval --out is the index": lambda ws: (
        (lambda p: ws.eval_forecast(p)[:-2] + ["--out", str(p)])(ws.index(name="r.json")),
        Raises(OutputError, r"--out .*r\.json: is the input")),
    "eval's markdown beside --out would replace the index": lambda ws: (
        (lambda p: ws.eval_forecast(p)[:-2] + ["--out", str(ws.inp / "r.json")])(ws.index(name="r.md")),
        Raises(OutputError, r"r\.md: is the input")),
    "eval --out under a file": lambda ws: (
        ws.eval_forecast(ws.index())[:-2] + ["--out", str(ws.inp / "index.json" / "r.json")],
        Raises(OutputError, r"is a file, not a folder")),
    "check-data --json where nothing can be written": lambda ws: (
        ws.check(ws.index(), "--json", "/proc/occtens-test/problems.json"), Raises(OutputError, r"cannot write there")),
    "synth into a non-empty folder": lambda ws: (
        _synth_into_non_empty(ws),
        Raises(OutputError, r"folder is not empty \(it holds 'old\.txt'\) and is not an earlier `occtens synth` output")),
    "render --out is its input": lambda ws: (
        (lambda p: ["render", str(p), "--out", str(p)])(next((ws.layout() / "gts" / "s1").glob("*/labels.npz"))),
        Raises(OutputError, r"labels\.npz: is the input")),
    # ---- pickles that run code or take gigabytes
    **{f"pickle naming {m}.{n}": _refused_global(m, n) for m, n in DANGEROUS_GLOBALS},
    "36-byte pickle asking for a 2.2 GB bytearray": lambda ws: (
        ws.pickle_file(_call("builtins", "bytearray", b"(I2200000000\nt")), Raises(UnsafePickleError, r"builtins\.bytearray")),
    "set(range(10**11))": lambda ws: (
        ws.pickle_file(_call("builtins", "set", b"(cbuiltins\nrange\n(I100000000000\ntRt")),
        Raises(UnsafePickleError, r"global builtins\.set")),
    "numpy _reconstruct of 800 GB": lambda ws: (
        ws.pickle_file(_call("numpy.core.multiarray", "_reconstruct",
                             b"(cnumpy\nndarray\n(I100000000000\ntS'f8'\nt")),
        Raises(UnsafePickleError, r"_reconstruct of ndarray with shape \(100000000000,\)")),
    "_codecs.encode with another codec": lambda ws: (
        ws.pickle_file(_call("_codecs", "encode", b"(S'x'\nS'rot13'\nt")), Raises(UnsafePickleError, r"encoding 'rot13'")),
    # ---- label files that would take gigabytes, or crash the listing
    "npz member that inflates far beyond the grid": lambda ws: _label_case(
        ws, _npy("(8388608,)", data=bytes(8 << 20)), r"member 'semantics' would inflate to \d+ bytes, more than"),
    "npz header shape (1e23, 2)": lambda ws: _label_case(
        ws, _npy("(100000000000000000000000, 2)"), r"'semantics' has shape \(100000000000000000000000, 2\), expected"),
    "npz header 2 GB long": lambda ws: _label_case(
        ws, _npy("(8, 6, 2)", version=2, hlen=1 << 31), r"member 'semantics' has a 2147483648-byte \.npy header"),
    "npz of Python objects": lambda ws: _label_case(ws, _npy("(8, 6, 2)", descr="|O"), r"member 'semantics' holds Python objects"),
    # ---- a saved config tied to its weights
    "config.json edited after saving": lambda ws: (
        _pretrained_case(ws, lambda m: m["config"].update(beta=0.9)), Raises(CheckpointError, r"checksum differs")),
    "weights file outside the run folder": lambda ws: (
        _pretrained_case(ws, lambda m: m["weights"].update(file="../../other.safetensors")),
        Raises(CheckpointError, r"weights file '\.\./\.\./other\.safetensors' is not a file name inside")),
    "weights entry is not a mapping": lambda ws: (
        _pretrained_case(ws, lambda m: m.update(weights="model.safetensors")),
        Raises(CheckpointError, r"'weights' a mapping")),
    # ---- training meets a bad label file at start-up
    "truncated label file in the train split": lambda ws: (
        _truncated_train_label(ws), Raises(LabelError, r"1 of 12 label files of split 'train' are unusable: .*s1-tok004")),
    # ---- meaningless arguments
    "check-data --workers -4": lambda ws: (ws.check(ws.inp, "--workers", "-4"), Usage(r"--workers: -4 must be >= 1")),
    "check-data --min-frames -1": lambda ws: (ws.check(ws.inp, "--min-frames", "-1"), Usage(r"--min-frames: -1 must be >= 1")),
    "check-data --gap-factor -1": lambda ws: (ws.check(ws.inp, "--gap-factor", "-1"), Usage(r"--gap-factor: -1\.0 must be > 1")),
    "eval --save-examples -3": lambda ws: (ws.eval_forecast(ws.inp, "--save-examples", "-3"),
                                           Usage(r"--save-examples: -3 must be >= 0")),
    "render --size 100000x100000": lambda ws: (["render", str(ws.inp), "--out", str(ws.out / "x.png"), "--size",
                                                "100000x100000"], Usage(r"each side must be 16\.\.8192")),
}


def _snapshot(base: Path, skip: Path) -> dict[str, str]:
    """Every file and folder under ``base`` except ``skip``, with a hash of each file's bytes."""
    out = {}
    for p in sorted(base.rglob("*")):
        if p == skip or skip in p.parents:
            continue
        out[str(p.relative_to(base))] = hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "dir"
    return out


@pytest.mark.parametrize("name", list(CASES))
def test_bad_input(name, tmp_path, monkeypatch, capsys):
    ws = Workspace(tmp_path)
    (tmp_path / "cwd").mkdir()
    monkeypatch.chdir(tmp_path / "cwd")  # a relative write would land here, outside out/
    argv, expect = CASES[name](ws)
    run_case(argv, expect, ws, capsys, roots=(tmp_path,))


def test_the_table_covers_at_least_thirty_kinds():
    assert len(CASES) >= 30


# ------------------------------------------------------------------ the helpers the table relies on
def test_unpickler_allow_list_is_exactly_this_set():
    cores = ("numpy.core", "numpy._core")
    assert ALLOWED_GLOBALS == frozenset(
        [(f"{c}.multiarray", "_reconstruct") for c in cores] + [(f"{c}.multiarray", "scalar") for c in cores]
        + [(f"{c}.numeric", "_frombuffer") for c in cores]
        + [("numpy", "ndarray"), ("numpy", "dtype"), ("_codecs", "encode")])


def test_protocol_2_bytes_still_load():
    """mmcv writes info pickles with protocol 2, whose bytes go through _codecs.encode(..., 'latin1')."""
    assert loads_pickle(pickle.dumps({"b": b"\x00\xff", "a": np.arange(3)}, protocol=2))["b"] == b"\x00\xff"


@pytest.mark.parametrize("name, want", [
    ("scene-0103", "scene-0103"), ("a_b", "a_b"),
    ("a/b", "a_b-c14cddc0"), ("my scene", "my_scene-"), ("../../somewhere/evil", "_.._somewhere_evil-"), ("..", "_-"), (".hidden", "hidden-"),
])
def test_safe_component(name, want):
    got = safe_component(name)
    assert got.startswith(want) and "/" not in got and not got.startswith(".")
    assert safe_component(got) == got  # a safe name is kept as it is


def test_safe_relpath(tmp_path):
    assert safe_relpath(tmp_path, "gts/a/../b.npz") == tmp_path / "gts/a/../b.npz"
    for rel in ("../x", "a/../../x", "/etc/passwd"):
        with pytest.raises(UnsafePathError, match="points outside"):
            safe_relpath(tmp_path, rel)
    assert safe_relpath(tmp_path, "/etc/passwd", allow_outside=True) == Path("/etc/passwd")


def test_example_saver_keeps_crafted_scene_names_inside(tmp_path):
    """Even handed a scene name that validation would refuse, the saver writes inside its folder."""
    import torch

    from occtens.eval.forecast import ExampleSaver

    saver = ExampleSaver(tmp_path / "ex", 1, TINY, "copy-last", 0.5)
    labels = torch.zeros((1, 3, *TINY.shape), dtype=torch.uint8)
    batch = {"labels": labels, "traj": torch.zeros(1, 1, 2), "scene": ["../../evil"], "start": torch.tensor([0])}
    saver(batch, {"occ": labels[:, 2:]})
    assert [Path(p).parent for p in saver.saved] == [tmp_path / "ex"]
    assert not (tmp_path.parent / "evil_0000.npz").exists()


def test_os_and_memory_errors_are_one_line(monkeypatch, capsys):
    """A full disk or too little memory is the user's world, not a bug: one line, exit 1."""
    import errno

    import occtens.data.cli as data_cli

    def full(args):
        raise OSError(errno.ENOSPC, "No space left on device", "/data/out.json")

    monkeypatch.setattr(data_cli, "cmd_check_data", full)
    assert main(["check-data", "x"]) == 1
    assert capsys.readouterr().err == "occtens check-data: error: /data/out.json: No space left on device\n"

    def oom(args):
        raise MemoryError()

    monkeypatch.setattr(data_cli, "cmd_check_data", oom)
    assert main(["check-data", "x"]) == 1
    assert "out of memory" in capsys.readouterr().err
    with pytest.raises(MemoryError):
        main(["--debug", "check-data", "x"])


def test_a_bug_keeps_its_traceback(monkeypatch):
    import occtens.data.cli as data_cli

    def bug(args):
        raise TypeError("unsupported operand")

    monkeypatch.setattr(data_cli, "cmd_check_data", bug)
    with pytest.raises(TypeError):
        main(["check-data", "x"])


class _Stop(Exception):
    pass


def test_synth_force_replaces_the_folder_whole(tmp_path, monkeypatch):
    """An earlier synth output is replaced whole: the new set is written into an empty folder (no
    old file beside it); a run that fails leaves the old output as it was (tests/cli/test_bad_outputs.py)."""
    import occtens.data.synthetic.generate as gen
    from occtens.io import write_output_marker

    out = tmp_path / "ds"
    (out / "gts").mkdir(parents=True)
    (out / "gts" / "old_labels.npz").write_bytes(b"old")
    write_output_marker(out, "synth")

    def generate(path, cfg, progress):
        assert not any(Path(path).iterdir()), "the old files are still there"
        raise _Stop

    monkeypatch.setattr(gen, "generate_dataset", generate)
    with pytest.raises(_Stop):
        main(["synth", "--out", str(out), "--force", "--quiet"])
    assert (out / "gts" / "old_labels.npz").read_bytes() == b"old"


def test_outputs_that_are_new_files_are_written(tmp_path):
    """The refusals are not blanket: a new --json file beside the inputs is written."""
    ws = Workspace(tmp_path)
    assert main(["check-data", str(ws.index()), "--quiet", "--json", str(ws.out / "p.json")]) == 0
    assert json.loads((ws.out / "p.json").read_text())["problems"] == []


def run_case(argv: list[str], expect, ws, capsys, roots) -> None:
    """The checks every refusal gets: a usage error exits 2 naming the problem; a listing exits 1
    with each pattern listed; any other refusal exits 1 with one line and raises exactly
    ``expect.error`` under --debug, leaving no file in out/; and nothing under ``roots`` (outside
    out/) is written or changed."""
    before = [_snapshot(r, ws.out) for r in roots]
    capsys.readouterr()
    if isinstance(expect, Usage):
        with pytest.raises(SystemExit) as ei:
            main(argv)
        assert ei.value.code == 2
        assert re.search(expect.match, capsys.readouterr().err)
    elif isinstance(expect, Lists):
        assert main(argv) == 1
        listed = capsys.readouterr().out
        for pattern in (expect.match, *expect.also):
            assert re.search(pattern, listed), f"{pattern!r} not listed in:\n{listed}"
    else:
        assert main(argv) == 1
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and err.startswith("occtens "), err
        with pytest.raises(expect.error, match=expect.match) as ei:
            main(["--debug", *argv])
        assert type(ei.value) is expect.error, f"{type(ei.value).__name__}: {ei.value}"
        assert not [p for p in ws.out.rglob("*") if p.is_file()], "a refused command left a file in out/"
    assert [_snapshot(r, ws.out) for r in roots] == before, "a file outside out/ was written or changed"
