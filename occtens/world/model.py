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
V_x * V_y * V_theta can be fine without a softmax over all of it; ``pose_head="gaussian"`` makes
the tables and heads ordinal (:mod:`occtens.world.pose`).

The ablations (docs/architecture.md: Baselines and ablations) are the same module with another
layout (``WorldConfig.variant``, ``pose_token``): NTP makes every generation position its own block with the previous token's
embedding as input; the non-decomposed model has one frame-wise causal stack and no stack 2;
without a pose token the start position predicts scale 1.
"""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from occtens.world.config import WorldConfig
from occtens.world.layers import KVCache, Stack, sincos_1d
from occtens.world.pose import GaussianBinHead, OrdinalEmbedding, constant_velocity_autoregression

__all__ = ["TENSFormer", "WorldLogits", "flatten_scales", "unflatten_scales"]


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
        gaussian = cfg.pose_head == "gaussian"
        pose_emb = (lambda v: OrdinalEmbedding(v, D)) if gaussian else (lambda v: nn.Embedding(v, D))
        self.pose_emb = nn.ModuleList(pose_emb(v) for v in cfg.motion_bins) if cfg.pose_token else None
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
        if cfg.tie_embeddings:
            self.occ_head.weight = self.tok_emb.weight  # one (V, D) table: embedding and head
        pose_head = (lambda v: GaussianBinHead(D, v)) if gaussian else (lambda v: nn.Linear(D, v))
        self.pose_heads = nn.ModuleList(pose_head(v) for v in cfg.motion_bins) if cfg.pose_token else None
        if cfg.motion_prior and not gaussian:  # the previous pose's embedding scores its own bins highest from the start
            for head, emb in zip(self.pose_heads, self.pose_emb):
                head.weight = emb.weight
        if cfg.motion_prior_order > 1:  # (3 K + 1, 3): lags 1..K (dx, dy, dtheta each), then a constant
            # until fitted: constant velocity, as order 1; persistent: fitted once, saved with the weights
            ar = constant_velocity_autoregression(cfg.motion_prior_order)
            self.register_buffer("pose_ar", torch.from_numpy(ar).float())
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
        for m in self.modules():  # after both: an ordinal embedding's table starts at zero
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

    @staticmethod
    def _prev_pose(prev_pose_B3: Tensor | None) -> Tensor:
        """The previous frame's pose bins a motion-prior model needs, or a clear error without them."""
        if prev_pose_B3 is None:
            raise ValueError("this world model has a motion prior: give the previous frame's pose bins")
        return prev_pose_B3

    def prior_embedding(self, prior_BL: Tensor | None, prev_pose_B3: Tensor | None) -> Tensor | None:
        """(B, N, D) ego-motion priors of one frame's generation positions (:mod:`occtens.world.prior`):
        the previous pose's embedding at position 0 (``motion_prior``), the embedding of warp-prior
        token j - 1 at positions j >= 1 (``warp_prior``); zeros where a prior is not used or not
        known yet (``prior_BL`` None: before the frame's pose is drawn). None for a model without priors."""
        cfg = self.cfg
        if not (cfg.warp_prior or cfg.motion_prior):
            return None
        if cfg.motion_prior:
            self._prev_pose(prev_pose_B3)
        B = (prev_pose_B3 if prev_pose_B3 is not None else prior_BL).shape[0]
        zeros = self.start.new_zeros
        first = self.embed_pose(prev_pose_B3)[:, None] if cfg.motion_prior else zeros(B, 1, cfg.width)
        rest = (self.tok_emb(prior_BL) if cfg.warp_prior and prior_BL is not None
                else zeros(B, cfg.occ_tokens_per_frame, cfg.width))
        return torch.cat([first, rest], dim=1)

    def embed_generation(self, occ_idx_BTL: Tensor, pose_bins_BT3: Tensor | None, next_in_BTMC: Tensor | None,
                         t0: int = 0, prior_BTL: Tensor | None = None, prev_pose_BT3: Tensor | None = None) -> Tensor:
        """Stack 3's generation part (B, T, N, D) for teacher forcing: start, then what is known
        before each frame position (the pose, then the next-scale inputs; for NTP the previous
        token's embedding), plus the ego-motion priors when the model uses them."""
        B, T = occ_idx_BTL.shape[:2]
        start = self.start.expand(B, T, -1)[:, :, None]
        if self.cfg.variant == "ntp":
            parts = [start, self._token_embeddings(occ_idx_BTL, pose_bins_BT3)[:, :, :-1]]
        else:
            parts = [start] + ([self.embed_pose(pose_bins_BT3)[:, :, None]] if self.P else [])
            parts.append(self.embed_next_scale(next_in_BTMC))
        x = torch.cat(parts, dim=2) + self.frame_emb + self._time(t0, T)[None, :, None]
        if self.cfg.warp_prior and prior_BTL is None:
            raise ValueError("this world model has a warp prior: give the warp-prior tokens of every frame")
        prior = self.prior_embedding(None if prior_BTL is None else prior_BTL.flatten(0, 1),
                                     None if prev_pose_BT3 is None else prev_pose_BT3.flatten(0, 1))
        return x if prior is None else x + prior.reshape(B, T, self.N, -1)

    def embed_generation_block(self, x_BMD: Tensor, start: int, t: int, ctx_BND: Tensor,
                               prior_BND: Tensor | None = None) -> Tensor:
        """One generation block at inference: ``x_BMD`` (already embedded) for generation positions
        [start, start + M) of frame time ``t``, plus their fixed embeddings (and, with
        ``guidance_residual``, the guidance ``ctx_BND`` at the same positions; with priors, the
        frame's :meth:`prior_embedding` ``prior_BND`` at the same positions)."""
        M = x_BMD.shape[1]
        x = x_BMD + self.frame_emb[start:start + M] + self._time(t, 1)
        if prior_BND is not None:
            x = x + prior_BND[:, start:start + M]
        return x + ctx_BND[:, start:start + M] if self.cfg.guidance_residual else x

    # ------------------------------------------------------------------ heads
    def occ_logits(self, h_BLD: Tensor) -> Tensor:
        if self.cfg.tie_embeddings:  # a tied table's rows are unit-variance vectors: scale like attention
            return F.linear(h_BLD, self.occ_head.weight, self.occ_head.bias) * self.cfg.width ** -0.5
        return self.occ_head(h_BLD)

    def pose_centre(self, pose_lags_BK3: Tensor | None) -> Tensor:
        """(..., K, 3) pose bins of the previous K frames (lag 1 first) -> (..., 3) float centres in
        bins: the fitted autoregression ``pose_ar`` (``motion_prior_order`` K > 1), in float32 (or
        float64) outside any autocast, like the Gaussian head it feeds."""
        K = self.cfg.motion_prior_order
        if pose_lags_BK3 is None or pose_lags_BK3.shape[-2:] != (K, 3):
            got = None if pose_lags_BK3 is None else tuple(pose_lags_BK3.shape)
            raise ValueError(f"this world model's pose prior reads the previous {K} frames' pose bins: "
                             f"give pose_lags of shape (..., {K}, 3), got {got}")
        dt = torch.promote_types(self.pose_ar.dtype, torch.float32)
        with torch.autocast(pose_lags_BK3.device.type, enabled=False):
            x = pose_lags_BK3.flatten(-2).to(dt)
            return x @ self.pose_ar[:-1].to(dt) + self.pose_ar[-1].to(dt)

    def pose_logits(self, h_BD: Tensor, prev_pose_B3: Tensor | None = None,
                    pose_lags_BK3: Tensor | None = None) -> list[Tensor]:
        """Logits [(..., V_x), (..., V_y), (..., V_theta)] of the pose bins from the start position's
        hidden state; a Gaussian head with ``motion_prior`` centres them on the previous pose bins
        ``prev_pose_B3`` (..., 3), or with ``motion_prior_order`` K > 1 on :meth:`pose_centre` of
        the previous K frames' bins ``pose_lags_BK3`` (..., K, 3)."""
        if self.pose_heads is None:
            raise ValueError("this world model has no pose token (pose_token=False)")
        if self.cfg.pose_head == "gaussian":
            if self.cfg.motion_prior_order > 1:
                centres = self.pose_centre(pose_lags_BK3).unbind(-1)
            elif self.cfg.motion_prior:
                centres = self._prev_pose(prev_pose_B3).unbind(-1)
            else:
                centres = (None,) * 3
            return [head(h_BD, c) for head, c in zip(self.pose_heads, centres)]
        if self.cfg.motion_prior:  # tied to the pose embeddings: scaled like the tied occupancy head
            return [head(h_BD) * self.cfg.width ** -0.5 for head in self.pose_heads]
        return [head(h_BD) for head in self.pose_heads]

    # ------------------------------------------------------------------ training
    def forward(self, occ_idx_BTL: Tensor, pose_bins_BT3: Tensor | None, next_in_BTMC: Tensor | None,
                prior_BTL: Tensor | None = None, prev_pose_BT3: Tensor | None = None,
                pose_lags_BTK3: Tensor | None = None) -> WorldLogits:
        """Teacher-forced logits of every frame of the window in one pass.

        ``occ_idx_BTL``: scene tokens (:func:`flatten_scales` per frame); ``pose_bins_BT3``: motion
        bins of each frame's pose token (unused without one); ``next_in_BTMC``: the tokenizer's
        teacher-forcing inputs per frame (unused by NTP). Frame t is predicted from G_{t-1} (the BOS
        for t = 0). Without a pose token the pose logits are None. ``prior_BTL`` (warp-prior scene
        tokens) and ``prev_pose_BT3`` (the previous frame's pose bins) are the ego-motion priors
        of a model with ``warp_prior`` / ``motion_prior`` (:mod:`occtens.world.prior`);
        ``pose_lags_BTK3`` the previous K frames' pose bins of a ``motion_prior_order`` K > 1 model.
        """
        B, T, L = occ_idx_BTL.shape
        N, D, P = self.N, self.cfg.width, self.P
        if L != N - P:
            raise ValueError(f"occ_idx has {L} tokens per frame, the model's scales need {N - P}")
        x1 = self.embed_frames(occ_idx_BTL, pose_bins_BT3)
        h1 = self.temporal(x1.reshape(B, T * N, D), self.temporal_block_ends(T)).reshape(B, T, N, D)
        G = self.guidance(h1)
        ctx = torch.cat([self.bos.expand(B, 1, N, D), G[:, :-1]], dim=1)
        gen = self.embed_generation(occ_idx_BTL, pose_bins_BT3, next_in_BTMC, 0, prior_BTL, prev_pose_BT3)
        if self.cfg.guidance_residual:
            gen = gen + ctx
        h3 = self.generation(torch.cat([ctx, gen], dim=2).reshape(B * T, 2 * N, D), self.generation_block_ends())
        h3 = h3[:, N:].reshape(B, T, N, D)
        return WorldLogits((self.occ_logits(h3[:, :, P:]), self.pose_logits(h3[:, :, 0], prev_pose_BT3, pose_lags_BTK3)
                                                       if P else None))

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
