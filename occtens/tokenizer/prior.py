"""Scene tokens of a frame re-rendered from another pose: the warp prior of a world model with
``warp_prior`` (why, and how it is used: :mod:`occtens.world.prior`). Here, below the world model,
because the token cache (:func:`occtens.tokenizer.cache.tokenize_split`) stores them."""

from __future__ import annotations

import torch
from torch import Tensor

from occtens.data.warp import se2_from_motion, warp_labels
from occtens.grid import GridSpec

__all__ = ["warp_prior_tokens", "empty_prior_tokens"]


@torch.no_grad()
def warp_prior_tokens(tokenizer, prev_labels_BXYZ: Tensor, motion_B3: Tensor, grid: GridSpec) -> list[Tensor]:
    """encode(warp(prev, motion)): per-scale tokens [(B, s_k, s_k)] of the previous frames seen from
    the poses ``motion_B3`` ((dx, dy, dtheta) of the new frame in the previous frame's ego frame)."""
    if prev_labels_BXYZ.dim() != 4 or motion_B3.shape != (prev_labels_BXYZ.shape[0], 3):
        raise ValueError(f"warp_prior_tokens: labels (B, X, Y, Z) and motion (B, 3), got "
                         f"{tuple(prev_labels_BXYZ.shape)} and {tuple(motion_B3.shape)}")
    T = se2_from_motion(torch.as_tensor(motion_B3, dtype=torch.float64).cpu())[:, None]  # (B, 1, 3, 3)
    warped, _ = warp_labels(prev_labels_BXYZ, T.to(prev_labels_BXYZ.device), grid)
    return tokenizer.encode(warped[:, 0])


def empty_prior_tokens(tokenizer, batch: int, device: torch.device | str = "cpu") -> list[Tensor]:
    """The warp prior of a frame with no previous frame: the tokens of an all-free grid."""
    g = tokenizer.cfg.grid_spec()
    free = torch.full((batch, *g.shape), g.free_index, dtype=torch.uint8, device=device)
    return tokenizer.encode(free)
