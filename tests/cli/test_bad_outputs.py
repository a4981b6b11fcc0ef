"""Outputs never overwrite what the user owns.

Each refusal runs the ``occtens`` command line as tests/cli/test_bad_inputs.py does: exit 1 with one
line on stderr, exactly the expected exception and message under ``--debug``, and the whole test
folder hashed before and after (nothing written, nothing removed). The commands that write a
folder (forecast, synth) write it beside its place and rename it when complete: a failure leaves
the old folder or none, never a partial tree, and a full disk names the folder.

``forecast`` runs the real command with its world model replaced by :class:`_FakeWorld` (copies of
the last history frame, straight-ahead motion): what is tested is how the command writes, not
what the model predicts. One test (:func:`test_forecast_with_a_trained_model`) repeats the main
rules with a real tiny model trained for a few steps (about 20 s).
"""

from __future__ import annotations

import errno
import json
import os
import re
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import occtens.data.synthetic.generate as synth_generate
import occtens.world.cli as world_cli
from occtens.cli import main
from occtens.data.labels import load_labels
from occtens.data.readers import read_occ3d
from occtens.io import OUTPUT_MARKER, OutputError, output_marker

from ..data.conftest import TINY, write_occ3d_layout
from .test_bad_inputs import Workspace, _snapshot

FORECAST_FILES = {"annotations.json", "gts", "forecast.npz", "forecast.png", "forecast.gif", OUTPUT_MARKER}
TINY_SYNTH = ["--train-scenes", "1", "--val-scenes", "0", "--frames", "2", "--workers", "1", "--quiet"]


class _FakeWorld:
    """Stands in for a trained world model: 2 history frames, the last one repeated as the forecast."""

    name = "fake-world"

    def check_steps(self, steps: int, what: str) -> None:
        """Any number of steps is fine here (the real model bounds them by its rollout memory)."""

    def forecast_scene(self, index: Any, scene_name: str, start: int, steps: int, motion: Any) -> dict[str, Any]:
        scene = index.scene(scene_name)
        frames = scene.frames[start:start + 2 + steps]
        hist = np.stack([load_labels(index.label_file(f), index.label_format, index.grid, masks=False).semantics
                         for f in frames[:2]])
        mot = np.tile([[1.0, 0.0, 0.0]], (steps, 1)) if motion is None else np.asarray(motion, dtype=np.float64)
        return {"history": hist, "pred": np.repeat(hist[-1:], steps, axis=0), "gt": None, "gt_traj": None,
                "pose0": scene.ego2global_array()[start + 1], "frames": frames, "motion": mot,
                "traj": np.cumsum(mot[:, :2], axis=0)}


