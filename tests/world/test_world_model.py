"""TENSFormer: masks by perturbation, cached generation vs teacher forcing, layouts."""

from __future__ import annotations

import pytest
import torch

from occtens.world.generate import run_generation
from occtens.world.layers import block_prefix_attention
from occtens.world.model import TENSFormer, flatten_scales, unflatten_scales

from .conftest import random_window, tiny_world_config


def test_block_prefix_attention_equals_dense_mask():
    torch.manual_seed(0)
    q, k, v = (torch.randn(2, 3, 9, 4, dtype=torch.float64) for _ in range(3))
    ends = [1, 2, 6, 9]
    mask = torch.zeros(9, 9, dtype=torch.bool)
    start = 0
    for e in ends:
        mask[start:e, :e] = True
        start = e
    ref = torch.nn.functional.scaled_dot_product_attention(q, k, v, attn_mask=mask)
    assert torch.allclose(block_prefix_attention(q, k, v, 0, ends), ref, atol=1e-12)


def test_flatten_round_trip():
    idx = [torch.randint(0, 9, (2, 3, s, s)) for s in (1, 2, 4)]
    flat = flatten_scales(idx)
    assert flat.shape == (2, 3, 21)
    assert all(torch.equal(a, b) for a, b in zip(unflatten_scales(flat, (1, 2, 4)), idx))
    assert torch.equal(flat[..., 1:5], idx[1].flatten(-2))  # row-major within a scale


def test_layout_sizes_paper():
    from occtens.world.config import WorldConfig

    cfg = WorldConfig()
    assert cfg.tokens_per_frame == 1377
    assert cfg.frame_block_ends == (1, 2, 27, 127, 352, 752, 1377)


def _perturb_outputs(model, tok, frame: int, pos: int):
    """Teacher-forced logits of a window before / after changing frame `frame`'s token `pos`
    (pos 0 = the pose token, else scene token pos - 1)."""
    occ, pose, _ = random_window(tok, model, 1, 4, seed=3)
    cfg = model.cfg

    def run(o, p):
        idx = unflatten_scales(o.reshape(4, -1), cfg.scales)
        nxt = tok.teacher_forcing_inputs(idx).reshape(1, 4, -1, cfg.code_dim)
        out = model(o, p, nxt)
        return out.occ, torch.cat(out.pose, -1)

    a_occ, a_pose = run(occ, pose)
    occ2, pose2 = occ.clone(), pose.clone()
    if pos == 0:
        pose2[0, frame, 0] = (pose2[0, frame, 0] + 1) % cfg.motion_bins[0]
    else:
        occ2[0, frame, pos - 1] = (occ2[0, frame, pos - 1] + 1) % cfg.codebook_size
    b_occ, b_pose = run(occ2, pose2)
    # outputs at generation position j of frame t (0 = pose prediction, j = scene token j - 1)
    changed = torch.zeros(4, model.N, dtype=torch.bool)
    changed[:, 0] = (a_pose - b_pose).abs().amax(-1)[0] > 1e-6
    changed[:, 1:] = (a_occ - b_occ).abs().amax(-1)[0] > 1e-6
    return changed


@pytest.mark.parametrize("frame,pos", [(1, 0), (1, 1), (1, 3), (2, 9), (0, 20)])
def test_causality_by_perturbation(tiny_world, tiny_tokenizer, frame, pos):
    """Changing token `pos` of frame t may change only: frame t's predictions of tokens in
    later scale blocks (through the next-scale inputs, or the pose input for pos 0) and every
    prediction of later frames; never frame t's own earlier blocks nor earlier frames."""
    model, cfg = tiny_world, tiny_world.cfg
    changed = _perturb_outputs(model, tiny_tokenizer, frame, pos)
    ends = cfg.frame_block_ends
    block = next(i for i, e in enumerate(ends) if pos < e)  # 0 = pose, k = scale k
    assert not changed[:frame].any(), "an earlier frame saw a later token"
    # in frame t, output j predicts token j: it may see token pos only if token pos is in an
    # earlier block of the frame (pose input for j >= 1; scale k's tokens feed input(scale k+1))
    first_allowed = ends[block]  # outputs of the blocks after pos's block
    assert not changed[frame, :first_allowed].any(), "a prediction saw its own or a later block"
    if block < len(ends) - 1:
        assert changed[frame, first_allowed:].any(), "the next blocks of the frame ignore the token"
    if frame + 1 < 4:
        assert changed[frame + 1:].any(), "later frames ignore the token"


def test_cached_generation_matches_teacher_forcing(tiny_world, tiny_tokenizer):
    """Driving the generation loop with the window's own tokens reproduces the teacher-forced logits."""
    model, tok = tiny_world.double(), tiny_tokenizer.double()
    try:
        B, T, H = 2, 5, 2
        occ, pose, nxt = random_window(tok, model, B, T, seed=5)
        ref = model(occ, pose, nxt.double())
        got_occ = torch.zeros_like(ref.occ)
        got_pose = [torch.zeros_like(p) for p in ref.pose]
        ends = model.cfg.frame_block_ends

        def choose(kind, logits, f, k):
            t = H + f
            if kind == "pose":
                for i, lg in enumerate(logits):
                    got_pose[i][:, t] = lg
                return pose[:, t]
            got_occ[:, t, ends[k] - 1:ends[k + 1] - 1] = logits
            return occ[:, t, ends[k] - 1:ends[k + 1] - 1]

        gen = run_generation(model, tok, occ[:, :H], pose[:, :H], T - H, choose)
        assert torch.equal(gen.occ_idx, occ[:, H:]) and torch.equal(gen.pose_bins, pose[:, H:])
        assert (got_occ[:, H:] - ref.occ[:, H:]).abs().max() < 1e-5
        for g, r in zip(got_pose, ref.pose):
            assert (g[:, H:] - r[:, H:]).abs().max() < 1e-5
    finally:
        model.float()
        tok.float()


def test_cached_generation_float32(tiny_world, tiny_tokenizer):
    model, tok = tiny_world, tiny_tokenizer
    B, T, H = 1, 4, 2
    occ, pose, nxt = random_window(tok, model, B, T, seed=6)
    ref = model(occ, pose, nxt)
    worst = []
    ends = model.cfg.frame_block_ends

    def choose(kind, logits, f, k):
        t = H + f
        if kind == "pose":
            worst.extend((lg - r[:, t]).abs().max().item() for lg, r in zip(logits, ref.pose))
            return pose[:, t]
        worst.append((logits - ref.occ[:, t, ends[k] - 1:ends[k + 1] - 1]).abs().max().item())
        return occ[:, t, ends[k] - 1:ends[k + 1] - 1]

    run_generation(model, tok, occ[:, :H], pose[:, :H], T - H, choose)
    assert max(worst) < 1e-5


def test_model_refuses_wrong_token_count(tiny_world, tiny_tokenizer):
    occ, pose, nxt = random_window(tiny_tokenizer, tiny_world, 1, 2)
    with pytest.raises(ValueError, match="tokens per frame"):
        tiny_world(occ[..., :-1], pose, nxt)


def test_window_longer_than_context_is_refused(tiny_tokenizer):
    model = TENSFormer(tiny_world_config(tiny_tokenizer, context_frames=3))
    occ, pose, nxt = random_window(tiny_tokenizer, model, 1, 4)
    with pytest.raises(ValueError, match="context"):
        model(occ, pose, nxt)
