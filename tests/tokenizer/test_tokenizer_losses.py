"""Loss terms against independent small-case computations (Lovasz by integration, MonoScene by hand)."""

from __future__ import annotations

import dataclasses
import itertools
import math

import pytest
import torch

from occtens.tokenizer.losses import geo_scal_loss, lovasz_softmax, sem_scal_loss


def logits_from_probs(p_PK):
    """(P, K) probabilities -> logits (1, K, P, 1, 1) whose softmax is exactly p."""
    p = torch.tensor(p_PK, dtype=torch.float64)
    return p.log().t().reshape(1, p.shape[1], p.shape[0], 1, 1)


def labels_of(y):
    return torch.tensor(y).reshape(1, len(y), 1, 1)


def jaccard_loss_of_mistakes(mistakes: set[int], gt: set[int]) -> float:
    """Delta_J(M) = |M| / |gt U M| (Berman et al., eq. 3), 0 for an empty union."""
    union = gt | mistakes
    return len(mistakes) / len(union) if union else 0.0


def lovasz_extension_by_integration(m: list[float], gt: set[int]) -> float:
    """f(m) = integral_0^1 Delta({i : m_i > t}) dt, exactly, over the breakpoints of m."""
    pts = sorted(set([0.0, 1.0] + list(m)))
    total = 0.0
    for a, b in zip(pts, pts[1:]):
        level = {i for i, v in enumerate(m) if v >= b}
        total += (b - a) * jaccard_loss_of_mistakes(level, gt)
    return total


def test_lovasz_softmax_matches_brute_force_extension():
    g = torch.Generator().manual_seed(0)
    for trial in range(20):
        K, P = 3, 4
        p = torch.softmax(torch.randn(P, K, generator=g, dtype=torch.float64) * 2, dim=1)
        y = torch.randint(0, K, (P,), generator=g).tolist()
        want_per_class = []
        for c in range(K):
            gt = {i for i in range(P) if y[i] == c}
            if not gt:
                continue  # classes="present"
            m = [abs((1.0 if y[i] == c else 0.0) - float(p[i, c])) for i in range(P)]
            want_per_class.append(lovasz_extension_by_integration(m, gt))
        got = lovasz_softmax(logits_from_probs(p.tolist()), labels_of(y))
        assert math.isclose(float(got), sum(want_per_class) / len(want_per_class), rel_tol=1e-9, abs_tol=1e-12), trial


def test_lovasz_is_zero_for_a_perfect_prediction_and_permutation_invariant():
    y = [0, 1, 1, 2]
    p = [[1.0 if c == yi else 1e-30 for c in range(3)] for yi in y]
    assert float(lovasz_softmax(logits_from_probs(p), labels_of(y))) < 1e-12
    g = torch.Generator().manual_seed(1)
    p = torch.softmax(torch.randn(4, 3, generator=g, dtype=torch.float64), 1)
    base = float(lovasz_softmax(logits_from_probs(p.tolist()), labels_of(y)))
    for perm in itertools.permutations(range(4)):
        pp = p[list(perm)].tolist()
        yy = [y[i] for i in perm]
        assert math.isclose(float(lovasz_softmax(logits_from_probs(pp), labels_of(yy))), base, rel_tol=1e-12)


# three voxels, classes {0, 1, 2}, class 2 is free
P3 = [[0.6, 0.1, 0.3], [0.2, 0.2, 0.6], [0.1, 0.5, 0.4]]
Y3 = [0, 2, 1]


def test_geo_scal_by_hand():
    # p_occ = 1 - p_free = [.7, .4, .6]; occupied target = [1, 0, 1]
    precision = (0.7 + 0.6) / (0.7 + 0.4 + 0.6)
    recall = (0.7 + 0.6) / 2
    specificity = (1 - 0.4) / 1
    want = -math.log(precision) - math.log(recall) - math.log(specificity)
    got = geo_scal_loss(logits_from_probs(P3), labels_of(Y3), free_index=2)
    assert math.isclose(float(got), want, rel_tol=1e-9)


