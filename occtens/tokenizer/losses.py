"""Reconstruction losses of the scene tokenizer (DESIGN 3.1), apart from the network.

total = w_ce CE + w_lovasz Lovasz-softmax + w_geo geo_scal + w_sem sem_scal + w_vq VQ, with the
weights of :class:`TokenizerLossConfig` (10, 1, 0.3, 0.5, 1). The scene-completion terms follow
MonoScene's definitions, with the grid's ``free_index`` (17 on Occ3D-nuScenes) as the empty class:

- ``geo_scal``: binary occupied-vs-free precision, recall and specificity of the soft prediction,
  each pushed to 1 by a BCE against 1;
- ``sem_scal``: the same three per class c (over every class present in the target, free included),
  averaged over those classes;
- Lovasz-softmax (Berman et al.): the Lovasz extension of the per-class Jaccard loss applied to the
  per-voxel errors |1[y = c] - p_c| of the softmax probabilities, mean over present classes.

All computed in float32 whatever the autocast dtype of the logits.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from occtens.tokenizer.config import TokenizerConfig

__all__ = ["lovasz_softmax", "geo_scal_loss", "sem_scal_loss", "TokenizerLoss", "lovasz_grad"]

_EPS = 1e-12


def _bce_to_one(x: Tensor) -> Tensor:
    """BCE(x, 1) = -log x, clamped like torch's binary_cross_entropy (log >= -100)."""
    return -torch.log(x.clamp_min(_EPS)).clamp_max(100.0)


def _probs_BKQ(logits_BKXYZ: Tensor) -> Tensor:
    """Softmax over classes, kept in the logits' own (B, K, Q) layout (no transposed copy)."""
    if logits_BKXYZ.dtype in (torch.float16, torch.bfloat16):
        logits_BKXYZ = logits_BKXYZ.float()
    B, K = logits_BKXYZ.shape[:2]
    return F.softmax(logits_BKXYZ.reshape(B, K, -1), dim=1)


def lovasz_grad(gt_sorted_KP: Tensor) -> Tensor:
    """Gradient of the Lovasz extension of the Jaccard loss at the sorted errors, per row.

    Row entries are 1 where the voxel belongs to the class, in order of decreasing error. Entry i
    is J(top i) - J(top i-1), where J(top i) = 1 - |gt \\ top_i| / |gt U top_i| is the Jaccard loss
    when the i largest-error voxels are the mistakes.
    """
    gts = gt_sorted_KP.sum(dim=1, keepdim=True)
    intersection = gts - gt_sorted_KP.cumsum(dim=1)
    union = gts + (1.0 - gt_sorted_KP).cumsum(dim=1)
    jaccard = 1.0 - intersection / union
    return torch.cat([jaccard[:, :1], jaccard[:, 1:] - jaccard[:, :-1]], dim=1)


def lovasz_softmax_flat(probs_KP: Tensor, labels_P: Tensor, classes: str = "present") -> Tensor:
    """Lovasz-softmax of flattened probabilities (K, P) and labels (P,); mean over classes."""
    K = probs_KP.shape[0]
    fg_KP = F.one_hot(labels_P, K).t().to(probs_KP.dtype)
    if classes == "present":
        keep = fg_KP.sum(dim=1) > 0
        fg_KP, probs_KP = fg_KP[keep], probs_KP[keep]
    elif classes != "all":
        raise ValueError(f"classes must be 'present' or 'all', got {classes!r}")
    if fg_KP.shape[0] == 0:
        return probs_KP.sum() * 0.0
    errors = (fg_KP - probs_KP).abs()
    errors_sorted, perm = torch.sort(errors, dim=1, descending=True)
    fg_sorted = torch.gather(fg_KP, 1, perm)
    return (errors_sorted * lovasz_grad(fg_sorted)).sum(dim=1).mean()


def _lovasz_from_probs(probs_BKQ: Tensor, labels_BQ: Tensor, classes: str, max_voxels: int,
                       generator: torch.Generator | None) -> Tensor:
    B, K, Q = probs_BKQ.shape
    if 0 < max_voxels < B * Q:
        # uniform draw (with replacement: a randperm of millions of voxels costs more than the loss)
        flat = torch.randint(0, B * Q, (max_voxels,), generator=generator, device=probs_BKQ.device)
        b, q = flat // Q, flat % Q
        probs_KP = probs_BKQ[b, :, q].t()
        labels_P = labels_BQ[b, q]
    else:
        probs_KP = probs_BKQ.transpose(0, 1).reshape(K, -1)
        labels_P = labels_BQ.reshape(-1)
    return lovasz_softmax_flat(probs_KP, labels_P, classes)


def lovasz_softmax(logits_BKXYZ: Tensor, labels_BXYZ: Tensor, classes: str = "present",
                   max_voxels: int = 0, generator: torch.Generator | None = None) -> Tensor:
    """Lovasz-softmax over the whole batch (one Jaccard per class over all voxels).

    ``max_voxels > 0`` evaluates it on that many voxels drawn uniformly (with replacement).
    """
    probs = _probs_BKQ(logits_BKXYZ)
    return _lovasz_from_probs(probs, labels_BXYZ.reshape(probs.shape[0], -1).long(), classes, max_voxels, generator)