@pytest.fixture
def ws(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Workspace:
    """A Workspace (tests/cli/test_bad_inputs.py) run from tmp/cwd, its forecasts by :class:`_FakeWorld`."""
    (tmp_path / "cwd").mkdir()
    monkeypatch.chdir(tmp_path / "cwd")
    monkeypatch.setattr(world_cli, "load_predictor", lambda *a, **k: _FakeWorld())
    return Workspace(tmp_path)


def forecast(ws: Workspace, out: Path, *extra: str) -> list[str]:
    return ["forecast", "--checkpoint", str(ws.inp / "run"), "--data", str(ws.inp / "index.json"),
            "--scene", "s2", "--steps", "2", "--out", str(out), *extra]


def refused(base: Path, argv: list[str], error: type[BaseException], match: str, capsys) -> str:
    """Run ``argv`` plainly and under --debug: exit 1, one line, exactly ``error`` matching ``match``,
    and nothing under ``base`` written, changed or removed. Returns the one-line message."""
    before = _snapshot(base, base / "cwd")
    capsys.readouterr()
    assert main(argv) == 1
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and err.startswith("occtens "), err
    with pytest.raises(error, match=match) as ei:
        main(["--debug", *argv])
    assert type(ei.value) is error, f"{type(ei.value).__name__}: {ei.value}"
    assert _snapshot(base, base / "cwd") == before, "a refused command wrote, changed or removed a file"
    assert not list((base / "cwd").iterdir()), "a refused command wrote into the working directory"
    return err


def no_partials(base: Path) -> None:
    left = [p for p in base.rglob(".*") if ".partial-" in p.name or ".old-" in p.name]
    assert not left, f"temporary folders left behind: {left}"


# ------------------------------------------------------------------ forecast
def test_forecast_out_the_dataset_root_is_refused(ws, capsys):
    """Finding 1: forecast --out DATA replaced DATA/annotations.json (10,163 -> 542 bytes)."""
    ws.index()
    root = ws.inp / "ds"
    refused(ws.base, forecast(ws, root), OutputError,
            rf"^--out {re.escape(str(root))}: is the data root of {re.escape(str(ws.inp / 'index.json'))} "
            rf"\({re.escape(str(root))}\); write the output elsewhere$", capsys)


def test_forecast_out_inside_the_dataset_root_is_refused(ws, capsys):
    ws.index()
    out = ws.inp / "ds" / "gts" / "fc"
    refused(ws.base, forecast(ws, out), OutputError,
            rf"^--out {re.escape(str(out))}: lies inside the data root of .*index\.json \(.*ds\); write the output "
            "outside it$", capsys)


def test_forecast_out_a_folder_holding_the_data_is_refused(ws, capsys):
    ws.index()
    refused(ws.base, forecast(ws, ws.inp), OutputError,
            rf"^--out {re.escape(str(ws.inp))}: holds the data root of .*index\.json", capsys)


def test_forecast_into_a_folder_of_the_users_is_refused(ws, capsys):
    """Forecast wrote its files among the user's; now only a new, empty or earlier forecast folder."""
    ws.index()
    mine = ws.out / "notes"
    mine.mkdir()
    (mine / "annotations.json").write_text("my own annotations")
    refused(ws.base, forecast(ws, mine), OutputError,
            r"notes: folder is not empty \(it holds 'annotations\.json'\) and is not an earlier `occtens forecast` "
            r"output \(no \.occtens-output\.json\); write to a new or empty folder$", capsys)


def test_forecast_replaces_its_own_earlier_output_whole(ws, capsys):
    ws.index()
    fc = ws.out / "fc"
    assert main(forecast(ws, fc)) == 0
    assert {p.name for p in fc.iterdir()} == FORECAST_FILES and output_marker(fc) == "forecast"
    stale = fc / "gts" / "old-scene" / "old-tok" / "labels.npz"
    stale.parent.mkdir(parents=True)
    stale.write_bytes(b"from an earlier forecast")
    assert main(forecast(ws, fc, "--start", "3")) == 0
    assert not stale.exists() and {p.name for p in fc.iterdir()} == FORECAST_FILES
    assert [t for t in json.loads((fc / "annotations.json").read_text())["scene_infos"]["s2"]] == [
        "s2-forecast-00", "s2-forecast-01"]
    no_partials(ws.base)
    # the forecast folder reads as a dataset; forecasting from that index into the folder again is
    # allowed (its files are forecast's own), and replaces it
    (ws.out / "fc.json").write_text(json.dumps(read_occ3d(fc, grid=TINY).to_dict()))
    assert main(["forecast", "--checkpoint", str(ws.inp / "run"), "--data", str(ws.out / "fc.json"), "--scene", "s2",
                 "--steps", "1", "--out", str(fc)]) == 0
    assert list(json.loads((fc / "annotations.json").read_text())["scene_infos"]["s2"]) == ["s2-forecast-00"]


def test_forecast_replaces_an_output_written_before_markers(ws):
    """A forecast folder of an earlier version (no marker, nothing but forecast files) is still its own."""
    ws.index()
    fc = ws.out / "fc"
    assert main(forecast(ws, fc)) == 0
    (fc / OUTPUT_MARKER).unlink()
    assert main(forecast(ws, fc)) == 0 and output_marker(fc) == "forecast"


def test_forecast_disk_full_keeps_the_old_folder_and_names_it(ws, capsys, monkeypatch):
    """Finding 9: a full disk mid-forecast left a mix of old and new files and 'file system: No space
    left on device'. A write that fails as f.write does (ENOSPC, no file name) is simulated."""
    ws.index()
    fc = ws.out / "fc"
    assert main(forecast(ws, fc)) == 0
    before = _snapshot(ws.base, ws.base / "cwd")

    def full(path, frames, *a, **k):
        with open(path, "wb") as f:  # a partly written file in the new folder, as a full disk leaves one
            f.write(b"GIF89a")
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(world_cli, "save_animation", full)
    capsys.readouterr()
    assert main(forecast(ws, fc, "--start", "3")) == 1
    err = capsys.readouterr().err
    assert err == (f"occtens forecast: error: {fc}: No space left on device (writing the forecast output beside it "
                   f"as .fc.partial-{os.getpid()}; that was removed, the folder is as it was)\n"), err
    assert _snapshot(ws.base, ws.base / "cwd") == before
    no_partials(ws.base)


def _mount_tmpfs(where: Path, size: str) -> None:
    if os.geteuid() != 0:
        pytest.skip("a small tmpfs needs root (mount -t tmpfs); the simulated ENOSPC test covers the logic")
    where.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({r.stderr.strip() or r.returncode})")


def test_forecast_on_a_really_full_disk(ws, capsys):
    """The same on a 1 MiB tmpfs filled up after the first forecast (where the platform allows a mount)."""
    ws.index()
    disk = ws.base / "disk"
    _mount_tmpfs(disk, "1m")
    try:
        fc = disk / "fc"
        assert main(forecast(ws, fc)) == 0
        fd = os.open(disk / "filler", os.O_WRONLY | os.O_CREAT)
        try:
            while True:
                os.write(fd, b"\0" * 4096)
        except OSError as e:
            assert e.errno == errno.ENOSPC
        finally:
            os.close(fd)
        before = _snapshot(ws.base, ws.base / "cwd")
        capsys.readouterr()
        assert main(forecast(ws, fc, "--start", "3")) == 1
        err = capsys.readouterr().err
        assert err.startswith(f"occtens forecast: error: {fc}: No space left on device (writing the forecast output "
                              "beside it"), err
        assert _snapshot(ws.base, ws.base / "cwd") == before
        no_partials(disk)
    finally:
        subprocess.run(["umount", str(disk)], check=False)


@pytest.fixture(scope="module")
def tiny_world(tmp_path_factory) -> tuple[Path, Path]:
    """A real tiny world model (4 steps of the tiny preset on a tiny index): (index, world run)."""
    from occtens.presets import get_preset

    from ..train.train_tiny_data import make_tiny_index

    root = tmp_path_factory.mktemp("tiny_world")
    index = make_tiny_index(root / "data", get_preset("tiny").tokenizer.grid_spec(), train_scenes=2, val_scenes=1,
                            frames=6)
    common = ["--preset", "tiny", "--data", str(index), "--no-progress", "--no-tensorboard"]
    assert main(["train", "tokenizer", *common, "--out", str(root / "tok")]) == 0
    assert main(["train", "world", *common, "--tokenizer", str(root / "tok"), "--out", str(root / "world")]) == 0
    return index, root / "world"


def test_forecast_with_a_trained_model(tiny_world, tmp_path, capsys):
    """The same rules with the real model: the data root and the run folder are refused, a new
    folder is written whole with its marker, and a second forecast replaces it."""
    index, run = tiny_world
    data_root, base = index.parent, index.parent.parent  # base/data (index.json inside), base/tok, base/world
    argv = ["forecast", "--checkpoint", str(run), "--data", str(index), "--scene", "scene-0002", "--steps", "2",
            "--out"]
    before = _snapshot(base, tmp_path)
    for out, msg in ((data_root, f"{data_root}: is the data root of {index}"), (run, f"{run}: is the input {run}"),
                     (base, f"{base}: holds the data root of {index}")):
        capsys.readouterr()
        assert main([*argv, str(out)]) == 1
        assert msg in capsys.readouterr().err
    assert _snapshot(base, tmp_path) == before
    fc = tmp_path / "fc"
    assert main([*argv, str(fc)]) == 0 and output_marker(fc) == "forecast"
    assert {p.name for p in fc.iterdir()} == FORECAST_FILES
    first = _snapshot(fc, fc / OUTPUT_MARKER)
    assert main([*argv, str(fc), "--start", "1"]) == 0
    assert {p.name for p in fc.iterdir()} == FORECAST_FILES and _snapshot(fc, fc / OUTPUT_MARKER) != first
    no_partials(tmp_path)


# ------------------------------------------------------------------ eval
def test_eval_out_the_datasets_annotations_is_refused(ws, capsys):
    """Finding 2: eval --out DATA/annotations.json replaced the dataset's annotations with the report."""
    data = ws.index()
    ann = ws.inp / "ds" / "annotations.json"
    refused(ws.base, ws.eval_forecast(data)[:-2] + ["--out", str(ann)], OutputError,
            rf"^--out {re.escape(str(ann))}: lies inside the data root of {re.escape(str(data))} "
            rf"\({re.escape(str(ws.inp / 'ds'))}\); write the output outside it$", capsys)


def test_eval_out_a_new_file_inside_the_data_root_is_refused(ws, capsys):
    data = ws.index()
    out = ws.inp / "ds" / "reports" / "r.json"
    refused(ws.base, ws.eval_forecast(data)[:-2] + ["--out", str(out)], OutputError,
            r"r\.json: lies inside the data root of .*index\.json", capsys)


def test_eval_recon_out_inside_the_data_root_is_refused(ws, capsys):
    run, data = ws.tokenizer_run()
    out = ws.inp / "ds" / "recon.json"
    refused(ws.base, ws.recon(run, data)[:-3] + ["--out", str(out), "--no-progress"], OutputError,
            r"recon\.json: lies inside the data root of .*index\.json", capsys)


def test_eval_examples_folder_that_is_the_data_root_is_refused(ws, capsys):
    """--save-examples writes OUT_examples/ beside the report: it too stays out of the data."""
    root = ws.inp / "r_examples"
    write_occ3d_layout(root, {"s1": 12, "s2": 12}, val=("s2",))
    data = ws.inp / "index.json"
    data.write_text(json.dumps(read_occ3d(root, grid=TINY).to_dict()))
    out = ws.inp / "r.json"
    refused(ws.base, ws.eval_forecast(data, "--save-examples", "1")[:-4] + ["--out", str(out), "--save-examples", "1"],
            OutputError, rf"^--save-examples folder {re.escape(str(root))}: is the data root of .*index\.json", capsys)


# ------------------------------------------------------------------ train, tokenize
def test_train_out_inside_the_data_root_is_refused(ws, capsys):
    run, data = ws.tokenizer_run()
    out = ws.inp / "ds" / "runs" / "tok"
    refused(ws.base, ["train", "tokenizer", "--preset", "tiny", "--data", str(data), "--out", str(out),
                      "--no-progress", "--no-tensorboard"], OutputError,
            rf"^--out {re.escape(str(out))}: lies inside the data root of {re.escape(str(data))}", capsys)


def test_tokenize_out_inside_the_data_root_is_refused(ws, capsys):
    run, data = ws.tokenizer_run()
    out = ws.inp / "ds" / "tokens"
    refused(ws.base, ["tokenize", "--checkpoint", str(run), "--data", str(data), "--out", str(out), "--no-progress"],
            OutputError, rf"^--out {re.escape(str(out))}: lies inside the data root of", capsys)


# ------------------------------------------------------------------ index, check-data, render
def test_index_never_replaces_a_file_of_its_dataset(ws, capsys):
    """An index may go inside the dataset folder, new or over an earlier index, never over its files."""
    root = ws.layout()
    notes = root / "notes.json"
    notes.write_text('{"mine": true}')
    refused(ws.base, ["index", "--source", "occ3d", "--root", str(root), "--out", str(notes)], OutputError,
            rf"^--out {re.escape(str(notes))}: is a file of the dataset folder {re.escape(str(root))}, not an earlier "
            "occtens index; write the index elsewhere$", capsys)
    for _ in range(2):  # new, then over its own earlier index
        assert main(["index", "--source", "occ3d", "--root", str(root), "--out", str(root / "index.json")]) == 0
    assert json.loads(notes.read_text()) == {"mine": True}


def test_check_data_json_inside_the_data_root_is_refused(ws, capsys):
    data = ws.index()
    refused(ws.base, ws.check(data, "--json", str(ws.inp / "ds" / "p.json")), OutputError,
            r"^--json .*p\.json: lies inside the data root of", capsys)


def test_render_out_inside_the_data_root_is_refused(ws, capsys):
    data = ws.index()
    refused(ws.base, ["render", str(data), "--scene", "s1", "--frames", "0", "--out", str(ws.inp / "ds" / "x.png")],
            OutputError, r"x\.png: lies inside the data root of", capsys)


# ------------------------------------------------------------------ synth
def test_synth_force_keeps_a_folder_it_never_wrote(ws, capsys):
    """Finding 9: synth --force deleted any folder (it held .ssh/id_rsa in the trial)."""
    home = ws.inp / "home"
    (home / ".ssh").mkdir(parents=True)
    (home / ".ssh" / "id_rsa").write_text("-----BEGIN OPENSSH PRIVATE KEY-----")
    (home / "annotations.json").write_text("{}")
    refused(ws.base, ["synth", "--out", str(home), "--force", *TINY_SYNTH], OutputError,
            rf"^--out {re.escape(str(home))}: folder is not empty \(it holds '\.ssh'\) and is not an earlier "
            r"`occtens synth` output \(no \.occtens-output\.json\); write to a new or empty folder$", capsys)
    assert (home / ".ssh" / "id_rsa").read_text().startswith("-----BEGIN")


def test_synth_force_keeps_a_real_dataset_with_synths_file_names(ws, capsys):
    """A release folder holding just annotations.json, agents.json and gts/ is not taken for a synth
    output of an earlier version: its scene folders are not named as synth names them."""
    root = ws.layout()
    (root / "agents.json").write_text('{"format": "occtens-agents", "version": 1, "frame": "global", "scenes": {}}')
    refused(ws.base, ["synth", "--out", str(root), "--force", *TINY_SYNTH], OutputError,
            r"ds: folder is not empty \(it holds 'agents\.json'\) and is not an earlier `occtens synth` output", capsys)


def test_synth_force_replaces_its_own_output(ws, capsys):
    out = ws.out / "synth"
    assert main(["synth", "--out", str(out), *TINY_SYNTH]) == 0
    assert output_marker(out) == "synth"
    first = _snapshot(out, out / OUTPUT_MARKER)
    refused(ws.base, ["synth", "--out", str(out), *TINY_SYNTH], OutputError,
            r"synth: folder is not empty; pass --force to replace it whole$", capsys)
    assert main(["synth", "--out", str(out), "--force", "--seed", "1", *TINY_SYNTH]) == 0
    assert _snapshot(out, out / OUTPUT_MARKER) != first  # another seed: every file was replaced
    (out / OUTPUT_MARKER).unlink()  # written before markers existed: nothing but synth's own files
    assert main(["synth", "--out", str(out), "--force", *TINY_SYNTH]) == 0
    assert _snapshot(out, out / OUTPUT_MARKER) == first and output_marker(out) == "synth"
    no_partials(ws.base)


class _Stop(Exception):
    pass


@pytest.mark.parametrize("existing", [False, True], ids=["new folder", "earlier output"])
def test_a_failed_synth_leaves_no_tree(ws, monkeypatch, existing):
    """Finding 9: a failed synth left a partial tree that then needed --force. Now a failure leaves
    nothing new: no folder, or the earlier output as it was."""
    out = ws.out / "synth"
    if existing:
        assert main(["synth", "--out", str(out), *TINY_SYNTH]) == 0
    before = _snapshot(ws.base, ws.base / "cwd")
    real = synth_generate.generate_scene

    def half_then_fail(cfg, split, idx, out_dir, renderer=None):
        real(cfg, split, idx, out_dir, renderer)  # the scene's label files are written ...
        raise _Stop  # ... and then the run dies

    monkeypatch.setattr(synth_generate, "generate_scene", half_then_fail)
    with pytest.raises(_Stop):
        main(["synth", "--out", str(out), "--force", *TINY_SYNTH])
    assert _snapshot(ws.base, ws.base / "cwd") == before
    assert out.exists() == existing
    no_partials(ws.base)
    monkeypatch.undo()
    if not existing:  # and the next run needs no --force
        assert main(["synth", "--out", str(out), *TINY_SYNTH]) == 0
