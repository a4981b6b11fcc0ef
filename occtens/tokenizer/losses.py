"""Reconstruction losses of the scene tokenizer (docs/architecture.md: The scene tokenizer), apart from the network.

total = w_ce CE + w_lovasz Lovasz-softmax + w_geo geo_scal + w_sem sem_scal + w_vq VQ, with the
weights of :class:`TokenizerLossConfig` (10, 1, 0.3, 0.5, 1). The scene-completion terms follow
MonoScene's definitions, with the grid's ``free_index`` (17 on Occ3D-nuScenes) as the empty class:

- ``geo_scal``: binary occupied-vs-free precision, recall and specificity of the soft prediction,
  each pushed to 1 by a BCE against 1;
- ``sem_scal``: the same three per class c (over every class present in the target, free included),
  averaged over those classes;
- Lovasz-softmax (Berman et al.): the Lovasz extension of the per-class Jaccard loss applied to the
  per-voxel errors |1[y = c] - p_c| of the softmax probabilities, mean over present classes.

Two ways in, one set of definitions:

- training: :class:`TokenizerLoss` hands the decoder's ``logits_flat`` (N, K), in the decoder's
  own voxel order and cast to float32 if autocast made them half precision, with the labels put
  in that order (``TokenizerOutput.flat_labels``), to :func:`fused_recon_loss`: every term is a
  sum or a sort over voxels, so their order does not matter (beyond which voxels a uniform
  Lovasz draw picks). It gives the same value and
  gradient as composing the standalone terms with autograd, with far less memory traffic, and
  reads no tensor value back to the host;
- reference: :func:`lovasz_softmax`, :func:`geo_scal_loss` and :func:`sem_scal_loss` take
  (B, K, X, Y, Z) logits, flattened by ``_flat_NK`` (computed in float32 whatever the autocast
  dtype, or in the logits' own float64); they are the readable definitions the fused loss is
  tested against.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from occtens.tokenizer.config import TokenizerLossConfig

__all__ = ["lovasz_softmax", "geo_scal_loss", "sem_scal_loss", "TokenizerLoss", "lovasz_grad", "fused_recon_loss",
           "class_balanced_weights"]

_EPS = 1e-12


def _bce_to_one(x: Tensor) -> Tensor:
    """BCE(x, 1) = -log x, clamped like torch's binary_cross_entropy (log >= -100)."""
    return -torch.log(x.clamp_min(_EPS)).clamp_max(100.0)


def _flat_NK(logits_BKXYZ: Tensor) -> Tensor:
    """(B, K, X, Y, Z) logits -> (N, K) float32, N = B*X*Y*Z voxels in [b, x, y, z] order.

    For the reference losses: a free view when the classes are innermost in memory (as in
    ``TokenizerOutput.logits``), a copy otherwise.
    """
    K = logits_BKXYZ.shape[1]
    flat = logits_BKXYZ.movedim(1, -1).reshape(-1, K)
    return flat.float() if flat.dtype in (torch.float16, torch.bfloat16) else flat


def _probs_NK(logits_BKXYZ: Tensor) -> Tensor:
    return F.softmax(_flat_NK(logits_BKXYZ), dim=1)


def lovasz_grad(gt_sorted_KP: Tensor, fg_total_K: Tensor | None = None) -> Tensor:
    """Gradient of the Lovasz extension of the Jaccard loss at the sorted errors, per row.

    Row entries are 1 where the voxel belongs to the class, in order of decreasing error. Entry i
    is J(top i) - J(top i-1), where J(top i) = 1 - |gt \\ top_i| / |gt U top_i| is the Jaccard loss
    when the i largest-error voxels are the mistakes. ``fg_total_K`` (default: the row sums) is
    |gt| when the rows are a subset of the voxels whose other members count as predicted right.
    """
    gts = gt_sorted_KP.sum(dim=1, keepdim=True) if fg_total_K is None else fg_total_K.to(gt_sorted_KP.dtype)[:, None]
    intersection = gts - gt_sorted_KP.cumsum(dim=1)
    union = gts + (1.0 - gt_sorted_KP).cumsum(dim=1)
    jaccard = 1.0 - intersection / union
    return torch.cat([jaccard[:, :1], jaccard[:, 1:] - jaccard[:, :-1]], dim=1)


