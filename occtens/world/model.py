"""The TENSFormer: scene by scene in time, scale by scale in space, the pose token first.

(docs/architecture.md: The TENSFormer)

A frame is N = 1 + sum_k s_k^2 tokens: its pose token (the ego motion since the previous frame,
"scale 0") and its K token maps, coarse to fine. Three stacks:

1. **temporal** (scale-wise temporal causal): the frames of a window, every token embedded with
   its scale, position-within-scale and time; a token of frame t, scale k sees every token of
   earlier frames and the tokens of frame t at scales <= k (block-prefix attention, no mask).
2. **spatial** (frame-wise): full attention among the N outputs of one frame, frames batched
   independently: the guidance G_t of frame t.
3. **generation** (scale by scale): to generate frame t, [G_{t-1} | start | pose(P_t) |
   input(scale 2) | ... | input(scale K)]; the guidance attends only to itself, every generation
   block to the guidance, the earlier blocks and itself. With s_1 = 1 the generation part is N
   long and output j predicts frame token j: the start predicts the pose, the pose predicts scale
   1, input(scale k) (f_hat of the scales below k, area-downsampled to s_k, from the frozen
   tokenizer) predicts scale k. G_{-1}, the guidance before a window's first frame, is a learned BOS.

The module is pure: no tokenizer, no loss, no sampling. :meth:`forward` is the teacher-forced pass
(training); the ``temporal_*`` / ``generation_*`` methods are the inference steps that
:mod:`occtens.world.generate` drives with KV caches. Pose tokens are factorised into their
(dx, dy, dtheta) bins: one embedding table and one head per component, so the motion vocabulary
V_x * V_y * V_theta can be fine without a softmax over all of it (:mod:`occtens.world.pose`).

The ablations (docs/architecture.md: Baselines and ablations) are the same module with another
layout (``WorldConfig.variant``, ``pose_token``): NTP makes every generation position its own block with the previous token's
embedding as input; the non-decomposed model has one frame-wise causal stack and no stack 2;
without a pose token the start position predicts scale 1.

What is not in the paper (``WorldConfig.ego_priors``, the shipped CPU model's starting points for
a short training) is :mod:`occtens.world.prior`; ``self.ego`` is None for the paper's model, and
the priors enter only where marked "not in the paper": at construction, in
:meth:`TENSFormer.generation_input` (stack 3's input, one method for training and generation)
and in the two heads.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Callable, Sequence

import torch
from torch import Tensor, nn

from occtens.world.config import WorldConfig
from occtens.world.layers import KVCache, Stack, sincos_1d
from occtens.world.layout import flatten_scales, unflatten_scales
from occtens.world.pose import OrdinalEmbedding, pose_embeddings, pose_heads
from occtens.world.prior import (add_ego_priors, attach_ego_priors, ego_pose_logits, scale_occ_logits,
                                 window_ego_embedding)

__all__ = ["TENSFormer", "WorldBatch", "WorldLogits", "flatten_scales", "unflatten_scales"]


@dataclass
class WorldBatch:
    """One batch of B training windows of T frames: what a teacher-forced pass reads
    (:meth:`TENSFormer.forward`), built by :func:`occtens.world.data.collate_token_windows`.
    L scene tokens, M next-scale inputs of C dims and K pose lags per frame."""

    occ: Tensor  # int64 (B, T, L) scene tokens (flatten_scales per frame)
    pose: Tensor | None = None  # int64 (B, T, 3) motion bins of each frame's pose token (unused without one)
    pose_valid: Tensor | None = None  # bool (B, T) False where a frame has no previous frame (no pose loss)
    next_in: Tensor | None = None  # float (B, T, M, C) the frozen tokenizer's next-scale inputs (unused by NTP)
    # the ego priors' inputs (WorldConfig.ego_priors, not in the paper; read only by a model with them)
    prior: Tensor | None = None  # int64 (B, T, L) warp-prior scene tokens
    prev_pose: Tensor | None = None  # int64 (B, T, 3) the previous frame's pose bins
    pose_lags: Tensor | None = None  # int64 (B, T, K, 3) the previous K frames' pose bins, lag 1 first

    def map(self, fn: Callable[[Tensor], Tensor]) -> "WorldBatch":
        """This batch with ``fn`` applied to every tensor it holds."""
        return dataclasses.replace(self, **{f.name: fn(v) for f in dataclasses.fields(self)
                                            if (v := getattr(self, f.name)) is not None})

    def to(self, device: torch.device | str) -> "WorldBatch":
        return self.map(lambda t: t.to(device, non_blocking=True))

    @property
    def size(self) -> int:
        """B, the windows in the batch."""
        return self.occ.shape[0]


class WorldLogits(tuple):
    """(occ (B, T, L, V), pose [(B, T, V_x), (B, T, V_y), (B, T, V_theta)] or None) of a teacher-forced pass."""

    @property
    def occ(self) -> Tensor:
        return self[0]

    @property
    def pose(self) -> list[Tensor] | None:
        return self[1]


def _frame_embedding(cfg: WorldConfig) -> Tensor:
    """(N, D) fixed embedding of every frame position: its scale index (0 = pose) plus its
    position within the scale, as 1-D sine-cosine features of the row and of the column in
    latent-grid units (centres of an s_k grid mapped onto the s_K grid, so one place has one
    position at every scale)."""
    D, S, P = cfg.width, cfg.scales[-1], cfg.pose_slots
    scale_ids = [0] * P + [k + 1 for k, n in enumerate(cfg.scale_lengths) for _ in range(n)]
    emb = sincos_1d(torch.tensor(scale_ids), D)
    rows, cols = [torch.zeros(P)], [torch.zeros(P)]
    for s in cfg.scales:
        c = (torch.arange(s, dtype=torch.float64) + 0.5) * (S / s)
        rows.append(c.repeat_interleave(s))
        cols.append(c.repeat(s))
    pos = torch.cat([sincos_1d(torch.cat(rows), D // 2), sincos_1d(torch.cat(cols), D // 2)], dim=-1)
    pos[:P] = 0.0  # the pose token has no place in the map
    return emb + pos


class TENSFormer(nn.Module):
    """See the module docstring. Shapes: B batch, T frames, N tokens per frame, L = N - 1 scene
    tokens per frame, M next-scale inputs per frame (L - s_1^2), D width, C code dim, V codes."""

    def __init__(self, cfg: WorldConfig) -> None:
        super().__init__()
        cfg.validate()
        self.cfg = cfg
        D, N = cfg.width, cfg.tokens_per_frame
        self.N = N
        self.P = cfg.pose_slots
        self.tok_emb = nn.Embedding(cfg.codebook_size, D)
        self.pose_emb = pose_embeddings(cfg) if cfg.pose_token else None  # one table per motion component
        self.next_in = nn.Linear(cfg.code_dim, D) if cfg.variant != "ntp" else None
        self.start = nn.Parameter(torch.zeros(1, 1, D))
        self.bos = nn.Parameter(torch.zeros(1, N, D))
        if cfg.variant == "nondecomposed":  # one frame-wise causal stack in place of stacks 1 + 2
            self.temporal = Stack(cfg.temporal_layers + cfg.spatial_layers, D, cfg.heads, cfg.mlp_ratio)
            self.spatial = None
        else:
            self.temporal = Stack(cfg.temporal_layers, D, cfg.heads, cfg.mlp_ratio)
            self.spatial = Stack(cfg.spatial_layers, D, cfg.heads, cfg.mlp_ratio)
        self.generation = Stack(cfg.generation_layers, D, cfg.heads, cfg.mlp_ratio)
        self.occ_head = nn.Linear(D, cfg.codebook_size)
        self.pose_heads = pose_heads(cfg) if cfg.pose_token else None  # one head per motion component
        self.ego = cfg.ego_priors  # not in the paper (occtens.world.prior); None: the paper's model
        if self.ego is not None:  # tied heads, the pose autoregression's buffer
            attach_ego_priors(self)
        self.register_buffer("frame_emb", _frame_embedding(cfg), persistent=False)  # (N, D)
        self.register_buffer("time_emb", sincos_1d(torch.arange(cfg.context_frames), D), persistent=False)
        self._init_weights()

    def _init_weights(self) -> None:
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.trunc_normal_(m.weight, std=0.02)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
        for m in self.modules():  # after the Linears: a tied head shares the embedding's table
            if isinstance(m, nn.Embedding):
                nn.init.normal_(m.weight, std=1.0)
        for m in self.modules():  # after both: an ordinal embedding's table (not in the paper) starts at zero
            if isinstance(m, OrdinalEmbedding):
                m.reset_parameters()
        nn.init.normal_(self.start, std=1.0)
        nn.init.normal_(self.bos, std=1.0)

    # ------------------------------------------------------------------ layouts
    def temporal_block_ends(self, frames: int) -> list[int]:
        """Block ends of ``frames`` consecutive frames in stack 1: (pose, scale 1, ..., scale K) per
        frame; the non-decomposed stack is causal over whole frames."""
        if self.cfg.variant == "nondecomposed":
            return [(t + 1) * self.N for t in range(frames)]
        return [t * self.N + e for t in range(frames) for e in self.cfg.frame_block_ends]

    def generation_block_ends(self) -> list[int]:
        """Stack 3 over [guidance | generation]: the guidance is one block, then the generation
        blocks (the frame's own blocks; for NTP every position)."""
        N = self.N
        gen = range(1, N + 1) if self.cfg.variant == "ntp" else self.cfg.frame_block_ends
        return [N] + [N + e for e in gen]

    def _time(self, t0: int, frames: int) -> Tensor:
        if t0 < 0 or t0 + frames > self.cfg.context_frames:
            raise ValueError(f"frames [{t0}, {t0 + frames}) exceed the model's {self.cfg.context_frames}-frame "
                             "context (slide the window)")
        return self.time_emb[t0:t0 + frames]

    # ------------------------------------------------------------------ embeddings
    def embed_pose(self, pose_bins_B3: Tensor) -> Tensor:
        """(..., 3) motion bins -> (..., D): the sum of the three component embeddings."""
        if self.pose_emb is None:
            raise ValueError("this world model has no pose token (pose_token=False)")
        return sum(e(pose_bins_B3[..., i]) for i, e in enumerate(self.pose_emb))

    def embed_next_scale(self, next_in_BMC: Tensor) -> Tensor:
        """Next-scale inputs (f_hat of the coarser scales, C dims) -> (..., D)."""
        return self.next_in(next_in_BMC.to(self.next_in.weight.dtype))

    def _token_embeddings(self, occ_idx_BTL: Tensor, pose_bins_BT3: Tensor | None) -> Tensor:
        """(B, T, N, D) raw embeddings of a frame's tokens (pose first when the model has one)."""
        x = self.tok_emb(occ_idx_BTL)
        if self.P:
            x = torch.cat([self.embed_pose(pose_bins_BT3)[:, :, None], x], dim=2)
        return x

    def embed_frames(self, occ_idx_BTL: Tensor, pose_bins_BT3: Tensor | None, t0: int = 0) -> Tensor:
        """Stack 1's input (B, T, N, D): pose then scene tokens, plus scale / position / time embeddings."""
        T = occ_idx_BTL.shape[1]
        return self._token_embeddings(occ_idx_BTL, pose_bins_BT3) + self.frame_emb + self._time(t0, T)[None, :, None]

    def generation_tokens(self, batch: WorldBatch) -> Tensor:
        """Stack 3's generation part (B, T, N, D) for teacher forcing, before any fixed embedding:
        start, then what is known before each frame position (the pose, then the next-scale inputs;
        for NTP the previous token's embedding)."""
        B, T = batch.occ.shape[:2]
        start = self.start.expand(B, T, -1)[:, :, None]
        if self.cfg.variant == "ntp":
            return torch.cat([start, self._token_embeddings(batch.occ, batch.pose)[:, :, :-1]], dim=2)
        parts = [start] + ([self.embed_pose(batch.pose)[:, :, None]] if self.P else [])
        return torch.cat(parts + [self.embed_next_scale(batch.next_in)], dim=2)

    def generation_input(self, x_BMD: Tensor, start: int, time_D: Tensor, ctx_BND: Tensor,
                         ego_BND: Tensor | None) -> Tensor:
        """Stack 3's input at generation positions [start, start + M) of a frame: the embedded
        inputs ``x_BMD`` (..., M, D) plus their scale / position embeddings and the frame's time
        embedding ``time_D`` (broadcast). Training builds all N positions of every frame at once
        (``...`` = B, T), generation one block at a time (``...`` = B), both through here; the
        guidance ``ctx_BND`` (..., N, D) that predicts the frame and its ego priors ``ego_BND``
        are read only by a model with ego priors."""
        M = x_BMD.shape[-2]
        x = x_BMD + self.frame_emb[start:start + M] + time_D
        if self.ego is not None:  # not in the paper: the guidance residual, the warp and motion priors
            x = add_ego_priors(self, x, start, ctx_BND, ego_BND)
        return x

    def embed_generation_block(self, x_BMD: Tensor, start: int, t: int, ctx_BND: Tensor,
                               ego_BND: Tensor | None = None) -> Tensor:
        """One generation block at inference: :meth:`generation_input` of ``x_BMD`` (already
        embedded) at generation positions [start, start + M) of frame time ``t``."""
        return self.generation_input(x_BMD, start, self._time(t, 1), ctx_BND, ego_BND)

    # ------------------------------------------------------------------ heads
    def occ_logits(self, h_BLD: Tensor) -> Tensor:
        """(..., D) hidden states -> (..., V) logits of the scene tokens."""
        logits = self.occ_head(h_BLD)
        return logits if self.ego is None else scale_occ_logits(self, logits)  # a tied head: not in the paper

    def pose_logits(self, h_BD: Tensor, prev_pose_B3: Tensor | None = None,
                    pose_lags_BK3: Tensor | None = None) -> list[Tensor]:
        """Logits [(..., V_x), (..., V_y), (..., V_theta)] of the pose bins from the start position's
        hidden state. The previous pose bins ``prev_pose_B3`` (..., 3) and the previous K frames'
        ``pose_lags_BK3`` (..., K, 3) are read only by the ego priors' heads."""
        if self.pose_heads is None:
            raise ValueError("this world model has no pose token (pose_token=False)")
        if self.ego is not None:  # not in the paper: Gaussian or tied heads
            return ego_pose_logits(self, h_BD, prev_pose_B3, pose_lags_BK3)
        return [head(h_BD) for head in self.pose_heads]

    # ------------------------------------------------------------------ training
    def forward(self, batch: WorldBatch) -> WorldLogits:
        """Teacher-forced logits of every frame of the window in one pass.

        ``batch``: a window's scene tokens, pose bins and the tokenizer's next-scale inputs
        (:class:`WorldBatch`; a model with ego priors also reads theirs). Frame t is predicted from
        G_{t-1} (the BOS for t = 0). Without a pose token the pose logits are None.
        """
        B, T, L = batch.occ.shape
        N, D, P = self.N, self.cfg.width, self.P
        if L != N - P:
            raise ValueError(f"occ_idx has {L} tokens per frame, the model's scales need {N - P}")
        x1 = self.embed_frames(batch.occ, batch.pose)
        h1 = self.temporal(x1.reshape(B, T * N, D), self.temporal_block_ends(T)).reshape(B, T, N, D)
        G = self.guidance(h1)
        ctx = torch.cat([self.bos.expand(B, 1, N, D), G[:, :-1]], dim=1)  # (B, T, N, D): G_{t-1}
        x3 = self.generation_tokens(batch)  # before the priors: the order a shared table's gradients add up in
        ego = None if self.ego is None else window_ego_embedding(self, batch)  # not in the paper
        gen = self.generation_input(x3, 0, self._time(0, T)[None, :, None], ctx, ego)
        h3 = self.generation(torch.cat([ctx, gen], dim=2).reshape(B * T, 2 * N, D), self.generation_block_ends())
        h3 = h3[:, N:].reshape(B, T, N, D)
        occ = self.occ_logits(h3[:, :, P:])
        return WorldLogits((occ, self.pose_logits(h3[:, :, 0], batch.prev_pose, batch.pose_lags) if P else None))

    # ------------------------------------------------------------------ inference steps
    def new_temporal_caches(self, batch: int, dtype: torch.dtype, device: torch.device | str) -> list[KVCache]:
        return self.temporal.new_caches(batch, self.cfg.context_frames * self.N, dtype, device)

    def new_generation_caches(self, batch: int, dtype: torch.dtype, device: torch.device | str) -> list[KVCache]:
        return self.generation.new_caches(batch, 2 * self.N, dtype, device)

    def temporal_step(self, x_BTND: Tensor, caches: Sequence[KVCache], t0: int) -> Tensor:
        """Stack 1 on embedded frames [t0, t0 + T) of the window, appended to ``caches``: (B, T, N, D).

        Prefill (the history) and step (one new frame) are the same call; earlier frames are read
        from the caches.
        """
        B, T, N, D = x_BTND.shape
        h = self.temporal(x_BTND.reshape(B, T * N, D), self.temporal_block_ends(T), caches, pos=t0 * N)
        return h.reshape(B, T, N, D)

    def guidance(self, h1_BTND: Tensor) -> Tensor:
        """Stack 2: the guidance G (B, T, N, D) of each frame from its stack-1 outputs (the
        non-decomposed model's single stack already gives it)."""
        if self.spatial is None:
            return h1_BTND
        B, T, N, D = h1_BTND.shape
        return self.spatial(h1_BTND.reshape(B * T, N, D), None).reshape(B, T, N, D)

    def generation_prefill(self, ctx_BND: Tensor, caches: Sequence[KVCache]) -> None:
        """Write the guidance of the previous frame (or the BOS) into stack 3's caches, positions [0, N)."""
        self.generation(ctx_BND, [ctx_BND.shape[1]], caches, pos=0)

    def generation_step(self, x_BMD: Tensor, caches: Sequence[KVCache], start: int) -> Tensor:
        """Stack 3 on one embedded generation block at generation positions [start, start + M):
        hidden states (B, M, D) that predict frame tokens [start, start + M)."""
        return self.generation(x_BMD, [x_BMD.shape[1]], caches, pos=self.N + start)

    def start_block(self, batch: int) -> Tensor:
        return self.start.expand(batch, -1, -1)
