"""benchmarks/tokenizer_ceiling.py: a predictor's frames passed through a tokenizer, everything else kept."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import torch

from occtens.tokenizer import SceneTokenizer, TokenizerConfig

REPO = Path(__file__).resolve().parents[1]


def _module():
    spec = importlib.util.spec_from_file_location("tokenizer_ceiling", REPO / "benchmarks" / "tokenizer_ceiling.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


class _Fixed:
    name, poses = "fixed", "ground-truth"

    def __init__(self, occ, traj):
        self.occ, self.traj = occ, traj

    def predict(self, batch):
        return {"occ": self.occ, "traj": self.traj}


def test_through_tokenizer_replaces_only_the_frames_by_their_reconstruction():
    torch.manual_seed(0)
    cfg = TokenizerConfig(grid_shape=(16, 16, 4), embed_dim=4, channels=(8, 16, 16, 16), head_dim=4, code_dim=8,
                          codebook_size=32, scales=(1, 2), phi_count=2)
    tok = SceneTokenizer(cfg).eval()
    occ = torch.randint(0, 18, (2, 3, 16, 16, 4), dtype=torch.uint8)  # (B, F, X, Y, Z)
    traj = torch.randn(2, 3, 2)
    wrapped = _module().ThroughTokenizer(_Fixed(occ, traj), tok)
    out = wrapped.predict({})
    assert wrapped.name == "fixed+tokenizer" and wrapped.poses == "ground-truth"
    assert out["traj"] is traj and out["occ"].shape == occ.shape and out["occ"].dtype == occ.dtype
    with torch.no_grad():  # the tokenizer's own methods on the frames stacked time-major, put back (B, F)
        tf = occ.transpose(0, 1).reshape(6, 16, 16, 4)
        want = tok.decode_labels(tok.indices_to_fhat(tok.encode(tf))).reshape(3, 2, 16, 16, 4).transpose(0, 1)
    assert torch.equal(out["occ"], want)
    assert not torch.equal(out["occ"], occ)  # an untrained tokenizer does not reproduce its input