def lovasz_softmax_flat(probs_KP: Tensor, labels_P: Tensor, classes: str = "present",
                        fg_total_K: Tensor | None = None) -> Tensor:
    """Lovasz-softmax of flattened probabilities (K, P) and labels (P,); mean over classes.

    ``fg_total_K``: per-class voxel counts of the whole set when the P voxels are a subset whose
    other voxels are taken as perfectly predicted (zero error); "present" then means present in the
    whole set. Default: the P voxels are the whole set.

    Absent classes are masked out of the mean rather than indexed away, so that how many classes
    are present never has to reach the host (a GPU would stall on it); their rows are finite
    (|gt| = 0 gives a Jaccard loss of 1 from the first voxel on) and weigh nothing.
    """
    if classes not in ("present", "all"):
        raise ValueError(f"classes must be 'present' or 'all', got {classes!r}")
    K = probs_KP.shape[0]
    fg_KP = F.one_hot(labels_P, K).t().to(probs_KP.dtype)
    counts_K = fg_KP.sum(dim=1) if fg_total_K is None else fg_total_K
    errors_KP = (fg_KP - probs_KP).abs()
    errors_sorted, perm = torch.sort(errors_KP, dim=1, descending=True)
    fg_sorted = torch.gather(fg_KP, 1, perm)
    per_class_K = (errors_sorted * lovasz_grad(fg_sorted, fg_total_K)).sum(dim=1)
    if classes == "all":
        return per_class_K.mean()
    keep_K = counts_K > 0
    return torch.where(keep_K, per_class_K, 0.0).sum() / keep_K.sum().clamp_min(1)


def _lovasz_from_probs(probs_NK: Tensor, labels_N: Tensor, classes: str, max_voxels: int,
                       generator: torch.Generator | None) -> Tensor:
    N = probs_NK.shape[0]
    if 0 < max_voxels < N:
        # uniform draw (with replacement: a randperm of millions of voxels costs more than the loss)
        pick = torch.randint(0, N, (max_voxels,), generator=generator, device=probs_NK.device)
        probs_NK, labels_N = probs_NK[pick], labels_N[pick]
    return lovasz_softmax_flat(probs_NK.t(), labels_N, classes)


def lovasz_softmax(logits_BKXYZ: Tensor, labels_BXYZ: Tensor, classes: str = "present",
                   max_voxels: int = 0, generator: torch.Generator | None = None) -> Tensor:
    """Lovasz-softmax over the whole batch (one Jaccard per class over all voxels).

    ``max_voxels > 0`` evaluates it on that many voxels drawn uniformly (with replacement).
    """
    return _lovasz_from_probs(_probs_NK(logits_BKXYZ), labels_BXYZ.reshape(-1).long(), classes, max_voxels, generator)


def _geo_from_probs(probs_NK: Tensor, labels_N: Tensor, free_index: int) -> Tensor:
    p_occ = 1.0 - probs_NK[:, free_index]
    t_occ = (labels_N != free_index).to(p_occ.dtype)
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
        loss = loss + _bce_to_one((probs_NK[:, free_index] * (1.0 - t_occ)).sum() / n_free)
    return loss


def geo_scal_loss(logits_BKXYZ: Tensor, labels_BXYZ: Tensor, free_index: int) -> Tensor:
    """MonoScene's geometry scene-class-affinity loss with ``free_index`` as the empty class."""
    return _geo_from_probs(_probs_NK(logits_BKXYZ), labels_BXYZ.reshape(-1).long(), free_index)


