"""Scene tokens of a frame re-rendered from another pose: the warp prior of a world model with
``warp_prior`` (why, and how it is used: :mod:`occtens.world.prior`). Here, below the world model,
because the token cache (:func:`occtens.tokenizer.cache.tokenize_split`) stores them."""

from __future__ import annotations

import torch
from torch import Tensor

from occtens.data.warp import se2_from_motion, warp_labels
from occtens.grid import GridSpec

__all__ = ["warp_prior_tokens", "warped_tokens", "empty_prior_tokens"]


@torch.no_grad()
def warp_prior_tokens(tokenizer, prev_labels_BXYZ: Tensor, motion_B3: Tensor, grid: GridSpec) -> list[Tensor]:
    """encode(warp(prev, motion)): per-scale tokens [(B, s_k, s_k)] of the previous frames seen from
    the poses ``motion_B3`` ((dx, dy, dtheta) of the new frame in the previous frame's ego frame)."""
    if motion_B3.shape != (prev_labels_BXYZ.shape[0], 3):
        raise ValueError(f"warp_prior_tokens: motion must be (B, 3), got {tuple(motion_B3.shape)}")
    return warped_tokens(tokenizer, prev_labels_BXYZ, se2_from_motion(torch.as_tensor(motion_B3, dtype=torch.float64)), grid)


@torch.no_grad()
def warped_tokens(tokenizer, src_labels_BXYZ: Tensor, pose_B33: Tensor, grid: GridSpec) -> list[Tensor]:
    """encode(warp(src, pose)): the tokens of ``src`` re-rendered from ``pose_B33`` (the target
    frame's pose in the source frame's ego frame, :func:`occtens.data.warp.warp_labels`)."""
    if src_labels_BXYZ.dim() != 4 or pose_B33.shape != (src_labels_BXYZ.shape[0], 3, 3):
        raise ValueError(f"warped_tokens: labels (B, X, Y, Z) and poses (B, 3, 3), got "
                         f"{tuple(src_labels_BXYZ.shape)} and {tuple(pose_B33.shape)}")
    warped, _ = warp_labels(src_labels_BXYZ, pose_B33[:, None].to(src_labels_BXYZ.device), grid)
    return tokenizer.encode(warped[:, 0])


def empty_prior_tokens(tokenizer, batch: int, device: torch.device | str = "cpu") -> list[Tensor]:
    """The warp prior of a frame with no previous frame: the tokens of an all-free grid."""
    g = tokenizer.cfg.grid_spec()
    free = torch.full((batch, *g.shape), g.free_index, dtype=torch.uint8, device=device)
    return tokenizer.encode(free)
