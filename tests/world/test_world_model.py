"""TENSFormer: masks by perturbation, cached generation vs teacher forcing, layouts."""

from __future__ import annotations

import pytest
import torch

from occtens.world.config import EgoPriors
from occtens.world.generate import run_generation
from occtens.world.layers import block_prefix_attention
from occtens.world.model import TENSFormer, flatten_scales, unflatten_scales

from .conftest import prior_fn_of, random_window, tiny_world_config, window_priors, world_batch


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


RESIDUAL_TIED = dict(guidance_residual=True, tie_embeddings=True)
PRIORS = dict(warp_prior=True, motion_prior=True)
VARIANTS = [dict(), dict(variant="ntp"), dict(variant="nondecomposed"), dict(pose_token=False),
            dict(ego_priors=EgoPriors(**RESIDUAL_TIED)),
            dict(variant="ntp", ego_priors=EgoPriors(guidance_residual=True)),
            dict(ego_priors=EgoPriors(**RESIDUAL_TIED, **PRIORS)),
            dict(variant="ntp", ego_priors=EgoPriors(**PRIORS)), dict(ego_priors=EgoPriors(pose_head="gaussian")),
            dict(ego_priors=EgoPriors(**RESIDUAL_TIED, **PRIORS, pose_head="gaussian")),
            dict(ego_priors=EgoPriors(**RESIDUAL_TIED, **PRIORS, pose_head="gaussian", motion_prior_order=2))]
VARIANT_IDS = ["tens", "ntp", "nondecomposed", "no-pose", "residual-tied", "ntp-residual", "priors", "ntp-priors",
               "gaussian", "gaussian-priors", "gaussian-ar2"]


@pytest.fixture(scope="module", params=VARIANTS, ids=VARIANT_IDS)
def variant_world(request, tiny_tokenizer):
    torch.manual_seed(2)
    model = TENSFormer(tiny_world_config(tiny_tokenizer, **request.param)).eval()
    if model.cfg.pose_lags > 1:  # a fitted-looking autoregression, not the identity it starts as
        model.pose_ar.copy_(torch.randn(model.pose_ar.shape, generator=torch.Generator().manual_seed(4)))
    return model


def _changed_outputs(model, tok, frame: int, pos: int):
    """(T, N) bool: which teacher-forced outputs (output j of frame t predicts frame token j) change
    when frame ``frame``'s token at frame position ``pos`` changes."""
    occ, pose, _ = random_window(tok, model, 1, 4, seed=3)
    cfg, P = model.cfg, model.P
    pri = window_priors(model, occ, pose)  # fixed inputs: the priors do not follow the perturbed token

    def run(o, p):
        idx = unflatten_scales(o.reshape(4, -1), cfg.scales)
        nxt = tok.teacher_forcing_inputs(idx).reshape(1, 4, -1, cfg.code_dim)
        return model(world_batch(o, p, nxt, **pri))

    a = run(occ, pose)
    occ2, pose2 = occ.clone(), pose.clone()
    if pos < P:
        pose2[0, frame, 0] = (pose2[0, frame, 0] + 1) % cfg.motion_bins[0]
    else:
        occ2[0, frame, pos - P] = (occ2[0, frame, pos - P] + 1) % cfg.codebook_size
    b = run(occ2, pose2)
    changed = torch.zeros(4, model.N, dtype=torch.bool)
    if P:
        changed[:, 0] = (torch.cat(a.pose, -1) - torch.cat(b.pose, -1)).abs().amax(-1)[0] > 1e-6
    changed[:, P:] = (a.occ - b.occ).abs().amax(-1)[0] > 1e-6
    return changed


@pytest.mark.parametrize("frame,pos", [(1, 0), (1, 1), (1, 3), (2, 9), (0, 20)])
def test_causality_by_perturbation(variant_world, tiny_tokenizer, frame, pos):
    """Changing the token at position ``pos`` of frame t may change only frame t's predictions of
    positions in later blocks (later tokens for NTP) and predictions of later frames; never frame
    t's own block or earlier blocks, nor earlier frames."""
    model = variant_world
    changed = _changed_outputs(model, tiny_tokenizer, frame, pos)
    ends = [e - model.N for e in model.generation_block_ends()[1:]]  # generation blocks in frame positions
    first_allowed = next(e for e in ends if pos < e)  # outputs from the block after pos's block on
    assert not changed[:frame].any(), "an earlier frame saw a later token"
    assert not changed[frame, :first_allowed].any(), "a prediction saw its own or a later block"
    if first_allowed < model.N:
        assert changed[frame, first_allowed:].any(), "the next blocks of the frame ignore the token"
    if frame + 1 < 4:
        assert changed[frame + 1:].any(), "later frames ignore the token"