def _sem_from_probs(probs_NK: Tensor, labels_N: Tensor) -> Tensor:
    N, K = probs_NK.shape
    # per class without a one-hot: the probability of the true class, summed per true class
    p_true_N = probs_NK.gather(1, labels_N.unsqueeze(1)).squeeze(1)
    inter = torch.zeros(K, dtype=probs_NK.dtype, device=probs_NK.device).index_add(0, labels_N, p_true_N)
    n_pos = torch.bincount(labels_N, minlength=K).to(probs_NK.dtype)
    n_neg = N - n_pos
    p_sum = probs_NK.sum(dim=0)
    # sum over negatives of (1 - p_c) = (N - sum p_c) - (n_pos - inter)
    spec_num = (N - p_sum) - (n_pos - inter)
    present = n_pos > 0
    if not bool(present.any()):
        return probs_NK.sum() * 0.0
    zero = probs_NK.new_zeros(K)
    prec = torch.where(p_sum > 0, _bce_to_one(inter / p_sum.clamp_min(_EPS)), zero)
    rec = _bce_to_one(inter / n_pos.clamp_min(1.0))
    spec = torch.where(n_neg > 0, _bce_to_one(spec_num / n_neg.clamp_min(1.0)), zero)
    per_class = prec + rec + spec
    return per_class[present].sum() / present.sum()


def sem_scal_loss(logits_BKXYZ: Tensor, labels_BXYZ: Tensor) -> Tensor:
    """MonoScene's semantic scene-class-affinity loss: per present class precision/recall/specificity."""
    return _sem_from_probs(_probs_NK(logits_BKXYZ), labels_BXYZ.reshape(-1).long())


def _bce_grad(x: Tensor) -> Tensor:
    """d/dx of :func:`_bce_to_one` (0 where the clamp at eps holds it constant)."""
    return torch.where(x > _EPS, -1.0 / x.clamp_min(_EPS), torch.zeros_like(x))


class _InjectGrad(torch.autograd.Function):
    """Returns ``value``; backward hands ``grad_output * grad`` to ``x`` (a gradient computed in forward)."""

    @staticmethod
    def forward(ctx, x: Tensor, value: Tensor, grad: Tensor) -> Tensor:  # noqa: ARG004
        ctx.save_for_backward(grad)
        return value.clone()

    @staticmethod
    def backward(ctx, grad_output: Tensor):
        (grad,) = ctx.saved_tensors
        return grad * grad_output, None, None


@dataclass
class _ClassSums:
    """Pass 1 of :func:`fused_recon_loss`: per-class sums over the N voxels, float64.

    The scene-class-affinity terms and CE see the voxels only through these.
    """

    n: int  # voxels
    inter_K: Tensor  # sum over the voxels of class c of p_c (their true-class probability)
    psum_K: Tensor  # sum over all voxels of p_c
    npos_K: Tensor  # voxels of class c
    nll_K: Tensor  # sum over the voxels of class c of -log p_c
    p_true_N: Tensor  # each voxel's true-class probability (kept only when asked, else empty)


def _class_sums(z_NK: Tensor, labels_N: Tensor, chunk: int, keep_p_true: bool) -> _ClassSums:
    N, K = z_NK.shape
    f64 = {"dtype": torch.float64, "device": z_NK.device}
    s = _ClassSums(n=N, inter_K=torch.zeros(K, **f64), psum_K=torch.zeros(K, **f64), npos_K=torch.zeros(K, **f64),
                   nll_K=torch.zeros(K, **f64),
                   p_true_N=torch.empty(N if keep_p_true else 0, dtype=z_NK.dtype, device=z_NK.device))
    for a in range(0, N, chunk):
        zc, yc = z_NK[a:a + chunk], labels_N[a:a + chunk]
        logp = torch.log_softmax(zc, dim=1)
        logp_true = logp.gather(1, yc.unsqueeze(1)).squeeze(1)
        s.nll_K.index_add_(0, yc, -logp_true.double())
        p_true = logp_true.exp()
        if keep_p_true:
            s.p_true_N[a:a + chunk] = p_true
        s.inter_K.index_add_(0, yc, p_true.double())
        s.psum_K += logp.exp().sum(dim=0, dtype=torch.float64)
        # counted here, not by bincount, which reads the largest label back to the host on a GPU
        s.npos_K.index_add_(0, yc, torch.ones_like(p_true, dtype=torch.float64))
    return s


def _cross_entropy(s: _ClassSums, class_weights: tuple[float, ...] | None) -> tuple[Tensor, Tensor | float]:
    """CE as torch's (weighted) mean, and its normaliser: N, or the sum of the voxels' class weights."""
    if class_weights is None:
        return s.nll_K.sum() / float(s.n), float(s.n)
    cw_K = torch.tensor(class_weights, dtype=torch.float64, device=s.nll_K.device)
    norm = (cw_K * s.npos_K).sum()
    return (cw_K * s.nll_K).sum() / norm.clamp_min(_EPS), norm


