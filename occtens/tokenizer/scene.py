"""The scene tokenizer: occupancy labels <-> multi-scale token maps (DESIGN 3.1).

Labels (B, X, Y, Z) get a small class embedding per voxel; height is folded into channels
(Z * e), so the whole network is 2D over the BEV plane (cheap, and heights of one column stay
together). A residual conv encoder downsamples the plane by ``downsample`` to the latent
F (B, C, S, S); the :class:`MultiScaleQuantizer` turns F into K token maps; a mirrored decoder
brings f_hat back to (X, Y), splits channels back into Z heights of ``head_dim`` features, and a
head shared by all voxels turns each into class logits.

Methods by use site (contract 7): :meth:`SceneTokenizer.encode`, :meth:`indices_to_fhat`,
:meth:`teacher_forcing_inputs`, :meth:`next_scale_input`, :meth:`decode`, :meth:`decode_labels`;
training: :meth:`forward` -> :class:`TokenizerOutput` (the losses live in ``losses.py``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from occtens.pretrained import CheckpointError, load_pretrained_config, load_pretrained_state, save_pretrained
from occtens.tokenizer.config import TokenizerConfig
from occtens.tokenizer.quantizer import MultiScaleQuantizer

__all__ = ["SceneTokenizer", "TokenizerOutput", "LabelRangeError", "load_tokenizer", "save_tokenizer",
           "check_labels"]

KIND = "TokenizerConfig"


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
        self.patch = patch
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
        if self.patch > 1:
            x = F.pixel_unshuffle(x, self.patch)  # (B, c*p*p, X/p, Y/p)
        return self.conv_out(F.silu(self.norm_out(self.body(self.conv_in(x)))))


class Decoder(nn.Module):
    """(B, C, S, S) -> (B, c_out, S*d, S*d): the encoder mirrored (nearest x2 + conv to upsample)."""

    def __init__(self, c_latent: int, channels: tuple[int, ...], num_res_blocks: int, c_out: int,
                 full_res_blocks: int | None = None, stem_kernel: int = 3, patch: int = 1) -> None:
        super().__init__()
        self.patch = patch
        self.conv_in = nn.Conv2d(c_latent, channels[-1], 3, padding=1)
        layers: list[nn.Module] = [ResBlock(channels[-1], channels[-1]) for _ in range(num_res_blocks)]
        for i in reversed(range(len(channels) - 1)):
            layers += [nn.Upsample(scale_factor=2, mode="nearest"), nn.Conv2d(channels[i + 1], channels[i], 3, padding=1)]
            n = num_res_blocks if i > 0 or full_res_blocks is None else full_res_blocks
            layers += [ResBlock(channels[i], channels[i]) for _ in range(n)]
        self.body = nn.Sequential(*layers)
        self.norm_out = nn.GroupNorm(_groups(channels[0]), channels[0])
        self.conv_out = nn.Conv2d(channels[0], c_out * patch * patch, stem_kernel, padding=stem_kernel // 2)

    def forward(self, z: Tensor) -> Tensor:
        h = self.conv_out(F.silu(self.norm_out(self.body(self.conv_in(z)))))
        return F.pixel_shuffle(h, self.patch) if self.patch > 1 else h  # (B, c_out, X, Y)


@dataclass
class TokenizerOutput:
    """What one training pass gives the loss and the logs (contract 10)."""

    logits: Tensor  # (B, num_classes, X, Y, Z)
    f_hat: Tensor  # (B, C, S, S) quantized latent (detached values; equals indices_to_fhat(indices))
    vq_loss: Tensor  # scalar
    indices: list[Tensor]  # per scale (B, s_k, s_k) long
    usage: list[Tensor]  # per scale (V,) long code counts in this batch

    def usage_fraction(self) -> list[float]:
        """Per scale, the fraction of the codebook used in this batch (for logs)."""
        return [float((u > 0).float().mean()) for u in self.usage]


class SceneTokenizer(nn.Module):
    """Occupancy labels <-> K token maps; see the module docstring for the shape story."""

    def __init__(self, cfg: TokenizerConfig) -> None:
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
            cfg.codebook_size, cfg.code_dim, cfg.scales, cfg.phi_count, cfg.phi_ratio, cfg.beta, cfg.restart_bank_size
        )
        self.decoder = Decoder(cfg.code_dim, cfg.channels, cfg.num_res_blocks, Z * cfg.head_dim,
                               cfg.full_res_blocks, cfg.stem_kernel, cfg.patch)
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
        e_BXYZE = self.class_embed(labels_BXYZ.long())
        x = e_BXYZE.reshape(B, X, Y, Z * self.cfg.embed_dim).permute(0, 3, 1, 2)  # channel = z * e + j
        return self.encoder(x.contiguous())

    def _voxel_features(self, f_hat_BCSS: Tensor) -> Tensor:
        """f_hat -> per-voxel head inputs (B, X*Y*Z, head_dim), voxels in [x, y, z] order."""
        h = self.decoder(f_hat_BCSS)  # (B, Z * head_dim, X, Y), channel = z * head_dim + d
        B, _, X, Y = h.shape
        # move height next to the voxel axis on the small tensor (head_dim < classes)
        return F.silu(h).view(B, self.Z, self.cfg.head_dim, X, Y).permute(0, 3, 4, 1, 2).reshape(B, -1, self.cfg.head_dim)

    def decode(self, f_hat_BCSS: Tensor) -> Tensor:
        """f_hat -> per-voxel class logits (B, num_classes, X, Y, Z).

        The tensor is a channels-last view (classes innermost in memory): the class head is one
        GEMM shared by every voxel, and softmax / argmax over classes read contiguous memory.
        """
        X, Y, Z = self.grid.shape
        logits_BQK = F.linear(self._voxel_features(f_hat_BCSS), self.head.weight, self.head.bias)
        B = logits_BQK.shape[0]
        return logits_BQK.view(B, X, Y, Z, -1).permute(0, 4, 1, 2, 3)

    @torch.no_grad()
    def decode_labels(self, f_hat_BCSS: Tensor) -> Tensor:
        """f_hat -> most likely class per voxel, uint8 (B, X, Y, Z)."""
        X, Y, Z = self.grid.shape
        logits_BQK = F.linear(self._voxel_features(f_hat_BCSS), self.head.weight, self.head.bias)
        return logits_BQK.argmax(dim=-1).to(torch.uint8).view(-1, X, Y, Z)

    # ------------------------------------------------------------------ token use sites
    @torch.no_grad()
    def encode(self, labels_BXYZ: Tensor) -> list[Tensor]:
        """Labels -> token indices per scale, each (B, s_k, s_k) long."""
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
    def forward(self, labels_BXYZ: Tensor) -> TokenizerOutput:
        """Training pass: encode, quantize (straight-through), decode; losses are applied outside."""
        f = self.encode_latent(labels_BXYZ)
        q = self.quantizer.quantize(f)
        logits = self.decode(q.f_hat_st)
        return TokenizerOutput(logits=logits, f_hat=q.f_hat, vq_loss=q.vq_loss, indices=q.indices, usage=q.usage)


def save_tokenizer(run_dir: str | Path, model: SceneTokenizer, extra: dict | None = None) -> Path:
    """``run_dir/config.json`` + ``model.safetensors`` (weights first, then the config vouching for them)."""
    model = getattr(model, "module", model)  # accept a DDP-wrapped model
    return save_pretrained(run_dir, model, model.cfg, kind=KIND, extra=extra)


def load_tokenizer(run_dir: str | Path, expected_config: TokenizerConfig | None = None,
                   map_location: str | torch.device = "cpu") -> SceneTokenizer:
    """The trained tokenizer in ``run_dir`` in eval mode; refuses a mismatched config or bad weights.

    ``run_dir`` may be a training run whose weights sit in ``run_dir/model`` (the folder holding
    ``config.json`` is searched first at ``run_dir`` itself).
    """
    run_dir = Path(run_dir)
    if not (run_dir / "config.json").is_file() and (run_dir / "model" / "config.json").is_file():
        run_dir = run_dir / "model"
    cfg = load_pretrained_config(run_dir, TokenizerConfig, kind=KIND)
    if expected_config is not None and cfg != expected_config:
        from occtens.config import to_dict

        a, b = to_dict(cfg), to_dict(expected_config)
        diff = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
        raise CheckpointError(f"{run_dir / 'config.json'}: saved tokenizer config differs from the expected one in {diff}")
    model = SceneTokenizer(cfg)
    load_pretrained_state(run_dir, model, cfg, kind=KIND)
    return model.to(map_location).eval()
