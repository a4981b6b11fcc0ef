"""What a predictor is allowed to see of a collated window batch (contract 5).

An evaluation window has H history frames and F future frames. The harness scores the future, so
the predictor gets :func:`hide_future`'s view of the batch: every per-frame entry cut to the H
history frames (labels, masks, agents, frame tokens) and, by default, everything that reveals the
future ego motion removed or cut as well (``ego2global`` and ``rel_motion`` / ``rel_motion_valid``
cut to H, ``traj`` / ``traj_valid`` removed). A read of the future then fails (KeyError) or
gives nothing (an empty slice), instead of quietly giving the answer. The view keeps ``history``
and ``future`` (ints), so :func:`window_sizes` works on it.

A predictor that needs the ground-truth future poses by definition (a warp by the GT ego motion,
the GT-trajectory oracle, a world model evaluated with GT poses given) declares it with the
attribute ``poses = "ground-truth"``; only then does the harness keep the future poses
(:func:`predictor_view`). Without the attribute a predictor predicts its own poses
(``"predicted"``). Every report says which of the two it was.
"""

from __future__ import annotations

from typing import Any

from occtens.world.predictor import POSE_KINDS

__all__ = ["window_sizes", "hide_future", "pose_kind", "predictor_view"]


# per-frame tensors (B, T, ...) of a collated batch: always cut to the history
_FRAME_TENSORS = ("labels", "mask_camera", "mask_lidar")
# per-frame tensors that carry the ego poses: cut to the history unless the future poses are kept
_POSE_TENSORS = ("ego2global", "rel_motion", "rel_motion_valid")
# future-only entries (B, F, ...): removed unless the future poses are kept
_FUTURE_POSE_TENSORS = ("traj", "traj_valid")
# per-window lists of T per-frame items (or None): always cut to the history
_FRAME_LISTS = ("agents", "tokens")
# per-window entries that say nothing about the future
_WINDOW_KEYS = ("scene", "start")


def window_sizes(batch: dict[str, Any]) -> tuple[int, int]:
    """(H, F) of a collated batch: from its ``history`` / ``future`` entries, else F from ``traj``
    (B, F, 2) and H = T - F."""
    F = int(batch["future"]) if "future" in batch else int(batch["traj"].shape[1])
    if "history" in batch:
        return int(batch["history"]), F
    T = int((batch["labels"] if "labels" in batch else batch["ego2global"]).shape[1])
    if not 0 < F < T:
        raise ValueError(f"batch has T={T} frames and F={F} future steps: need 0 < F < T")
    return T - F, F


def hide_future(batch: dict[str, Any], keep_future_poses: bool = False) -> dict[str, Any]:
    """The predictor's view of ``batch``: history frames only, future poses kept only on request.

    A key this function does not know is refused: it cannot tell whether the key reveals the future.
    """
    H, F = window_sizes(batch)
    unknown = set(batch) - {*_FRAME_TENSORS, *_POSE_TENSORS, *_FUTURE_POSE_TENSORS, *_FRAME_LISTS, *_WINDOW_KEYS,
                            "history", "future"}
    if unknown:
        raise ValueError(f"hide_future: batch key(s) {sorted(unknown)} not known to hide or keep")
    out: dict[str, Any] = {"history": H, "future": F}
    for k in _WINDOW_KEYS:
        if k in batch:
            out[k] = batch[k]
    for k in _FRAME_TENSORS:
        if k in batch:
            out[k] = batch[k][:, :H]
    for k in _POSE_TENSORS:
        if k in batch:
            out[k] = batch[k] if keep_future_poses else batch[k][:, :H]
    if keep_future_poses:
        out.update({k: batch[k] for k in _FUTURE_POSE_TENSORS if k in batch})
    for k in _FRAME_LISTS:
        if k in batch:
            out[k] = [None if items is None else list(items)[:H] for items in batch[k]]
    return out


def pose_kind(predictor: Any) -> str:
    """The predictor's declared ``poses`` attribute ("predicted" when absent), validated."""
    kind = getattr(predictor, "poses", "predicted")
    if kind not in POSE_KINDS:
        raise ValueError(f"predictor {getattr(predictor, 'name', predictor)!r} declares poses={kind!r}; "
                         f"expected one of {POSE_KINDS}")
    return kind


def predictor_view(batch: dict[str, Any], predictor: Any) -> dict[str, Any]:
    """:func:`hide_future` with the future poses kept only for a ``"ground-truth"`` predictor."""
    return hide_future(batch, keep_future_poses=pose_kind(predictor) == "ground-truth")