def _sem_scal(s: _ClassSums, weight: float) -> tuple[Tensor, Tensor, Tensor]:
    """sem_scal over the present classes, and ``weight`` x its derivatives by ``inter_K`` and ``psum_K``."""
    inter, p_sum, n_pos = s.inter_K, s.psum_K, s.npos_K
    n_neg = s.n - n_pos
    present, has_p, has_neg = n_pos > 0, p_sum > 0, n_neg > 0
    n_present = present.sum().to(torch.float64).clamp_min(1.0)
    prec_x = inter / p_sum.clamp_min(_EPS)
    rec_x = inter / n_pos.clamp_min(1.0)
    spec_x = ((s.n - p_sum) - (n_pos - inter)) / n_neg.clamp_min(1.0)  # sum over negatives of (1 - p_c), per negative
    zero = torch.zeros_like(inter)
    per_class = (torch.where(has_p, _bce_to_one(prec_x), zero) + _bce_to_one(rec_x)
                 + torch.where(has_neg, _bce_to_one(spec_x), zero))
    sem = torch.where(present, per_class, zero).sum() / n_present
    scale = weight / n_present
    gp = torch.where(has_p & present, _bce_grad(prec_x), zero)
    gr = torch.where(present, _bce_grad(rec_x), zero)
    gs = torch.where(has_neg & present, _bce_grad(spec_x), zero)
    d_inter = scale * (gp / p_sum.clamp_min(_EPS) + gr / n_pos.clamp_min(1.0) + gs / n_neg.clamp_min(1.0))
    d_psum = scale * (-gp * inter / p_sum.clamp_min(_EPS) ** 2 - gs / n_neg.clamp_min(1.0))
    return sem, d_inter, d_psum


def _geo_scal(s: _ClassSums, free_index: int, weight: float) -> tuple[Tensor, Tensor, Tensor]:
    """geo_scal on p_occ = 1 - p_free, and ``weight`` x its derivative by one voxel's p_free (occupied, free).

    A term whose denominator is empty (an all-free batch has no recall) is 0, selected on the
    device rather than branched on in Python.
    """
    n_free, free_hit, s_free = s.npos_K[free_index], s.inter_K[free_index], s.psum_K[free_index]
    t_sum = s.n - n_free  # occupied voxels in the target
    g_inter = t_sum - (s_free - free_hit)  # sum over occupied voxels of p_occ
    g_psum = s.n - s_free  # sum of p_occ
    has_p, has_occ, has_free = g_psum > 0, t_sum > 0, n_free > 0
    x1, x2 = g_inter / g_psum.clamp_min(_EPS), g_inter / t_sum.clamp_min(1.0)
    x3 = free_hit / n_free.clamp_min(1.0)
    zero, one = torch.zeros_like(x1), torch.ones_like(x1)
    geo = (zero + torch.where(has_p, _bce_to_one(x1), zero) + torch.where(has_occ, _bce_to_one(x2), zero)
           + torch.where(has_free, _bce_to_one(x3), zero))
    # d/d p_free of one voxel: -d/d g_inter on occupied voxels, -d/d g_psum on all, + d/d free_hit on
    # free ones; the denominators are 1 where their term is off, so that no branch divides by 0
    gp_d, t_d, f_d = torch.where(has_p, g_psum, one), torch.where(has_occ, t_sum, one), torch.where(has_free, n_free, one)
    d_ginter = (zero + torch.where(has_p, _bce_grad(x1) / gp_d, zero)
                + torch.where(has_occ, _bce_grad(x2) / t_d, zero))
    d_gpsum = zero - torch.where(has_p, _bce_grad(x1) * g_inter / gp_d ** 2, zero)
    d_fhit = torch.where(has_free, _bce_grad(x3) / f_d, zero)
    return geo, weight * (-d_ginter - d_gpsum), weight * (d_fhit - d_gpsum)


def _lovasz_on_hardest(w: TokenizerLossConfig, n_voxels: int) -> bool:
    return w.lovasz > 0 and w.lovasz_select == "hardest" and 0 < w.lovasz_voxels < n_voxels


