"""The run layout lives in one place (occtens.runs): every file of a tokenizer run, a world run, a
token cache and a shipped export, the modules that read or write them use it, and the names the
trainer spells on its own side agree with it."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

import occtens
from occtens import runs
from occtens.pretrained import CheckpointError, ShippedWeightsError
from occtens.runs import ModelFolder, TokenCache, TokenizerRun, TrainRun, WorldRun

PACKAGE = Path(occtens.__file__).parent
SHIPPED = PACKAGE.parent / "weights" / "cpu"


def test_the_trainer_spells_the_same_names():
    from occtens.train import inputs, lock, trainer

    assert (runs.METRICS_CSV, runs.TB_DIR, runs.CKPT_DIR, runs.TRAIN_CONFIG_FILE) == (
        trainer.METRICS_CSV, trainer.TB_DIR, trainer.CKPT_DIR, trainer.TRAIN_CONFIG_FILE)
    assert runs.LOCK_FILE == lock.LOCK_FILE and runs.RUN_RECORD == inputs.RUN_RECORD


def test_the_names_other_modules_import_are_the_layouts():
    from occtens import demo, pretrained, shipped
    from occtens.train import tokenizer_stage
    from occtens.world import predictor

    assert predictor.MOTION_FILE == tokenizer_stage.MOTION_FILE == runs.MOTION_FILE
    assert predictor.TOKENIZER_DIR == runs.TOKENIZER_DIR
    assert (tokenizer_stage.RECIPE_FILE, tokenizer_stage.MOTION_REPORT_FILE) == (runs.RECIPE_FILE,
                                                                                 runs.MOTION_REPORT_FILE)
    assert pretrained.MANIFEST_FILE == shipped.MANIFEST_FILE == runs.MANIFEST_FILE
    assert shipped.EXPORT_FILES == WorldRun.EXPORT_FILES
    assert demo.WORLD_FILES == WorldRun.PREDICTOR_FILES
    assert set(WorldRun.EXPORT_FILES) == set(WorldRun.PREDICTOR_FILES) | {runs.RUN_RECORD}


def test_every_file_of_a_run_has_its_path(tmp_path):
    w = WorldRun(str(tmp_path))  # a str is taken, held as a Path
    assert w.path == tmp_path and Path(w) == tmp_path and str(w) == str(tmp_path)
    rel = {k: getattr(w, k).relative_to(tmp_path).as_posix() for k in (
        "config", "weights", "manifest", "motion_tokenizer", "run_record", "train_config", "metrics_csv",
        "tensorboard", "checkpoints", "lock", "tokens")}
    assert rel == {"config": "config.json", "weights": "model.safetensors", "manifest": "MANIFEST.json",
                   "motion_tokenizer": "motion_tokenizer.json", "run_record": "run.json",
                   "train_config": "train_config.json", "metrics_csv": "metrics.csv", "tensorboard": "tb",
                   "checkpoints": "checkpoints", "lock": "train.lock", "tokens": "tokens"}
    assert isinstance(w.tokenizer, TokenizerRun) and w.tokenizer.config == tmp_path / "tokenizer" / "config.json"
    assert w.token_cache("val") == TokenCache(tmp_path / "tokens" / "val")
    t = TokenizerRun(tmp_path)
    assert (t.recipe.name, t.motion_tokenizer.name, t.motion_report.name) == (
        "tokenizer_recipe.json", "motion_tokenizer.json", "motion_tokenizer_report.json")
    assert isinstance(t, TrainRun) and isinstance(t, ModelFolder)
    c = TokenCache(tmp_path)
    assert (c.manifest.name, c.motion_tokenizer.name) == ("manifest.json", "motion_tokenizer.json")
    assert TokenCache.scene_relpath("scene-0103") == "scenes/scene-0103.npz"
    assert c.scene_file("scene-0103") == tmp_path / "scenes" / "scene-0103.npz"
    with pytest.raises(AttributeError):  # frozen
        w.path = tmp_path / "other"  # type: ignore[misc]
    assert w == WorldRun(tmp_path) and hash(w) == hash(WorldRun(tmp_path))


def test_a_plain_folder_verifies_as_none_and_a_missing_manifest_is_refused_when_required(tmp_path):
    w = WorldRun(tmp_path)
    assert w.verify() is None and w.read_manifest() is None
    assert w.missing(WorldRun.EXPORT_FILES) == list(WorldRun.EXPORT_FILES)
    with pytest.raises(ShippedWeightsError, match="MANIFEST.json: not found"):
        w.verify(manifest_required=True)
    with pytest.raises(CheckpointError, match="config.json: not found"):
        w.load()


@pytest.mark.skipif(not (SHIPPED / "MANIFEST.json").is_file(), reason="no shipped weights in weights/cpu")
def test_the_shipped_export_is_a_world_run():
    w = WorldRun(SHIPPED)
    man = w.verify()
    assert man == json.loads((SHIPPED / "MANIFEST.json").read_text()) == w.read_manifest()
    assert sorted(man["files"]) == sorted(WorldRun.EXPORT_FILES) and w.missing(WorldRun.EXPORT_FILES) == []
    # the tokenizer copy is vouched for by the export's manifest (its parent's)
    assert w.tokenizer.covering_manifest() == SHIPPED.resolve() and w.tokenizer.verify() == man
    tok = w.tokenizer.load(frozen=True)
    assert not any(p.requires_grad for p in tok.parameters())
    assert w.tokenizer_record()["weights_sha256"]


def test_no_module_spells_a_run_file_name_but_the_layout():
    """The names only runs.py may write as a literal (anywhere else: import the constant or use a run)."""
    names = [runs.MOTION_FILE, runs.MOTION_REPORT_FILE, runs.RECIPE_FILE, runs.MANIFEST_FILE, runs.WEIGHTS_FILE]
    pattern = re.compile("|".join(re.escape(f'"{n}"') for n in names))
    hits = [f"{p.relative_to(PACKAGE)}:{i}" for p in sorted(PACKAGE.rglob("*.py")) if p.name != "runs.py" or
            p.parent != PACKAGE for i, line in enumerate(p.read_text().splitlines(), 1) if pattern.search(line)]
    assert not hits, f"a run's file name spelled outside occtens/runs.py: {hits}"