def _forced_chooser(model, occ, pose, H, got_occ, got_pose):
    """A chooser that records the logits and returns the window's own tokens."""
    P = model.P

    def choose(kind, logits, f, start):
        t = H + f
        if kind == "pose":
            for i, lg in enumerate(logits):
                got_pose[i][:, t] = lg
            return pose[:, t]
        M = logits.shape[1]
        got_occ[:, t, start - P:start - P + M] = logits
        return occ[:, t, start - P:start - P + M]

    return choose


def test_cached_generation_matches_teacher_forcing(variant_world, tiny_tokenizer):
    """Driving the generation loop with the window's own tokens reproduces the teacher-forced
    logits (float64, every variant)."""
    model, tok = variant_world.double(), tiny_tokenizer.double()
    try:
        B, T, H = 2, 5, 2
        occ, pose, nxt = random_window(tok, model, B, T, seed=5)
        pri = window_priors(model, occ, pose)
        ref = model(world_batch(occ, pose, nxt.double(), **pri))
        got_occ = torch.zeros_like(ref.occ)
        got_pose = [torch.zeros_like(p) for p in ref.pose] if model.P else []
        gen = run_generation(model, tok, occ[:, :H], pose[:, :H], T - H,
                             _forced_chooser(model, occ, pose, H, got_occ, got_pose), prior_fn=prior_fn_of(pri, H))
        assert torch.equal(gen.occ_idx, occ[:, H:])
        assert (got_occ[:, H:] - ref.occ[:, H:]).abs().max() < 1e-9
        if model.P:
            assert torch.equal(gen.pose_bins, pose[:, H:])
            for g, r in zip(got_pose, ref.pose):
                assert (g[:, H:] - r[:, H:]).abs().max() < 1e-9
        else:
            assert gen.pose_bins is None
    finally:
        model.float()
        tok.float()


def test_cached_generation_float32(tiny_world, tiny_tokenizer):
    """The paper model in float32: cached logits within 1e-5 of the teacher-forced ones."""
    model, tok = tiny_world, tiny_tokenizer
    B, T, H = 1, 4, 2
    occ, pose, nxt = random_window(tok, model, B, T, seed=6)
    ref = model(world_batch(occ, pose, nxt))
    got_occ = torch.zeros_like(ref.occ)
    got_pose = [torch.zeros_like(p) for p in ref.pose]
    run_generation(model, tok, occ[:, :H], pose[:, :H], T - H, _forced_chooser(model, occ, pose, H, got_occ, got_pose))
    assert (got_occ[:, H:] - ref.occ[:, H:]).abs().max() < 1e-5
    assert max((g[:, H:] - r[:, H:]).abs().max() for g, r in zip(got_pose, ref.pose)) < 1e-5


def test_cached_generation_bf16_autocast(variant_world, tiny_tokenizer):
    """Under bf16 autocast (the bench's and the CLI's bf16 path) the cached loop, whose KV caches
    are then bf16, stays within bf16 rounding of the teacher-forced pass under the same autocast;
    a wrong cache position or mask would be off by the logits' own size."""
    model, tok = variant_world, tiny_tokenizer
    B, T, H = 1, 4, 2
    occ, pose, nxt = random_window(tok, model, B, T, seed=7)
    pri = window_priors(model, occ, pose)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        ref = model(world_batch(occ, pose, nxt, **pri))
        got_occ = torch.zeros_like(ref.occ)
        got_pose = [torch.zeros_like(p) for p in ref.pose] if model.P else []
        gen = run_generation(model, tok, occ[:, :H], pose[:, :H], T - H,
                             _forced_chooser(model, occ, pose, H, got_occ, got_pose), prior_fn=prior_fn_of(pri, H))
    assert ref.occ.dtype == torch.bfloat16 and torch.equal(gen.occ_idx, occ[:, H:])
    scale = ref.occ[:, H:].float().abs().max()
    assert (got_occ[:, H:].float() - ref.occ[:, H:].float()).abs().max() < 0.05 * scale
    for g, r in zip(got_pose, ref.pose or []):
        assert (g[:, H:].float() - r[:, H:].float()).abs().max() < 0.05 * r[:, H:].float().abs().max()


