"""The tokenizer's token paths are float32 whatever the caller's autocast; the frozen loader."""

from __future__ import annotations

import torch

from occtens.presets import get_preset
from occtens.tokenizer import MultiScaleQuantizer, SceneTokenizer, save_tokenizer
from occtens.tokenizer.scene import load_frozen_tokenizer

BF16 = dict(device_type="cpu", dtype=torch.bfloat16)


def _labels(B=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 18, (B, 32, 32, 4), generator=g)


def _tiny() -> SceneTokenizer:
    torch.manual_seed(0)
    return SceneTokenizer(get_preset("tiny").tokenizer).eval()


def _crowded():
    """A quantizer where precision matters: 4096 unit-variance codes in 32 dims, so the nearest and
    second-nearest code of a residual are often closer than bf16's rounding of their distances."""
    torch.manual_seed(0)
    q = MultiScaleQuantizer(4096, 32, (1, 2, 4, 8), phi_count=2).eval()
    with torch.no_grad():
        q.codebook.weight.normal_()
    return q, torch.randn(4, 32, 8, 8)


def _same(a_list, b_list) -> bool:
    return len(a_list) == len(b_list) and all(torch.equal(a, b) for a, b in zip(a_list, b_list))


def test_tiny_tokenizer_codes_are_the_same_with_and_without_bf16_autocast():
    model = _tiny()
    x = _labels()
    ref = model.encode(x)
    f = model.encode_latent(x).detach()
    with torch.autocast(**BF16):
        assert _same(model.encode(x), ref)  # the encoder runs in float32 too
        assert _same(model.quantizer.encode(f), ref)
        assert _same(model.quantizer.quantize(f).indices, ref)


def test_crowded_codebook_codes_are_the_same_under_bf16_autocast():
    q, f = _crowded()
    ref = q.encode(f)
    r_NC = f.permute(0, 2, 3, 1).reshape(-1, 32)
    nearest32 = q.nearest_code(r_NC)
    with torch.autocast(**BF16):
        # the case matters: the bare nearest-code search, in bf16, picks other codes for some residuals
        assert not torch.equal(q.nearest_code(r_NC), nearest32)
        assert _same(q.encode(f), ref)
        out = q.quantize(f)
    assert _same(out.indices, ref)
    assert torch.equal(out.f_hat, q.indices_to_fhat(ref)) and out.f_hat.dtype == torch.float32


def test_world_model_inputs_under_autocast_equal_float32():
    q, f = _crowded()
    idx = q.encode(f)
    tf32, fhat32 = q.teacher_forcing_inputs(idx), q.indices_to_fhat(idx)
    steps32, h = [], None
    for k, i in enumerate(idx):
        h, nxt = q.next_scale_input(k, h, i)
        steps32.append(nxt)
    with torch.autocast(**BF16):
        tf, fhat = q.teacher_forcing_inputs(idx), q.indices_to_fhat(idx)
        h = None
        for k, i in enumerate(idx):
            h, nxt = q.next_scale_input(k, h, i)
            assert (nxt is None) == (steps32[k] is None)
            assert nxt is None or (nxt.dtype == torch.float32 and torch.equal(nxt, steps32[k]))
    assert tf.dtype == fhat.dtype == torch.float32
    assert torch.equal(tf, tf32) and torch.equal(fhat, fhat32) and torch.equal(h, fhat32)


def test_load_frozen_tokenizer(tmp_path):
    model = _tiny()
    save_tokenizer(tmp_path / "run", model)
    frozen = load_frozen_tokenizer(tmp_path / "run")
    assert not frozen.training
    assert all(not p.requires_grad for p in frozen.parameters())
    x = _labels()
    idx = frozen.encode(x)
    assert _same(idx, model.encode(x))
    assert not frozen.teacher_forcing_inputs(idx).requires_grad
