"""The default synthetic world looks like Occ3D: every row of ``occtens data stats``
within the band spanned by the two real fixture frames (and, for the motion rows, the fixture
pickle's 81 keyframes). Slow: it generates 12 default scenes (the ego's yaw-rate percentile varies
from scene to scene: 4 scenes give anything from 9 to 20 deg/s)."""

from __future__ import annotations

from pathlib import Path

import pytest

from occtens.data.readers.occ3d import read_occ3d
from occtens.data.readers.occworld import read_occworld_pkl
from occtens.data.stats import FRAME_STATS, index_stats, label_files_stats, reference_band
from occtens.data.synthetic import SynthConfig, generate_dataset
from occtens.grid import OCC3D_NUSCENES

FIX = Path(__file__).resolve().parents[1] / "fixtures" / "nuscenes"
MOTION_ROWS = ("ego_yaw_rate_p90_dps", "pedestrians_moving_pct")  # the motion rows


@pytest.mark.slow
def test_default_world_statistics_are_within_the_real_frames_band(tmp_path):
    if not (FIX / "nuscenes_mini_infos_val.pkl").is_file():
        pytest.skip(f"real fixtures not found at {FIX}")
    real = label_files_stats([FIX / f"occ3d_frame_{k}_labels.npz" for k in "ab"], OCC3D_NUSCENES)
    poses = index_stats(read_occworld_pkl(FIX / "nuscenes_mini_infos_val.pkl", tmp_path / "none"), "fixture")
    generate_dataset(tmp_path / "s", SynthConfig(train_scenes=10, val_scenes=2, workers=2))
    synth = index_stats(read_occ3d(tmp_path / "s"), "synth", max_frames=60)
    out = []
    for row, _ in FRAME_STATS:
        lo, hi = reference_band([r.value[row.key] for r in real])
        if not lo <= synth.value[row.key] <= hi:
            out.append(f"{row.key} {synth.value[row.key]:.2f} not in [{lo:.2f}, {hi:.2f}]")
    for key in MOTION_ROWS:
        lo, hi = reference_band([poses.value[key]])
        if not lo <= synth.value[key] <= hi:
            out.append(f"{key} {synth.value[key]:.2f} not in [{lo:.2f}, {hi:.2f}]")
    assert not out, out
