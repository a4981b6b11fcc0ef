"""The trained world model behind the evaluation's Predictor interface (``occtens eval ... --predictor RUN``).

:class:`WorldPredictor` tokenizes the history frames with the frozen scene tokenizer (float32),
turns their ego motions into pose tokens, runs the one generation loop, and decodes the generated
tokens back to occupancy; the generated pose tokens decode to per-step motions that chain into
the planned trajectory. ``poses="predicted"`` (the default) draws the future pose tokens like any
other token (forecasting and planning); ``poses="ground-truth"`` forces them to the batch's GT
future motion (the "with GT poses" forecast, labelled so in every report), and
:meth:`WorldPredictor.predict_controlled` forces them to a commanded motion (pose control).

A run folder holds everything the predictor needs (see :mod:`occtens.train.world_stage`): the
world model, a copy of its tokenizer whose checksum must equal the one recorded when the model
was trained, and the motion tokenizer.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from occtens.config import from_dict
from occtens.data.labels import load_labels
from occtens.data.poses import future_trajectory, relative_motions
from occtens.grid import GridSpec
from occtens.pretrained import CheckpointError, load_pretrained_config, load_pretrained_state
from occtens.runs import MOTION_FILE, TOKENIZER_DIR, WorldRun  # the file names re-exported (imported from here)
from occtens.tokenizer.cache import weights_sha256
from occtens.tokenizer.motion import MotionTokenizer, compose_trajectory
from occtens.tokenizer.scene import SceneTokenizer, check_labels, load_frozen_tokenizer
from occtens.world.config import SamplingConfig, WorldConfig
from occtens.world.generate import Generation, generate
from occtens.world.model import TENSFormer, flatten_scales, unflatten_scales
from occtens.world.prior import WarpPrior

__all__ = ["WorldPredictor", "load_world", "load_predictor", "POSE_KINDS", "TOKENIZER_DIR", "MOTION_FILE",
           "MAX_ROLLOUT_CONTEXTS"]

POSE_KINDS = ("predicted", "ground-truth")  # what a predictor may be given of the future poses
# the longest forecast, in multiples of the model's context (stack 1's sliding window): past
# context_frames - history steps the window holds generated frames only, and every generated frame
# is decoded in one batch and held in memory (labels, files, animation), so memory grows with the
# steps while what the model still knows of the scene does not
MAX_ROLLOUT_CONTEXTS = 10


def load_world(run_dir: str | Path, map_location: str | torch.device = "cpu",
               tokenizer_dir: str | Path | None = None) -> tuple[TENSFormer, SceneTokenizer, MotionTokenizer]:
    """The world model of ``run_dir`` with the tokenizers it was trained on, in eval mode.

    ``tokenizer_dir`` (default ``run_dir/tokenizer``) must hold the very tokenizer the model was
    trained with (same weights checksum), else a CheckpointError names both.
    """
    run = WorldRun(run_dir)
    run_dir = run.path
    cfg = load_pretrained_config(run_dir, WorldConfig)
    model = TENSFormer(cfg)
    load_pretrained_state(run_dir, model, cfg)
    record = run.tokenizer_record()
    tok_dir = Path(tokenizer_dir) if tokenizer_dir is not None else run.tokenizer.path
    tok = load_frozen_tokenizer(tok_dir, map_location)
    sha = weights_sha256(tok)
    if record.get("weights_sha256") != sha:
        raise CheckpointError(f"{tok_dir}: this tokenizer (weights {sha[:12]}) is not the one "
                              f"{run_dir} was trained with ({str(record.get('weights_sha256'))[:12]}, "
                              f"from {record.get('source')})")
    if tuple(tok.cfg.scales) != cfg.scales or tok.cfg.codebook_size != cfg.codebook_size:
        raise CheckpointError(f"{tok_dir}: tokenizer scales / codebook differ from {run.config}")
    motion = MotionTokenizer.load(run.motion_tokenizer)
    if tuple(motion.cfg.num_bins) != cfg.motion_bins:
        raise CheckpointError(f"{run.motion_tokenizer}: {motion.cfg.num_bins} motion bins, the model has "
                              f"{cfg.motion_bins}")
    model.requires_grad_(False)
    return model.to(map_location).eval(), tok, motion


class WorldPredictor:
    """Forecast / plan / steer with a trained TENSFormer (module docstring)."""

    def __init__(self, model: TENSFormer, tokenizer: SceneTokenizer, motion: MotionTokenizer, grid: GridSpec,
                 device: str | torch.device = "cpu", sampling: SamplingConfig | None = None,
                 poses: str = "predicted", name: str = "tensformer", keep_exact: bool = False) -> None:
        if poses not in POSE_KINDS:
            raise ValueError(f"poses must be one of {POSE_KINDS}, got {poses!r}")
        if poses == "ground-truth" and not model.cfg.pose_token:
            raise ValueError("poses='ground-truth': this world model has no pose token to force")
        tokenizer.cfg.grid_spec().check_fits(grid, "world model", "its tokenizer")
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        self.tokenizer = tokenizer.to(self.device).eval()
        self.motion = motion
        self.grid = grid
        self.sampling = sampling or SamplingConfig()
        self.sampling.validate()
        self.poses = poses
        if keep_exact and not model.cfg.reads_warp_prior:
            raise ValueError("keep_exact: this world model has no warp prior, so nothing says what stays")
        self.keep_exact = keep_exact
        self.name = (name if poses == "predicted" else f"{name}+gt-poses") + ("+keep-exact" if keep_exact else "")

    @property
    def max_steps(self) -> int:
        """The most frames one forecast generates: MAX_ROLLOUT_CONTEXTS x the model's context."""
        return MAX_ROLLOUT_CONTEXTS * self.model.cfg.context_frames

    def check_steps(self, steps: int, what: str = "steps") -> int:
        """``steps`` when 1 <= steps <= :attr:`max_steps`, else a ValueError that says why the bound."""
        cfg = self.model.cfg
        if not 1 <= steps <= self.max_steps:
            raise ValueError(
                f"{what} {steps}: this model forecasts 1..{self.max_steps} frames ({MAX_ROLLOUT_CONTEXTS} x its "
                f"{cfg.context_frames}-frame context): past {cfg.context_frames - cfg.history} steps its sliding "
                "window holds generated frames only, and every generated frame is decoded and held in memory at once")
        return steps

    # ------------------------------------------------------------------ tokens
    @torch.no_grad()
    def encode_history(self, labels_BHXYZ: torch.Tensor, motion_BH3: torch.Tensor,
                       motion_valid_BH: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """History labels and ego motions -> (scene tokens (B, H, L), pose bins (B, H, 3))."""
        B, H = labels_BHXYZ.shape[:2]
        cfg = self.model.cfg
        if not 1 <= H <= cfg.context_frames - 1:
            raise ValueError(f"history of {H} frames: this model takes 1..{cfg.context_frames - 1} "
                             f"(trained with {cfg.history})")
        lab = torch.as_tensor(labels_BHXYZ).to(self.device).reshape(B * H, *labels_BHXYZ.shape[2:])
        check_labels(lab, self.tokenizer.cfg)
        occ = flatten_scales(self.tokenizer.encode(lab)).reshape(B, H, -1)
        m = torch.as_tensor(motion_BH3, dtype=torch.float64).cpu()
        m = torch.where(torch.as_tensor(motion_valid_BH, dtype=torch.bool).cpu()[..., None], m, torch.zeros_like(m))
        return occ, self.motion_bins(m)

    def motion_bins(self, motion_BF3: torch.Tensor) -> torch.Tensor:
        """(B, F, 3) motions -> (B, F, 3) long bins on the predictor's device (refuses NaN / inf)."""
        m = torch.as_tensor(motion_BF3, dtype=torch.float64).cpu()
        if not torch.isfinite(m).all():
            raise ValueError("commanded / history motions contain NaN or inf")
        return torch.from_numpy(self.motion.bins(m.numpy())).to(self.device)

    @torch.no_grad()
    def decode(self, gen: Generation) -> dict[str, torch.Tensor]:
        """Generated tokens -> {"occ": uint8 (B, F, X, Y, Z), "traj": float32 (B, F, 2), "motion": (B, F, 3)}
        (occupancy only for a model without a pose token)."""
        B, Fr, L = gen.occ_idx.shape
        with torch.autocast(device_type=self.device.type, enabled=False):
            idx = unflatten_scales(gen.occ_idx.reshape(B * Fr, L), self.model.cfg.scales)
            occ = self.tokenizer.decode_labels(self.tokenizer.indices_to_fhat(idx))
        out = {"occ": occ.reshape(B, Fr, *occ.shape[1:]).cpu()}
        if gen.pose_bins is not None:  # a model without a pose token plans nothing
            motion = self.motion.decode_bins(gen.pose_bins.cpu().numpy())  # (B, F, 3) float64
            out["traj"] = torch.from_numpy(compose_trajectory(motion)).float()
            out["motion"] = torch.from_numpy(motion).float()
        return out

    # ------------------------------------------------------------------ the Predictor interface
    def _history(self, batch: dict[str, Any]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, int, int]:
        if "history" not in batch or "future" not in batch:
            raise ValueError("batch must say its window sizes ('history', 'future'), as collate_windows does")
        H, Fr = int(batch["history"]), int(batch["future"])
        labels = torch.as_tensor(batch["labels"])
        if labels.ndim != 5:
            raise ValueError(f"batch labels must be (B, T, X, Y, Z), got shape {tuple(labels.shape)}")
        occ, pose = self.encode_history(labels[:, :H], torch.as_tensor(batch["rel_motion"])[:, :H],
                                        torch.as_tensor(batch["rel_motion_valid"])[:, :H])
        return occ, pose, labels[:, H - 1], H, Fr

    @torch.no_grad()
    def forecast(self, occ_BHL: torch.Tensor, pose_BH3: torch.Tensor, steps: int,
                 force_pose_BF3: torch.Tensor | None = None,
                 last_labels_BXYZ: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """Generate and decode ``steps`` frames; ``last_labels_BXYZ`` (the last history frame) is
        what a model with a warp prior (``ego_priors.warp_prior``) warps for its first frame."""
        prior_fn = None
        if self.model.cfg.reads_warp_prior:
            if last_labels_BXYZ is None:
                raise ValueError("this world model has a warp prior: forecast needs the last history frame's labels")
            prior_fn = WarpPrior(self.tokenizer, torch.as_tensor(last_labels_BXYZ), self.motion.decode_bins)
        gen = generate(self.model, self.tokenizer, occ_BHL, pose_BH3, steps, self.sampling, force_pose_BF3,
                       prior_fn=prior_fn)
        out = self.decode(gen)
        if self.keep_exact:
            out["occ_model"] = out["occ"]
            out["occ"] = self.keep_exact_labels(out["occ"], prior_fn)
        return out

    @torch.no_grad()
    def keep_exact_labels(self, occ_BFXYZ: torch.Tensor, prior: WarpPrior) -> torch.Tensor:
        """The exact-keep output (``keep_exact``; not in the paper): where a decoded frame equals its
        decoded warp prior, the model changed nothing there, so the exact re-rendered last history
        frame is kept instead of its pass through the tokenizer (decode(encode(x)) alone costs a
        perfectly moved scene a fifth of its mIoU, docs/experiments.md); where they differ, the
        model's decoded voxels stand. ``prior`` is the generation's :class:`WarpPrior`, which holds
        each frame's exact re-rendered labels and prior tokens. Returns uint8 (B, F, X, Y, Z)."""
        B, Fr = occ_BFXYZ.shape[:2]
        if len(prior.tokens) != Fr:
            raise ValueError(f"keep_exact: the warp prior holds {len(prior.tokens)} frames, the forecast {Fr}")
        with torch.autocast(device_type=self.device.type, enabled=False):
            idx = unflatten_scales(torch.stack(prior.tokens, 1).reshape(B * Fr, -1), self.model.cfg.scales)
            dec_prior = self.tokenizer.decode_labels(self.tokenizer.indices_to_fhat(idx))
        dec_prior = dec_prior.reshape(occ_BFXYZ.shape).cpu()
        exact = torch.stack(prior.warped, 1).cpu()
        return torch.where(occ_BFXYZ != dec_prior, occ_BFXYZ, exact)

    def predict(self, batch: dict[str, Any]) -> dict[str, torch.Tensor]:
        occ, pose, last, H, Fr = self._history(batch)
        force = None
        if self.poses == "ground-truth":
            rel = torch.as_tensor(batch["rel_motion"])
            if rel.shape[1] < H + Fr:
                raise ValueError("poses='ground-truth' needs the batch's future ego motion, which was hidden")
            force = self.motion_bins(rel[:, H:H + Fr])
        return self.forecast(occ, pose, Fr, force, last)

    def predict_controlled(self, batch: dict[str, Any], motion_BF3: torch.Tensor) -> dict[str, torch.Tensor]:
        """Forecast under commanded motions; ``"clipped"`` (B, F, 3) bool says which commanded values
        were outside the motion tokenizer's range and so followed as its edge bin (eval control
        counts them in its report)."""
        occ, pose, last, H, Fr = self._history(batch)
        m = torch.as_tensor(motion_BF3)
        if tuple(m.shape) != (occ.shape[0], Fr, 3):
            raise ValueError(f"commanded motion of shape {tuple(m.shape)}, expected {(occ.shape[0], Fr, 3)}")
        out = self.forecast(occ, pose, Fr, self.motion_bins(m), last)
        out["clipped"] = torch.from_numpy(self.motion.outside(m.detach().cpu().double().numpy()))
        return out


    @torch.no_grad()
    def forecast_scene(self, index: Any, scene_name: str, start: int = 0, steps: int | None = None,
                       motion_F3: Any | None = None) -> dict[str, Any]:
        """Forecast ``steps`` frames (default: the model's ``future``) of one scene of a scene index
        from its ``history`` frames starting at ``start``; with ``motion_F3`` (steps, 3) the pose
        tokens follow that commanded motion. Returns numpy arrays: ``history`` (H, X, Y, Z), ``pred``
        (F, X, Y, Z), ``traj`` / ``motion`` (planned positions / per-step motions; absent without a
        pose token), ``gt`` / ``gt_traj`` (None where the scene ends first), ``pose0`` (the last
        history frame's ego2global) and ``frames`` (the index frames used). A commanded motion
        outside the motion tokenizer's range is refused (``MotionTokenizer.check_commands`` clips
        one on request), never clamped silently; ``steps`` is at most :attr:`max_steps`."""
        scene = index.scene(scene_name)
        H = self.model.cfg.history
        steps = self.check_steps(self.model.cfg.future if steps is None else steps)
        if motion_F3 is not None:
            motion_F3, _ = self.motion.check_commands(motion_F3, "commanded motion",
                                                      hint="clip it first (MotionTokenizer.check_commands, clip=True)")
        T = len(scene.frames)
        if start < 0 or start + H > T:
            raise ValueError(f"scene {scene_name!r} has {T} frames: start {start} leaves no {H} history frames")
        frames = scene.frames[start:start + H + steps]
        labels = [load_labels(index.label_file(f), index.label_format, index.grid, masks=False).semantics
                  for f in frames]
        poses = scene.ego2global_array()
        rel = relative_motions(poses)[start:start + H]
        valid = np.arange(start, start + H) > 0
        hist = torch.from_numpy(np.stack(labels[:H]))[None]
        occ, pose = self.encode_history(hist, torch.from_numpy(rel)[None], torch.from_numpy(valid)[None])
        force = None if motion_F3 is None else self.motion_bins(torch.as_tensor(motion_F3, dtype=torch.float64)[None])
        out = self.forecast(occ, pose, steps, force, hist[:, -1])
        full = len(labels) == H + steps
        gt_traj = future_trajectory(poses, start + H - 1, steps) if full else None
        res = {"history": hist[0].numpy(), "pred": out["occ"][0].numpy(), "gt": np.stack(labels[H:]) if full else None,
               "gt_traj": gt_traj, "pose0": poses[start + H - 1], "frames": frames}
        for k in ("traj", "motion"):
            if k in out:
                res[k] = out[k][0].numpy()
        return res


def load_predictor(run_dir: str | Path, grid: GridSpec, *, device: str | torch.device = "cpu",
                   sampling: dict[str, Any] | SamplingConfig | None = None, poses: str = "predicted",
                   tokenizer_dir: str | Path | None = None, keep_exact: bool | None = None) -> WorldPredictor:
    """``occtens eval --predictor RUN_DIR``: the world model of a run folder as a Predictor.

    ``keep_exact`` (:meth:`WorldPredictor.keep_exact_labels`, ``--keep-exact`` / ``--no-keep-exact``):
    None takes the model's own default (``world.ego_priors.keep_exact``: on for the shipped
    ``weights/cpu``, off for the paper's model, which has no warp prior to keep)."""
    s = sampling if isinstance(sampling, SamplingConfig) else from_dict(SamplingConfig, sampling or {})
    model, tok, motion = load_world(run_dir, device, tokenizer_dir)
    if keep_exact is None:
        keep_exact = model.cfg.keeps_exact
    return WorldPredictor(model, tok, motion, grid, device=device, sampling=s, poses=poses,
                          name=f"tensformer:{Path(run_dir).name}", keep_exact=keep_exact)
