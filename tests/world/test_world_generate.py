"""The generation loop: sampling rules, seeded reproducibility, pose forcing, the sliding window."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from occtens.world.config import SamplingConfig
from occtens.world.generate import generate, sample_logits
from occtens.world.model import TENSFormer

from .conftest import random_window, tiny_world_config


def test_sampling_filters_hand_made():
    logits = torch.log(torch.tensor([[0.5, 0.3, 0.15, 0.05]]))
    g = torch.Generator().manual_seed(0)
    assert int(sample_logits(logits, SamplingConfig(), g)) == 0  # greedy
    draws = {int(sample_logits(logits, SamplingConfig(temperature=1.0, top_k=2), g)) for _ in range(200)}
    assert draws == {0, 1}
    # top_p 0.7: the smallest set whose mass reaches 0.7 is {0, 1} (0.5 < 0.7 <= 0.8)
    draws = {int(sample_logits(logits, SamplingConfig(temperature=1.0, top_p=0.7), g)) for _ in range(200)}
    assert draws == {0, 1}
    draws = {int(sample_logits(logits, SamplingConfig(temperature=1.0, top_p=0.5), g)) for _ in range(100)}
    assert draws == {0}
    draws = {int(sample_logits(logits, SamplingConfig(temperature=1.0), g)) for _ in range(400)}
    assert draws == {0, 1, 2, 3}


def test_top_k_one_is_greedy(tiny_world, tiny_tokenizer):
    occ, pose, _ = random_window(tiny_tokenizer, tiny_world, 2, 2, seed=1)
    a = generate(tiny_world, tiny_tokenizer, occ, pose, 2)
    b = generate(tiny_world, tiny_tokenizer, occ, pose, 2, SamplingConfig(temperature=0.7, top_k=1, seed=3))
    assert torch.equal(a.occ_idx, b.occ_idx) and torch.equal(a.pose_bins, b.pose_bins)


def test_seeded_sampling_is_reproducible(tiny_world, tiny_tokenizer):
    occ, pose, _ = random_window(tiny_tokenizer, tiny_world, 2, 2, seed=2)
    s = SamplingConfig(temperature=1.0, top_p=0.95, seed=11)
    a = generate(tiny_world, tiny_tokenizer, occ, pose, 3, s)
    b = generate(tiny_world, tiny_tokenizer, occ, pose, 3, s)
    c = generate(tiny_world, tiny_tokenizer, occ, pose, 3, dataclasses.replace(s, seed=12))
    assert torch.equal(a.occ_idx, b.occ_idx) and torch.equal(a.pose_bins, b.pose_bins)
    assert not torch.equal(a.occ_idx, c.occ_idx)


def test_pose_control_forces_the_pose_tokens(tiny_world, tiny_tokenizer):
    occ, pose, _ = random_window(tiny_tokenizer, tiny_world, 2, 2, seed=4)
    forced = torch.tensor([[[4, 3, 2], [0, 0, 0], [1, 2, 1]], [[2, 1, 0], [3, 3, 2], [4, 0, 1]]])
    free = generate(tiny_world, tiny_tokenizer, occ, pose, 3, SamplingConfig(temperature=1.0, seed=0))
    gen = generate(tiny_world, tiny_tokenizer, occ, pose, 3, SamplingConfig(temperature=1.0, seed=0), force_pose_BF3=forced)
    assert torch.equal(gen.pose_bins, forced)
    assert not torch.equal(gen.occ_idx, free.occ_idx)  # the scene follows the command
    with pytest.raises(ValueError, match="forced pose bins"):
        generate(tiny_world, tiny_tokenizer, occ, pose, 2, force_pose_BF3=forced)


def test_sliding_window_rolls_past_the_context(tiny_tokenizer):
    """A rollout longer than the context runs; until the first slide it equals a roomier model's."""
    torch.manual_seed(0)
    small = TENSFormer(tiny_world_config(tiny_tokenizer, context_frames=4)).eval()
    big = TENSFormer(tiny_world_config(tiny_tokenizer, context_frames=12)).eval()
    big.load_state_dict(small.state_dict())
    occ, pose, _ = random_window(tiny_tokenizer, small, 1, 2, seed=8)
    long = generate(small, tiny_tokenizer, occ, pose, 9)
    ref = generate(big, tiny_tokenizer, occ, pose, 9)
    assert long.occ_idx.shape == (1, 9, small.cfg.occ_tokens_per_frame)
    assert torch.equal(long.occ_idx[:, :2], ref.occ_idx[:, :2])  # frames 2, 3 of the window: no slide yet


def test_history_longer_than_the_window_is_refused(tiny_world, tiny_tokenizer):
    occ, pose, _ = random_window(tiny_tokenizer, tiny_world, 1, 5, seed=0)
    with pytest.raises(ValueError, match="history of 5 frames"):
        generate(tiny_world, tiny_tokenizer, occ, pose, 1)


@pytest.mark.slow
def test_paper_preset_trains_a_step_and_generates_six_frames():
    from occtens.presets import get_preset
    from occtens.tokenizer.scene import SceneTokenizer
    from occtens.train.world_stage import world_loss
    from occtens.world.model import WorldBatch, flatten_scales

    p = get_preset("paper")
    assert p.world.tokens_per_frame == 1377 and p.world.width == 128
    torch.manual_seed(0)
    tok = SceneTokenizer(p.tokenizer).eval()
    model = TENSFormer(p.world)
    T = 4
    idx = [torch.randint(0, 4096, (T, s, s)) for s in p.world.scales]
    occ = flatten_scales(idx)[None]
    pose = torch.zeros(1, T, 3, dtype=torch.long)
    with torch.no_grad():
        nxt = tok.teacher_forcing_inputs(idx).reshape(1, T, -1, p.world.code_dim)
    batch = WorldBatch(occ=occ, pose=pose, pose_valid=torch.ones(1, T, dtype=torch.bool), next_in=nxt)
    loss, _ = world_loss(model(batch), batch, p.world, p.world_recipe)
    loss.backward()
    assert torch.isfinite(loss) and model.occ_head.weight.grad is not None
    gen = generate(model.eval(), tok, occ, pose, 6)
    assert gen.occ_idx.shape == (1, 6, 1376) and gen.pose_bins.shape == (1, 6, 3)