def test_sem_scal_by_hand():
    terms = {
        # class: (precision, recall, specificity)
        0: (0.6 / 0.9, 0.6 / 1, ((1 - 0.2) + (1 - 0.1)) / 2),
        1: (0.5 / 0.8, 0.5 / 1, ((1 - 0.1) + (1 - 0.2)) / 2),
        2: (0.6 / 1.3, 0.6 / 1, ((1 - 0.3) + (1 - 0.4)) / 2),
    }
    want = sum(-sum(math.log(v) for v in t) for t in terms.values()) / 3
    got = sem_scal_loss(logits_from_probs(P3), labels_of(Y3))
    assert math.isclose(float(got), want, rel_tol=1e-9)


def test_sem_scal_averages_only_present_classes():
    y = [0, 2, 0]  # class 1 absent
    terms = {
        0: ((0.6 + 0.1) / 0.9, (0.6 + 0.1) / 2, (1 - 0.2) / 1),
        2: (0.6 / 1.3, 0.6 / 1, ((1 - 0.3) + (1 - 0.4)) / 2),
    }
    want = sum(-sum(math.log(v) for v in t) for t in terms.values()) / 2
    assert math.isclose(float(sem_scal_loss(logits_from_probs(P3), labels_of(y))), want, rel_tol=1e-9)


def test_geo_scal_all_free_skips_undefined_terms():
    y = [2, 2, 2]
    # no occupied target: recall undefined (skipped); precision = 0 -> clamped; specificity defined
    got = geo_scal_loss(logits_from_probs(P3), labels_of(y), free_index=2)
    spec = ((1 - 0.7) + (1 - 0.4) + (1 - 0.6)) / 3
    assert torch.isfinite(got)
    assert float(got) >= -math.log(spec) - 1e-9


def test_tokenizer_loss_parts_equal_the_standalone_terms():
    from types import SimpleNamespace

    from occtens.presets import tiny
    from occtens.tokenizer.losses import TokenizerLoss

    p = tiny()
    g = torch.Generator().manual_seed(3)
    logits = torch.randn(2, 18, 32, 32, 4, generator=g, dtype=torch.float64)
    y = torch.randint(0, 18, (2, 32, 32, 4), generator=g)
    out = SimpleNamespace(logits_flat=logits.movedim(1, -1).reshape(-1, 18), vq_loss=torch.tensor(0.5, dtype=torch.float64),
                          flat_labels=lambda lab: lab.reshape(-1).long())
    total, parts = TokenizerLoss(p.tokenizer_recipe.loss, p.tokenizer.free_index)(out, y)
    torch.testing.assert_close(parts["ce"], torch.nn.functional.cross_entropy(logits, y))
    torch.testing.assert_close(parts["lovasz"], lovasz_softmax(logits, y))
    torch.testing.assert_close(parts["geo_scal"], geo_scal_loss(logits, y, 17))
    torch.testing.assert_close(parts["sem_scal"], sem_scal_loss(logits, y))
    # the sampled Lovasz is the exact one on the sampled voxels (all of them when max_voxels >= P)
    torch.testing.assert_close(lovasz_softmax(logits, y, max_voxels=10**9), parts["lovasz"])
    assert torch.isfinite(lovasz_softmax(logits, y, max_voxels=100, generator=torch.Generator().manual_seed(0)))


def _reference_total(logits, y, w, generator):
    """The four terms composed with plain autograd, exactly as the standalone functions define them."""
    cw = None if w.class_weights is None else torch.tensor(w.class_weights, dtype=logits.dtype)
    ce = torch.nn.functional.cross_entropy(logits, y, weight=cw)  # torch's weighted mean: the reference
    lov = lovasz_softmax(logits, y, max_voxels=w.lovasz_voxels, generator=generator)
    return w.ce * ce + w.lovasz * lov + w.geo_scal * geo_scal_loss(logits, y, 17) + w.sem_scal * sem_scal_loss(logits, y)


