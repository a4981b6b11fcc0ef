"""``WorldConfig``: everything needed to rebuild and run a TENSFormer (saved as ``config.json``).

The world model's token vocabulary comes from the two tokenizers it is trained on: ``scales``,
``codebook_size`` and ``code_dim`` from the scene tokenizer, ``motion_bins`` from the motion
tokenizer. :func:`WorldConfig.for_tokenizers` fills them in, so a preset only says the sizes of the
transformer. How the model is trained (window length, loss weights, progressive schedule) is the
training recipe (:class:`WorldRecipe`), saved with the run's training config, not here.

Everything the paper's TENSFormer does not have is in one place, :class:`EgoPriors`
(``WorldConfig.ego_priors``; None is the paper's model): the shipped CPU model's starting points
for a short training. The paper's own ablations (``variant``, ``pose_token``) stay top-level.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Literal

__all__ = ["WorldConfig", "EgoPriors", "WorldRecipe", "SamplingConfig", "VARIANTS", "POSE_HEADS"]

VARIANTS = ("tens", "ntp", "nondecomposed")
MAX_PRIOR_ORDER = 4  # previous frames a pose autoregression may read
POSE_HEADS = ("categorical", "gaussian")


@dataclass(frozen=True)
class EgoPriors:
    """The shipped CPU model's additions to the paper's TENSFormer: none of them is in the paper.

    Why they exist: on two cores the world model gets a few thousand teacher-forced steps
    (docs/experiments.md), too few to learn from scratch that the next frame is mostly the previous
    one seen from the new pose, with the ego at its previous speed. Each option makes an untrained
    model start there, so training learns what differs. ``WorldConfig.ego_priors`` None is the
    paper's model (the ``paper`` preset); an instance with every option off is normalised to None.
    The code is :mod:`occtens.world.prior` (and :mod:`occtens.world.pose` for the ordinal pose
    head); it enters the TENSFormer where stack 3's input is built (one method that training and
    generation share) and where the heads score it.
    """

    guidance_residual: bool = False
    """Not in the paper. Adds the previous frame's guidance at frame position j to stack 3's input
    j, which predicts frame token j: the "this place looked like that a moment ago" path then exists
    from the first step instead of having to be learnt as position-matched attention."""

    tie_embeddings: bool = False
    """Not in the paper. The occupancy head's weight is the token embedding table (logits scaled by
    1 / sqrt(width)), as language models do: a state close to a token's embedding scores that token
    highest from the start, so with the residual an untrained model copies the previous frame
    (a 30-step probe: 9 % finest-scale token accuracy against 0.2 % without the two)."""

    warp_prior: bool = False
    """Not in the paper. Stack 3's input j >= 1 also gets the embedding of token j - 1 of the
    previous frame re-rendered from this frame's pose and re-encoded (a static world after the ego's
    motion): a residual tokenizer's fine codes change almost everywhere once the ego moves, and the
    shift would otherwise have to be learnt. Needs the pose token, and token caches with priors."""

    motion_prior: bool = False
    """Not in the paper. The start position, which predicts the pose, also gets the embedding of
    the previous frame's pose bins, and the pose heads are tied to the pose embeddings (a Gaussian
    head is centred on them instead): an untrained model plans at constant velocity. Needs the
    pose token."""

    pose_head: Literal["categorical", "gaussian"] = "categorical"
    """``"categorical"`` is the paper's (an embedding row and a logit per bin). ``"gaussian"`` is not
    in the paper: each motion component's bins are ordered, so a smooth embedding over the bins and
    a discretised-Gaussian head (centred on the previous frame's bin with ``motion_prior``) can embed
    and predict a speed never seen in training, which a categorical head cannot (a val scene drives
    7 m per step, the fastest train scene 6)."""

    motion_prior_order: int = 1
    """Not in the paper (K; a Gaussian head with ``motion_prior``). K > 1 centres the pose head on a
    linear autoregression of the previous K frames' pose bins, fitted by least squares to the
    training motions before the first step and frozen in the weights
    (:func:`occtens.world.prior.fit_pose_autoregression`): an order-2 fit predicts the next motion
    about twice as well as constant velocity (K = 1), which 1200 steps did not teach the head."""

    keep_exact: bool = False
    """Not in the paper; decoding only (no weight depends on it). Where a decoded frame equals its
    decoded warp prior the model changed nothing there, so the forecast keeps the exact re-rendered
    last history frame instead of its pass through the tokenizer, which alone costs a perfectly
    moved scene a fifth of its mIoU (:meth:`occtens.world.predictor.WorldPredictor.keep_exact_labels`).
    The model still decides what changes; this only stops the tokenizer's loss where it decided
    nothing does. Needs the warp prior. The default of a loaded predictor, which ``keep_exact=`` /
    ``--keep-exact`` / ``--no-keep-exact`` override."""

    @property
    def any(self) -> bool:
        """Whether any option is on (all off is the paper's model)."""
        return self != EgoPriors()

    def validate(self) -> None:
        if self.pose_head not in POSE_HEADS:
            raise ValueError(f"world.ego_priors.pose_head must be one of {POSE_HEADS}, got {self.pose_head!r}")
        if not 1 <= self.motion_prior_order <= MAX_PRIOR_ORDER:
            raise ValueError(f"world.ego_priors.motion_prior_order must be 1..{MAX_PRIOR_ORDER}, "
                             f"got {self.motion_prior_order}")
        if self.motion_prior_order > 1 and not (self.motion_prior and self.pose_head == "gaussian"):
            raise ValueError("world.ego_priors.motion_prior_order > 1 needs motion_prior=True and "
                             "pose_head='gaussian' (it is the Gaussian head's centre)")
        if self.keep_exact and not self.warp_prior:
            raise ValueError("world.ego_priors.keep_exact needs warp_prior=True (the warp prior says what stays)")

    def without_pose(self) -> "EgoPriors | None":
        """These options less those that read the pose token (the warp and motion priors, the
        pose head's options); None when nothing is left."""
        rest = dataclasses.replace(self, warp_prior=False, motion_prior=False, pose_head="categorical",
                                   motion_prior_order=1, keep_exact=False)
        return rest if rest.any else None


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

    ``ego_priors`` (:class:`EgoPriors`): what the shipped CPU model adds to the paper's model, none
    of it in the paper; None (the default) is the paper's model.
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
    ego_priors: EgoPriors | None = None  # not in the paper (EgoPriors); None: the paper's model

    def __post_init__(self) -> None:
        self.scales = tuple(int(s) for s in self.scales)
        self.motion_bins = tuple(int(v) for v in self.motion_bins)  # type: ignore[assignment]
        if self.ego_priors is not None and not self.ego_priors.any:  # one config per model: all off is None
            self.ego_priors = None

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
    def reads_warp_prior(self) -> bool:
        """Whether the model reads warp-prior tokens (``ego_priors.warp_prior``, not in the paper):
        its token caches must hold them and its generation needs a prior function."""
        return self.ego_priors is not None and self.ego_priors.warp_prior

    @property
    def keeps_exact(self) -> bool:
        """Whether a loaded predictor keeps exact voxels by default (``ego_priors.keep_exact``, not in
        the paper; decoding only)."""
        return self.ego_priors is not None and self.ego_priors.keep_exact

    @property
    def pose_lags(self) -> int:
        """K: the previous frames whose pose bins the pose head reads, ``ego_priors.motion_prior_order``
        (not in the paper); 1 for every other model (the previous frame at most)."""
        return 1 if self.ego_priors is None else self.ego_priors.motion_prior_order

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
        if self.variant not in VARIANTS:
            raise ValueError(f"world.variant must be one of {VARIANTS}, got {self.variant!r}")
        ego = self.ego_priors
        if ego is None:
            return
        ego.validate()
        if (ego.warp_prior or ego.motion_prior) and not self.pose_token:
            raise ValueError("world.ego_priors.warp_prior / motion_prior need the pose token (pose_token=True); the "
                             "no-pose ablation of a preset with them also turns them off (WorldConfig.without_pose)")
        if ego.motion_prior_order > self.context_frames - 1:
            raise ValueError(f"world.ego_priors.motion_prior_order ({ego.motion_prior_order}) must be below "
                             f"context_frames ({self.context_frames})")

    def without_pose(self) -> "WorldConfig":
        """The no-pose-aggregation ablation of this config: no pose token, and so none of the ego
        priors that read it (:meth:`EgoPriors.without_pose`). Training it from the ``cpu`` preset is
        ``--set world.pose_token=false --set world.ego_priors.warp_prior=false --set
        world.ego_priors.motion_prior=false --set world.ego_priors.pose_head=categorical --set
        world.ego_priors.motion_prior_order=1 --set world.ego_priors.keep_exact=false``."""
        ego = None if self.ego_priors is None else self.ego_priors.without_pose()
        return dataclasses.replace(self, pose_token=False, ego_priors=ego)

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

