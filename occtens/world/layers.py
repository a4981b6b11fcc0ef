"""Transformer pieces of the TENSFormer: sine-cosine embeddings, block-prefix attention, KV caches.

Every mask the TENSFormer needs is *block-prefix*: the sequence is cut into consecutive blocks
(a frame's pose / scale blocks, stack 3's start / pose / next-scale-input blocks) and a query in
block i sees every key up to the end of block i. So no mask is ever built: each block's queries
attend, through ``F.scaled_dot_product_attention`` with no mask, to a prefix of the keys
(:func:`block_prefix_attention`). Full attention is one block; token-level causality is
``is_causal``. The cost is what the mask would allow, not the dense L x L product.

Inference writes keys / values into a preallocated :class:`KVCache` (gpt-fast's habit: fixed
buffers written at positions, no concatenation per step) and attends to its filled prefix.
"""

from __future__ import annotations

import functools
import math
from typing import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["sincos_1d", "KVCache", "block_prefix_attention", "Attention", "Block", "Stack"]


def sincos_1d(positions: Tensor, dim: int, base: float = 10000.0) -> Tensor:
    """(...,) positions (int or float) -> (..., dim) fixed sine-cosine features (Transformer / MAE style)."""
    if dim % 2:
        raise ValueError(f"sincos_1d: dim must be even, got {dim}")
    half = dim // 2
    freqs = torch.exp(-math.log(base) * torch.arange(half, dtype=torch.float64) / half)
    ang = positions.to(torch.float64)[..., None] * freqs
    return torch.cat([torch.sin(ang), torch.cos(ang)], dim=-1).float()


class KVCache(nn.Module):
    """Preallocated keys / values (B, heads, max_len, head_dim) of one attention layer.

    ``write(pos, k, v)`` stores a block at positions [pos, pos + M); the attention then reads the
    prefix [0, pos + M). Buffers are not part of any state_dict (``persistent=False``).
    """

    def __init__(self, batch: int, heads: int, max_len: int, head_dim: int, dtype: torch.dtype,
                 device: torch.device | str) -> None:
        super().__init__()
        shape = (batch, heads, max_len, head_dim)
        self.register_buffer("k", torch.zeros(shape, dtype=dtype, device=device), persistent=False)
        self.register_buffer("v", torch.zeros(shape, dtype=dtype, device=device), persistent=False)
        self.max_len = max_len

    def write(self, pos: int, k_BhMd: Tensor, v_BhMd: Tensor) -> tuple[Tensor, Tensor]:
        end = pos + k_BhMd.shape[2]
        if pos < 0 or end > self.max_len:
            raise IndexError(f"KVCache: positions [{pos}, {end}) outside the cache's {self.max_len}")
        self.k[:, :, pos:end] = k_BhMd
        self.v[:, :, pos:end] = v_BhMd
        return self.k[:, :, :end], self.v[:, :, :end]

    def shift(self, drop: int, keep: int) -> None:
        """Move positions [drop, drop + keep) to [0, keep) (a sliding window forgets its oldest part)."""
        self.k[:, :, :keep] = self.k[:, :, drop:drop + keep].clone()
        self.v[:, :, :keep] = self.v[:, :, drop:drop + keep].clone()


SMALL_BLOCK = 64  # consecutive query blocks shorter than this share one call with a small boolean mask


@functools.lru_cache(maxsize=256)
def run_mask(q_offset: int, run_ends: tuple[int, ...], run_start: int, device: torch.device) -> Tensor:
    """(M, S) bool for a run of consecutive query blocks [run_start, run_ends[-1]) (relative to
    ``q_offset``): query i of block b sees key j iff j < q_offset + run_ends[b], S = q_offset + run_ends[-1]."""
    ends = torch.tensor(run_ends, device=device)
    sizes = torch.diff(ends, prepend=ends.new_full((1,), run_start))
    q_end = torch.repeat_interleave(ends + q_offset, sizes)
    return torch.arange(q_offset + run_ends[-1], device=device)[None, :] < q_end[:, None]


def _runs(block_ends: Sequence[int]) -> list[tuple[int, tuple[int, ...]]]:
    """Group block ends into calls: each big block alone, runs of small blocks together."""
    runs: list[tuple[int, list[int]]] = []
    start = 0
    for end in block_ends:
        small = end - start < SMALL_BLOCK
        if small and runs and runs[-1][2]:  # type: ignore[misc]
            runs[-1][1].append(end)
        else:
            runs.append((start, [end], small))  # type: ignore[arg-type]
        start = end
    return [(r[0], tuple(r[1])) for r in runs]


