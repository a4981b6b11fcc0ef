"""The scene tokenizer: occupancy labels <-> multi-scale token maps (docs/architecture.md: The scene tokenizer).

Labels (B, X, Y, Z) get a small class embedding per voxel; height is folded into channels
(Z * e), so the whole network is 2D over the BEV plane (cheap, and heights of one column stay
together). A residual conv encoder downsamples the plane by ``downsample`` to the latent
F (B, C, S, S); the :class:`MultiScaleQuantizer` turns F into K token maps; a mirrored decoder
brings f_hat back to (X, Y), splits channels back into Z heights of ``head_dim`` features, and a
head shared by all voxels turns each into class logits. With ``patch`` > 1 the first and last
layers work on patch x patch columns folded into channels, so nothing runs at full resolution.

Methods by use site (contract 7): :meth:`SceneTokenizer.encode`, :meth:`indices_to_fhat`,
:meth:`teacher_forcing_inputs`, :meth:`next_scale_input`, :meth:`decode`, :meth:`decode_labels`;
training: :meth:`forward` -> :class:`TokenizerOutput` (the losses live in ``losses.py``).
``encode`` (encoder and quantizer) and the quantizer's token paths run in float32 with autocast
off, so tokens do not depend on the precision the caller runs in; the world model loads the
tokenizer with :func:`load_frozen_tokenizer`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from occtens.config import to_dict
from occtens.pretrained import CheckpointError, load_pretrained_config, load_pretrained_state, save_pretrained
from occtens.tokenizer.config import TokenizerConfig
from occtens.tokenizer.quantizer import MultiScaleQuantizer, float32

__all__ = ["SceneTokenizer", "TokenizerOutput", "LabelRangeError", "load_tokenizer", "load_frozen_tokenizer",
           "save_tokenizer", "check_labels"]

KIND = "TokenizerConfig"
LABEL_CHUNK = 32768  # voxels per block in decode_labels: 32768 x 18 float logits = 2.3 MB


class LabelRangeError(ValueError):
    """Labels whose shape, dtype or class ids do not fit the tokenizer's grid."""


def check_labels(labels: Tensor, cfg: TokenizerConfig) -> None:
    """Refuse labels that are not integer (B, X, Y, Z) with ids in [0, num_classes)."""
    grid = cfg.grid_spec()
    if labels.ndim != 4 or tuple(labels.shape[1:]) != grid.shape:
        raise LabelRangeError(
            f"labels must be (B, {', '.join(map(str, grid.shape))}) for grid {grid.name}, got {tuple(labels.shape)}"
        )
    if labels.dtype.is_floating_point or labels.dtype == torch.bool or labels.is_complex():
        raise LabelRangeError(f"labels must be an integer tensor of class ids, got dtype {labels.dtype}")
    if labels.numel():
        lo, hi = int(labels.min()), int(labels.max())
        if lo < 0 or hi >= grid.num_classes:
            bad = hi if hi >= grid.num_classes else lo
            raise LabelRangeError(
                f"labels contain class id {bad} outside [0, {grid.num_classes}) of grid {grid.name} "
                f"(free is {grid.free_index}; map raw dataset ids such as Waymo's 23 before tokenizing)"
            )


def _groups(ch: int) -> int:
    for g in (32, 16, 8, 4, 2, 1):
        if ch % g == 0:
            return g
    return 1


class ResBlock(nn.Module):
    """GroupNorm-SiLU-conv twice, plus a (1x1 when widths differ) skip."""

    def __init__(self, c_in: int, c_out: int) -> None:
        super().__init__()
        self.norm1 = nn.GroupNorm(_groups(c_in), c_in)
        self.conv1 = nn.Conv2d(c_in, c_out, 3, padding=1)
        self.norm2 = nn.GroupNorm(_groups(c_out), c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, padding=1)
        self.skip = nn.Identity() if c_in == c_out else nn.Conv2d(c_in, c_out, 1)

    def forward(self, x: Tensor) -> Tensor:
        h = self.conv1(F.silu(self.norm1(x)))
        h = self.conv2(F.silu(self.norm2(h)))
        return self.skip(x) + h