def test_model_refuses_wrong_token_count(tiny_world, tiny_tokenizer):
    occ, pose, nxt = random_window(tiny_tokenizer, tiny_world, 1, 2)
    with pytest.raises(ValueError, match="tokens per frame"):
        tiny_world(world_batch(occ[..., :-1], pose, nxt))


def test_variant_layouts():
    from occtens.world.config import WorldConfig

    assert WorldConfig(pose_token=False).frame_block_ends == (1, 26, 126, 351, 751, 1376)
    assert WorldConfig(pose_token=False).scale_starts == (0, 1, 26, 126, 351, 751)
    assert WorldConfig().scale_starts == (1, 2, 27, 127, 352, 752)


def test_window_longer_than_context_is_refused(tiny_tokenizer):
    model = TENSFormer(tiny_world_config(tiny_tokenizer, context_frames=3))
    occ, pose, nxt = random_window(tiny_tokenizer, model, 1, 4)
    with pytest.raises(ValueError, match="context"):
        model(world_batch(occ, pose, nxt))


def test_uncached_loop_equals_cached_loop(variant_world, tiny_tokenizer):
    """The no-KV-cache reference gives the same logits as the cached loop (sliding window included)."""
    from occtens.world.generate import run_generation as run

    model = variant_world
    B, T, H = 1, 6, 2
    occ, pose, _ = random_window(tiny_tokenizer, model, B, T, seed=9)
    pri = window_priors(model, occ, pose)
    logs = {True: [], False: []}

    def chooser(cache):
        def choose(kind, logits, f, start):
            t = H + f
            logs[cache].append(torch.cat(list(logits), -1) if kind == "pose" else logits)
            if kind == "pose":
                return pose[:, t]
            return occ[:, t, start - model.P:start - model.P + logits.shape[1]]
        return choose

    for cache in (True, False):
        run(model, tiny_tokenizer, occ[:, :H], pose[:, :H], T - H, chooser(cache), use_cache=cache,
            prior_fn=prior_fn_of(pri, H))
    assert len(logs[True]) == len(logs[False])
    assert max((a - b).abs().max().item() for a, b in zip(logs[True], logs[False])) < 1e-4


def test_block_prefix_attention_groups_small_blocks_exactly():
    """Runs of small blocks (masked calls) and big blocks (prefix calls) mixed, with a query offset."""
    from occtens.world.layers import _runs

    torch.manual_seed(1)
    ends = [1, 2, 5, 80, 81, 82, 83, 200]
    assert _runs(ends) == [(0, (1, 2, 5)), (5, (80,)), (80, (81, 82, 83)), (83, (200,))]
    off = 7
    q = torch.randn(1, 2, 200, 4, dtype=torch.float64)
    k, v = (torch.randn(1, 2, off + 200, 4, dtype=torch.float64) for _ in range(2))
    mask = torch.zeros(200, off + 200, dtype=torch.bool)
    start = 0
    for e in ends:
        mask[start:e, :off + e] = True
        start = e
    ref = torch.nn.functional.scaled_dot_product_attention(q, k, v, attn_mask=mask)
    assert torch.allclose(block_prefix_attention(q, k, v, off, ends), ref, atol=1e-12)


