"""Typed configs of the two tokenizers and of how the scene tokenizer is trained.

(docs/architecture.md: The scene tokenizer, The motion tokenizer)

One dataclass per component, validated on construction through :func:`occtens.config.from_dict`
(and by calling :meth:`validate` directly). :class:`TokenizerConfig` holds every number that
changes the network's shapes or the meaning of a token and nothing else, so ``config.json``
identifies exactly one model; :class:`TokenizerRecipe` (loss weights, dead-code restarts,
quantizer warm-up, augmentation) is how one run trained it, saved with the run's training config.

Every field that is not the paper's says so ("not in the paper") and why it exists: most of them
are what it takes to train the tokenizer on two CPU cores and small synthetic sets.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from occtens.grid import GridSpec, get_grid

__all__ = ["TokenizerLossConfig", "TokenizerRecipe", "TokenizerConfig", "MotionTokenizerConfig"]


@dataclass
class TokenizerLossConfig:
    """Weights of the reconstruction loss: 10 CE + 1 Lovasz + 0.3 geo + 0.5 sem + VQ
    (docs/architecture.md: The scene tokenizer)."""

    ce: float = 10.0
    lovasz: float = 1.0
    geo_scal: float = 0.3
    sem_scal: float = 0.5
    vq: float = 1.0
    # not in the paper (which uses every voxel). Lovasz needs one sort of all voxels per class (640k
    # per frame): on a CPU that is most of a training step. > 0 computes it on this many voxels drawn
    # uniformly per batch (a stochastic estimate of the same per-class Jaccard surrogate); 0 = every
    # voxel (exact, the default).
    lovasz_voxels: int = 0
    # not in the paper. Which lovasz_voxels voxels: "uniform" draws them at random; "hardest" takes those with the
    # lowest probability of their true class and counts every other voxel as predicted right (zero
    # error): the Lovasz extension at those errors, within max(1 - p_true) of the dropped voxels of
    # the exact loss, and it keeps every voxel a rare class gets wrong (a uniform 10 % keeps 2 of a
    # frame's 19 cone voxels)
    lovasz_select: str = "uniform"
    # not in the paper (unweighted CE): per-class CE weights (weighted mean, as torch's
    # cross_entropy(weight=...)); None = unweighted. Rare classes (a cone is 3e-5 of the voxels) get
    # almost no CE gradient otherwise.
    class_weights: tuple[float, ...] | None = None
    # not in the paper: > 0 and no class_weights, the trainer fits w_c = f_c ** -class_balance from
    # the train split's class frequencies f_c and stores them in class_weights (so the saved config
    # carries them)
    class_balance: float = 0.0

    def validate(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name == "lovasz_select":
                if v not in ("uniform", "hardest"):
                    raise ValueError(f"loss.lovasz_select must be 'uniform' or 'hardest', got {v!r}")
            elif f.name == "class_weights":
                if v is not None and not (len(v) > 0 and all(x >= 0 for x in v) and any(x > 0 for x in v)):
                    raise ValueError(f"loss.class_weights must be non-negative with one > 0, got {v}")
            elif not v >= 0:
                raise ValueError(f"loss.{f.name} must be >= 0, got {v}")


@dataclass
class TokenizerRecipe:
    """How the scene tokenizer is trained (read by the tokenizer training stage), not what it is.

    Saved with the run's training config (``RUN_DIR/tokenizer_recipe.json``, and the preset in
    ``run.json``); a resume must use the same recipe.
    """

    loss: TokenizerLossConfig = field(default_factory=TokenizerLossConfig)
    # dead-code restarts (quantizer.restart_dead_codes), not in the paper: on small datasets a
    # codebook trained by gradient collapses to a few codes, so unused codes are restarted on recent
    # residual vectors
    restart_every: int = 100  # optimiser steps between restarts; 0 = never
    restart_min_count: int = 1  # a code picked fewer times than this since the last restart is dead
    restart_bank_size: int = 4096  # recent residual vectors kept to restart dead codes on
    # not in the paper: over the first quantizer_warmup optimizer steps the decoder's input slides linearly from the
    # encoder's F to the quantized f_hat ((1 - a) F + a f_hat, a = (step + 1) / N, still with F's
    # gradient: SceneTokenizer.forward's quantizer_mix); the VQ loss trains the codes and the
    # commitment from the first step. The autoencoder then learns its features before the
    # quantizer's error sets in, instead of learning to decode codes that are still mostly wrong.
    # 0 = quantized from the first step (VAR)
    quantizer_warmup: int = 0
    # not in the paper: each frame is seen under a random one of the 8 symmetries of the square BEV plane (flip x,
    # flip y, swap x and y); a mirrored street is still a street, and the small synthetic / real
    # training sets otherwise repeat the same buildings frame after frame
    augment: bool = False

    def validate(self) -> None:
        self.loss.validate()
        for name in ("restart_every", "restart_min_count", "restart_bank_size", "quantizer_warmup"):
            v = getattr(self, name)
            low = 0 if name in ("restart_every", "quantizer_warmup") else 1
            if isinstance(v, bool) or not isinstance(v, int) or v < low:
                raise ValueError(f"{name} must be an int >= {low}, got {v!r}")

    def check_fits(self, cfg: "TokenizerConfig") -> None:
        """Refuse a recipe whose per-class weights do not match the tokenizer's grid."""
        grid = cfg.grid_spec()
        w = self.loss.class_weights
        if w is not None and len(w) != grid.num_classes:
            raise ValueError(
                f"loss.class_weights: need one weight per class of grid {grid.name} ({grid.num_classes}), got {len(w)}"
            )

    def __post_init__(self) -> None:
        if self.loss.class_weights is not None:
            self.loss.class_weights = tuple(float(w) for w in self.loss.class_weights)


