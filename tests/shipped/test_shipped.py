"""Shipped weights: export round trip on a tiny world run, checksum refusals, the figure comparison,
the synth-arguments check, and the evaluation API the export measures with."""

from __future__ import annotations

import importlib.util
import json
import shutil
from pathlib import Path

import pytest
import torch

from occtens.cli import main
from occtens.data.index import SceneIndex
from occtens.data.windows import collate_windows
from occtens.eval.api import EvalOptions, evaluate, spread_positions
from occtens.eval.batch import predictor_view
from occtens.eval.loop import EvalConfig, make_windows
from occtens.shipped import (EXPORT_FILES, MANIFEST_FILE, TOLERANCE, ShippedWeightsError, check_figure_set,
                             compare_figures, evaluate_figures, load_shipped, synth_provenance, verify_shipped)
from occtens.world import load_predictor

# the tiny index / tokenizer / world-run fixtures of tests/world/conftest.py, shared rather than rebuilt
_spec = importlib.util.spec_from_file_location("world_fixtures", Path(__file__).parents[1] / "world" / "conftest.py")
_world_fixtures = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_world_fixtures)
tiny_runs = _world_fixtures.tiny_runs
tiny_world_run = _world_fixtures.tiny_world_run


@pytest.fixture(scope="module")
def tiny_export(tiny_runs, tiny_world_run, tmp_path_factory):
    """``occtens export-weights`` of the tiny world run into ROOT/tiny: the whole split and 2 windows."""
    index, tok = tiny_runs
    root = tmp_path_factory.mktemp("shipped")
    # the fixtures train through main(argv) inside pytest, so their run.json records pytest's
    # sys.argv: the commands they ran are given instead, as for a run whose record is incomplete
    common = f"--preset tiny --data {index} --no-progress --no-tensorboard"
    assert main(["export-weights", "--world", str(tiny_world_run), "--out", str(root / "tiny"), "--data", str(index),
                 "--eval-windows", "all", "2", "--world-wall-minutes", "0.5", "--no-progress",
                 "--tokenizer-command", f"occtens train tokenizer {common} --out {tok}",
                 "--world-command", f"occtens train world {common} --tokenizer {tok} --out {tiny_world_run}",
                 "--world-command", f"occtens train world --data {index} --tokenizer {tok} --out {tiny_world_run} "
                                    "--resume --max-steps 2"]) == 0
    return root, root / "tiny"


def _copy(folder: Path, tmp_path: Path) -> Path:
    dst = tmp_path / folder.name
    shutil.copytree(folder, dst)
    return dst


def test_export_holds_what_load_predictor_needs_and_its_record(tiny_export, tiny_world_run, tiny_runs):
    root, folder = tiny_export
    index_path, tok_run = tiny_runs
    files = sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file())
    assert files == sorted([*EXPORT_FILES, MANIFEST_FILE])
    for name in EXPORT_FILES:  # byte copies of the run's files
        assert (folder / name).read_bytes() == (tiny_world_run / name).read_bytes(), name
    m = verify_shipped(folder)
    assert load_shipped("tiny", root=root) == folder
    assert m["total_bytes"] == sum((folder / n).stat().st_size for n in EXPORT_FILES)
    assert m["dtypes"] == {"model.safetensors": ["F32"], "tokenizer/model.safetensors": ["F32"]}
    # provenance from the runs' own records
    assert m["world"]["recorded_argv"] == json.loads((tiny_world_run / "run.json").read_text())["argv"]
    assert m["world"]["command"].startswith("occtens train world --preset tiny")
    assert m["world"]["command_source"] == "given to occtens export-weights"
    # a run resumed under other settings: every invocation in order, the first names the preset
    assert len(m["world"]["commands"]) == 2 and m["world"]["commands"][0] == m["world"]["command"]
    assert m["world"]["commands"][1].endswith("--resume --max-steps 2")
    assert len(m["tokenizer"]["commands"]) == 1
    assert m["world"]["preset"] == "tiny" and m["world"]["wall_seconds"] == 30.0
    csv_steps = [int(line.split(",")[0]) for line in (tiny_world_run / "metrics.csv").read_text().splitlines()[1:]]
    assert m["world"]["steps"] == max(csv_steps) > 0
    assert m["world"]["train_loop_seconds"] > 0
    assert m["tokenizer"]["run"] == str(Path(tok_run).resolve())
    assert m["tokenizer"]["command"].startswith("occtens train tokenizer")
    assert m["tokenizer"]["config"]["tokenizer"]["codebook_size"] > 0
    assert m["data"]["synth_args"] is None  # the tiny index is not synthetic
    # figure sets: the whole split and the recorded 2-window subset; the test re-checks the smaller
    whole, sub = m["figures"]
    cfg = json.loads((folder / "config.json").read_text())["config"]  # the tiny preset: 2 + 2 frames
    assert (whole["history"], whole["future"]) == (cfg["history"], cfg["future"]) == (2, 2)
    n_windows = len(make_windows(SceneIndex.load(index_path), "val", EvalConfig(history=2, future=2)))
    assert whole["windows"] == "all" and whole["num_windows"] == n_windows
    assert sub["num_windows"] == 2 and len(sub["windows"]) == 2 and len(sub["frames"]) == 2
    assert check_figure_set(m) is sub or check_figure_set(m) == sub
    assert set(whole["forecast"]) >= set(TOLERANCE["forecast"]) and set(whole["planning"]) >= set(TOLERANCE["planning"])
    assert "--eval-windows all 2" in m["created_by"]


