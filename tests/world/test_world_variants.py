"""Every ablation trains with `occtens train world` and generates through the predictor.

(docs/architecture.md: Baselines and ablations)
"""

from __future__ import annotations

import pytest
import torch

from occtens.cli import main
from occtens.data.index import SceneIndex
from occtens.presets import get_preset
from occtens.world import load_predictor

from .test_world_predictor import _batch


@pytest.mark.parametrize("sets", [["world.variant=ntp"], ["world.variant=nondecomposed"], ["world.pose_token=false"]],
                         ids=["ntp", "nondecomposed", "no-pose"])
def test_variant_trains_and_generates(tiny_runs, tmp_path, sets):
    index, tok = tiny_runs
    out = tmp_path / "w"
    args = ["train", "world", "--preset", "tiny", "--data", str(index), "--tokenizer", str(tok), "--out", str(out),
            "--max-steps", "2", "--no-progress", "--no-tensorboard"]
    for s in sets:
        args += ["--set", s]
    assert main(args) == 0
    pred = load_predictor(out, SceneIndex.load(index).grid)
    res = pred.predict(_batch(index))
    assert res["occ"].shape == (2, 2, 32, 32, 4)
    if pred.model.cfg.pose_token:
        assert res["traj"].shape == (2, 2, 2)
    else:
        assert "traj" not in res
        with pytest.raises(ValueError, match="no pose token"):
            pred.predict_controlled(_batch(index), torch.zeros(2, 2, 3))


def test_scale_count_variant_trains_and_generates(tiny_runs, tmp_path):
    index, _ = tiny_runs
    tok = tmp_path / "tok2"
    assert main(["train", "tokenizer", "--preset", "tiny", "--data", str(index), "--out", str(tok), "--set",
                 "tokenizer.scales=[1,4]", "--no-progress", "--no-tensorboard"]) == 0
    out = tmp_path / "w"
    assert main(["train", "world", "--preset", "tiny", "--data", str(index), "--tokenizer", str(tok), "--out", str(out),
                 "--max-steps", "2", "--no-progress", "--no-tensorboard"]) == 0
    pred = load_predictor(out, SceneIndex.load(index).grid)
    assert pred.model.cfg.scales == (1, 4)
    assert pred.predict(_batch(index))["occ"].shape == (2, 2, 32, 32, 4)


@pytest.mark.parametrize("n", [2, 4, 6, 8])
def test_scale_presets(n):
    p = get_preset(f"cpu-scales{n}")
    assert len(p.tokenizer.scales) == n and p.tokenizer.scales[0] == 1 and p.tokenizer.scales[-1] == 25
    assert p.world.scales == p.tokenizer.scales