@dataclass
class TokenizerConfig:
    """The scene tokenizer's network: encoder, multi-scale residual quantizer, decoder.

    ``grid`` names a built-in :class:`GridSpec`; ``grid_shape`` optionally replaces its (X, Y, Z)
    with a smaller one (same classes, free index, voxel size), which is how the test preset gets a
    grid that trains in milliseconds. ``channels`` lists the encoder width at each BEV resolution
    from full size down to the latent (so ``len(channels) == log2(downsample) + 1``); the decoder
    mirrors it. The latent is ``scales[-1] x scales[-1]`` and must equal ``X / downsample``.
    """

    grid: str = "occ3d-nuscenes"
    grid_shape: tuple[int, int, int] | None = None  # not in the paper: the test preset's small grid
    embed_dim: int = 8  # class embedding size per voxel; the encoder input has Z * embed_dim channels
    channels: tuple[int, ...] = (64, 128, 256, 256)
    num_res_blocks: int = 1  # residual blocks per resolution level (encoder and decoder)
    # not in the paper: the full-resolution level dominates the cost on a CPU, so its block count
    # (None = num_res_blocks) and the kernel of the convs in and out of the network (3, or 1 for a
    # per-column stem/head) can be cut
    full_res_blocks: int | None = None
    stem_kernel: int = 3
    # not in the paper: > 1 folds patch x patch columns into channels before the first conv and the decoder unfolds
    # them after its last: no conv runs at full resolution, which on a CPU is most of the cost; the
    # stride-2 levels then cover downsample / patch
    patch: int = 1
    downsample: int = 8
    head_dim: int = 16  # per-voxel feature size the decoder hands to the shared class head
    # not in the paper: > 0 puts a 1x1 hidden layer of this width (+ SiLU) before the decoder's last conv: with a
    # patch fold, that conv alone turns one feature vector into the features of p*p*Z voxels, and a
    # single linear map is a narrow way to place small objects inside the patch; 0 = none
    out_hidden: int = 0
    code_dim: int = 128  # C
    codebook_size: int = 4096  # V
    scales: tuple[int, ...] = (1, 5, 10, 15, 20, 25)
    phi_count: int = 4  # shared Phi convs, picked by k / (K - 1)
    phi_ratio: float = 0.5  # a in Phi(h) = (1 - a) h + a conv3x3(h)
    # commitment weight (the encoder's term of the VQ loss): a training weight, kept here because
    # the quantizer computes its VQ loss itself
    beta: float = 0.25
    # not in the paper (an initialisation only, on in every preset): initial P(free) of every voxel
    # (the class head's bias). Most voxels are free, so starting at the prior instead of uniform
    # saves the first few hundred steps of learning just that; None = 0 bias
    free_prior: float | None = 0.9

    # ------------------------------------------------------------------ derived
    def grid_spec(self) -> GridSpec:
        """The GridSpec the tokenizer reads and writes (the named one, resized if asked)."""
        base = get_grid(self.grid)
        if self.grid_shape is None or tuple(self.grid_shape) == base.shape:
            return base
        shape = tuple(int(s) for s in self.grid_shape)
        return dataclasses.replace(base, name=f"{base.name}@{shape[0]}x{shape[1]}x{shape[2]}", shape=shape)

    @property
    def num_classes(self) -> int:
        return get_grid(self.grid).num_classes

    @property
    def free_index(self) -> int:
        return get_grid(self.grid).free_index

    @property
    def num_downsamples(self) -> int:
        """Stride-2 levels of the encoder (the patch fold does the rest of the downsampling)."""
        return (self.downsample // self.patch).bit_length() - 1

    @property
    def latent_size(self) -> int:
        return self.scales[-1]

    @property
    def tokens_per_frame(self) -> int:
        """sum_k s_k^2: scene tokens per frame (the world model adds 1 pose token)."""
        return sum(s * s for s in self.scales)

    # ------------------------------------------------------------------ checks
    def validate(self) -> None:
        try:
            grid = get_grid(self.grid)
        except KeyError as e:
            raise ValueError(f"grid: {e.args[0]}") from None
        if self.grid_shape is not None and (len(self.grid_shape) != 3 or min(self.grid_shape) <= 0):
            raise ValueError(f"grid_shape must be 3 positive ints, got {self.grid_shape}")
        X, Y, Z = self.grid_shape if self.grid_shape is not None else grid.shape
        if self.downsample < 1 or self.downsample & (self.downsample - 1):
            raise ValueError(f"downsample must be a power of two, got {self.downsample}")
        if X % self.downsample or Y % self.downsample:
            raise ValueError(
                f"downsample: grid {X}x{Y} is not divisible by {self.downsample} "
                "(choose a grid_shape or downsample that divides the BEV plane)"
            )
        if X != Y:
            raise ValueError(f"grid_shape: the multi-scale quantizer needs a square BEV plane, got {X}x{Y}")
        if self.patch < 1 or self.patch & (self.patch - 1) or self.patch > self.downsample:
            raise ValueError(f"patch must be a power of two <= downsample ({self.downsample}), got {self.patch}")
        if len(self.channels) != self.num_downsamples + 1:
            raise ValueError(
                f"channels: need log2(downsample / patch) + 1 = {self.num_downsamples + 1} widths "
                f"(the first conv's resolution down to the latent), got {len(self.channels)}"
            )
        for name in ("embed_dim", "head_dim", "code_dim", "codebook_size", "phi_count"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if min(self.channels) < 1:
            raise ValueError(f"channels must be positive, got {self.channels}")
        if self.full_res_blocks is not None and self.full_res_blocks < 0:
            raise ValueError(f"full_res_blocks must be >= 0 or null, got {self.full_res_blocks}")
        if not isinstance(self.out_hidden, int) or self.out_hidden < 0:
            raise ValueError(f"out_hidden must be an int >= 0, got {self.out_hidden!r}")
        if self.stem_kernel not in (1, 3):
            raise ValueError(f"stem_kernel must be 1 or 3, got {self.stem_kernel}")
        if self.num_res_blocks < 0:
            raise ValueError(f"num_res_blocks must be >= 0, got {self.num_res_blocks}")
        if not self.scales or any(b <= a for a, b in zip(self.scales, self.scales[1:])) or self.scales[0] < 1:
            raise ValueError(f"scales must be strictly increasing positive ints, got {self.scales}")
        if self.scales[-1] != X // self.downsample:
            raise ValueError(
                f"scales: the last scale ({self.scales[-1]}) must equal the latent size "
                f"X / downsample = {X // self.downsample}"
            )
        if self.free_prior is not None and not 0.0 < self.free_prior < 1.0:
            raise ValueError(f"free_prior must be in (0, 1) or null, got {self.free_prior}")
        if not 0.0 <= self.phi_ratio <= 1.0:
            raise ValueError(f"phi_ratio must be in [0, 1], got {self.phi_ratio}")
        if not self.beta >= 0.0:
            raise ValueError(f"beta must be >= 0, got {self.beta}")

    def __post_init__(self) -> None:
        # tuples from JSON lists; validate() runs in from_dict and when a model is built from it
        self.channels = tuple(int(c) for c in self.channels)
        self.scales = tuple(int(s) for s in self.scales)
        if self.grid_shape is not None:
            self.grid_shape = tuple(int(s) for s in self.grid_shape)  # type: ignore[assignment]


@dataclass
class MotionTokenizerConfig:
    """Uniform bins over (dx, dy, dtheta) of the relative ego motion, zero motion a bin centre
    (docs/architecture.md: The motion tokenizer).

    ``range_min`` / ``range_max`` fix the ranges; left ``None`` they are fitted from training
    motions by :meth:`MotionTokenizer.fit` as the ``fit_percentile`` / ``100 - fit_percentile``
    percentiles (robust to a few bad poses), widened by ``fit_margin`` of the span on each side:
    a quarter, because a clamped motion costs its whole excess at every later step of a planned
    trajectory, and a val split's fastest ego can be well beyond the train split's (on the default
    synthetic set 7.0 against 6.0 m per step). Either way the range is widened to contain zero and then to the narrowest bins with a centre
    at exactly zero (see :mod:`occtens.tokenizer.motion`). ``dt`` is the time between frames
    (2 Hz keyframes), used for the planning-floor horizons. The bin counts are the paper's
    vocabulary; fitting the ranges (``fit_percentile``, ``fit_margin``) is not in the paper, which
    does not say how its ranges were chosen.
    """

    num_bins: tuple[int, int, int] = (128, 64, 128)
    range_min: tuple[float, float, float] | None = None
    range_max: tuple[float, float, float] | None = None
    fit_percentile: float = 0.5
    fit_margin: float = 0.25
    dt: float = 0.5

    @property
    def vocab_size(self) -> int:
        vx, vy, vt = self.num_bins
        return vx * vy * vt

    def validate(self) -> None:
        if len(self.num_bins) != 3 or min(self.num_bins) < 1:
            raise ValueError(f"num_bins must be 3 positive ints (V_x, V_y, V_theta), got {self.num_bins}")
        if self.vocab_size > 2**31 - 1:
            raise ValueError(f"num_bins {self.num_bins}: {self.vocab_size} tokens do not fit the token cache's int32")
        if (self.range_min is None) != (self.range_max is None):
            raise ValueError("range_min and range_max must both be given or both be None (fitted)")
        if self.range_min is not None and self.range_max is not None:
            if len(self.range_min) != 3 or len(self.range_max) != 3:
                raise ValueError("range_min / range_max must have 3 entries (dx, dy, dtheta)")
            for i, (lo, hi) in enumerate(zip(self.range_min, self.range_max)):
                if not hi > lo:
                    raise ValueError(f"range_max[{i}] ({hi}) must exceed range_min[{i}] ({lo})")
        if not 0.0 <= self.fit_percentile < 50.0:
            raise ValueError(f"fit_percentile must be in [0, 50), got {self.fit_percentile}")
        if not self.fit_margin >= 0.0:
            raise ValueError(f"fit_margin must be >= 0, got {self.fit_margin}")
        if not self.dt > 0.0:
            raise ValueError(f"dt must be > 0, got {self.dt}")

    def __post_init__(self) -> None:
        self.num_bins = tuple(int(v) for v in self.num_bins)  # type: ignore[assignment]
        if self.range_min is not None:
            self.range_min = tuple(float(v) for v in self.range_min)  # type: ignore[assignment]
        if self.range_max is not None:
            self.range_max = tuple(float(v) for v in self.range_max)  # type: ignore[assignment]