def _geo_from_probs(probs_BKQ: Tensor, labels_BQ: Tensor, free_index: int) -> Tensor:
    p_occ = 1.0 - probs_BKQ[:, free_index]
    t_occ = (labels_BQ != free_index).to(p_occ.dtype)
    inter = (p_occ * t_occ).sum()
    p_sum, t_sum = p_occ.sum(), t_occ.sum()
    n_free = t_occ.numel() - t_sum
    loss = p_occ.new_zeros(())
    # a term whose denominator is empty (e.g. an all-free batch) has no meaning and is skipped
    if p_sum > 0:
        loss = loss + _bce_to_one(inter / p_sum)
    if t_sum > 0:
        loss = loss + _bce_to_one(inter / t_sum)
    if n_free > 0:
        # sum over free voxels of (1 - p_occ) = their free probability
        loss = loss + _bce_to_one((probs_BKQ[:, free_index] * (1.0 - t_occ)).sum() / n_free)
    return loss


def geo_scal_loss(logits_BKXYZ: Tensor, labels_BXYZ: Tensor, free_index: int) -> Tensor:
    """MonoScene's geometry scene-class-affinity loss with ``free_index`` as the empty class."""
    probs = _probs_BKQ(logits_BKXYZ)
    return _geo_from_probs(probs, labels_BXYZ.reshape(probs.shape[0], -1).long(), free_index)


def _sem_from_probs(probs_BKQ: Tensor, labels_BQ: Tensor) -> Tensor:
    B, K, Q = probs_BKQ.shape
    P = B * Q
    # per class without a one-hot: the probability of the true class, summed per true class
    p_true = probs_BKQ.gather(1, labels_BQ.unsqueeze(1)).reshape(-1)
    lab = labels_BQ.reshape(-1)
    inter = torch.zeros(K, dtype=probs_BKQ.dtype, device=probs_BKQ.device).index_add(0, lab, p_true)
    n_pos = torch.bincount(lab, minlength=K).to(probs_BKQ.dtype)
    n_neg = P - n_pos
    p_sum = probs_BKQ.sum(dim=(0, 2))
    # sum over negatives of (1 - p_c) = (P - sum p_c) - (n_pos - inter)
    spec_num = (P - p_sum) - (n_pos - inter)
    present = n_pos > 0
    if not bool(present.any()):
        return probs_BKQ.sum() * 0.0
    zero = probs_BKQ.new_zeros(K)
    prec = torch.where(p_sum > 0, _bce_to_one(inter / p_sum.clamp_min(_EPS)), zero)
    rec = _bce_to_one(inter / n_pos.clamp_min(1.0))
    spec = torch.where(n_neg > 0, _bce_to_one(spec_num / n_neg.clamp_min(1.0)), zero)
    per_class = prec + rec + spec
    return per_class[present].sum() / present.sum()


def sem_scal_loss(logits_BKXYZ: Tensor, labels_BXYZ: Tensor) -> Tensor:
    """MonoScene's semantic scene-class-affinity loss: per present class precision/recall/specificity."""
    probs = _probs_BKQ(logits_BKXYZ)
    return _sem_from_probs(probs, labels_BXYZ.reshape(probs.shape[0], -1).long())


class TokenizerLoss(nn.Module):
    """``TokenizerLoss(cfg)(out, labels) -> (total, parts)`` (contract 10).

    ``parts`` holds each detached unweighted term (``ce``, ``lovasz``, ``geo_scal``, ``sem_scal``,
    ``vq``) for the logs (accuracy is left to the caller, who may already have the argmax).
    """

    def __init__(self, cfg: TokenizerConfig) -> None:
        super().__init__()
        self.w = cfg.loss
        self.free_index = cfg.free_index

    def forward(self, out, labels_BXYZ: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
        logits = out.logits
        if logits.dtype in (torch.float16, torch.bfloat16):
            logits = logits.float()
        B, K = logits.shape[:2]
        labels = labels_BXYZ.long()
        logits_BKQ = logits.reshape(B, K, -1)
        labels_BQ = labels.reshape(B, -1)
        # one log-softmax serves CE and (through exp) the three probability-based terms
        logp = F.log_softmax(logits_BKQ, dim=1)
        # CE as a gather: nll_loss is slow on the decoder's channels-last logits
        ce = -logp.gather(1, labels_BQ.unsqueeze(1)).mean()
        probs = logp.exp()
        zero = logits.new_zeros(())
        lov = _lovasz_from_probs(probs, labels_BQ, "present", self.w.lovasz_voxels, None) if self.w.lovasz > 0 else zero
        geo = _geo_from_probs(probs, labels_BQ, self.free_index) if self.w.geo_scal > 0 else zero
        sem = _sem_from_probs(probs, labels_BQ) if self.w.sem_scal > 0 else zero
        vq = out.vq_loss.float()
        total = self.w.ce * ce + self.w.lovasz * lov + self.w.geo_scal * geo + self.w.sem_scal * sem + self.w.vq * vq
        parts = {"ce": ce.detach(), "lovasz": lov.detach(), "geo_scal": geo.detach(), "sem_scal": sem.detach(),
                 "vq": vq.detach()}
        return total, parts
