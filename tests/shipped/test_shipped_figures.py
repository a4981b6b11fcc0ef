"""The shipped weights (weights/cpu) load, verify their checksums and reproduce their recorded val
figures on the synthetic val set, which this test writes itself with the recorded command.

Slow: it synthesizes the val worlds the manifest's check set needs (its ``synth_val_scenes``;
a synthetic val world depends on the seed and its index only, so ``--train-scenes 0`` writes the
very same ones) and runs the world model over the recorded windows. ``OCCTENS_WEIGHTS`` points
it at another folder of shipped weights (e.g. a trial export).
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from occtens.cli import main
from occtens.data.index import SceneIndex
from occtens.shipped import (MANIFEST_FILE, SHIPPED_ROOT, TOLERANCE, WEIGHTS_ENV, check_figure_set,
                             compare_figures, evaluate_figures, load_shipped, verify_shipped)

NAME = "cpu"


@pytest.mark.slow
def test_shipped_weights_reproduce_their_recorded_figures(tmp_path):
    manifest_path = Path(os.environ.get(WEIGHTS_ENV) or SHIPPED_ROOT) / NAME / MANIFEST_FILE
    if not manifest_path.is_file():
        pytest.skip(f"{manifest_path} absent: no shipped weights yet (`occtens export-weights` writes them)")
    folder = load_shipped(NAME)  # verifies every file's size and SHA-256 first
    manifest = verify_shipped(folder)
    for group, tol in TOLERANCE.items():  # the recorded tolerance is the stated one, not looser
        assert manifest["tolerance"][group] == tol, group
    fig = check_figure_set(manifest)
    synth = manifest["data"]["synth_args"]
    assert synth is not None, f"{manifest_path}: records no synth command, so its val set cannot be written again"

    data, index_path = tmp_path / "data", tmp_path / "index.json"
    assert main(["synth", "--out", str(data), *synth, "--train-scenes", "0",
                 "--val-scenes", str(fig["synth_val_scenes"]), "--workers", "2", "--quiet"]) == 0
    assert main(["index", "--source", "occ3d", "--root", str(data), "--out", str(index_path)]) == 0
    index = SceneIndex.load(index_path)

    def recorded(spec):
        return None if spec == "all" else spec

    measured = evaluate_figures(folder, index, fig["split"], windows=recorded(fig["windows"]),
                                frames=recorded(fig["frames"]))
    assert measured["num_windows"] == fig["num_windows"] and measured["num_frames"] == fig["num_frames"]
    problems = compare_figures(fig, measured, manifest["tolerance"])
    assert not problems, "shipped weights drifted from MANIFEST.json:\n" + "\n".join(problems)
