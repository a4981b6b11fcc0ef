"""``tokenized:BASELINE`` predictors: decode(encode(baseline)) through a tokenizer folder or a world run's copy."""

from __future__ import annotations

import math

import pytest
import torch

from occtens.data.warp import se2_from_motion, se2_power, warp_labels
from occtens.eval.baselines import EgoWarpCV
from occtens.eval.predictors import load_predictor
from occtens.eval.tokenized import resolve_tokenizer_dir
from occtens.tokenizer import SceneTokenizer, TokenizerConfig
from occtens.tokenizer.scene import save_tokenizer

CFG = TokenizerConfig(grid_shape=(16, 16, 4), embed_dim=4, channels=(8, 16, 16, 16), head_dim=4, code_dim=8,
                      codebook_size=32, scales=(1, 2), phi_count=2)


@pytest.fixture()
def tiny_tokenizer(tmp_path):
    torch.manual_seed(0)
    tok = SceneTokenizer(CFG).eval()
    save_tokenizer(tmp_path / "tok", tok)
    return tok, tmp_path / "tok"


def _batch(B: int = 2, H: int = 2, F: int = 3) -> dict:
    g = torch.Generator().manual_seed(1)
    labels = torch.randint(0, 18, (B, H + F, 16, 16, 4), generator=g, dtype=torch.uint8)
    motion = torch.tensor([[0.8, 0.0, 0.0], [0.4, 0.4, math.pi / 2]], dtype=torch.float64)[:B]
    rel = torch.zeros(B, H + F, 3, dtype=torch.float64)
    rel[:, H - 1] = motion
    return {"labels": labels, "rel_motion": rel, "rel_motion_valid": torch.ones(B, H + F, dtype=torch.bool),
            "history": H, "future": F}


def test_tokenized_ego_warp_cv_is_decode_of_encode_of_the_warp(tiny_tokenizer):
    tok, folder = tiny_tokenizer
    grid = CFG.grid_spec()
    pred = load_predictor("tokenized:ego-warp-cv", grid, tokenizer=str(folder))
    assert pred.name == "tokenized:ego-warp-cv" and not hasattr(pred, "poses")  # own (predicted) poses
    batch = _batch()
    out = pred.predict(batch)
    # independently: the constant-velocity warp of the last history frame, then the tokenizer
    # frame by frame (not the wrapper's batched reshape)
    H, F = 2, 3
    T = se2_power(se2_from_motion(batch["rel_motion"][:, H - 1]), F)
    warp, _ = warp_labels(batch["labels"][:, H - 1], T, grid)
    assert torch.equal(warp, EgoWarpCV(grid).predict(batch)["occ"])
    with torch.no_grad():
        want = torch.stack([torch.stack([tok.decode_labels(tok.indices_to_fhat(tok.encode(warp[b, f][None])))[0]
                                         for f in range(F)]) for b in range(2)]).to(torch.uint8)
    assert torch.equal(out["occ"], want)
    assert not torch.equal(out["occ"], warp)  # an untrained tokenizer does not reproduce its input
    assert torch.equal(out["traj"], EgoWarpCV(grid).predict(batch)["traj"])  # the trajectory is the warp's


def test_tokenized_ego_warp_gt_keeps_its_ground_truth_pose_kind_and_a_world_run_gives_its_tokenizer(
        tiny_tokenizer, tmp_path):
    _, folder = tiny_tokenizer
    run = tmp_path / "run"
    (run / "tokenizer").mkdir(parents=True)
    for f in folder.iterdir():
        (run / "tokenizer" / f.name).write_bytes(f.read_bytes())
    (run / "config.json").write_text("{}")  # a world run's own config beside its tokenizer copy
    assert resolve_tokenizer_dir(run) == run / "tokenizer"
    assert resolve_tokenizer_dir(folder) == folder
    pred = load_predictor("tokenized:ego-warp-gt", CFG.grid_spec(), tokenizer=str(run))
    assert pred.poses == "ground-truth"
    with pytest.raises(ValueError, match="ground-truth poses by definition"):
        load_predictor("tokenized:ego-warp-gt", CFG.grid_spec(), tokenizer=str(run), poses="predicted")


def test_tokenized_refusals(tiny_tokenizer, tmp_path, tiny_grid):
    _, folder = tiny_tokenizer
    with pytest.raises(ValueError, match="needs --tokenizer"):
        load_predictor("tokenized:ego-warp-cv", CFG.grid_spec())
    with pytest.raises(ValueError, match="unknown baseline 'nope'"):
        load_predictor("tokenized:nope", CFG.grid_spec(), tokenizer=str(folder))
    with pytest.raises(ValueError, match="applies to a tokenized:BASELINE"):
        load_predictor("ego-warp-cv", CFG.grid_spec(), tokenizer=str(folder))
    with pytest.raises(ValueError, match="does not fit"):
        load_predictor("tokenized:ego-warp-cv", tiny_grid, tokenizer=str(folder))
    with pytest.raises(ValueError, match="neither a tokenizer folder"):
        load_predictor("tokenized:ego-warp-cv", CFG.grid_spec(), tokenizer=str(tmp_path))