def test_fused_loss_matches_autograd_reference_in_value_and_gradient():
    """The fused two-pass loss (hand-derived gradient, chunked) against autograd over the reference terms."""
    from occtens.tokenizer.config import TokenizerLossConfig
    from occtens.tokenizer.losses import _flat_NK, fused_recon_loss

    g = torch.Generator().manual_seed(11)
    cases = []
    for _ in range(2):  # random labels over every class
        cases.append(torch.randint(0, 18, (2, 6, 6, 4), generator=g))
    mostly_free = torch.where(torch.rand(2, 6, 6, 4, generator=g) < 0.85, 17, torch.randint(0, 4, (2, 6, 6, 4), generator=g))
    cases += [mostly_free, torch.full((2, 6, 6, 4), 17)]  # realistic, and all free (geo's undefined terms skipped)
    weights = [TokenizerLossConfig(), TokenizerLossConfig(lovasz_voxels=50),
               TokenizerLossConfig(ce=2.0, lovasz=0.0, geo_scal=1.5, sem_scal=0.0),
               TokenizerLossConfig(class_weights=tuple(0.5 + 0.25 * c for c in range(17)) + (0.1,)),
               TokenizerLossConfig(lovasz_voxels=50, class_weights=(0.0,) * 5 + (3.0,) * 13)]  # zero-weight classes
    for y in cases:
        for w in weights:
            base = (3 * torch.randn(2, 6, 6, 4, 18, generator=g, dtype=torch.float64)).permute(0, 4, 1, 2, 3)
            ref_in = base.detach().clone().requires_grad_()
            ref = _reference_total(ref_in, y, w, torch.Generator().manual_seed(4))
            ref.backward()
            fused_in = base.detach().clone().requires_grad_()
            got, parts = fused_recon_loss(_flat_NK(fused_in), y.reshape(-1), w, 17,
                                          torch.Generator().manual_seed(4), chunk=37)  # chunks that do not divide N
            got.backward()
            torch.testing.assert_close(got, ref, rtol=1e-9, atol=1e-9)
            torch.testing.assert_close(fused_in.grad, ref_in.grad, rtol=1e-7, atol=1e-10)
            assert set(parts) == {"ce", "lovasz", "geo_scal", "sem_scal"}


def test_fused_loss_without_grad_gives_the_value_only():
    from occtens.tokenizer.config import TokenizerLossConfig
    from occtens.tokenizer.losses import _flat_NK, fused_recon_loss

    g = torch.Generator().manual_seed(2)
    logits = torch.randn(1, 18, 4, 4, 4, generator=g)
    y = torch.randint(0, 18, (1, 4, 4, 4), generator=g)
    w = TokenizerLossConfig()
    with torch.no_grad():
        got, _ = fused_recon_loss(_flat_NK(logits), y.reshape(-1), w, 17)
    torch.testing.assert_close(got, _reference_total(logits, y, w, None), rtol=1e-5, atol=1e-5)
    assert not got.requires_grad


