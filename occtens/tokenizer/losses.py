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


def _flatten(logits_BKXYZ: Tensor, labels_BXYZ: Tensor) -> tuple[Tensor, Tensor]:
    """(B, K, ...) logits and (B, ...) labels -> probs (K, P) (at least float32), labels (P,) long."""
    K = logits_BKXYZ.shape[1]
    if logits_BKXYZ.dtype in (torch.float16, torch.bfloat16):
        logits_BKXYZ = logits_BKXYZ.float()
    probs = F.softmax(logits_BKXYZ, dim=1)
    probs_KP = probs.transpose(0, 1).reshape(K, -1)
    return probs_KP, labels_BXYZ.reshape(-1).long()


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


def lovasz_softmax(logits_BKXYZ: Tensor, labels_BXYZ: Tensor, classes: str = "present",
                   max_voxels: int = 0, generator: torch.Generator | None = None) -> Tensor:
    """Lovasz-softmax over the whole batch (one Jaccard per class over all voxels).

    ``max_voxels > 0`` evaluates it on that many voxels drawn uniformly without replacement.
    """
    probs_KP, labels_P = _flatten(logits_BKXYZ, labels_BXYZ)
    P = labels_P.shape[0]
    if 0 < max_voxels < P:
        sel = torch.randperm(P, generator=generator, device=labels_P.device)[:max_voxels]
        probs_KP, labels_P = probs_KP[:, sel], labels_P[sel]
    return lovasz_softmax_flat(probs_KP, labels_P, classes)


def geo_scal_loss(logits_BKXYZ: Tensor, labels_BXYZ: Tensor, free_index: int) -> Tensor:
    """MonoScene's geometry scene-class-affinity loss with ``free_index`` as the empty class."""
    probs_KP, labels_P = _flatten(logits_BKXYZ, labels_BXYZ)
    p_occ = 1.0 - probs_KP[free_index]
    t_occ = (labels_P != free_index).to(p_occ.dtype)
    inter = (p_occ * t_occ).sum()
    loss = p_occ.new_zeros(())
    # a term whose denominator is empty (e.g. an all-free batch) has no meaning and is skipped
    if p_occ.sum() > 0:
        loss = loss + _bce_to_one(inter / p_occ.sum())
    if t_occ.sum() > 0:
        loss = loss + _bce_to_one(inter / t_occ.sum())
    if (1.0 - t_occ).sum() > 0:
        loss = loss + _bce_to_one(((1.0 - t_occ) * (1.0 - p_occ)).sum() / (1.0 - t_occ).sum())
    return loss


def sem_scal_loss(logits_BKXYZ: Tensor, labels_BXYZ: Tensor) -> Tensor:
    """MonoScene's semantic scene-class-affinity loss: per present class precision/recall/specificity."""
    probs_KP, labels_P = _flatten(logits_BKXYZ, labels_BXYZ)
    K = probs_KP.shape[0]
    t_KP = F.one_hot(labels_P, K).t().to(probs_KP.dtype)
    n_pos = t_KP.sum(1)
    n_neg = t_KP.shape[1] - n_pos
    p_sum = probs_KP.sum(1)
    inter = (probs_KP * t_KP).sum(1)
    spec_num = ((1.0 - probs_KP) * (1.0 - t_KP)).sum(1)
    present = n_pos > 0
    if not bool(present.any()):
        return probs_KP.sum() * 0.0
    zero = probs_KP.new_zeros(K)
    prec = torch.where(p_sum > 0, _bce_to_one(inter / p_sum.clamp_min(_EPS)), zero)
    rec = _bce_to_one(inter / n_pos.clamp_min(1.0))
    spec = torch.where(n_neg > 0, _bce_to_one(spec_num / n_neg.clamp_min(1.0)), zero)
    per_class = prec + rec + spec
    return per_class[present].sum() / present.sum()


class TokenizerLoss(nn.Module):
    """``TokenizerLoss(cfg)(out, labels) -> (total, parts)`` (contract 10).

    ``parts`` holds each detached unweighted term (``ce``, ``lovasz``, ``geo_scal``, ``sem_scal``,
    ``vq``) for the logs, plus ``acc`` (voxel accuracy).
    """

    def __init__(self, cfg: TokenizerConfig) -> None:
        super().__init__()
        self.w = cfg.loss
        self.free_index = cfg.free_index

    def forward(self, out, labels_BXYZ: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
        logits = out.logits.float()
        labels = labels_BXYZ.long()
        ce = F.cross_entropy(logits, labels)
        zero = logits.new_zeros(())
        lov = lovasz_softmax(logits, labels, max_voxels=self.w.lovasz_voxels) if self.w.lovasz > 0 else zero
        geo = geo_scal_loss(logits, labels, self.free_index) if self.w.geo_scal > 0 else zero
        sem = sem_scal_loss(logits, labels) if self.w.sem_scal > 0 else zero
        vq = out.vq_loss.float()
        total = self.w.ce * ce + self.w.lovasz * lov + self.w.geo_scal * geo + self.w.sem_scal * sem + self.w.vq * vq
        with torch.no_grad():
            acc = (logits.argmax(1) == labels).float().mean()
        parts = {"ce": ce.detach(), "lovasz": lov.detach(), "geo_scal": geo.detach(), "sem_scal": sem.detach(),
                 "vq": vq.detach(), "acc": acc}
        return total, parts
