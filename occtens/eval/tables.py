"""Markdown tables laid out like the papers' (OccWorld / OccTENS Table 1 and the planning table).

One row per method; a list of reports renders a comparison table. Every row says whether the
method was given the ground-truth future poses (column "Poses": predicted / ground-truth).
"""

from __future__ import annotations

from typing import Any, Sequence

__all__ = ["forecast_markdown", "planning_markdown", "control_markdown", "longterm_markdown", "fmt"]


def fmt(v: Any, digits: int = 2) -> str:
    if v is None:
        return "-"
    try:
        f = float(v)
    except (TypeError, ValueError):
        return str(v)
    if f != f:  # nan
        return "-"
    return f"{f:.{digits}f}"


def _heads(rep: dict[str, Any]) -> list[str]:
    return list(rep.get("headline_steps", {}).keys())


def _row(cells: Sequence[str]) -> str:
    return "| " + " | ".join(cells) + " |"


def _frames(rep: dict[str, Any]) -> str:
    """The data's time step as a heading names it: ``, 0.5 s per frame, keyframe stride 5`` (the stride
    only when the index kept every N-th source frame; a report written before these keys: empty)."""
    out = f", {rep['frame_seconds']:g} s per frame" if rep.get("frame_seconds") is not None else ""
    if rep.get("keyframe_stride", 1) != 1:
        out += f", keyframe stride {rep['keyframe_stride']}"
    if rep.get("camera_mask_rule"):
        out += f", camera mask {rep['camera_mask_rule']}"
    return out


def _method(rep: dict[str, Any]) -> list[str]:
    """The first two cells of a method's row: its name and the kind of poses it was given."""
    return [str(rep.get("predictor", "?")), str(rep.get("poses", "?"))]


def forecast_markdown(reports: Sequence[dict[str, Any]] | dict[str, Any]) -> str:
    reports = [reports] if isinstance(reports, dict) else list(reports)
    r0 = reports[0]
    heads = _heads(r0)
    lines = [
        f"## 4D occupancy forecasting ({r0['protocol']} protocol, history {r0['history']}, "
        f"future {r0['future']}, {r0['num_windows']} windows{_frames(r0)})",
        "",
        _row(["Method", "Poses"] + [f"mIoU (%) {h}" for h in heads] + ["mIoU Avg."]
             + [f"IoU (%) {h}" for h in heads] + ["IoU Avg."]),
        _row(["---"] * (4 + 2 * len(heads))),
    ]
    for r in reports:
        lines.append(_row(_method(r) + [fmt(r.get(f"miou_{h}")) for h in heads]
                          + [fmt(r.get("miou_avg"))] + [fmt(r.get(f"iou_{h}")) for h in heads] + [fmt(r.get("iou_avg"))]))
    lines += [
        "",
        "mIoU over the classes present only (classes with no GT voxels at a step left out):",
        "",
        _row(["Method", "Poses"] + [f"mIoU-present {h}" for h in heads] + ["Avg."]),
        _row(["---"] * (3 + len(heads))),
    ]
    for r in reports:
        lines.append(_row(_method(r) + [fmt(r.get(f"miou_present_{h}")) for h in heads]
                          + [fmt(r.get("miou_present_avg"))]))
    for r in reports:
        steps = r["step_seconds"]
        lines += [
            "",
            f"### Per-class IoU (%), {r.get('predictor', '?')} ({r.get('poses', '?')} poses), every future step"
            " (`*` = no GT voxels at that step: scored 100 under the occworld rule)",
            "",
            _row(["Class"] + [f"{s:g} s" for s in steps]),
            _row(["---"] * (1 + len(steps))),
        ]
        for name, vals in r["per_class_iou"].items():
            pres = r.get("class_present", {}).get(name, [True] * len(vals))
            lines.append(_row([name] + [fmt(v) + ("" if p else "*") for v, p in zip(vals, pres)]))
        lines.append(_row(["**mIoU**"] + [fmt(v) for v in r["miou"]]))
        lines.append(_row(["**mIoU-present**"] + [fmt(v) for v in r["miou_present"]]))
        lines.append(_row(["**IoU**"] + [fmt(v) for v in r["iou"]]))
    return "\n".join(lines) + "\n"


