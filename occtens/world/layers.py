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


MAX_BLOCK_CALLS = 32  # more query blocks than this (token-level causality): one call with a boolean mask


@functools.lru_cache(maxsize=64)
def prefix_mask(q_offset: int, block_ends: tuple[int, ...], num_keys: int, device: torch.device) -> Tensor:
    """(L, S) bool: query i (in block b) may see key j iff j < q_offset + block_ends[b]. Built once
    per layout, only for layouts of many small blocks (a frame pair of NTP, not a whole window)."""
    ends = torch.tensor(block_ends, device=device)
    sizes = torch.diff(ends, prepend=ends.new_zeros(1))
    q_end = torch.repeat_interleave(ends + q_offset, sizes)
    return torch.arange(num_keys, device=device)[None, :] < q_end[:, None]


def block_prefix_attention(q_BhLd: Tensor, k_BhSd: Tensor, v_BhSd: Tensor, q_offset: int,
                           block_ends: Sequence[int] | None) -> Tensor:
    """Attention where the queries of block i see keys [0, q_offset + block_ends[i]).

    ``q_BhLd`` holds the queries of positions [q_offset, q_offset + L); ``block_ends`` are the ends
    of the query blocks relative to ``q_offset`` (increasing, the last = L). ``None``: every query
    sees all S keys (one block).
    """
    L = q_BhLd.shape[2]
    if block_ends is None:
        return F.scaled_dot_product_attention(q_BhLd, k_BhSd, v_BhSd)
    if not block_ends or block_ends[-1] != L:
        raise ValueError(f"block_prefix_attention: block ends {list(block_ends)[-3:]} must end at L={L}")
    if len(block_ends) == 1:
        e = q_offset + L
        return F.scaled_dot_product_attention(q_BhLd, k_BhSd[:, :, :e], v_BhSd[:, :, :e])
    if len(block_ends) > MAX_BLOCK_CALLS:
        e = q_offset + L
        mask = prefix_mask(q_offset, tuple(block_ends), e, q_BhLd.device)
        return F.scaled_dot_product_attention(q_BhLd, k_BhSd[:, :, :e], v_BhSd[:, :, :e], attn_mask=mask)
    outs, start = [], 0
    for end in block_ends:
        e = q_offset + end
        outs.append(F.scaled_dot_product_attention(q_BhLd[:, :, start:end], k_BhSd[:, :, :e], v_BhSd[:, :, :e]))
        start = end
    return torch.cat(outs, dim=2)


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
