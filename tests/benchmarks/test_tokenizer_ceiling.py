"""``occtens bench ceiling``: a baseline exact and through a tokenizer; the wrapper replaces only the frames."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from occtens.bench.ceiling import tokenizer_ceiling
from occtens.cli import main
from occtens.data.index import Frame, Scene, SceneIndex
from occtens.eval.tokenized import ThroughTokenizer
from occtens.tokenizer import SceneTokenizer, TokenizerConfig
from occtens.tokenizer.scene import save_tokenizer

CFG = TokenizerConfig(grid_shape=(16, 16, 4), embed_dim=4, channels=(8, 16, 16, 16), head_dim=4, code_dim=8,
                      codebook_size=32, scales=(1, 2), phi_count=2)


class _Fixed:
    name, poses = "fixed", "ground-truth"

    def __init__(self, occ, traj):
        self.occ, self.traj = occ, traj

    def predict(self, batch):
        return {"occ": self.occ, "traj": self.traj}


def test_through_tokenizer_replaces_only_the_frames_by_their_reconstruction():
    torch.manual_seed(0)
    tok = SceneTokenizer(CFG).eval()
    occ = torch.randint(0, 18, (2, 3, 16, 16, 4), dtype=torch.uint8)  # (B, F, X, Y, Z)
    traj = torch.randn(2, 3, 2)
    wrapped = ThroughTokenizer(_Fixed(occ, traj), tok)
    out = wrapped.predict({})
    assert wrapped.name == "fixed+tokenizer" and wrapped.poses == "ground-truth"
    assert out["traj"] is traj and out["occ"].shape == occ.shape and out["occ"].dtype == occ.dtype
    with torch.no_grad():  # the tokenizer's own methods on the frames stacked time-major, put back (B, F)
        tf = occ.transpose(0, 1).reshape(6, 16, 16, 4)
        want = tok.decode_labels(tok.indices_to_fhat(tok.encode(tf))).reshape(3, 2, 16, 16, 4).transpose(0, 1)
    assert torch.equal(out["occ"], want)
    assert not torch.equal(out["occ"], occ)  # an untrained tokenizer does not reproduce its input


def _static_index(root: Path, frames: int = 12) -> Path:
    """One val scene on the tokenizer's grid, the ego standing still in a fixed random world: every
    frame is the same, so copy-last is exact."""
    grid = CFG.grid_spec()
    rng = np.random.default_rng(0)
    lab = rng.integers(0, grid.num_classes, size=grid.shape).astype(np.uint8)
    fr = []
    for t in range(frames):
        rel = f"gts/still/{t:03d}/labels.npz"
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(root / rel, semantics=lab, mask_lidar=np.ones_like(lab), mask_camera=np.ones_like(lab))
        fr.append(Frame(token=f"t{t}", timestamp=500_000 * t, label_path=rel, ego2global=np.eye(4)))
    idx = SceneIndex(grid=grid, label_format="occ3d", root=str(root), scenes=[Scene("still", fr)],
                     splits={"val": ["still"], "train": []})
    idx.save(root / "index.json")
    return root / "index.json"


def test_the_ceiling_prints_the_exact_row_and_the_tokenized_row(tmp_path, capsys):
    torch.manual_seed(0)
    save_tokenizer(tmp_path / "tok", SceneTokenizer(CFG).eval())
    index = _static_index(tmp_path / "data")
    rows = tokenizer_ceiling(SceneIndex.load(index), "copy-last", tmp_path / "tok")
    assert [name for name, _ in rows] == ["copy-last", "tokenized:copy-last"]
    exact, tokenized = rows[0][1], rows[1][1]
    assert exact["miou"] == pytest.approx([100.0] * len(exact["miou"]))  # a still world: the last frame is exact
    assert max(tokenized["miou"]) < 100.0  # an untrained tokenizer loses some of it
    assert main(["bench", "ceiling", "--data", str(index), "--tokenizer", str(tmp_path / "tok"),
                 "--baseline", "copy-last", "--threads", "1"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("copy-last ") and lines[1].startswith("tokenized:copy-last ")
    assert lines[1].split("mIoU per step ")[1].split("   ")[0] == " / ".join(f"{x:.2f}" for x in tokenized["miou"])


def test_the_ceiling_names_a_missing_tokenizer(tmp_path, capsys):
    index = _static_index(tmp_path / "data")
    assert main(["bench", "ceiling", "--data", str(index), "--tokenizer", str(tmp_path / "nope"), "--threads", "1"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("occtens bench: error: --tokenizer ") and "nope" in err and err.count("\n") == 1