def test_tied_residual_model_copies_the_previous_frame_at_initialisation(tiny_tokenizer):
    """With the guidance residual and a tied head, an untrained model already predicts many of the
    previous frame's tokens at the same positions (the copy path the options are for); without
    them it is at chance."""
    torch.manual_seed(0)
    cfg = tiny_world_config(tiny_tokenizer, ego_priors=EgoPriors(**RESIDUAL_TIED), width=64)
    model = TENSFormer(cfg).eval()
    assert model.occ_head.weight is model.tok_emb.weight
    occ, pose, nxt = random_window(tiny_tokenizer, model, 1, 3, seed=4)
    pred = model(world_batch(occ, pose, nxt)).occ.argmax(-1)  # (1, 3, L)
    copy_hits = (pred[:, 1:] == occ[:, :-1]).float().mean().item()
    plain = TENSFormer(tiny_world_config(tiny_tokenizer, width=64)).eval()
    plain_hits = (plain(world_batch(occ, pose, nxt)).occ.argmax(-1)[:, 1:] == occ[:, :-1]).float().mean().item()
    assert copy_hits > 0.3 and plain_hits < 0.1


def test_priors_reach_only_their_own_frame(tiny_tokenizer):
    """The warp prior of frame t changes frame t's scene-token predictions and nothing else (not
    its pose, not other frames: stack 3 feeds no later frame); the motion prior (the previous
    pose) changes frame t's pose prediction, and no other frame."""
    torch.manual_seed(3)
    model = TENSFormer(tiny_world_config(tiny_tokenizer, ego_priors=EgoPriors(**PRIORS))).eval()
    occ, pose, nxt = random_window(tiny_tokenizer, model, 1, 4, seed=12)
    pri = window_priors(model, occ, pose)
    a = model(world_batch(occ, pose, nxt, **pri))
    p2 = {k: v.clone() for k, v in pri.items()}
    p2["prior"][0, 2, 5] = (p2["prior"][0, 2, 5] + 1) % model.cfg.codebook_size
    b = model(world_batch(occ, pose, nxt, **p2))
    occ_changed = (a.occ - b.occ).abs().amax(-1)[0] > 1e-6  # (T, L)
    assert occ_changed[2].any() and not occ_changed[[0, 1, 3]].any()
    assert all(torch.equal(x, y) for x, y in zip(a.pose, b.pose))
    p3 = {k: v.clone() for k, v in pri.items()}
    p3["prev_pose"][0, 1, 0] = (p3["prev_pose"][0, 1, 0] + 1) % model.cfg.motion_bins[0]
    c = model(world_batch(occ, pose, nxt, **p3))
    pose_changed = (torch.cat(a.pose, -1) - torch.cat(c.pose, -1)).abs().amax(-1)[0] > 1e-6  # (T,)
    assert pose_changed.tolist() == [False, True, False, False]


def test_prior_model_follows_its_priors_at_initialisation(tiny_tokenizer):
    """With tied heads an untrained prior model already predicts the warp prior's tokens and the
    previous frame's pose bins (constant velocity): the starting point the options are for."""
    torch.manual_seed(0)
    cfg = tiny_world_config(tiny_tokenizer, ego_priors=EgoPriors(tie_embeddings=True, **PRIORS), width=64)
    model = TENSFormer(cfg).eval()
    assert all(h.weight is e.weight for h, e in zip(model.pose_heads, model.pose_emb))
    occ, pose, nxt = random_window(tiny_tokenizer, model, 1, 4, seed=4)
    pri = window_priors(model, occ, pose)
    out = model(world_batch(occ, pose, nxt, **pri))
    prior_hits = (out.occ.argmax(-1) == pri["prior"]).float().mean().item()
    cv_hits = torch.stack([lg.argmax(-1) for lg in out.pose], -1).eq(pri["prev_pose"]).float().mean().item()
    assert prior_hits > 0.5 and cv_hits > 0.5


def test_prior_model_refuses_missing_priors(tiny_tokenizer):
    model = TENSFormer(tiny_world_config(tiny_tokenizer, ego_priors=EgoPriors(**PRIORS))).eval()
    occ, pose, nxt = random_window(tiny_tokenizer, model, 1, 3)
    with pytest.raises(ValueError, match="warp prior"):
        model(world_batch(occ, pose, nxt))
    with pytest.raises(ValueError, match="prior function"):
        run_generation(model, tiny_tokenizer, occ[:, :2], pose[:, :2], 1, lambda *a: None)
    with pytest.raises(ValueError, match="pose token"):
        tiny_world_config(tiny_tokenizer, ego_priors=EgoPriors(warp_prior=True), pose_token=False).validate()
