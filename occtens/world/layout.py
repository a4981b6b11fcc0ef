"""A frame's scene tokens as one sequence: the K token maps flattened row-major, coarse to fine.

Below the TENSFormer (:mod:`occtens.world.model`, which re-exports both functions) so that the
modules the model builds on, :mod:`occtens.world.prior` among them, can use them too.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor

__all__ = ["flatten_scales", "unflatten_scales"]


def flatten_scales(idx_list: Sequence[Tensor]) -> Tensor:
    """Per-scale token maps [(..., s_k, s_k)] -> (..., sum_k s_k^2), row-major within each scale."""
    return torch.cat([i.flatten(-2) for i in idx_list], dim=-1)


def unflatten_scales(idx_L: Tensor, scales: Sequence[int]) -> list[Tensor]:
    """Inverse of :func:`flatten_scales`."""
    out, start = [], 0
    for s in scales:
        out.append(idx_L[..., start:start + s * s].unflatten(-1, (s, s)))
        start += s * s
    if start != idx_L.shape[-1]:
        raise ValueError(f"unflatten_scales: {idx_L.shape[-1]} tokens, scales {list(scales)} need {start}")
    return out
