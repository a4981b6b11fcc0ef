"""decode_labels' blocked SiLU / head / argmax equals the argmax of the full logits, across block edges."""

from __future__ import annotations

import torch

from occtens.presets import get_preset
from occtens.tokenizer import scene
from occtens.tokenizer.scene import SceneTokenizer


def test_blocked_decode_labels_equal_the_full_argmax(monkeypatch):
    torch.manual_seed(3)
    tok = SceneTokenizer(get_preset("tiny").tokenizer).eval()
    f_hat = torch.randn(2, tok.code_dim, 4, 4)
    with torch.no_grad():  # the preset's free prior would make every voxel free: spread the classes
        tok.head.bias.zero_()
        tok.head.weight.normal_(std=3.0)
    with torch.no_grad():
        ref = tok.decode(f_hat).argmax(1).to(torch.uint8)  # (2, 32, 32, 4)
        monkeypatch.setattr(scene, "LABEL_CHUNK", 1000)  # 8192 voxels: 9 blocks, the last one partial
        got = tok.decode_labels(f_hat)
    assert got.dtype == torch.uint8 and got.shape == (2, 32, 32, 4)
    assert torch.equal(got, ref)
    assert len(torch.unique(ref)) > 3  # random weights still spread the argmax over several classes
