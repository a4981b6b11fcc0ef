"""The world-model loss and the training pass against hand-computed references.

The hand test of :func:`world_loss` uses uniform logits and the default weights 1 and 1: its
cross-entropy is log V whatever tokens are counted and beta_1 = beta_2 hides which weight goes
with which term. Here the logits are random (the cross-entropy written out as log-sum-exp minus
the target's logit), the weights differ, and only the finest scale's targets change; and a
motion-prior model's training pass is shown to read the previous frame's pose, not the frame's
own (which would leak the target into the input).
"""

from __future__ import annotations

import math
from dataclasses import replace
from types import SimpleNamespace

import pytest
import torch

from occtens.presets import get_preset
from occtens.tokenizer.scene import SceneTokenizer
from occtens.train.world_stage import teacher_forced_logits, world_loss
from occtens.world.config import EgoPriors, WorldRecipe
from occtens.world.model import TENSFormer, WorldBatch, WorldLogits, flatten_scales


def _cfg():
    return get_preset("tiny").world  # scales (1, 2, 4): L = 21 tokens, V = 64 codes, motion bins (8, 4, 4)


def _ce(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean cross-entropy by hand, float64: log(sum_v exp(l_v)) - l_target per row."""
    lg = logits.double().reshape(-1, logits.shape[-1])
    t = target.reshape(-1)
    rows = [math.log(sum(math.exp(v) for v in lg[i].tolist())) - float(lg[i, t[i]]) for i in range(len(t))]
    return torch.tensor(sum(rows) / len(rows), dtype=torch.float64)


def _batch(cfg, B: int = 2, T: int = 3, seed: int = 0) -> tuple[WorldLogits, WorldBatch]:
    """Random, non-uniform logits and random targets; frame 0 of each window has no previous frame."""
    g = torch.Generator().manual_seed(seed)
    L, V = cfg.occ_tokens_per_frame, cfg.codebook_size
    logits = WorldLogits((3 * torch.randn(B, T, L, V, generator=g),
                          [3 * torch.randn(B, T, v, generator=g) for v in cfg.motion_bins]))
    batch = WorldBatch(occ=torch.randint(0, V, (B, T, L), generator=g),
                       pose=torch.stack([torch.randint(0, v, (B, T), generator=g) for v in cfg.motion_bins], -1),
                       pose_valid=torch.ones(B, T, dtype=torch.bool))
    batch.pose_valid[:, 0] = False
    return logits, batch


def _pose_ce(logits: WorldLogits, batch: WorldBatch) -> torch.Tensor:
    """The pose term by hand: per frame the sum of the three components' CE, valid frames only,
    divided by every frame."""
    B, T = batch.pose_valid.shape
    total = 0.0
    for b in range(B):
        for t in range(T):
            if batch.pose_valid[b, t]:
                total += sum(float(_ce(lg[b, t][None], batch.pose[b, t, i][None])) for i, lg in enumerate(logits.pose))
    return torch.tensor(total / (B * T), dtype=torch.float64)


def test_occupancy_loss_counts_every_scale_by_hand():
    """Item 10: loss_occ is the mean CE over every token of every scale, the finest included."""
    cfg = _cfg()
    logits, batch = _batch(cfg)
    _, m = world_loss(logits, batch, cfg, WorldRecipe(window=3))
    assert torch.isclose(m["loss_occ"].double(), _ce(logits.occ, batch.occ), rtol=1e-5)


def test_occupancy_loss_follows_the_finest_scales_targets():
    """Item 10: changing only the finest scale's targets changes the loss, by exactly the hand
    CE's change; with ``scales_in_loss`` = K - 1 (progressive training) it does not."""
    cfg = _cfg()
    K, fine = cfg.num_scales, cfg.scale_lengths[-1]
    logits, batch = _batch(cfg, seed=1)
    other = replace(batch, occ=batch.occ.clone())
    other.occ[..., -fine:] = (other.occ[..., -fine:] + 7) % cfg.codebook_size
    recipe = WorldRecipe(window=3)
    _, a = world_loss(logits, batch, cfg, recipe)
    _, b = world_loss(logits, other, cfg, recipe)
    assert abs(float(a["loss_occ"]) - float(b["loss_occ"])) > 1e-3
    assert torch.isclose(b["loss_occ"].double(), _ce(logits.occ, other.occ), rtol=1e-5)
    _, c = world_loss(logits, batch, cfg, recipe, scales_in_loss=K - 1)
    _, d = world_loss(logits, other, cfg, recipe, scales_in_loss=K - 1)
    coarse = sum(cfg.scale_lengths[:-1])
    assert torch.equal(c["loss_occ"], d["loss_occ"])
    assert torch.isclose(c["loss_occ"].double(), _ce(logits.occ[..., :coarse, :], batch.occ[..., :coarse]), rtol=1e-5)


@pytest.mark.parametrize("occ_w,pose_w", [(0.25, 3.0), (2.0, 0.0), (0.0, 0.5)])
def test_loss_weights_go_with_their_terms(occ_w, pose_w):
    """Item 8: loss = occ_weight * CE(occupancy) + pose_weight * CE(pose), each weight on its own
    term, checked with weights other than the default 1 and 1."""
    cfg = _cfg()
    logits, batch = _batch(cfg, seed=2)
    loss, m = world_loss(logits, batch, cfg, WorldRecipe(window=3, occ_weight=occ_w, pose_weight=pose_w))
    want = occ_w * _ce(logits.occ, batch.occ) + pose_w * _pose_ce(logits, batch)
    assert torch.isclose(loss.double(), want, rtol=1e-5, atol=1e-6)
    s, n = m["loss_pose"]
    assert float(n) == 4 and math.isclose(float(s) / 6, float(_pose_ce(logits, batch)), rel_tol=1e-5)


@pytest.fixture(scope="module")
def tok() -> SceneTokenizer:
    torch.manual_seed(0)
    t = SceneTokenizer(get_preset("tiny").tokenizer).eval()
    for p in t.parameters():
        p.requires_grad_(False)
    return t


PRIOR_MODELS = [EgoPriors(motion_prior=True), EgoPriors(motion_prior=True, pose_head="gaussian"),
                EgoPriors(motion_prior=True, pose_head="gaussian", motion_prior_order=2)]


def _window(tok, cfg, T: int = 4, seed: int = 3) -> WorldBatch:
    """A TokenWindows-style batch of one scene's first window: prev_pose is the frames' poses
    shifted by one (frame 0: its own), pose_lags lag j of frame t is frame max(t - j, 0)."""
    g = torch.Generator().manual_seed(seed)
    idx = [torch.randint(0, cfg.codebook_size, (T, s, s), generator=g) for s in cfg.scales]
    pose = torch.stack([torch.randint(0, v, (T,), generator=g) for v in cfg.motion_bins], -1)
    lags = None
    if cfg.pose_lags > 1:
        t = torch.arange(T)[:, None] - torch.arange(1, cfg.pose_lags + 1)[None]
        lags = pose[t.clamp(min=0)][None]
    return WorldBatch(occ=flatten_scales(idx)[None], pose=pose[None], pose_valid=torch.ones(1, T, dtype=torch.bool),
                      prev_pose=torch.cat([pose[:1], pose[:-1]])[None], pose_lags=lags)


@pytest.mark.parametrize("ego", PRIOR_MODELS, ids=["categorical", "gaussian", "gaussian-ar2"])
def test_training_pass_reads_the_previous_pose_not_the_target(tok, ego):
    """Item 9: in the training pass (:func:`teacher_forced_logits`, what WorldStage trains on) a
    motion-prior model's pose prediction of frame t reads the previous frame's pose: changing
    frame t's own pose (the target) leaves it unchanged, changing the previous pose moves it."""
    torch.manual_seed(4)
    cfg = replace(_cfg(), ego_priors=ego)
    model = TENSFormer(cfg).eval()
    batch = _window(tok, cfg)
    t = 2
    with torch.no_grad():
        a = teacher_forced_logits(model, tok, cfg, batch)
        target = replace(batch, pose=batch.pose.clone())
        target.pose[0, t] = (target.pose[0, t] + 1) % torch.tensor(cfg.motion_bins)
        b = teacher_forced_logits(model, tok, cfg, target)
        prev = replace(batch, prev_pose=batch.prev_pose.clone())
        prev.prev_pose[0, t] = (prev.prev_pose[0, t] + 1) % torch.tensor(cfg.motion_bins)
        c = teacher_forced_logits(model, tok, cfg, prev)
    for x, y in zip(a.pose, b.pose):
        assert torch.equal(x[:, t], y[:, t]), "frame t's pose prediction saw frame t's own pose"
    assert max((x[:, t] - z[:, t]).abs().max() for x, z in zip(a.pose, c.pose)) > 1e-4


def test_training_pass_gives_each_batch_entry_to_its_field(tok):
    """Each entry of the batch reaches the model in the field of its name (a spy model): a swap of
    two same-shaped entries (pose and prev_pose) would pass every shape check; the next-scale
    inputs are added from the tokenizer."""
    cfg = replace(_cfg(), ego_priors=EgoPriors(motion_prior=True, pose_head="gaussian", motion_prior_order=2))
    batch = _window(tok, cfg)
    batch.prior = torch.zeros_like(batch.occ)
    seen = {}

    def spy(b):
        seen["batch"] = b
        return SimpleNamespace()

    teacher_forced_logits(spy, tok, cfg, batch)
    got = seen["batch"]
    for k in ("occ", "pose", "pose_valid", "prior", "prev_pose", "pose_lags"):
        assert getattr(got, k) is getattr(batch, k), k
    assert batch.next_in is None and got.next_in.shape == (1, 4, sum(cfg.scale_lengths[1:]), cfg.code_dim)