def test_hardest_voxel_lovasz_is_the_lovasz_extension_with_the_other_voxels_counted_right():
    """lovasz_select="hardest": Lovasz on the M voxels least sure of their label equals the exact
    Lovasz-softmax of logits where every other voxel is made perfectly right (value and gradient,
    the other terms untouched), and stays within max(1 - p_true) of the dropped voxels of the exact loss."""
    from occtens.tokenizer.config import TokenizerLossConfig
    from occtens.tokenizer.losses import fused_recon_loss

    g = torch.Generator().manual_seed(5)
    for y in (torch.randint(0, 18, (1, 6, 6, 5), generator=g),
              torch.where(torch.rand(1, 6, 6, 5, generator=g) < 0.8, 17, torch.randint(0, 6, (1, 6, 6, 5), generator=g))):
        yf = y.reshape(-1)
        N, M = yf.numel(), 70
        base = 4 * torch.randn(N, 18, generator=g, dtype=torch.float64)
        base[torch.arange(N), yf] += 6.0  # most voxels fairly sure of their label
        w = TokenizerLossConfig(lovasz_voxels=M, lovasz_select="hardest")
        z = base.clone().requires_grad_()
        got, parts = fused_recon_loss(z, yf, w, 17, chunk=29)
        got.backward()
        # the reference: the M lowest true-class probabilities kept, every other row a sure one-hot
        p_true = torch.softmax(base, 1)[torch.arange(N), yf]
        kept = torch.zeros(N, dtype=torch.bool)
        kept[torch.argsort(p_true)[:M]] = True
        ref_in = base.clone().requires_grad_()
        sure = 1000.0 * torch.nn.functional.one_hot(yf, 18).double()
        z_lov = torch.where(kept[:, None], ref_in, sure)
        logits5 = lambda t: t.reshape(1, 6, 6, 5, 18).permute(0, 4, 1, 2, 3)  # noqa: E731
        no_lov = dataclasses.replace(w, lovasz=0.0)
        ref = _reference_total(logits5(ref_in), y, no_lov, None) + lovasz_softmax(logits5(z_lov), y)
        ref.backward()
        torch.testing.assert_close(got, ref, rtol=1e-9, atol=1e-9)
        torch.testing.assert_close(z.grad, ref_in.grad, rtol=1e-7, atol=1e-10)
        exact = lovasz_softmax(logits5(base), y)
        assert abs(float(parts["lovasz"]) - float(exact)) <= float((1 - p_true[~kept]).max()) + 1e-12
        assert float(parts["lovasz"]) <= float(exact) + 1e-12  # the extension is monotone in the errors


def test_lovasz_absent_classes_weigh_nothing():
    """A class absent from the target is masked out of the mean (not indexed away): adding an
    absent class to K leaves value and gradient unchanged; with no class present the loss is 0."""
    from occtens.tokenizer.losses import lovasz_softmax_flat

    g = torch.Generator().manual_seed(8)
    p = torch.softmax(torch.randn(5, 3, generator=g, dtype=torch.float64), 1)
    y = torch.tensor([0, 2, 2, 0, 2])  # class 1 absent
    base = p.t().clone().requires_grad_()
    got = lovasz_softmax_flat(base, y)
    got.backward()
    want_per_class = []
    for c in (0, 2):
        gt = {i for i in range(5) if int(y[i]) == c}
        m = [abs((1.0 if int(y[i]) == c else 0.0) - float(p[i, c])) for i in range(5)]
        want_per_class.append(lovasz_extension_by_integration(m, gt))
    assert math.isclose(float(got.detach()), sum(want_per_class) / 2, rel_tol=1e-12)
    assert torch.all(base.grad[1] == 0)  # the absent class's row gets no gradient
    empty = lovasz_softmax_flat(p.t(), y, fg_total_K=torch.zeros(3, dtype=torch.float64))
    assert float(empty) == 0.0


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA: host syncs exist only against a device")
def test_fused_loss_reads_nothing_back_to_the_host_on_cuda():
    """Forward and backward of the fused loss under CUDA's sync debug mode, which raises on any
    synchronising call (.item(), a bool of a tensor, bincount's max, a mask index's nonzero)."""
    from occtens.tokenizer.config import TokenizerLossConfig
    from occtens.tokenizer.losses import fused_recon_loss

    g = torch.Generator(device="cuda").manual_seed(0)
    y = torch.randint(0, 18, (4096,), generator=g, device="cuda")
    y[:2048] = 17  # mostly free, some classes absent from chunks
    for w in (TokenizerLossConfig(), TokenizerLossConfig(lovasz_voxels=500),
              TokenizerLossConfig(lovasz_voxels=500, lovasz_select="hardest")):
        z = torch.randn(4096, 18, generator=g, device="cuda", requires_grad=True)
        torch.cuda.synchronize()
        torch.cuda.set_sync_debug_mode("error")
        try:
            total, _ = fused_recon_loss(z, y, w, 17, chunk=1000)
            total.backward()
        finally:
            torch.cuda.set_sync_debug_mode("default")
        assert torch.isfinite(z.grad).all()