def block_prefix_attention(q_BhLd: Tensor, k_BhSd: Tensor, v_BhSd: Tensor, q_offset: int,
                           block_ends: Sequence[int] | None) -> Tensor:
    """Attention where the queries of block i see keys [0, q_offset + block_ends[i]).

    ``q_BhLd`` holds the queries of positions [q_offset, q_offset + L); ``block_ends`` are the ends
    of the query blocks relative to ``q_offset`` (increasing, the last = L). ``None``: every query
    sees all S keys (one block). A block of its own is one unmasked call on a prefix of the keys; a
    run of small blocks (the pose and scale 1, or NTP's single tokens) is one call with a boolean
    mask of the run's queries by its keys, never a mask over the whole sequence.
    """
    L = q_BhLd.shape[2]
    if block_ends is None:
        return F.scaled_dot_product_attention(q_BhLd, k_BhSd, v_BhSd)
    if not block_ends or block_ends[-1] != L:
        raise ValueError(f"block_prefix_attention: block ends {list(block_ends)[-3:]} must end at L={L}")
    outs = []
    for start, ends in _runs(block_ends):
        e = q_offset + ends[-1]
        q = q_BhLd[:, :, start:ends[-1]]
        mask = None if len(ends) == 1 else run_mask(q_offset, ends, start, q.device)
        outs.append(F.scaled_dot_product_attention(q, k_BhSd[:, :, :e], v_BhSd[:, :, :e], attn_mask=mask))
    return outs[0] if len(outs) == 1 else torch.cat(outs, dim=2)


class Attention(nn.Module):
    """Multi-head self-attention over block prefixes, with an optional KV cache."""

    def __init__(self, width: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.head_dim = width // heads
        self.qkv = nn.Linear(width, 3 * width)
        self.proj = nn.Linear(width, width)

    def forward(self, x_BLD: Tensor, block_ends: Sequence[int] | None, cache: KVCache | None = None,
                pos: int = 0) -> Tensor:
        """``x_BLD``: the tokens at positions [pos, pos + L). Without a cache, pos must be 0 and the
        keys are these tokens; with one, they are written at ``pos`` and the keys are the cache's
        prefix up to pos + L."""
        B, L, D = x_BLD.shape
        q, k, v = self.qkv(x_BLD).view(B, L, 3, self.heads, self.head_dim).permute(2, 0, 3, 1, 4).unbind(0)
        if cache is not None:
            k, v = cache.write(pos, k, v)
        elif pos != 0:
            raise ValueError("Attention: pos > 0 needs a KV cache holding the earlier positions")
        y = block_prefix_attention(q, k, v, pos, block_ends)
        return self.proj(y.transpose(1, 2).reshape(B, L, D))


class Block(nn.Module):
    """Pre-LayerNorm transformer block: x + attn(LN x); x + MLP(LN x)."""

    def __init__(self, width: int, heads: int, mlp_ratio: float) -> None:
        super().__init__()
        hidden = int(round(width * mlp_ratio))
        self.norm1 = nn.LayerNorm(width)
        self.attn = Attention(width, heads)
        self.norm2 = nn.LayerNorm(width)
        self.mlp = nn.Sequential(nn.Linear(width, hidden), nn.GELU(approximate="tanh"), nn.Linear(hidden, width))

    def forward(self, x: Tensor, block_ends: Sequence[int] | None, cache: KVCache | None = None, pos: int = 0) -> Tensor:
        x = x + self.attn(self.norm1(x), block_ends, cache, pos)
        return x + self.mlp(self.norm2(x))


class Stack(nn.Module):
    """``depth`` blocks and a final LayerNorm; caches, when given, are one per block."""

    def __init__(self, depth: int, width: int, heads: int, mlp_ratio: float) -> None:
        super().__init__()
        self.blocks = nn.ModuleList(Block(width, heads, mlp_ratio) for _ in range(depth))
        self.norm = nn.LayerNorm(width)

    def forward(self, x: Tensor, block_ends: Sequence[int] | None, caches: Sequence[KVCache] | None = None,
                pos: int = 0) -> Tensor:
        for i, blk in enumerate(self.blocks):
            x = blk(x, block_ends, None if caches is None else caches[i], pos)
        return self.norm(x)

    def new_caches(self, batch: int, max_len: int, dtype: torch.dtype, device: torch.device | str) -> list[KVCache]:
        a = self.blocks[0].attn
        return [KVCache(batch, a.heads, max_len, a.head_dim, dtype, device) for _ in self.blocks]