def test_recorded_figures_repeat_exactly_and_drift_is_caught(tiny_export, tiny_runs):
    _, folder = tiny_export
    m = verify_shipped(folder)
    index = SceneIndex.load(tiny_runs[0])
    sub = check_figure_set(m)
    again = evaluate_figures(folder, index, "val", windows=sub["windows"], frames=sub["frames"])
    zero = {g: {k: 0.0 for k in tol} for g, tol in TOLERANCE.items()}
    assert compare_figures(sub, again, zero) == []  # same machine, same files: the very same figures
    drifted = json.loads(json.dumps(again))
    drifted["forecast"]["miou_1s"] += 0.6  # beyond the 0.5-point tolerance
    drifted["planning"]["l2_at_1s"] += 0.01  # within 0.05 m (the tiny model forecasts 1 s: no 2 s / 3 s)
    problems = compare_figures(sub, drifted, m["tolerance"])
    assert len(problems) == 1 and problems[0].startswith("forecast.miou_1s")


def test_compare_figures_hand_made():
    tol = {"forecast": {"miou_1s": 0.5}, "planning": {"l2_at_1s": 0.05}}
    rec = {"forecast": {"miou_1s": 10.0}, "planning": {"l2_at_1s": 1.0}}
    assert compare_figures(rec, {"forecast": {"miou_1s": 10.5}, "planning": {"l2_at_1s": 0.95}}, tol) == []
    got = compare_figures(rec, {"forecast": {"miou_1s": 9.4}, "planning": {"l2_at_1s": None}}, tol)
    assert [p.split(":")[0] for p in got] == ["forecast.miou_1s", "planning.l2_at_1s"]
    assert compare_figures(rec, {"forecast": {}, "planning": {"l2_at_1s": 1.0}}, tol)[0].startswith("forecast.miou_1s")


def test_changed_missing_or_unlisted_files_are_refused_by_name(tiny_export, tmp_path):
    _, folder = tiny_export
    bad = _copy(folder, tmp_path / "flip")
    blob = bytearray((bad / "model.safetensors").read_bytes())
    blob[-1] ^= 0xFF
    (bad / "model.safetensors").write_bytes(bytes(blob))
    with pytest.raises(ShippedWeightsError, match=r"model\.safetensors: SHA-256 .* \(the file was changed\)"):
        verify_shipped(bad)
    with pytest.raises(ShippedWeightsError, match=r"model\.safetensors"):
        load_shipped(bad.name, root=bad.parent)
    assert load_shipped(bad.name, root=bad.parent, verify=False) == bad  # asked not to verify

    short = _copy(folder, tmp_path / "short")
    p = short / "tokenizer" / "model.safetensors"
    p.write_bytes(p.read_bytes()[:-8])
    with pytest.raises(ShippedWeightsError, match=r"tokenizer/model\.safetensors: \d+ bytes, .* records \d+"):
        verify_shipped(short)

    gone = _copy(folder, tmp_path / "gone")
    (gone / "tokenizer" / "config.json").unlink()
    with pytest.raises(ShippedWeightsError, match=r"tokenizer/config\.json: missing"):
        verify_shipped(gone)

    extra = _copy(folder, tmp_path / "extra")
    (extra / "notes.txt").write_text("hello")
    with pytest.raises(ShippedWeightsError, match=r"notes\.txt: not listed"):
        verify_shipped(extra)

    (extra / "notes.txt").unlink()
    (extra / MANIFEST_FILE).unlink()
    with pytest.raises(ShippedWeightsError, match=r"MANIFEST\.json: not found; shipped weights in .*: none"):
        load_shipped(extra.name, root=extra.parent)


