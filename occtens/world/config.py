"""``WorldConfig``: everything needed to rebuild and run a TENSFormer (saved as ``config.json``).

The world model's token vocabulary comes from the two tokenizers it is trained on: ``scales``,
``codebook_size`` and ``code_dim`` from the scene tokenizer, ``motion_bins`` from the motion
tokenizer. :func:`WorldConfig.for_tokenizers` fills them in, so a preset only says the sizes of the
transformer. How the model is trained (window length, loss weights, progressive schedule) is the
training recipe (:class:`WorldRecipe`), saved with the run's training config, not here.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Literal

__all__ = ["WorldConfig", "WorldRecipe", "SamplingConfig", "VARIANTS", "POSE_HEADS"]

VARIANTS = ("tens", "ntp", "nondecomposed")
MAX_PRIOR_ORDER = 4  # previous frames a pose autoregression may read
POSE_HEADS = ("categorical", "gaussian")


@dataclass
class WorldConfig:
    """The TENSFormer's shape and its ablations (docs/architecture.md: The TENSFormer, Baselines and ablations).

    Sequence layout of one frame (``tokens_per_frame`` = N = 1 + sum_k s_k^2): position 0 is the
    pose token (scale 0), then every scale's token map flattened row-major, coarse to fine.
    ``context_frames`` is the longest window stack 1 attends over (the range of its time
    embedding); longer rollouts slide over it (:mod:`occtens.world.generate`).

    ``variant``: ``"tens"`` (the paper's model); ``"ntp"`` (next-token prediction: stack 3 runs
    token by token in raster order, its inputs the previous tokens' embeddings); ``"nondecomposed"``
    (one frame-wise causal stack of ``temporal_layers + spatial_layers`` layers instead of stacks
    1 + 2). ``pose_token=False`` drops the pose token (no pose aggregation: forecasting only).

    ``guidance_residual`` (not in the paper; off in its preset) adds the previous frame's guidance
    at frame position j to stack 3's input at position j, which predicts frame token j: the
    "this place looked like that a moment ago" path then exists from the first step instead of
    having to be learnt as position-matched attention, which matters when training is short.
    ``tie_embeddings`` (also not in the paper) makes the occupancy head's weight the token
    embedding table, as language models do: a state close to a token's embedding then scores that
    token highest from the start, so with the residual the model copies the previous frame before
    it has learnt anything else.

    ``warp_prior`` / ``motion_prior`` (not in the paper; :mod:`occtens.world.prior`): stack 3's
    input at frame position j also gets the embedding of token j of the previous frame warped by
    this frame's pose and re-encoded, and the start position that predicts the pose gets the
    embedding of the previous frame's pose bins (the pose heads are then tied to the pose
    embeddings). With tied heads the model starts as "a static world seen from the new pose" and
    "constant velocity", and learns what differs. Both need the pose token.

    ``pose_head`` (:mod:`occtens.world.pose`): ``"categorical"`` is the paper's (an embedding row
    and a logit per bin); ``"gaussian"`` (not in the paper) treats each motion component's bins as
    ordered: a smooth embedding over the bins and a discretised-Gaussian head whose mean is the
    previous frame's bin (with ``motion_prior``) plus a predicted offset, so speeds and turn rates
    never seen in training can still be embedded and predicted.

    ``motion_prior_order`` K (not in the paper; Gaussian head with ``motion_prior``): the head's
    centre is a linear autoregression on the previous K frames' pose bins (all three components
    and a constant) instead of the previous frame's bins alone. K = 1 is constant velocity; K > 1
    is fitted by least squares to the training split's motions before the first step, stored in
    the weights and frozen (:func:`occtens.world.prior.fit_pose_autoregression`): a turn that
    eases, a speed that falls, become the starting point the predicted offset corrects.
    """

    width: int = 128
    heads: int = 4
    temporal_layers: int = 4  # stack 1: scale-wise temporal causal
    spatial_layers: int = 4  # stack 2: frame-wise spatial
    generation_layers: int = 4  # stack 3: scale-by-scale generation
    mlp_ratio: float = 4.0
    history: int = 4  # H frames given at inference (2 s)
    future: int = 6  # F frames forecast (3 s)
    context_frames: int = 10  # max frames in stack 1's window (>= history + 1)
    # filled from the tokenizers (for_tokenizers); the defaults are the paper's
    scales: tuple[int, ...] = (1, 5, 10, 15, 20, 25)
    codebook_size: int = 4096
    code_dim: int = 128
    motion_bins: tuple[int, int, int] = (32, 16, 16)
    variant: Literal["tens", "ntp", "nondecomposed"] = "tens"
    pose_token: bool = True  # False: the no-pose-aggregation ablation (forecasting only)
    guidance_residual: bool = False  # also add G_{t-1}[j] to generation input j (see below)
    tie_embeddings: bool = False  # the occupancy head's weight is the token embedding (see below)
    warp_prior: bool = False  # stack 3 input j += embedding of the warped previous frame's token j
    motion_prior: bool = False  # stack 3's start += embedding of the previous pose; pose heads tied
    pose_head: Literal["categorical", "gaussian"] = "categorical"  # see below
    motion_prior_order: int = 1  # K previous frames the Gaussian head's centre regresses on (see below)

    def __post_init__(self) -> None:
        self.scales = tuple(int(s) for s in self.scales)
        self.motion_bins = tuple(int(v) for v in self.motion_bins)  # type: ignore[assignment]

    # ------------------------------------------------------------------ derived sizes
    @property
    def num_scales(self) -> int:
        return len(self.scales)

    @property
    def scale_lengths(self) -> tuple[int, ...]:
        """Tokens per scale, s_k^2."""
        return tuple(s * s for s in self.scales)

    @property
    def occ_tokens_per_frame(self) -> int:
        return sum(self.scale_lengths)

    @property
    def pose_slots(self) -> int:
        """1 with a pose token, 0 without."""
        return int(self.pose_token)

    @property
    def tokens_per_frame(self) -> int:
        """N: the pose token (if any) plus every scale's tokens."""
        return self.pose_slots + self.occ_tokens_per_frame

    @property
    def frame_block_ends(self) -> tuple[int, ...]:
        """Ends of the (pose, scale 1, ..., scale K) blocks within a frame: (1, 1 + s_1^2, ...)
        (without a pose token: (s_1^2, s_1^2 + s_2^2, ...))."""
        ends, e = ([1], 1) if self.pose_token else ([], 0)
        for n in self.scale_lengths:
            e += n
            ends.append(e)
        return tuple(ends)

    @property
    def scale_starts(self) -> tuple[int, ...]:
        """Frame position of each scale's first token."""
        ends = self.frame_block_ends
        return tuple(ends[self.pose_slots + k - 1] if self.pose_slots + k > 0 else 0 for k in range(self.num_scales))

    def validate(self) -> None:
        for name in ("width", "heads", "temporal_layers", "spatial_layers", "generation_layers", "history",
                     "future", "context_frames", "codebook_size", "code_dim"):
            if getattr(self, name) < 1:
                raise ValueError(f"world.{name} must be >= 1, got {getattr(self, name)}")
        if self.width % self.heads:
            raise ValueError(f"world.width ({self.width}) must be divisible by world.heads ({self.heads})")
        if (self.width // self.heads) % 2:
            raise ValueError(f"world.width / world.heads must be even, got {self.width // self.heads}")
        if self.width % 4:
            raise ValueError(f"world.width must be a multiple of 4 (sine-cosine embeddings), got {self.width}")
        if not self.mlp_ratio > 0:
            raise ValueError(f"world.mlp_ratio must be > 0, got {self.mlp_ratio}")
        if not self.scales or self.scales[0] != 1 or list(self.scales) != sorted(set(self.scales)):
            raise ValueError(f"world.scales must increase strictly from 1 (VAR's first scale is one token), "
                             f"got {list(self.scales)}")
        if len(self.motion_bins) != 3 or min(self.motion_bins) < 1:
            raise ValueError(f"world.motion_bins must be 3 positive ints, got {self.motion_bins}")
        if self.context_frames < self.history + 1:
            raise ValueError(f"world.context_frames ({self.context_frames}) must be >= history + 1 "
                             f"({self.history + 1}): the window must hold the history and one new frame")
        if (self.warp_prior or self.motion_prior) and not self.pose_token:
            raise ValueError("world.warp_prior / motion_prior need the pose token (pose_token=True); the no-pose "
                             "ablation of a preset with them also sets world.warp_prior=false, "
                             "world.motion_prior=false, world.motion_prior_order=1 (WorldConfig.without_pose)")
        if self.pose_head not in POSE_HEADS:
            raise ValueError(f"world.pose_head must be one of {POSE_HEADS}, got {self.pose_head!r}")
        if self.variant not in VARIANTS:
            raise ValueError(f"world.variant must be one of {VARIANTS}, got {self.variant!r}")
        if not 1 <= self.motion_prior_order <= MAX_PRIOR_ORDER:
            raise ValueError(f"world.motion_prior_order must be 1..{MAX_PRIOR_ORDER}, got {self.motion_prior_order}")
        if self.motion_prior_order > 1 and not (self.motion_prior and self.pose_head == "gaussian"):
            raise ValueError("world.motion_prior_order > 1 needs motion_prior=True and pose_head='gaussian' "
                             "(it is the Gaussian head's centre)")
        if self.motion_prior_order > self.context_frames - 1:
            raise ValueError(f"world.motion_prior_order ({self.motion_prior_order}) must be below context_frames "
                             f"({self.context_frames})")

    def without_pose(self) -> "WorldConfig":
        """The no-pose-aggregation ablation of this config: no pose token, and so none of what reads
        it (the warp and motion priors; the pose head's options back to their defaults). Training
        it from a preset with priors is ``--set world.pose_token=false --set world.warp_prior=false
        --set world.motion_prior=false --set world.pose_head=categorical --set world.motion_prior_order=1``."""
        return dataclasses.replace(self, pose_token=False, warp_prior=False, motion_prior=False,
                                   pose_head="categorical", motion_prior_order=1)

    def for_tokenizers(self, tokenizer_cfg: Any, motion_bins: tuple[int, int, int]) -> "WorldConfig":
        """This config with the vocabulary of a scene tokenizer config and a motion tokenizer's bins."""
        return dataclasses.replace(self, scales=tuple(tokenizer_cfg.scales), codebook_size=int(tokenizer_cfg.codebook_size),
                                   code_dim=int(tokenizer_cfg.code_dim), motion_bins=tuple(motion_bins))


@dataclass
class WorldRecipe:
    """How the world model is trained (not part of the model's identity).

    ``window``: frames per training sequence (teacher forcing over all of them in one pass; at most
    ``WorldConfig.context_frames``). ``occ_weight`` / ``pose_weight``: beta_1, beta_2 of the loss.
    ``progressive_steps`` > 0: VAR-style progressive training, the occupancy loss covers the first
    ceil(K * step / progressive_steps) scales until ``progressive_steps`` (0 = every scale from
    the start).
    """

    window: int = 10
    occ_weight: float = 1.0
    pose_weight: float = 1.0
    progressive_steps: int = 0
    window_stride: int = 1

    def validate(self) -> None:
        if self.window < 2:
            raise ValueError(f"world_recipe.window must be >= 2, got {self.window}")
        if self.occ_weight < 0 or self.pose_weight < 0 or self.occ_weight + self.pose_weight == 0:
            raise ValueError("world_recipe.occ_weight / pose_weight must be >= 0 and not both 0")
        if self.progressive_steps < 0:
            raise ValueError(f"world_recipe.progressive_steps must be >= 0, got {self.progressive_steps}")
        if self.window_stride < 1:
            raise ValueError(f"world_recipe.window_stride must be >= 1, got {self.window_stride}")


@dataclass
class SamplingConfig:
    """How tokens are drawn at generation: ``temperature`` 0 = greedy (argmax).

    ``top_k`` / ``top_p`` filter the distribution before sampling (None = off); ``seed`` seeds the
    generator of each ``generate`` call, so a forecast is reproducible.
    """

    temperature: float = 0.0
    top_k: int | None = None
    top_p: float | None = None
    seed: int = 0

    def validate(self) -> None:
        if not self.temperature >= 0:
            raise ValueError(f"sampling temperature must be >= 0, got {self.temperature}")
        if self.top_k is not None and self.top_k < 1:
            raise ValueError(f"sampling top_k must be >= 1 or None, got {self.top_k}")
        if self.top_p is not None and not 0 < self.top_p <= 1:
            raise ValueError(f"sampling top_p must be in (0, 1] or None, got {self.top_p}")

