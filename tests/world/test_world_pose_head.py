"""The ordinal pose head (``EgoPriors.pose_head="gaussian"``, occtens.world.pose): logits against
the hand formula, float32 under bf16 autocast, an embedding whose unseen bins keep the smooth part,
a head that extrapolates a learnt offset to bins it never saw, and an untrained prior model that
predicts constant velocity at any bin, the vocabulary's edge included; the fitted pose
autoregression (``motion_prior_order``) against a known process, its fallback, and the head
following it."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from occtens.world.config import EgoPriors, WorldConfig
from occtens.world.model import TENSFormer
from occtens.world.pose import GaussianBinHead, OrdinalEmbedding
from occtens.world.prior import fit_pose_autoregression, pose_centre

from .conftest import random_window, tiny_world_config, window_priors, world_batch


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
    ego = EgoPriors(warp_prior=True, motion_prior=True, pose_head="gaussian")
    cfg = tiny_world_config(tiny_tokenizer, ego_priors=ego, width=64)
    cfg = WorldConfig(**{**cfg.__dict__, "motion_bins": (128, 64, 128)})
    model = TENSFormer(cfg).eval()
    occ, pose, nxt = random_window(tiny_tokenizer, model, 4, 4, seed=4)
    pose[:, :, 0] = 127  # the top dx bin, at every frame
    pri = window_priors(model, occ, pose)
    with torch.no_grad():
        out = model(world_batch(occ, pose, nxt, **pri))
    pred = torch.stack([lg.argmax(-1) for lg in out.pose], -1)  # (B, T, 3)
    assert pred[..., 0].eq(127).all()
    assert pred.eq(pri["prev_pose"]).float().mean() > 0.95
    mu, sigma = model.pose_heads[0].mean_sigma(torch.zeros(1, 64), torch.tensor([127]))
    assert mu.item() == pytest.approx(127.0) and sigma.item() == pytest.approx(GaussianBinHead.SIGMA_INIT)


def test_pose_head_is_validated(tiny_tokenizer):
    with pytest.raises(ValueError, match="pose_head"):
        tiny_world_config(tiny_tokenizer, ego_priors=EgoPriors(pose_head="laplace")).validate()
    model = TENSFormer(tiny_world_config(tiny_tokenizer, ego_priors=EgoPriors(motion_prior=True, pose_head="gaussian")))
    with pytest.raises(ValueError, match="previous frame's pose bins"):
        model.pose_logits(torch.zeros(1, model.cfg.width))
    assert not math.isnan(model.pose_logits(torch.zeros(1, model.cfg.width), torch.zeros(1, 3).long())[0].sum().item())


# ---------------------------------------------------------------- the fitted pose autoregression (motion_prior_order)

def _ar2_scene(T: int, seed: int, noise: float = 2.0):
    """Pose bins of an AR(2) process with cross-component terms (floats; the fit does not need ints)."""
    g = np.random.default_rng(seed)
    A1 = np.array([[1.6, 0.0, 0.1], [0.0, 0.5, 0.2], [0.0, 0.3, 0.9]])
    A2 = np.array([[-0.65, 0.0, 0.0], [0.0, 0.1, 0.0], [0.0, 0.0, -0.2]])
    c = np.array([2.0, 14.0, 20.0])
    x = [np.array([60.0, 32.0, 64.0]), np.array([61.0, 31.0, 63.0])]
    for _ in range(T - 2):
        x.append(x[-1] @ A1 + x[-2] @ A2 + c + noise * g.standard_normal(3))
    return np.stack(x), np.vstack([A1, A2, c[None]])


def test_pose_autoregression_recovers_a_known_process():
    scenes, truth = [], None
    for s in range(16):
        pose, truth = _ar2_scene(120, s)
        scenes.append((pose, np.r_[False, np.ones(119, bool)]))
    coef, rep = fit_pose_autoregression(scenes, 2)
    assert coef.shape == (7, 3) and rep["rows"] == 16 * 117  # frames 3..119: frame 0 has no real motion
    assert np.abs(coef[:6] - truth[:6]).max() < 0.1
    assert all(m < 1.7 and m < cv for m, cv in zip(rep["mae"], rep["mae_cv"]))  # noise 2: E|e| = 1.6
    # without the ridge: ordinary least squares on the same rows, by an independent solver
    X = np.concatenate([np.c_[p[2:-1], p[1:-2], np.ones(len(p) - 3)] for p, _ in scenes])
    Y = np.concatenate([p[3:] for p, _ in scenes])
    ols, _ = fit_pose_autoregression(scenes, 2, ridge=0.0)
    assert np.allclose(ols, np.linalg.lstsq(X, Y, rcond=None)[0], atol=1e-8)
    assert np.abs(coef - ols).max() < 0.01  # the default ridge is negligible beside 1872 rows


def test_pose_autoregression_skips_frames_without_real_history_and_falls_back_to_constant_velocity():
    pose, _ = _ar2_scene(40, 1)
    valid = np.ones(40, bool)
    valid[0] = False
    bad, bad_valid = pose.copy(), valid.copy()
    bad[20] = 1e4  # a frame without a real motion (a placeholder), its value must not matter ...
    bad_valid[20] = False  # ... neither as a target nor as a lag of frames 21 and 22
    b, rep = fit_pose_autoregression([(bad, bad_valid)], 2)
    # the same rows as two scenes cut at the placeholder (frames 3..19 and 23..39)
    a, rep_a = fit_pose_autoregression([(pose[:20], valid[:20]), (bad[20:], bad_valid[20:])], 2)
    assert rep["rows"] == rep_a["rows"] == 37 - 3 and np.allclose(a, b, atol=1e-9)
    cv, rep0 = fit_pose_autoregression([(pose[:2], valid[:2])], 2)  # no frame with two previous motions
    assert rep0["rows"] == 0 and np.array_equal(cv[:3], np.eye(3)) and not cv[3:].any()


def test_pose_centre_is_the_autoregression_and_the_untrained_head_follows_it():
    """With the head's own offset zeroed, greedy pose bins are the autoregression's prediction:
    here constant acceleration in dx (2 lag1 - lag2), lag 1 for dy, dtheta from dy's lag."""
    torch.manual_seed(0)
    cfg = WorldConfig(width=32, heads=2, temporal_layers=1, spatial_layers=1, generation_layers=1, scales=(1, 2),
                      codebook_size=16, code_dim=4, motion_bins=(128, 64, 128), history=2, future=1, context_frames=3,
                      ego_priors=EgoPriors(motion_prior=True, pose_head="gaussian", motion_prior_order=2))
    model = TENSFormer(cfg).eval()
    ar = torch.zeros(7, 3)
    ar[0, 0], ar[3, 0] = 2.0, -1.0  # dx_t = 2 dx_{t-1} - dx_{t-2}
    ar[1, 1] = 1.0
    ar[1, 2], ar[6, 2] = 1.0, 10.0  # dtheta_t = dy_{t-1} + 10
    with torch.no_grad():
        model.pose_ar.copy_(ar)
        for head in model.pose_heads:
            head.proj.weight.zero_()
            head.proj.bias.zero_()
    lags = torch.tensor([[[50, 20, 7], [47, 3, 100]], [[90, 40, 0], [100, 1, 1]]])  # (B, K=2, 3), lag 1 first
    want = torch.tensor([[53.0, 20.0, 30.0], [80.0, 40.0, 50.0]])
    assert torch.equal(pose_centre(model, lags), want)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert pose_centre(model, lags).dtype == torch.float32
        logits = model.pose_logits(torch.randn(2, 32), lags[:, 0], lags)
    assert torch.stack([lg.argmax(-1) for lg in logits], -1).tolist() == want.long().tolist()
    with pytest.raises(ValueError, match="previous 2 frames"):
        model.pose_logits(torch.randn(2, 32), lags[:, 0], lags[:, :1])


def test_motion_prior_order_is_validated():
    base = dict(motion_prior=True, pose_head="gaussian")
    with pytest.raises(ValueError, match="motion_prior_order must be 1"):
        WorldConfig(ego_priors=EgoPriors(motion_prior_order=0, **base)).validate()
    with pytest.raises(ValueError, match="needs motion_prior=True and pose_head='gaussian'"):
        WorldConfig(ego_priors=EgoPriors(motion_prior_order=2, motion_prior=True)).validate()
    with pytest.raises(ValueError, match="below context_frames"):
        WorldConfig(ego_priors=EgoPriors(motion_prior_order=3, **base), context_frames=3, history=2).validate()
    WorldConfig(ego_priors=EgoPriors(motion_prior_order=2, **base)).validate()
