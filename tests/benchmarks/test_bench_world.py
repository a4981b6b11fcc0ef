"""The training step ``benchmarks/bench_world.py`` times (:mod:`occtens.bench.train_step`): every variant's
step runs the inputs its model reads (the cpu preset's priors included)."""

from __future__ import annotations

import pytest
import torch

from occtens.bench import train_step as bench_world
from occtens.presets import get_preset
from occtens.tokenizer.scene import SceneTokenizer

PRIORS = ["world.ego_priors.warp_prior=true", "world.ego_priors.motion_prior=true", "world.ego_priors.pose_head=gaussian",
          "world.ego_priors.motion_prior_order=2"]


@pytest.mark.parametrize("variant", ["tens", "ntp", "nondecomposed", "no-pose"])
def test_every_variant_times_a_step_with_the_priors(variant):
    cfg = bench_world.world_config("tiny", window=4, variant=variant, overrides=PRIORS)
    assert cfg.pose_token == (variant != "no-pose") and cfg.reads_warp_prior == (variant != "no-pose")
    assert cfg.variant == ("tens" if variant == "no-pose" else variant)
    batch = bench_world.random_batch(cfg, 4)
    assert (batch.prior is not None) == cfg.reads_warp_prior and (batch.pose_lags is not None) == (cfg.pose_lags > 1)
    if batch.pose_lags is not None:  # lag 1 first: frame t's lags are the poses of t - 1, t - 2
        assert torch.equal(batch.pose_lags[0, 3, 0], batch.pose[0, 2])
        assert torch.equal(batch.pose_lags[0, 3, 1], batch.pose[0, 1])
    tok = SceneTokenizer(get_preset("tiny").tokenizer).eval()
    assert bench_world.time_step(cfg, tok, 4, "fp32", steps=1, warmup=0) > 0


def test_unknown_variant_is_refused():
    with pytest.raises(ValueError, match="unknown variant 'nope'"):
        bench_world.world_config("tiny", variant="nope")


def test_the_timed_step_trains_the_model(monkeypatch):
    """The step is timed with autograd on: each timed call (warm-up included) changes the weights."""
    cfg = bench_world.world_config("tiny", window=4)
    tok = SceneTokenizer(get_preset("tiny").tokenizer).eval()
    seen = []
    real = torch.optim.AdamW.step

    def step(self, *a, **k):
        seen.append(sum(float(p.grad.abs().sum()) for g in self.param_groups for p in g["params"] if p.grad is not None))
        return real(self, *a, **k)

    monkeypatch.setattr(torch.optim.AdamW, "step", step)
    assert bench_world.time_step(cfg, tok, 4, "fp32", steps=2, warmup=1) > 0
    assert len(seen) == 3 and all(s > 0 for s in seen)  # 1 warm-up + 2 timed steps, each with gradients