class Encoder(nn.Module):
    """(B, Z*e, X, Y) -> (B, C, X/d, Y/d) with residual blocks and stride-2 convs."""

    def __init__(self, c_in: int, channels: tuple[int, ...], num_res_blocks: int, c_latent: int,
                 full_res_blocks: int | None = None, stem_kernel: int = 3, patch: int = 1) -> None:
        super().__init__()
        self.conv_in = nn.Conv2d(c_in * patch * patch, channels[0], stem_kernel, padding=stem_kernel // 2)
        layers: list[nn.Module] = []
        for i in range(len(channels) - 1):
            n = num_res_blocks if i > 0 or full_res_blocks is None else full_res_blocks
            layers += [ResBlock(channels[i], channels[i]) for _ in range(n)]
            layers.append(nn.Conv2d(channels[i], channels[i + 1], 3, stride=2, padding=1))
        layers += [ResBlock(channels[-1], channels[-1]) for _ in range(num_res_blocks)]
        self.body = nn.Sequential(*layers)
        self.norm_out = nn.GroupNorm(_groups(channels[-1]), channels[-1])
        self.conv_out = nn.Conv2d(channels[-1], c_latent, 1)

    def forward(self, x: Tensor) -> Tensor:
        """x: (B, c_in * patch^2, X/p, Y/p), patches already folded into channels by the caller."""
        return self.conv_out(F.silu(self.norm_out(self.body(self.conv_in(x)))))


class Decoder(nn.Module):
    """(B, C, S, S) -> (B, c_out, S*d, S*d): the encoder mirrored (nearest x2 + conv to upsample)."""

    def __init__(self, c_latent: int, channels: tuple[int, ...], num_res_blocks: int, c_out: int,
                 full_res_blocks: int | None = None, stem_kernel: int = 3, patch: int = 1,
                 out_hidden: int = 0) -> None:
        super().__init__()
        self.conv_in = nn.Conv2d(c_latent, channels[-1], 3, padding=1)
        layers: list[nn.Module] = [ResBlock(channels[-1], channels[-1]) for _ in range(num_res_blocks)]
        for i in reversed(range(len(channels) - 1)):
            layers += [nn.Upsample(scale_factor=2, mode="nearest"), nn.Conv2d(channels[i + 1], channels[i], 3, padding=1)]
            n = num_res_blocks if i > 0 or full_res_blocks is None else full_res_blocks
            layers += [ResBlock(channels[i], channels[i]) for _ in range(n)]
        self.body = nn.Sequential(*layers)
        self.norm_out = nn.GroupNorm(_groups(channels[0]), channels[0])
        c_last = channels[0]
        # optional 1x1 hidden layer (TokenizerConfig.out_hidden): the last conv expands one feature
        # vector into p*p*Z voxels' features, a hidden layer makes that map non-linear
        self.hidden = None
        if out_hidden > 0:
            self.hidden = nn.Conv2d(channels[0], out_hidden, 1)
            c_last = out_hidden
        self.conv_out = nn.Conv2d(c_last, c_out * patch * patch, stem_kernel, padding=stem_kernel // 2)

    def forward(self, z: Tensor) -> Tensor:
        """-> (B, c_out * patch^2, X/p, Y/p): the caller unfolds patches (see SceneTokenizer)."""
        h = F.silu(self.norm_out(self.body(self.conv_in(z))))
        if self.hidden is not None:
            h = F.silu(self.hidden(h))
        return self.conv_out(h)


@dataclass
class TokenizerOutput:
    """What one training pass gives the loss and the logs (contract 10).

    The logits stay in the order the decoder produces voxels (patch-major [b, x/p, y/p, i, j, z]
    when the tokenizer folds p x p patches, else [b, x, y, z]); :meth:`flat_labels` puts labels in that same
    order, which is cheap (one byte per voxel) where reordering the logits is not (18 floats).
    """

    logits_flat: Tensor  # (N, num_classes), N = B*X*Y*Z voxels in the decoder's order (above)
    f_hat: Tensor  # (B, C, S, S) quantized latent (detached values; equals indices_to_fhat(indices))
    vq_loss: Tensor  # scalar
    indices: list[Tensor]  # per scale (B, s_k, s_k) long
    usage: list[Tensor]  # per scale (V,) long code counts in this batch
    grid_shape: tuple[int, int, int] = (0, 0, 0)  # (X, Y, Z)
    patch: int = 1

    def flat_labels(self, labels_BXYZ: Tensor) -> Tensor:
        """(B, X, Y, Z) labels -> (N,) long in the logits' voxel order."""
        return _to_voxel_order(labels_BXYZ, self.patch).reshape(-1).long()

    @property
    def batch_size(self) -> int:
        return self.logits_flat.shape[0] // math.prod(self.grid_shape)

    def predicted_labels(self) -> Tensor:
        """argmax per voxel, uint8 (B, X, Y, Z) in the natural order."""
        pred = self.logits_flat.argmax(dim=1).to(torch.uint8)
        return _from_voxel_order(pred, self.batch_size, self.grid_shape, self.patch)

    @property
    def logits(self) -> Tensor:
        """(B, num_classes, X, Y, Z) view (a copy when patches are folded): for inspection, not the hot path."""
        K = self.logits_flat.shape[1]
        return _from_voxel_order(self.logits_flat, self.batch_size, self.grid_shape, self.patch, K).permute(0, 4, 1, 2, 3)


def _to_voxel_order(v_BXYZ: Tensor, p: int) -> Tensor:
    """(B, X, Y, Z) -> (B, X/p, Y/p, p, p, Z) contiguous (patch-major voxel order); p = 1: unchanged."""
    if p == 1:
        return v_BXYZ
    B, X, Y, Z = v_BXYZ.shape
    return v_BXYZ.reshape(B, X // p, p, Y // p, p, Z).permute(0, 1, 3, 2, 4, 5).contiguous()


def _from_voxel_order(flat: Tensor, B: int, grid_shape: tuple[int, int, int], p: int, K: int | None = None) -> Tensor:
    """Inverse of :func:`_to_voxel_order` on flat voxels (N,) or (N, K) -> (B, X, Y, Z[, K])."""
    X, Y, Z = grid_shape
    tail = () if K is None else (K,)
    if p == 1:
        return flat.reshape(B, X, Y, Z, *tail)
    v = flat.reshape(B, X // p, Y // p, p, p, Z, *tail).permute(0, 1, 3, 2, 4, 5, *range(6, 6 + len(tail)))
    return v.reshape(B, X, Y, Z, *tail)


class SceneTokenizer(nn.Module):
    """Occupancy labels <-> K token maps; see the module docstring for the shape story.

    ``restart_bank_size`` (a training setting, :class:`TokenizerRecipe`) bounds the residuals the
    quantizer keeps in training mode for dead-code restarts; it is not part of the weights.
    """

    def __init__(self, cfg: TokenizerConfig, restart_bank_size: int = 4096) -> None:
        super().__init__()
        cfg.validate()
        self.cfg = cfg
        grid = cfg.grid_spec()
        self.grid = grid
        X, Y, Z = grid.shape
        self.Z = Z
        self.class_embed = nn.Embedding(grid.num_classes, cfg.embed_dim)
        self.encoder = Encoder(Z * cfg.embed_dim, cfg.channels, cfg.num_res_blocks, cfg.code_dim,
                               cfg.full_res_blocks, cfg.stem_kernel, cfg.patch)
        self.quantizer = MultiScaleQuantizer(
            cfg.codebook_size, cfg.code_dim, cfg.scales, cfg.phi_count, cfg.phi_ratio, cfg.beta, restart_bank_size
        )
        self.decoder = Decoder(cfg.code_dim, cfg.channels, cfg.num_res_blocks, Z * cfg.head_dim,
                               cfg.full_res_blocks, cfg.stem_kernel, cfg.patch, cfg.out_hidden)
        self.head = nn.Linear(cfg.head_dim, grid.num_classes)
        if cfg.free_prior is not None:
            # softmax(bias) puts free_prior on free and the rest evenly on the other classes
            K = grid.num_classes
            with torch.no_grad():
                self.head.bias.zero_()
                self.head.bias[grid.free_index] = math.log(cfg.free_prior / (1.0 - cfg.free_prior) * (K - 1))

    # ------------------------------------------------------------------ sizes the world model asks for
    @property
    def scales(self) -> tuple[int, ...]:
        return self.cfg.scales

    @property
    def codebook_size(self) -> int:
        return self.cfg.codebook_size

    @property
    def code_dim(self) -> int:
        return self.cfg.code_dim

    # ------------------------------------------------------------------ encoder / decoder
    def encode_latent(self, labels_BXYZ: Tensor) -> Tensor:
        """Labels -> the continuous latent F (B, C, S, S) before quantization."""
        check_labels(labels_BXYZ, self.cfg)
        B, X, Y, Z = labels_BXYZ.shape
        p, e = self.cfg.patch, self.cfg.embed_dim
        # reorder the (cheap) labels so the embedded voxels of a patch sit together: the embedding's
        # output is then already the folded, channels-last conv input (no copy of the wide tensor),
        # and the whole encoder runs channels-last (oneDNN's native layout: the paper preset's 4-frame
        # encode 1.26x faster than NCHW, docs/experiments.md "Where the forecast time goes")
        lab = _to_voxel_order(labels_BXYZ, p)
        e_ = self.class_embed(lab.long())  # (B, X/p, Y/p[, p, p], Z, e)
        x = e_.reshape(B, X // p, Y // p, p * p * Z * e).permute(0, 3, 1, 2)  # channel = ((i p + j) Z + z) e + k
        return self.encoder(x)

    def _voxel_features(self, f_hat_BCSS: Tensor) -> Tensor:
        """f_hat -> the decoder's per-voxel features before the SiLU, (N, head_dim) in voxel order.

        The decoder runs channels-last: oneDNN's convolutions then skip their NCHW <-> blocked
        reorders, and its output (B, X/p, Y/p, p*p*Z*head_dim) in memory, channel =
        ((i p + j) Z + z) head_dim + d, is already the voxel-order feature matrix, a view rather
        than a copy (what it saves: docs/experiments.md, "Where the forecast time goes"). Training
        runs the same path (:meth:`forward`).
        """
        h = self.decoder(f_hat_BCSS.contiguous(memory_format=torch.channels_last))
        return h.permute(0, 2, 3, 1).reshape(-1, self.cfg.head_dim)

    def _voxel_logits(self, f_hat_BCSS: Tensor) -> Tensor:
        """f_hat -> (N, num_classes) logits in voxel order (see :class:`TokenizerOutput`): one GEMM
        shared by every voxel, classes innermost."""
        return F.linear(F.silu(self._voxel_features(f_hat_BCSS)), self.head.weight, self.head.bias)

    def decode(self, f_hat_BCSS: Tensor) -> Tensor:
        """f_hat -> per-voxel class logits (B, num_classes, X, Y, Z)."""
        return self._output(self._voxel_logits(f_hat_BCSS)).logits

    @torch.no_grad()
    def decode_labels(self, f_hat_BCSS: Tensor) -> Tensor:
        """f_hat -> most likely class per voxel, uint8 (B, X, Y, Z).

        SiLU, head and argmax run over blocks of ``LABEL_CHUNK`` voxels, so the (N, num_classes)
        logits (276 MB per 6 paper frames in fp32) never exist at once. The head (16 -> 18 per
        voxel) is float32 under any autocast: cheap, and the argmax over bf16 logits was slower
        and coarser. ``max(dim=1).indices`` (the first maximum, as argmax) ran 1.6x faster than
        ``argmax(dim=1)`` over 18 classes here; reducing a classes-major (18, n) block along its
        long axis was 3x slower. The same labels as ``decode(f_hat).argmax(1)``.
        """
        feats = self._voxel_features(f_hat_BCSS)  # (N, head_dim)
        out = torch.empty(feats.shape[0], dtype=torch.uint8, device=feats.device)
        W, b = self.head.weight.float(), self.head.bias.float()
        with torch.autocast(device_type=feats.device.type, enabled=False):
            for i in range(0, feats.shape[0], LABEL_CHUNK):
                logits_nK = F.linear(F.silu(feats[i:i + LABEL_CHUNK].float()), W, b)
                out[i:i + LABEL_CHUNK] = logits_nK.max(dim=1).indices
        return _from_voxel_order(out, f_hat_BCSS.shape[0], self.grid.shape, self.cfg.patch)

    def _output(self, logits_NK: Tensor, **kw) -> TokenizerOutput:
        empty = logits_NK.new_zeros(())
        kw = {"f_hat": empty, "vq_loss": empty, "indices": [], "usage": [], **kw}
        return TokenizerOutput(logits_flat=logits_NK, grid_shape=self.grid.shape, patch=self.cfg.patch, **kw)

    # ------------------------------------------------------------------ token use sites
    @torch.no_grad()
    @float32
    def encode(self, labels_BXYZ: Tensor) -> list[Tensor]:
        """Labels -> token indices per scale, each (B, s_k, s_k) long (float32 whatever the autocast)."""
        return self.quantizer.encode(self.encode_latent(labels_BXYZ))

    def indices_to_fhat(self, idx_list: list[Tensor]) -> Tensor:
        return self.quantizer.indices_to_fhat(idx_list)

    def teacher_forcing_inputs(self, idx_list: list[Tensor]) -> Tensor:
        return self.quantizer.teacher_forcing_inputs(idx_list)

    def next_scale_input(self, k: int, f_hat_BCSS: Tensor | None, idx_k: Tensor) -> tuple[Tensor, Tensor | None]:
        return self.quantizer.next_scale_input(k, f_hat_BCSS, idx_k)

    indices_to_fhat.__doc__ = MultiScaleQuantizer.indices_to_fhat.__doc__
    teacher_forcing_inputs.__doc__ = MultiScaleQuantizer.teacher_forcing_inputs.__doc__
    next_scale_input.__doc__ = MultiScaleQuantizer.next_scale_input.__doc__

    # ------------------------------------------------------------------ training
    def forward(self, labels_BXYZ: Tensor, quantizer_mix: float = 1.0) -> TokenizerOutput:
        """Training pass: encode, quantize (straight-through), decode; losses are applied outside.

        ``quantizer_mix`` = a < 1 decodes ``(1 - a) F + a f_hat`` (the quantizer warm-up, see
        :meth:`MultiScaleQuantizer.quantize`); 1 decodes f_hat, as inference does.
        """
        f = self.encode_latent(labels_BXYZ)
        q = self.quantizer.quantize(f, quantizer_mix)
        return self._output(self._voxel_logits(q.f_hat_st), f_hat=q.f_hat, vq_loss=q.vq_loss, indices=q.indices,
                            usage=q.usage)


def save_tokenizer(run_dir: str | Path, model: SceneTokenizer, extra: dict | None = None) -> Path:
    """``run_dir/config.json`` + ``model.safetensors`` (weights first, then the config vouching for them)."""
    model = getattr(model, "module", model)  # accept a DDP-wrapped model
    return save_pretrained(run_dir, model, model.cfg, kind=KIND, extra=extra)


@dataclass
class _SavedTokenizerConfig(TokenizerConfig):
    """A ``config.json`` as read: the network's fields, plus the training-recipe fields that
    configs written before :class:`TokenizerRecipe` existed carried (read, then ignored)."""

    restart_every: Any = None
    restart_min_count: Any = None
    restart_bank_size: Any = None
    quantizer_warmup: Any = None
    augment: Any = None
    loss: Any = None


def load_tokenizer(run_dir: str | Path, expected_config: TokenizerConfig | None = None,
                   map_location: str | torch.device = "cpu") -> SceneTokenizer:
    """The trained tokenizer in ``run_dir`` (``config.json`` + ``model.safetensors``) in eval mode.

    Refuses a config other than ``expected_config`` (when given) and weights that do not match
    ``config.json``. A ``config.json`` that still lists the training recipe beside the network
    loads; those fields are ignored.
    """
    run_dir = Path(run_dir)
    saved = load_pretrained_config(run_dir, _SavedTokenizerConfig, kind=KIND)
    cfg = TokenizerConfig(**{f.name: getattr(saved, f.name) for f in dataclasses.fields(TokenizerConfig)})
    if expected_config is not None and cfg != expected_config:
        a, b = to_dict(cfg), to_dict(expected_config)
        diff = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
        raise CheckpointError(f"{run_dir / 'config.json'}: saved tokenizer config differs from the expected one in {diff}")
    model = SceneTokenizer(cfg)
    load_pretrained_state(run_dir, model)  # the weights' size and checksum against config.json
    return model.to(map_location).eval()


def load_frozen_tokenizer(run_dir: str | Path, map_location: str | torch.device = "cpu") -> SceneTokenizer:
    """The tokenizer as the world model's fixed dependency: eval mode, no parameter requires grad.

    Its token paths (``encode``, ``indices_to_fhat``, ``teacher_forcing_inputs``,
    ``next_scale_input``) run in float32 with autocast off, so a world model trained or run under
    bf16 autocast sees the same tokens and inputs as the float32 token cache.
    """
    model = load_tokenizer(run_dir, map_location=map_location)
    model.requires_grad_(False)
    return model
