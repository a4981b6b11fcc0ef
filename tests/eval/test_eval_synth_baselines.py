"""The baselines on a small synthetic world (the embedded default dataset), through the real readers.

Cross-area check: ``occtens synth`` layout -> ``read_occ3d`` index -> OccWindows -> evaluation.
If ego-warp-gt does not beat copy-last at every step, either the warp or the data's pose/label
alignment is wrong.
"""

from __future__ import annotations

import pytest

from occtens.eval.baselines import ConstantVelocityPlanner, CopyLast, EgoWarpGT, GroundTruthPlanner
from occtens.eval.forecast import evaluate_forecast
from occtens.eval.loop import EvalConfig, PoseWindows, collate_pose_windows, make_windows
from occtens.eval.planning import evaluate_planning


@pytest.fixture(scope="module")
def synth_index(tmp_path_factory):
    from occtens.data.readers.occ3d import read_occ3d
    from occtens.data.synthetic.config import SynthConfig
    from occtens.data.synthetic.generate import generate_dataset

    root = tmp_path_factory.mktemp("synth")
    generate_dataset(root, SynthConfig(train_scenes=0, val_scenes=1, frames=12, seed=3))
    return read_occ3d(root)


def test_ego_warp_gt_beats_copy_last_on_synth(synth_index):
    g = synth_index.grid
    cfg = EvalConfig(history=4, future=6, batch_size=2)
    ds = make_windows(synth_index, "val", cfg)
    assert len(ds) == 3
    cl = evaluate_forecast(CopyLast(g), ds, g, cfg, progress=False)
    wg = evaluate_forecast(EgoWarpGT(g), ds, g, cfg, progress=False)
    for f in range(6):
        assert wg["miou_present"][f] > cl["miou_present"][f], f
        assert wg["iou"][f] > cl["iou"][f], f


def test_planning_on_synth_agents(synth_index):
    cfg = EvalConfig(history=4, future=6, batch_size=3)
    ds = PoseWindows(synth_index, "val", cfg)
    gt = evaluate_planning(GroundTruthPlanner(synth_index.grid), ds, cfg, collate_fn=collate_pose_windows,
                           progress=False)
    assert gt["windows_without_agents"] == 0
    assert gt["l2_at"] == pytest.approx([0.0] * 6, abs=1e-5) and gt["collision_box"] == [0.0] * 6
    cv = evaluate_planning(ConstantVelocityPlanner(synth_index.grid), ds, cfg, collate_fn=collate_pose_windows,
                           progress=False)
    assert cv["l2_at"][5] >= cv["l2_at"][0] >= 0.0
