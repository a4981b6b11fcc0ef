"""The pose token's embeddings and heads: the paper's categorical ones, or ordinal ones over ordered
motion bins (``WorldConfig.ego_priors.pose_head``, :class:`occtens.world.config.EgoPriors`).

The paper's pose token is a categorical over the motion vocabulary: an embedding row and a logit
per bin, independent of each other (``"categorical"``). The bins of one motion component are
*ordered* (bin b means (b - z) * w metres or radians), and a categorical ignores that: a bin never
seen in training keeps a random embedding and is pushed down as a negative of every softmax, so a
model trained on speeds up to 6 m per step can never say 7 (the first cpu model drove a 7 m/step
val scene at 4.5, docs/experiments.md). ``"gaussian"`` (not in the paper) uses the order:

- :class:`OrdinalEmbedding`: a bin's embedding is a learned linear map of its fixed sine-cosine
  code (so neighbouring bins start close and every bin, seen or not, lies on one smooth curve)
  plus a per-bin table that starts at zero (a row gets gradient only when its bin is an input,
  so an unseen bin keeps the smooth part, not a random vector);
- :class:`GaussianBinHead`: the distribution over the V bins is a discretised Gaussian,
  softmax(-(b - mu)^2 / (2 sigma^2)), with mu = the previous frame's bin (with ``ego_priors.motion_prior``;
  else the middle bin) + a predicted offset and sigma predicted, both in bins, mixed with a
  uniform floor of weight ``FLOOR``. Constant velocity is "offset 0", whatever the speed, and the
  cross-entropy on the pose tokens (the paper's loss) trains mu and sigma; greedy decoding picks
  the bin nearest to mu. The floor bounds the loss of a motion far from mu (a scene's second
  frame, whose previous pose is the first frame's placeholder; the onset of a turn) at
  log(V / FLOOR) nats: a bare Gaussian's loss grows with the squared distance, and its
  gradients swamped the occupancy's under the global clip (a probe's grad-norm was 30 times the
  categorical head's).

:func:`pose_embeddings` and :func:`pose_heads` build one table / head per component for the
TENSFormer, whichever kind its config names.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from occtens.world.config import WorldConfig
from occtens.world.layers import sincos_1d

__all__ = ["OrdinalEmbedding", "GaussianBinHead", "constant_velocity_autoregression", "pose_embeddings", "pose_heads"]


def _ordinal(cfg: WorldConfig) -> bool:
    """Whether the config's pose token is ordinal (``ego_priors.pose_head="gaussian"``, not in the paper)."""
    return cfg.ego_priors is not None and cfg.ego_priors.pose_head == "gaussian"


def pose_embeddings(cfg: WorldConfig) -> nn.ModuleList:
    """One (V_c, D) embedding per motion component (dx, dy, dtheta): the paper's categorical rows,
    or :class:`OrdinalEmbedding` for the Gaussian pose head."""
    if _ordinal(cfg):
        return nn.ModuleList(OrdinalEmbedding(v, cfg.width) for v in cfg.motion_bins)
    return nn.ModuleList(nn.Embedding(v, cfg.width) for v in cfg.motion_bins)


def pose_heads(cfg: WorldConfig) -> nn.ModuleList:
    """One head per motion component, hidden state (..., D) -> (..., V_c): the paper's linear
    logits, or :class:`GaussianBinHead` (which also reads a centre) for the Gaussian pose head."""
    if _ordinal(cfg):
        return nn.ModuleList(GaussianBinHead(cfg.width, v) for v in cfg.motion_bins)
    return nn.ModuleList(nn.Linear(cfg.width, v) for v in cfg.motion_bins)


def constant_velocity_autoregression(order: int) -> np.ndarray:
    """(3 order + 1, 3) float64 coefficients of a pose autoregression (``TENSFormer.pose_ar``'s
    layout: lag 1's rows for dx, dy, dtheta first, then lags 2..order, the constant last) that
    predicts the previous frame's bins: constant velocity."""
    coef = np.zeros((3 * order + 1, 3))
    coef[:3] = np.eye(3)
    return coef


class OrdinalEmbedding(nn.Module):
    """(...,) bins of one ordered component -> (..., D): ``proj(sincos(b)) + table[b]``."""

    def __init__(self, num_bins: int, dim: int) -> None:
        super().__init__()
        # base 4 V: the slowest frequency's period is 8 pi V bins, so the features vary smoothly over the vocabulary
        self.register_buffer("code", sincos_1d(torch.arange(num_bins), dim, base=4.0 * num_bins), persistent=False)
        self.proj = nn.Linear(dim, dim, bias=False)
        self.table = nn.Embedding(num_bins, dim)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """proj: entries of variance 1 / D (outputs of variance ~1/2, like the other embeddings' scale);
        table: zeros (see the module docstring)."""
        nn.init.normal_(self.proj.weight, std=self.proj.in_features ** -0.5)
        nn.init.zeros_(self.table.weight)

    def forward(self, bins: Tensor) -> Tensor:
        smooth = self.proj(self.code.to(self.proj.weight.dtype))  # (V, D): V rows, cheaper than per input
        return F.embedding(bins, smooth) + self.table(bins)


class GaussianBinHead(nn.Module):
    """(..., D) hidden states -> (..., V) float32 (or float64) log-probabilities of a discretised
    Gaussian over V ordered bins, mixed with a uniform floor.

    ``centre`` (..., ) is the bin the offset is measured from (the previous frame's bin, or None
    for the middle bin). mu and the logits are float32 whatever the autocast dtype: bf16 holds only
    8 bits of mantissa, so a mean of bin ~100 would be off by up to half a bin.
    """

    SIGMA_INIT = 2.0  # bins: an untrained head spreads over a few bins around the centre
    SIGMA_MIN = 0.1  # bins: neighbouring logits then differ by >= 50, one-hot in practice
    FLOOR = 0.02  # the uniform component's weight

    def __init__(self, dim: int, num_bins: int) -> None:
        super().__init__()
        self.num_bins = num_bins
        self.proj = nn.Linear(dim, 2)  # (offset in bins, raw width)
        # softplus(raw + s0) + SIGMA_MIN = SIGMA_INIT at raw = 0
        self.s0 = math.log(math.expm1(self.SIGMA_INIT - self.SIGMA_MIN))

    def mean_sigma(self, h: Tensor, centre: Tensor | None) -> tuple[Tensor, Tensor]:
        """mu, sigma (...,) in bins, float32 (float64 for a float64 model)."""
        dt = torch.promote_types(self.proj.weight.dtype, torch.float32)
        with torch.autocast(h.device.type, enabled=False):
            out = F.linear(h.to(dt), self.proj.weight.to(dt), self.proj.bias.to(dt))
        base = (self.num_bins - 1) / 2.0 if centre is None else centre.to(dt)
        return base + out[..., 0], F.softplus(out[..., 1] + self.s0) + self.SIGMA_MIN

    def forward(self, h: Tensor, centre: Tensor | None) -> Tensor:
        """Log-probabilities (..., V) (normalised logits): log((1 - FLOOR) N(b) + FLOOR / V)."""
        mu, sigma = self.mean_sigma(h, centre)
        b = torch.arange(self.num_bins, device=h.device, dtype=mu.dtype)
        gauss = torch.log_softmax(-0.5 * ((b - mu[..., None]) / sigma[..., None]) ** 2, dim=-1)
        return torch.logaddexp(gauss + math.log1p(-self.FLOOR), gauss.new_tensor(math.log(self.FLOOR / self.num_bins)))