def _lovasz_subset(z_NK: Tensor, labels_N: Tensor, w: TokenizerLossConfig, s: _ClassSums,
                   generator: torch.Generator | None, need_grad: bool) -> tuple[Tensor, Tensor | None, Tensor | None]:
    """Lovasz-softmax through autograd on all, a uniform draw of, or the hardest ``w.lovasz_voxels`` voxels.

    Returns the value, its gradient by those voxels' logits (None without grad) and which voxels
    they are (None: all of them, in order).
    """
    N = z_NK.shape[0]
    pick, fg_total = None, None
    if _lovasz_on_hardest(w, N):
        # the voxels least sure of their true class; the others count as predicted right
        pick = torch.topk(s.p_true_N, w.lovasz_voxels, largest=False, sorted=False).indices
        fg_total = s.npos_K.to(z_NK.dtype)
    elif 0 < w.lovasz_voxels < N:
        pick = torch.randint(0, N, (w.lovasz_voxels,), generator=generator, device=z_NK.device)
    z_sub, y_sub = (z_NK, labels_N) if pick is None else (z_NK[pick], labels_N[pick])
    with torch.enable_grad():
        z_sub = z_sub.detach().requires_grad_(need_grad)
        lov = lovasz_softmax_flat(torch.softmax(z_sub, dim=1).t(), y_sub, "present", fg_total)
        g_lov = torch.autograd.grad(lov, z_sub)[0] if need_grad and lov.requires_grad else None
    return lov.detach(), g_lov, pick


def _logit_grad(z_NK: Tensor, labels_N: Tensor, d_psum_K: Tensor, d_inter_K: Tensor, geo_occ: Tensor,
                geo_free: Tensor, free_index: int, ce_w: Tensor | float, cw_K: Tensor | None, chunk: int) -> Tensor:
    """Pass 2: d loss / d logits of CE and the scene-class-affinity terms, chunk by chunk.

    dL/dp of a voxel is ``d_psum`` everywhere, plus ``d_inter`` on its true class, plus the geo
    term on the free class; the softmax Jacobian is applied row by row, and CE adds
    ``ce_w w_y (p - onehot)`` (``w_y`` = 1 unweighted).
    """
    grad = torch.empty_like(z_NK)
    for a in range(0, z_NK.shape[0], chunk):
        zc, yc = z_NK[a:a + chunk], labels_N[a:a + chunk]
        p = torch.softmax(zc, dim=1)
        onehot = torch.zeros_like(p).scatter_(1, yc.unsqueeze(1), 1.0)
        G = d_psum_K.expand_as(p) + onehot * d_inter_K
        is_free = (yc == free_index).to(p.dtype)
        G[:, free_index] += geo_free * is_free + geo_occ * (1.0 - is_free)
        gc = p * (G - (p * G).sum(dim=1, keepdim=True))
        if cw_K is None:
            gc += ce_w * (p - onehot)
        else:
            gc += (ce_w * cw_K[yc]).unsqueeze(1) * (p - onehot)
        grad[a:a + chunk] = gc
    return grad


