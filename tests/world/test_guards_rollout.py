"""The sliding window and the inference warp prior against references that do not share their code.

The cached and uncached loops share the slide, and the existing slide test compares only frames
before it; here a rollout past the slide is checked against a *fresh* generation (no slide) whose
history is the frames the window should hold. The warp prior's pose composition is checked with a
90-degree turn, where the two orders of composing put the ego metres apart.
"""

from __future__ import annotations

import dataclasses
import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from occtens.data.warp import se2_from_motion
from occtens.presets import get_preset
from occtens.tokenizer.prior import warped_tokens
from occtens.tokenizer.scene import SceneTokenizer
from occtens.world.generate import run_generation
from occtens.world.model import TENSFormer, flatten_scales
from occtens.world.prior import WarpPrior

from .conftest import random_window, tiny_world_config


@pytest.fixture(scope="module")
def tok64() -> SceneTokenizer:
    """A float64 tiny tokenizer of its own (the shared fixture stays float32)."""
    torch.manual_seed(0)
    tok = SceneTokenizer(get_preset("tiny").tokenizer).double().eval()
    for p in tok.parameters():
        p.requires_grad_(False)
    return tok


def _scripted(occ_BFL: torch.Tensor, pose_BF3: torch.Tensor, log: list):
    """A chooser that returns the scripted frames' tokens (distinct random frames: an untrained
    model's greedy rollout repeats one frame, which would hide which frames a slide keeps) and
    records every logit tensor it is given."""
    def choose(kind, logits, f, start):
        if kind == "pose":
            log.append(torch.cat(list(logits), -1))
            return pose_BF3[:, f]
        log.append(logits)
        return occ_BFL[:, f, start - 1:start - 1 + logits.shape[1]]
    return choose


def _run(model, tok, occ, pose, H, steps, keep=None, use_cache=True):
    """Generate ``steps`` frames after the window's frames [0, H), drawing the window's frames
    [H, H + steps): the logits of each (one pose, then one per scale)."""
    log: list = []
    run_generation(model, tok, occ[:, :H], pose[:, :H], steps, _scripted(occ[:, H:], pose[:, H:], log),
                   keep=keep, use_cache=use_cache)
    per_frame = 1 + model.cfg.num_scales
    assert len(log) == steps * per_frame
    return [log[f * per_frame:(f + 1) * per_frame] for f in range(steps)]


def _close(a: list, b: list) -> bool:
    return max((x - y).abs().max().item() for x, y in zip(a, b)) < 1e-9


@pytest.mark.parametrize("use_cache", [True, False], ids=["cached", "uncached"])
def test_rollout_after_the_slide_equals_a_fresh_generation_from_the_kept_frames(tok64, use_cache):
    """Context 4, history (h0, h1), keep 2 (the default: the history length). Frames g0, g1 fill
    the window; before g2 it slides to the last two frames (g0, g1): g2 is guided by g1's state in
    the slid window (a fresh generation with history (g0, g1); the pre-slide window's state guides
    no frame in training), is appended at time 2, and g3 and g4 (drawn before the next slide
    changes anything g4 reads) are generated from the window (g0, g1, g2): exactly a fresh
    generation with history (g0, g1, g2). Keeping the oldest frames, or any other two, changes
    g3's logits."""
    torch.manual_seed(0)
    model = TENSFormer(tiny_world_config(tok64, context_frames=4)).double().eval()
    assert model.cfg.history == 2
    occ, pose, _ = random_window(tok64, model, 1, 7, seed=8)  # h0, h1, g0 .. g4
    roll = _run(model, tok64, occ, pose, 2, 5, use_cache=use_cache)
    fresh = _run(model, tok64, occ[:, 2:], pose[:, 2:], 3, 2)  # history g0, g1, g2; then g3, g4
    assert _close(roll[3], fresh[0]) and _close(roll[4], fresh[1])
    after_slide = _run(model, tok64, occ[:, 2:], pose[:, 2:], 2, 1)  # history g0, g1; then g2
    assert _close(roll[2], after_slide[0])
    # and the check can fail: a fresh generation from the oldest frames (h0, h1, g2) differs
    oldest = _run(model, tok64, occ[:, [0, 1, 4, 5]], pose[:, [0, 1, 4, 5]], 3, 1)
    assert not _close(roll[3], oldest[0])


