"""The one interface every forecaster / planner is evaluated through (contract 5).

A predictor sees a collated batch of windows (``occtens.data.windows.collate_windows``) through
:func:`occtens.eval.batch.hide_future`: the H history frames only, with ``history`` / ``future``
ints telling it H and F (:func:`occtens.eval.batch.window_sizes`). The future ego poses are in its
view only when it declares ``poses = "ground-truth"`` (needing them is its definition); by default
(``"predicted"``) it predicts its own, and every report says which of the two it was.

``predict(batch) -> {"occ": uint8 (B, F, X, Y, Z), "traj": float32 (B, F, 2) (optional),
"motion": float (B, F, 3) (optional)}``: ``traj`` are the future positions in the last history
frame's ego frame, ``motion`` the predicted relative motions (dx, dy, dtheta) of future frames
1..F, each in the previous frame's ego frame; a long rollout (:mod:`occtens.eval.longterm`)
composes a ``"predicted"`` predictor's history poses from its own ``motion`` (standing still
without one).

A predictor that can be steered (pose control, docs/evaluation.md) also has
``predict_controlled(batch, motion_BF3) -> same dict``, where ``motion_BF3`` are the commanded
relative motions of future frames 1..F (the only future motion it is given); one that can follow
only some motions (a world model: its motion tokenizer's range) adds ``"clipped"``, a (B, F, 3)
bool of the commanded values it could not follow as given, which the controllability report counts.

A predictor with ``needs_occupancy = False`` (the pose-only planners) is evaluated for planning
on pose-only windows (:class:`occtens.eval.loop.PoseWindows`: no label file is read); every other
predictor gets the full windows.

A trained world model plugs in through ``occtens.world.load_predictor(run_dir, grid, device=...,
sampling=..., poses=...) -> Predictor``: :func:`load_predictor` below calls it for a folder.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import torch

import occtens.world as world
from occtens.config import from_dict, to_dict
from occtens.eval.baselines import BASELINE_NAMES, BASELINES
from occtens.eval.batch import pose_kind
from occtens.eval.tokenized import is_tokenized, make_tokenized
from occtens.grid import GridSpec
from occtens.world.config import SamplingConfig
from occtens.world.predictor import POSE_KINDS

__all__ = ["Predictor", "ControllablePredictor", "SAMPLING_KEYS", "check_sampling", "make_baseline", "load_predictor"]

SAMPLING_KEYS = tuple(f.name for f in dataclasses.fields(SamplingConfig))


@runtime_checkable
class Predictor(Protocol):
    name: str

    def predict(self, batch: dict[str, Any]) -> dict[str, torch.Tensor]: ...


@runtime_checkable
class ControllablePredictor(Predictor, Protocol):
    def predict_controlled(self, batch: dict[str, Any], motion_BF3: torch.Tensor) -> dict[str, torch.Tensor]: ...


def check_sampling(sampling: dict[str, Any] | None) -> dict[str, Any] | None:
    """Validate a sampling dict (exactly the fields of :class:`occtens.world.config.SamplingConfig`,
    typed and ranged by it); None means greedy decoding, so a given temperature must be > 0."""
    if sampling is None:
        return None
    if set(sampling) != set(SAMPLING_KEYS):
        raise ValueError(f"sampling must have exactly the keys {SAMPLING_KEYS}, got {sorted(sampling)}")
    cfg = from_dict(SamplingConfig, sampling)
    if cfg.temperature == 0:
        raise ValueError("sampling temperature must be > 0 (give no sampling options for greedy decoding)")
    return to_dict(cfg)


def make_baseline(name: str, grid: GridSpec) -> Predictor:
    if name not in BASELINES:
        raise ValueError(f"unknown baseline {name!r}; baselines: {', '.join(BASELINE_NAMES)}")
    return BASELINES[name](grid)


def load_predictor(name_or_path: str, grid: GridSpec, *, device: str = "cpu", sampling: dict[str, Any] | None = None,
                   poses: str | None = None, tokenizer: str | None = None, keep_exact: bool | None = None) -> Predictor:
    """A baseline by name, ``tokenized:BASELINE`` (decode(encode()) of its frames through the
    tokenizer at ``tokenizer``, a tokenizer folder or a world-model run: occtens.eval.tokenized),
    or a trained world model from its run folder.

    ``poses``: "predicted" or "ground-truth" (given the GT future poses); None = the predictor's
    own kind (a baseline's declared one, "predicted" for a world model). A baseline runs on the
    CPU (``device`` does not move it) and samples nothing, so ``sampling`` or the other pose kind
    is refused for it, and so is ``keep_exact`` (the world model's exact-keep output,
    :meth:`occtens.world.predictor.WorldPredictor.keep_exact_labels`; None: the model's default).
    A folder goes to
    ``occtens.world.load_predictor``, whose own errors surface as they are.
    """
    if poses is not None and poses not in POSE_KINDS:
        raise ValueError(f"poses must be one of {POSE_KINDS}, got {poses!r}")
    sampling = check_sampling(sampling)
    if tokenizer is not None and not is_tokenized(name_or_path):
        raise ValueError(f"--tokenizer applies to a tokenized:BASELINE predictor, not {name_or_path!r}")
    if name_or_path in BASELINES or is_tokenized(name_or_path):
        predictor = (make_tokenized(name_or_path, grid, tokenizer, device) if is_tokenized(name_or_path)
                     else make_baseline(name_or_path, grid))
        if poses is not None and poses != pose_kind(predictor):
            raise ValueError(f"baseline {name_or_path!r} uses {pose_kind(predictor)} poses by definition, "
                             f"not {poses}")
        if sampling is not None:
            raise ValueError(f"baseline {name_or_path!r} samples nothing: the sampling options apply to a world model")
        if keep_exact is not None:
            raise ValueError(f"baseline {name_or_path!r}: --keep-exact / --no-keep-exact apply to a world model with a warp prior")
        return predictor
    path = Path(name_or_path)
    if not path.is_dir():
        raise ValueError(
            f"--predictor {name_or_path!r} is neither a baseline name nor a checkpoint folder; "
            f"baselines: {', '.join(BASELINE_NAMES)} (each also as tokenized:NAME with --tokenizer)"
        )
    return world.load_predictor(path, grid, device=device, sampling=sampling, poses=poses or "predicted",
                                keep_exact=keep_exact)