def fused_recon_loss(logits_NK: Tensor, labels_N: Tensor, w: TokenizerLossConfig, free_index: int,
                     generator: torch.Generator | None = None, chunk: int = 1 << 16) -> tuple[Tensor, dict[str, Tensor]]:
    """``w.ce CE + w.lovasz Lovasz + w.geo_scal geo_scal + w.sem_scal sem_scal`` of (N, K) logits, in chunks.

    CE is the ``w.class_weights``-weighted mean when those are set (torch's ``cross_entropy(weight=)``).

    The same value and gradient as composing :func:`lovasz_softmax`, :func:`geo_scal_loss`,
    :func:`sem_scal_loss` and CE with autograd (pinned by the tests), at a fraction of the memory
    traffic: autograd keeps a dozen (N, K) intermediates alive and walks each of them again
    backwards, 640k voxels x 18 classes per frame. Here the scene-class-affinity terms depend on
    the voxels only through per-class sums (true-class probability, probability mass, counts), so
    one pass over chunks gathers those sums and a second writes d loss / d logits per chunk
    (softmax Jacobian applied row by row) while each chunk is still in cache. Lovasz needs a sort
    over its (sampled) voxels and goes through autograd on that subset only. Nothing here reads a
    tensor value back to the host: cases such as absent classes or an all-free batch are
    selected on the device.
    """
    need_grad = torch.is_grad_enabled() and logits_NK.requires_grad
    z = logits_NK.detach()
    dt = z.dtype
    with torch.no_grad():
        s = _class_sums(z, labels_N, chunk, keep_p_true=_lovasz_on_hardest(w, z.shape[0]))
        ce, ce_norm = _cross_entropy(s, w.class_weights)
        sem, d_inter, d_psum = _sem_scal(s, w.sem_scal)
        geo, geo_occ, geo_free = _geo_scal(s, free_index, w.geo_scal)
    if w.lovasz > 0:
        lov, g_lov, pick = _lovasz_subset(z, labels_N, w, s, generator, need_grad)
    else:
        lov, g_lov, pick = z.new_zeros(()), None, None
    total = (w.ce * ce + w.lovasz * lov.double() + w.geo_scal * geo + w.sem_scal * sem).to(dt)
    parts = {"ce": ce.to(dt), "lovasz": lov.to(dt), "geo_scal": geo.to(dt), "sem_scal": sem.to(dt)}
    if not need_grad:
        return total, parts
    with torch.no_grad():
        ce_w = (w.ce / ce_norm.clamp_min(_EPS)).to(dt) if isinstance(ce_norm, Tensor) else w.ce / max(ce_norm, _EPS)
        cw_K = None if w.class_weights is None else torch.tensor(w.class_weights, dtype=dt, device=z.device)
        grad = _logit_grad(z, labels_N, d_psum.to(dt), d_inter.to(dt), geo_occ.to(dt), geo_free.to(dt), free_index,
                           ce_w, cw_K, chunk)
        if g_lov is not None:
            if pick is None:
                grad += w.lovasz * g_lov
            else:
                grad.index_add_(0, pick, w.lovasz * g_lov)
    return _InjectGrad.apply(logits_NK, total, grad), parts


def class_balanced_weights(counts_K, power: float) -> tuple[float, ...]:
    """Per-class CE weights ``w_c = f_c ** -power`` from voxel counts, scaled so the voxels' mean weight is 1.

    ``f_c`` is class c's share of the counted voxels. A class with no voxel gets the largest weight
    of the counted ones (it has no CE term on this data; on other data it should count as rare).
    ``power`` 0 gives all ones, 1 gives every class the same share of the CE.
    """
    counts = torch.as_tensor(counts_K, dtype=torch.float64).reshape(-1)
    if not bool((counts >= 0).all()) or float(counts.sum()) <= 0:
        raise ValueError(f"class counts must be non-negative with a positive total, got {counts.tolist()}")
    if power < 0:
        raise ValueError(f"class balance power must be >= 0, got {power}")
    f = counts / counts.sum()
    seen = f > 0
    w = torch.zeros_like(f)
    w[seen] = f[seen] ** -power
    w = w / (f * w).sum()
    w[~seen] = w[seen].max()
    return tuple(float(x) for x in w)


class TokenizerLoss(nn.Module):
    """``TokenizerLoss(recipe.loss, cfg.free_index)(out, labels) -> (total, parts)`` (contract 10).

    ``parts`` holds each detached unweighted term (``ce``, ``lovasz``, ``geo_scal``, ``sem_scal``,
    ``vq``) for the logs (accuracy is left to the caller, who may already have the argmax).
    """

    def __init__(self, weights: TokenizerLossConfig, free_index: int) -> None:
        super().__init__()
        self.w = weights
        self.free_index = int(free_index)

    def forward(self, out, labels_BXYZ: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
        logits_NK = out.logits_flat
        if logits_NK.dtype in (torch.float16, torch.bfloat16):
            logits_NK = logits_NK.float()
        recon, parts = fused_recon_loss(logits_NK, out.flat_labels(labels_BXYZ), self.w, self.free_index)
        vq = out.vq_loss.to(recon.dtype)
        parts["vq"] = vq.detach()
        return recon + self.w.vq * vq, parts
