"""The ordinal pose head (``WorldConfig.pose_head="gaussian"``, occtens.world.pose): logits against
the hand formula, float32 under bf16 autocast, an embedding whose unseen bins keep the smooth part,
a head that extrapolates a learnt offset to bins it never saw, and an untrained prior model that
predicts constant velocity at any bin, the vocabulary's edge included."""

from __future__ import annotations

import math

import pytest
import torch

from occtens.world.config import WorldConfig
from occtens.world.model import TENSFormer
from occtens.world.pose import GaussianBinHead, OrdinalEmbedding

from .conftest import random_window, tiny_world_config, window_priors


def test_gaussian_logits_equal_the_hand_formula():
    head = GaussianBinHead(4, 7)
    with torch.no_grad():
        head.proj.weight.zero_()
        head.proj.bias.copy_(torch.tensor([0.5, 0.0]))  # offset 0.5 bins, width at its initial value
    h = torch.randn(2, 4)
    logits = head(h, torch.tensor([2, 6]))
    sigma, eps = GaussianBinHead.SIGMA_INIT, GaussianBinHead.FLOOR

    def hand(mu):
        g = [math.exp(-0.5 * ((b - mu) / sigma) ** 2) for b in range(7)]
        return [math.log((1 - eps) * x / sum(g) + eps / 7) for x in g]

    for row, mu in enumerate((2.5, 6.5)):
        assert logits[row].tolist() == pytest.approx(hand(mu), abs=1e-6)
    assert logits.exp().sum(-1).tolist() == pytest.approx([1.0, 1.0])
    middle = head(h, None)[0]  # no centre: the middle bin, (7 - 1) / 2 = 3
    assert middle.tolist() == pytest.approx(hand(3.5), abs=1e-6)
    assert logits.argmax(-1).tolist() == [2, 6]  # ties of b = 2 / 3 resolve to the first; 6.5 is past the edge


def test_gaussian_loss_is_bounded_by_the_floor():
    """A target 80 bins from mu costs at most log(V / FLOOR) nats, where a bare Gaussian of width
    2 would cost 80^2 / 8 = 800."""
    head = GaussianBinHead(4, 128)
    logits = head(torch.zeros(1, 4), torch.tensor([10]))
    loss = torch.nn.functional.cross_entropy(logits, torch.tensor([90])).item()
    assert loss == pytest.approx(math.log(128 / GaussianBinHead.FLOOR), rel=1e-3)


def test_gaussian_head_is_float32_under_bf16_autocast():
    """bf16 cannot hold 100.3 (its spacing there is 0.5): the head computes mu in float32."""
    torch.manual_seed(0)
    head = GaussianBinHead(8, 128)
    h, centre = torch.randn(3, 8), torch.tensor([100, 101, 127])
    ref = head(h, centre)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = head(h, centre)
    assert out.dtype == torch.float32
    assert torch.allclose(out, ref, atol=1e-4)


def test_ordinal_embedding_is_smooth_and_unseen_bins_keep_the_smooth_part():
    torch.manual_seed(0)
    emb = OrdinalEmbedding(64, 32)
    table0 = emb(torch.arange(64)).detach()
    cos = torch.nn.functional.cosine_similarity
    assert cos(table0[10], table0[11], dim=0) > 0.9 > cos(table0[10], table0[50], dim=0)
    opt = torch.optim.AdamW(emb.parameters(), lr=1e-2, weight_decay=0.1)
    seen = torch.arange(0, 40)
    target = torch.randn(40, 32)
    for _ in range(20):
        opt.zero_grad()
        ((emb(seen) - target) ** 2).mean().backward()
        opt.step()
    assert emb.table.weight[:40].abs().sum() > 0
    assert torch.equal(emb.table.weight[40:], torch.zeros(24, 32))  # never an input: still exactly zero
    smooth = emb.proj(emb.code)  # what an unseen bin's embedding is
    assert torch.equal(emb(torch.arange(40, 64)), smooth[40:])


def test_gaussian_head_extrapolates_a_learnt_offset_to_unseen_bins():
    """Targets are always centre + 3 for centres in [0, 60); the head is then asked about centres
    in [100, 124), never seen: it still says centre + 3. A categorical head over the same bins
    cannot, since bins above 63 were never a target (checked beside it)."""
    torch.manual_seed(0)
    V, D = 128, 8
    head = GaussianBinHead(D, V)
    cat = torch.nn.Linear(D + V, V)  # a categorical head that even sees the centre one-hot
    opt = torch.optim.Adam(list(head.parameters()) + list(cat.parameters()), lr=0.05)
    h = torch.ones(64, D)
    for _ in range(300):
        centre = torch.randint(0, 60, (64,))
        opt.zero_grad()
        loss = torch.nn.functional.cross_entropy(head(h, centre), centre + 3)
        x = torch.cat([h, torch.nn.functional.one_hot(centre, V).float()], -1)
        loss = loss + torch.nn.functional.cross_entropy(cat(x), centre + 3)
        loss.backward()
        opt.step()
    unseen = torch.arange(100, 124)
    with torch.no_grad():
        assert head(h[:24], unseen).argmax(-1).tolist() == (unseen + 3).tolist()
        x = torch.cat([h[:24], torch.nn.functional.one_hot(unseen, V).float()], -1)
        assert (cat(x).argmax(-1) == unseen + 3).float().mean() < 0.2


def test_untrained_gaussian_prior_model_predicts_constant_velocity_at_any_bin(tiny_tokenizer):
    torch.manual_seed(0)
    cfg = tiny_world_config(tiny_tokenizer, warp_prior=True, motion_prior=True, pose_head="gaussian", width=64)
    cfg = WorldConfig(**{**cfg.__dict__, "motion_bins": (128, 64, 128)})
    model = TENSFormer(cfg).eval()
    occ, pose, nxt = random_window(tiny_tokenizer, model, 4, 4, seed=4)
    pose[:, :, 0] = 127  # the top dx bin, at every frame
    pri = window_priors(model, occ, pose)
    with torch.no_grad():
        out = model(occ, pose, nxt, **pri)
    pred = torch.stack([lg.argmax(-1) for lg in out.pose], -1)  # (B, T, 3)
    assert pred[..., 0].eq(127).all()
    assert pred.eq(pri["prev_pose_BT3"]).float().mean() > 0.95
    mu, sigma = model.pose_heads[0].mean_sigma(torch.zeros(1, 64), torch.tensor([127]))
    assert mu.item() == pytest.approx(127.0) and sigma.item() == pytest.approx(GaussianBinHead.SIGMA_INIT)


def test_pose_head_is_validated(tiny_tokenizer):
    with pytest.raises(ValueError, match="pose_head"):
        tiny_world_config(tiny_tokenizer, pose_head="laplace").validate()
    model = TENSFormer(tiny_world_config(tiny_tokenizer, motion_prior=True, pose_head="gaussian"))
    with pytest.raises(ValueError, match="previous frame's pose bins"):
        model.pose_logits(torch.zeros(1, model.cfg.width))
    assert not math.isnan(model.pose_logits(torch.zeros(1, model.cfg.width), torch.zeros(1, 3).long())[0].sum().item())
