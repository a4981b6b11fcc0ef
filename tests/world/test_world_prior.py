"""The ego-motion priors (occtens.world.prior): the warp prior against a hand-shifted grid, the
token cache's priors against the function applied frame by frame, the windows' previous poses,
the inference prior function, and a prior model trained and evaluated end to end."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from occtens.cli import main
from occtens.data.index import SceneIndex
from occtens.data.labels import load_labels
from occtens.data.poses import relative_motions
from occtens.tokenizer.cache import load_scene_tokens, load_token_cache, tokenize_split
from occtens.tokenizer.motion import MotionTokenizer
from occtens.tokenizer.prior import empty_prior_tokens, warp_prior_tokens, warped_tokens
from occtens.tokenizer.scene import load_frozen_tokenizer
from occtens.world import load_predictor
from occtens.world.data import TokenWindows
from occtens.world.model import flatten_scales
from occtens.world.prior import WarpPrior


def _labels(seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    lab = torch.full((2, 32, 32, 4), 17, dtype=torch.uint8)
    lab[:, :, :, 0] = torch.randint(0, 17, (2, 32, 32), generator=g).to(torch.uint8)
    return lab


def test_zero_motion_prior_is_the_frame_itself(tiny_tokenizer):
    lab = _labels()
    got = warp_prior_tokens(tiny_tokenizer, lab, torch.zeros(2, 3), tiny_tokenizer.cfg.grid_spec())
    assert all(torch.equal(a, b) for a, b in zip(got, tiny_tokenizer.encode(lab)))


def test_one_voxel_forward_is_a_hand_shift(tiny_tokenizer):
    """Driving one voxel (0.4 m) forward: voxel x of the new frame is voxel x + 1 of the old one,
    the last row comes from outside the grid (free)."""
    grid = tiny_tokenizer.cfg.grid_spec()
    lab = _labels(1)
    shifted = torch.full_like(lab, grid.free_index)
    shifted[:, :-1] = lab[:, 1:]
    motion = torch.tensor([[float(grid.voxel_size[0]), 0.0, 0.0]] * 2)
    got = warp_prior_tokens(tiny_tokenizer, lab, motion, grid)
    assert all(torch.equal(a, b) for a, b in zip(got, tiny_tokenizer.encode(shifted)))


def test_token_cache_priors_are_the_warped_previous_frames(tiny_runs, tmp_path):
    """Every frame's cached prior = warp_prior_tokens(previous frame's labels, its quantised motion),
    the first frame's = the all-free grid's; batches of 3 end early at each 8-frame scene's end (a batch
    never holds two scenes), so a previous frame is never taken across a scene boundary."""
    index_path, tok_dir = tiny_runs
    index = SceneIndex.load(index_path)
    tok = load_frozen_tokenizer(tok_dir)
    motion = MotionTokenizer.load(tok_dir / "motion_tokenizer.json")
    m = tokenize_split(tok, index, "train", tmp_path / "c", motion, batch_size=3, priors=True)
    assert m["priors"] is True and load_token_cache(tmp_path / "c", tok)["priors"] is True
    K = len(tok.cfg.scales)
    empty = [e.numpy() for e in empty_prior_tokens(tok, 1)]
    for entry, scene in zip(m["scenes"], index.split_scenes("train")):
        d = load_scene_tokens(tmp_path / "c", entry, K)
        labels = torch.stack([torch.from_numpy(load_labels(index.label_file(f), index.label_format, index.grid,
                                                            masks=False).semantics) for f in scene.frames])
        q = motion.decode_bins(motion.bins(relative_motions(scene.ego2global_array())))
        want = warp_prior_tokens(tok, labels[:-1], torch.from_numpy(q[1:]), index.grid)
        for k in range(K):
            assert np.array_equal(d["prior"][k][1:], want[k].numpy())
            assert np.array_equal(d["prior"][k][0], empty[k][0])
    plain = tokenize_split(tok, index, "val", tmp_path / "p", motion)
    assert plain["priors"] is False and "prior" not in load_scene_tokens(tmp_path / "p", plain["scenes"][0], K)


def test_windows_give_the_previous_pose(tiny_world_run):
    ds = TokenWindows(tiny_world_run / "tokens" / "train", window=4, tokenizer=None)
    scene_pose = ds._pose[0]
    first, later = ds[0], ds[2]  # windows starting at frames 0 and 2 of scene 0
    assert torch.equal(first["prev_pose"][0], first["pose"][0])
    assert torch.equal(first["prev_pose"][1:], first["pose"][:-1])
    assert torch.equal(later["prev_pose"], torch.from_numpy(scene_pose[1:5]))
    assert "prior" not in first  # a cache made without priors


def test_inference_prior_warps_the_last_history_frame_by_the_accumulated_pose(tiny_tokenizer):
    """Frame 0's prior is the history frame seen from frame 0's pose; frame 1's the same history
    frame seen from the two motions composed."""
    from occtens.data.warp import se2_from_motion

    tok = tiny_tokenizer
    grid = tok.cfg.grid_spec()
    last = _labels(2)
    width = np.array([0.4, 0.2, 0.01])
    prior = WarpPrior(tok, last, lambda b: (b - 2) * width)
    bins0, bins1 = torch.tensor([[3, 2, 2], [2, 3, 1]]), torch.tensor([[4, 2, 3], [3, 3, 2]])
    m0, m1 = (torch.from_numpy((b.numpy() - 2) * width) for b in (bins0, bins1))
    assert torch.equal(prior(0, bins0), flatten_scales(warp_prior_tokens(tok, last, m0, grid)))
    want1 = flatten_scales(warped_tokens(tok, last, se2_from_motion(m0) @ se2_from_motion(m1), grid))
    assert torch.equal(prior(1, bins1), want1)


PRIOR_SETS = ["--set", "world.ego_priors.warp_prior=true", "--set", "world.ego_priors.motion_prior=true",
              "--set", "world.ego_priors.tie_embeddings=true", "--set", "world.ego_priors.guidance_residual=true"]


@pytest.fixture(scope="module")
def prior_run(tiny_runs, tmp_path_factory):
    index, tok = tiny_runs
    out = tmp_path_factory.mktemp("prior_run") / "world"
    assert main(["train", "world", "--preset", "tiny", "--data", str(index), "--tokenizer", str(tok), "--out",
                 str(out), "--no-progress", "--no-tensorboard", *PRIOR_SETS]) == 0
    return out


def test_prior_model_trains_on_a_cache_with_priors_and_forecasts(tiny_runs, prior_run, tmp_path):
    index_path, _ = tiny_runs
    assert load_token_cache(prior_run / "tokens" / "train")["priors"] is True
    index = SceneIndex.load(index_path)
    pred = load_predictor(prior_run, index.grid)
    assert pred.model.cfg.ego_priors.warp_prior and pred.model.cfg.ego_priors.motion_prior
    from occtens.data.windows import OccWindows, collate_windows
    from occtens.eval.batch import hide_future

    batch = hide_future(collate_windows([OccWindows(index, "val", history=2, future=2)[0]]))
    out = pred.predict(batch)
    assert out["occ"].shape == (1, 2, 32, 32, 4)
    cmd = torch.zeros(1, 2, 3, dtype=torch.float64)
    assert pred.predict_controlled(batch, cmd)["occ"].shape == (1, 2, 32, 32, 4)
    with pytest.raises(ValueError, match="last history frame"):
        pred.forecast(*pred.encode_history(batch["labels"][:, :2], batch["rel_motion"][:, :2],
                                           batch["rel_motion_valid"][:, :2]), 2)
    res = tmp_path / "f.json"
    assert main(["eval", "forecast", "--data", str(index_path), "--predictor", str(prior_run), "--history", "2",
                 "--future", "2", "--out", str(res), "--no-progress"]) == 0


def test_keep_exact_keeps_the_exact_warp_where_the_model_changed_nothing(tiny_runs, prior_run, tiny_world_run,
                                                                        tmp_path, capsys):
    """The exact-keep output against an independent composition: the same generation (decoded
    frames and trajectory equal to the plain predictor's), and per voxel the decoded frame where it
    differs from decode(encode(the last history frame re-rendered from the generated pose)), else
    that re-rendered frame itself (se2 of each generated motion, composed, then warp_labels)."""
    from occtens.data.warp import se2_from_motion, warp_labels
    from occtens.data.windows import OccWindows, collate_windows
    from occtens.eval.batch import hide_future
    from occtens.world.model import unflatten_scales

    index_path, _ = tiny_runs
    index = SceneIndex.load(index_path)
    plain, keep = load_predictor(prior_run, index.grid), load_predictor(prior_run, index.grid, keep_exact=True)
    ds = OccWindows(index, "val", history=2, future=3)
    batch = hide_future(collate_windows([ds[0], ds[1]]))
    out, outk = plain.predict(batch), keep.predict(batch)
    assert torch.equal(outk["occ_model"], out["occ"]) and torch.equal(outk["traj"], out["traj"])
    tok, grid = keep.tokenizer, keep.tokenizer.cfg.grid_spec()
    last = batch["labels"][:, 1]
    pose = None
    want = []
    for f in range(3):
        step = se2_from_motion(outk["motion"][:, f].double())
        pose = step if pose is None else pose @ step
        exact = warp_labels(last, pose[:, None], grid)[0][:, 0]
        idx = unflatten_scales(flatten_scales(tok.encode(exact)), keep.model.cfg.scales)
        dec = tok.decode_labels(tok.indices_to_fhat(idx))
        want.append(torch.where(out["occ"][:, f] != dec, out["occ"][:, f], exact))
    assert torch.equal(outk["occ"], torch.stack(want, 1))
    assert (outk["occ"] != out["occ"]).any()  # the tiny tokenizer's pass changes voxels the keep restores
    assert keep.name.endswith("+keep-exact")
    # refused where nothing says what stays, or where it means nothing
    with pytest.raises(ValueError, match="no warp prior"):
        load_predictor(tiny_world_run, index.grid, keep_exact=True)
    assert main(["eval", "forecast", "--data", str(index_path), "--predictor", "ego-warp-cv", "--keep-exact",
                 "--out", str(tmp_path / "r.json"), "--no-progress"]) == 1
    assert "apply to a world model with a warp prior" in capsys.readouterr().err


def test_keep_exact_is_the_models_default_when_its_config_says_so(tiny_runs, prior_run, tmp_path, capsys):
    """``world.ego_priors.keep_exact`` (the shipped weights' setting) makes the exact-keep output a
    loaded predictor's default: the same forecast as asking for it explicitly on the run without it,
    and ``keep_exact=False`` / ``--no-keep-exact`` give the plain one back. The config needs the warp
    prior, and the no-pose ablation turns it off."""
    import json
    import shutil

    from occtens.presets import CPU_EGO_PRIORS
    from occtens.pretrained import _config_checksum
    from occtens.world.config import EgoPriors
    from occtens.data.windows import OccWindows, collate_windows
    from occtens.eval.batch import hide_future

    index_path, _ = tiny_runs
    index = SceneIndex.load(index_path)
    run = tmp_path / "keeps"
    shutil.copytree(prior_run, run)
    meta = json.loads((run / "config.json").read_text())
    meta["config"]["ego_priors"]["keep_exact"] = True
    meta["checksum"] = _config_checksum(meta)
    (run / "config.json").write_text(json.dumps(meta))
    default, plain = load_predictor(run, index.grid), load_predictor(run, index.grid, keep_exact=False)
    assert default.keep_exact and default.name.endswith("+keep-exact") and not plain.keep_exact
    assert not load_predictor(prior_run, index.grid).keep_exact  # a config without it keeps the decoded frames
    batch = hide_future(collate_windows([OccWindows(index, "val", history=2, future=2)[0]]))
    want = load_predictor(prior_run, index.grid, keep_exact=True).predict(batch)["occ"]
    assert torch.equal(default.predict(batch)["occ"], want)
    assert torch.equal(plain.predict(batch)["occ"], load_predictor(prior_run, index.grid).predict(batch)["occ"])
    out = tmp_path / "r.json"
    assert main(["eval", "forecast", "--data", str(index_path), "--predictor", str(run), "--no-keep-exact",
                 "--history", "2", "--future", "2", "--out", str(out), "--no-progress"]) == 0
    assert json.loads(out.read_text())["predictor"] == "tensformer:keeps"
    capsys.readouterr()
    assert CPU_EGO_PRIORS.keep_exact and CPU_EGO_PRIORS.without_pose().keep_exact is False
    with pytest.raises(ValueError, match="keep_exact needs warp_prior"):
        EgoPriors(keep_exact=True).validate()
