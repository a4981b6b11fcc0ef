"""benchmarks/bench_world.py: every variant's timed step runs the inputs its model reads (the cpu preset's
priors included)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
import bench_world  # noqa: E402

from occtens.presets import get_preset  # noqa: E402
from occtens.tokenizer.scene import SceneTokenizer  # noqa: E402

PRIORS = ["world.warp_prior=true", "world.motion_prior=true", "world.pose_head=gaussian", "world.motion_prior_order=2"]


@pytest.mark.parametrize("variant", ["tens", "ntp", "nondecomposed", "no-pose"])
def test_every_variant_times_a_step_with_the_priors(variant):
    cfg = bench_world.world_config("tiny", window=4, variant=variant, overrides=PRIORS)
    assert cfg.pose_token == (variant != "no-pose") and cfg.warp_prior == (variant != "no-pose")
    assert cfg.variant == ("tens" if variant == "no-pose" else variant)
    batch = bench_world.random_batch(cfg, 4)
    assert ("prior" in batch) == cfg.warp_prior and ("pose_lags" in batch) == (cfg.motion_prior_order > 1)
    if "pose_lags" in batch:  # lag 1 first: frame t's lags are the poses of t - 1, t - 2
        assert torch.equal(batch["pose_lags"][0, 3, 0], batch["pose"][0, 2])
        assert torch.equal(batch["pose_lags"][0, 3, 1], batch["pose"][0, 1])
    tok = SceneTokenizer(get_preset("tiny").tokenizer).eval()
    assert bench_world.time_step(cfg, tok, 4, "fp32", steps=1, warmup=0) > 0


def test_unknown_variant_is_refused():
    with pytest.raises(ValueError, match="unknown variant 'nope'"):
        bench_world.world_config("tiny", variant="nope")
