"""Tiny world-model fixtures: a random tiny scene tokenizer and a matching TENSFormer."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch

from occtens.cli import main

from occtens.presets import get_preset
from occtens.tokenizer.scene import SceneTokenizer
from occtens.world.config import WorldConfig
from occtens.world.model import TENSFormer, WorldBatch, flatten_scales


@pytest.fixture(scope="module")
def tiny_tokenizer() -> SceneTokenizer:
    torch.manual_seed(0)
    tok = SceneTokenizer(get_preset("tiny").tokenizer).eval()
    for p in tok.parameters():
        p.requires_grad_(False)
    return tok


def tiny_world_config(tok: SceneTokenizer, **kw) -> WorldConfig:
    base = dict(width=32, heads=2, temporal_layers=2, spatial_layers=1, generation_layers=2, history=2, future=3,
                context_frames=5)
    base.update(kw)
    return WorldConfig(**base).for_tokenizers(tok.cfg, (5, 4, 3))


@pytest.fixture(scope="module")
def tiny_world(tiny_tokenizer) -> TENSFormer:
    torch.manual_seed(1)
    return TENSFormer(tiny_world_config(tiny_tokenizer)).eval()


def random_window(tok: SceneTokenizer, model: TENSFormer, B: int, T: int, seed: int = 0):
    """Random but self-consistent tokens: (occ (B, T, L), pose bins (B, T, 3), next-scale inputs (B, T, M, C))."""
    g = torch.Generator().manual_seed(seed)
    cfg = model.cfg
    idx = [torch.randint(0, cfg.codebook_size, (B * T, s, s), generator=g) for s in cfg.scales]
    occ = flatten_scales(idx).reshape(B, T, -1)
    pose = torch.stack([torch.randint(0, v, (B, T), generator=g) for v in cfg.motion_bins], dim=-1)
    nxt = tok.teacher_forcing_inputs(idx).reshape(B, T, -1, cfg.code_dim)
    return occ, pose, nxt


def window_priors(model: TENSFormer, occ, pose, seed: int = 11) -> dict:
    """The ego-motion priors of a window for a model that takes them (else {}), as WorldBatch
    fields: random warp-prior tokens ``prior`` (B, T, L) and the previous frames' pose bins
    ``prev_pose`` (frame 0: its own), as TokenWindows gives."""
    ego = model.cfg.ego_priors
    if ego is None or not (ego.warp_prior or ego.motion_prior):
        return {}
    g = torch.Generator().manual_seed(seed)
    prior = torch.randint(0, model.cfg.codebook_size, occ.shape, generator=g)
    out = {"prior": prior, "prev_pose": torch.cat([pose[:, :1], pose[:, :-1]], dim=1)}
    K = model.cfg.pose_lags
    if K > 1:  # lag j of frame t: frame max(t - j, 0), as TokenWindows and the generation loop take them
        t = torch.arange(pose.shape[1])[:, None] - torch.arange(1, K + 1)[None, :]
        out["pose_lags"] = pose[:, t.clamp(min=0)]
    return out


def world_batch(occ, pose, nxt, **priors) -> WorldBatch:
    """A teacher-forced pass's input from a window's tokens (:func:`random_window`) and its
    :func:`window_priors`."""
    return WorldBatch(occ=occ, pose=pose, next_in=nxt, **priors)


def prior_fn_of(pri: dict, H: int):
    """The generation loop's prior function replaying a window's warp priors (None without them)."""
    if "prior" not in pri:
        return None
    return lambda f, pose_bins: pri["prior"][:, H + f]


sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "train"))
from train_tiny_data import make_tiny_index  # noqa: E402


@pytest.fixture(scope="session")
def tiny_runs(tmp_path_factory):
    """A tiny index (3 train scenes + 1 val, 8 frames each) and a 4-step tiny tokenizer run."""
    root = tmp_path_factory.mktemp("world_runs")
    grid = get_preset("tiny").tokenizer.grid_spec()
    index = make_tiny_index(root / "data", grid, train_scenes=3, val_scenes=1, frames=8)
    assert main(["train", "tokenizer", "--preset", "tiny", "--data", str(index), "--out", str(root / "tok"),
                 "--no-progress", "--no-tensorboard"]) == 0
    return index, root / "tok"


@pytest.fixture(scope="session")
def tiny_world_run(tiny_runs, tmp_path_factory):
    """A 4-step tiny world-model run on ``tiny_runs``."""
    index, tok = tiny_runs
    out = tmp_path_factory.mktemp("world_run") / "world"
    assert main(["train", "world", "--preset", "tiny", "--data", str(index), "--tokenizer", str(tok), "--out",
                 str(out), "--no-progress", "--no-tensorboard"]) == 0
    return out