def test_an_explicit_keep_is_honoured(tok64):
    """keep=1 (not the default 2): before g2 the window slides to (g1) alone at time 0, g2 (a fresh
    generation from history (g1)) is appended at time 1, so g3 is a fresh
    generation from history (g1, g2); the default keep of 2 would give (g0, g1, g2)."""
    torch.manual_seed(1)
    model = TENSFormer(tiny_world_config(tok64, context_frames=4)).double().eval()
    occ, pose, _ = random_window(tok64, model, 1, 6, seed=9)  # h0, h1, g0 .. g3
    roll = _run(model, tok64, occ, pose, 2, 4, keep=1)
    fresh = _run(model, tok64, occ[:, 3:], pose[:, 3:], 2, 1)  # history g1, g2; then g3
    assert _close(roll[3], fresh[0])
    assert _close(roll[2], _run(model, tok64, occ[:, 3:], pose[:, 3:], 1, 1)[0])  # history g1; then g2


def _labels(seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    lab = torch.full((1, 32, 32, 4), 17, dtype=torch.uint8)
    lab[:, :, :, 0] = torch.randint(0, 17, (1, 32, 32), generator=g).to(torch.uint8)
    return lab


class _CentredGrid:
    """The tiny tokenizer seen through a grid centred on the ego: the tiny preset's 32 x 32 grid keeps
    the named grid's corner (x, y in [-40, -27.2] m), so a turn about the ego would carry every voxel
    out of it and any two poses would give the all-free grid's tokens."""

    def __init__(self, tok) -> None:
        grid = dataclasses.replace(tok.cfg.grid_spec(), range_min=(-6.4, -6.4, -1.0))
        self.cfg = SimpleNamespace(grid_spec=lambda: grid)
        self.encode = tok.encode


def test_warp_prior_composes_a_turn_then_a_step_in_the_turned_frame(tiny_tokenizer):
    """Item 6: frame 0 turns 90 degrees left on the spot, frame 1 drives 4 voxels forward. Frame 1's
    pose in the last history frame is se2(m0) @ se2(m1): the step is along the turned heading, the
    history frame's +y (by hand: translation (0, 1.6), heading pi / 2); the other order would put it
    at (1.6, 0), which moves most tokens. The prior must be the history frame seen from the first."""
    tok = _CentredGrid(tiny_tokenizer)
    grid = tok.cfg.grid_spec()
    last = _labels(5)
    width = np.array([0.4, 0.4, math.pi / 2])  # bin 2 is zero motion; a voxel is 0.4 m
    prior = WarpPrior(tok, last, lambda b: (np.asarray(b) - 2) * width)
    turn, step = torch.tensor([[2, 2, 3]]), torch.tensor([[6, 2, 2]])  # (0, 0, pi/2), (1.6, 0, 0)
    prior(0, turn)
    got = prior(1, step)
    pose = prior.pose_B33[0]
    assert torch.allclose(pose[:2, 2], torch.tensor([0.0, 1.6], dtype=torch.float64), atol=1e-9)
    assert math.isclose(math.atan2(float(pose[1, 0]), float(pose[0, 0])), math.pi / 2, abs_tol=1e-9)
    hand = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 1.6], [0.0, 0.0, 1.0]], dtype=torch.float64)
    want = flatten_scales(warped_tokens(tok, last, hand[None], grid))
    assert torch.equal(got, want)
    wrong = torch.tensor([[0.0, -1.0, 1.6], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    assert (want != flatten_scales(warped_tokens(tok, last, wrong[None], grid))).sum() > 5  # the order is seen
    # the same composition from the motions themselves (se2 of each decoded motion)
    m0 = torch.tensor([[0.0, 0.0, math.pi / 2]], dtype=torch.float64)
    m1 = torch.tensor([[1.6, 0.0, 0.0]], dtype=torch.float64)
    assert torch.allclose(prior.pose_B33, se2_from_motion(m0) @ se2_from_motion(m1), atol=1e-12)