def planning_markdown(reports: Sequence[dict[str, Any]] | dict[str, Any]) -> str:
    reports = [reports] if isinstance(reports, dict) else list(reports)
    r0 = reports[0]
    heads = _heads(r0)
    lines = [
        f"## Motion planning ({r0['protocol']} windows, history {r0['history']}, future {r0['future']}, "
        f"{r0['num_windows']} windows{_frames(r0)})",
        "",
    ]
    for conv, l2key, cbox, cpt in (
        ("at t (UniAD / OccWorld)", "l2_at", "collision_box", "collision_point"),
        ("mean up to t (ST-P3)", "l2_mean_upto", "collision_box_mean_upto", "collision_point_mean_upto"),
    ):
        lines += [
            f"### Convention: {conv}",
            "",
            _row(["Method", "Poses"] + [f"L2 (m) {h}" for h in heads] + ["L2 Avg."]
                 + [f"Collision (%) {h}" for h in heads] + ["Coll. Avg."]
                 + [f"Coll. point (%) {h}" for h in heads] + ["Point Avg."]),
            _row(["---"] * (5 + 3 * len(heads))),
        ]
        for r in reports:
            lines.append(_row(
                _method(r)
                + [fmt(r.get(f"{l2key}_{h}")) for h in heads] + [fmt(r.get(f"{l2key}_avg"))]
                + [fmt(r.get(f"{cbox}_{h}")) for h in heads] + [fmt(r.get(f"{cbox}_avg"))]
                + [fmt(r.get(f"{cpt}_{h}")) for h in heads] + [fmt(r.get(f"{cpt}_avg"))]
            ))
        lines.append("")
    for r in reports:
        if r.get("windows_without_agents"):
            lines.append(f"{r.get('predictor')}: {r['windows_without_agents']} windows had no agent boxes "
                         f"(no collision check on them).")
    return "\n".join(lines).rstrip() + "\n"


def control_markdown(rep: dict[str, Any]) -> str:
    steps = rep["step_seconds"]
    lines = [
        f"## Pose controllability ({rep['predictor']}, {rep.get('poses', '?')} poses, {rep['num_windows']} windows, "
        f"history {rep['history']}{_frames(rep)})",
        "",
        "Static-class agreement between each generated frame and the previous frame warped by the commanded "
        f"motion (static classes: {', '.join(rep['static_classes'])}).",
        "",
        _row(["Command", "static mIoU (%) mean", "static IoU (%) mean"] + [f"static mIoU {s:g} s" for s in steps]
             + ["traj L2 (m) last"]),
        _row(["---"] * (4 + len(steps))),
    ]
    for key, e in rep["commands"].items():
        l2 = e.get("traj_l2")
        lines.append(_row([key, fmt(e["static_miou_mean"]), fmt(e["static_iou_mean"])]
                          + [fmt(v) for v in e["static_miou"]] + [fmt(l2[-1] if l2 else None)]))
    return "\n".join(lines) + "\n"


def longterm_markdown(rep: dict[str, Any]) -> str:
    steps = rep["step_seconds"]
    lines = [
        f"## Long-term rollout ({rep['predictor']}, {rep.get('poses', '?')} poses, {rep['num_windows']} windows, "
        f"history {rep['history']}, "
        f"{rep['future']} frames in chunks of {rep['chunk']}{_frames(rep)})",
        "",
        _row(["Step (s)", "mIoU (%)", "mIoU-present (%)", "IoU (%)", "consecutive IoU (%)", "GT consecutive IoU (%)",
              "identical to previous", "GT identical"]),
        _row(["---"] * 8),
    ]
    for k, s in enumerate(steps):
        lines.append(_row([f"{s:g}", fmt(rep["miou"][k]), fmt(rep["miou_present"][k]), fmt(rep["iou"][k]),
                           fmt(rep["consecutive_iou"][k]), fmt(rep["gt_consecutive_iou"][k]),
                           fmt(rep["identical_fraction"][k], 3), fmt(rep["gt_identical_fraction"][k], 3)]))
    return "\n".join(lines) + "\n"