def test_the_shipped_folder_loads_like_a_run_folder(tiny_export, tiny_world_run, tiny_runs):
    _, folder = tiny_export
    index = SceneIndex.load(tiny_runs[0])
    shipped, run = load_predictor(folder, index.grid), load_predictor(tiny_world_run, index.grid)
    ds = make_windows(index, "val", EvalConfig(history=2, future=2))
    batch = collate_windows([ds[0]])
    a, b = shipped.predict(predictor_view(batch, shipped)), run.predict(predictor_view(batch, run))
    assert torch.equal(a["occ"], b["occ"]) and torch.equal(a["traj"], b["traj"])


def test_export_refuses_a_tokenizer_run_that_is_not_the_models(tiny_world_run, tiny_runs, tmp_path):
    index, _ = tiny_runs
    assert main(["train", "tokenizer", "--preset", "tiny", "--data", str(index), "--out", str(tmp_path / "tok2"),
                 "--max-steps", "1", "--no-progress", "--no-tensorboard"]) == 0
    rc = main(["export-weights", "--world", str(tiny_world_run), "--out", str(tmp_path / "w"), "--data", str(index),
               "--tokenizer-run", str(tmp_path / "tok2"), "--eval-windows", "1", "--no-progress"])
    assert rc == 1 and not (tmp_path / "w" / MANIFEST_FILE).exists()


def test_synth_args_are_checked_against_the_data(tmp_path):
    data = tmp_path / "data"
    assert main(["synth", "--out", str(data), "--train-scenes", "0", "--val-scenes", "1", "--frames", "2",
                 "--seed", "3", "--quiet"]) == 0
    assert main(["index", "--source", "occ3d", "--root", str(data), "--out", str(tmp_path / "index.json")]) == 0
    index = SceneIndex.load(tmp_path / "index.json")
    rec = synth_provenance(index, tmp_path / "index.json", "--seed 3 --frames 2")
    assert rec["synth_command"] == "occtens synth --out DATA --seed 3 --frames 2"
    assert rec["synth_args"] == ["--seed", "3", "--frames", "2"]
    with pytest.raises(ValueError, match="is not what `occtens synth --seed 4 --frames 2` writes"):
        synth_provenance(index, tmp_path / "index.json", "--seed 4 --frames 2")  # another world
    with pytest.raises(ValueError, match="labels.npz: differs from what `occtens synth"):
        synth_provenance(index, tmp_path / "index.json", "--seed 3 --frames 2 --lidar-sweeps 1")  # same names
    with pytest.raises(ValueError, match="without --out"):
        synth_provenance(index, tmp_path / "index.json", "--out x")


def test_spread_positions_hand_computed():
    assert spread_positions(10, 4) == [0, 2, 5, 7]
    assert spread_positions(124, 16)[:3] == [0, 7, 15] and len(spread_positions(124, 16)) == 16
    assert spread_positions(3, 5) == [0, 1, 2]
    with pytest.raises(ValueError):
        spread_positions(3, 0)


def test_evaluate_api_subsets_and_one_pass_planning(tiny_world_run, tiny_runs):
    index = SceneIndex.load(tiny_runs[0])
    model = load_predictor(tiny_world_run, index.grid)
    both = evaluate(model, index, EvalOptions(tasks=("forecast", "planning"), windows=2))
    alone = evaluate(model, index, EvalOptions(tasks=("planning",), windows=2))["planning"]
    assert both["forecast"]["num_windows"] == 2 and both["forecast"]["windows"] == both["planning"]["windows"]
    assert both["forecast"]["history"] == 2 and both["forecast"]["future"] == 2  # the model's own window
    # planning on the forecasting pass's trajectories = planning with its own pass
    for key in ("l2_at", "collision_box", "num_windows", "windows"):
        assert both["planning"][key] == alone[key], key
    pairs = both["forecast"]["windows"]
    again = evaluate(model, index, EvalOptions(windows=pairs))["forecast"]
    assert again["miou"] == both["forecast"]["miou"] and again["windows"] == pairs
    with pytest.raises(ValueError, match="is not in split 'val'"):
        evaluate(model, index, EvalOptions(windows=[["no-such-scene", 0]]))
    with pytest.raises(ValueError, match="tasks must be"):
        evaluate(model, index, EvalOptions(tasks=("recon",)))
