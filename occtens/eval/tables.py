"""Markdown tables laid out like the papers' (OccWorld / OccTENS Table 1 and the planning table).

One row per method; a list of reports renders a comparison table. Every row says whether the
method was given the ground-truth future poses (column "Poses": predicted / ground-truth).
The ablation table (OccTENS's variants: rows by variant, forecast metrics and latency) joins
each variant's forecast report with its ``occtens bench latency --json`` figure.
"""

from __future__ import annotations

from typing import Any, Sequence

__all__ = ["forecast_markdown", "planning_markdown", "control_markdown", "longterm_markdown", "fmt", "cell",
           "compare_markdown",
           "ABLATION_ROWS", "ablation_rows", "ablation_markdown"]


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


def cell(rep: dict[str, Any], key: str, digits: int = 2) -> str:
    """``rep[key]`` with its scene-bootstrap 95 % CI where the report has one: ``21.12 [19.80, 22.41]``
    (a percentile interval is not symmetric, so both ends are printed rather than a ``±``)."""
    v = fmt(rep.get(key), digits)
    ci = (rep.get("ci") or {}).get(key)
    if v == "-" or not ci or ci[0] is None or ci[1] is None:
        return v
    return f"{v} [{fmt(ci[0], digits)}, {fmt(ci[1], digits)}]"


def _ci_note(reports: Sequence[dict[str, Any]]) -> list[str]:
    """The line that says what the bracketed intervals are (none when no report has a CI)."""
    cis = [r["ci"] for r in reports if r.get("ci")]
    if not cis:
        return []
    draws = sorted({(c.get("resamples"), c.get("seed"), c.get("scenes")) for c in cis})
    how = "; ".join(f"{n} resamples of {s} scenes, seed {seed}" for n, seed, s in draws)
    return ["", f"[lo, hi]: 95 % confidence interval, scenes resampled with replacement ({how})."]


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
    """The first two cells of a method's row: its name (``NAME -F`` when its history was predicted
    occupancy, the papers' naming) and the kind of poses it was given."""
    name = str(rep.get("predictor", "?")) + (" -F" if rep.get("input_data") else "")
    return [name, str(rep.get("poses", "?"))]


def _input_text(rep: dict[str, Any]) -> str:
    """``input: ground truth`` or ``input: predicted occupancy (PRED), N history frames matched``."""
    out = f"input: {rep['input']}"
    if rep.get("input_frames_matched") is not None:
        out += f", {rep['input_frames_matched']} history frames matched"
    return out


def _input_note(reports: Sequence[dict[str, Any]]) -> list[str]:
    """Where each row's history frames came from (nothing for reports written before the key)."""
    with_key = [r for r in reports if r.get("input")]
    if not with_key:
        return []
    if len(reports) == 1:
        return ["", _input_text(reports[0]) + "."]
    return [""] + [f"- {_method(r)[0]} ({r.get('poses', '?')} poses): {_input_text(r)}" for r in with_key]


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
        lines.append(_row(_method(r) + [cell(r, f"miou_{h}") for h in heads]
                          + [cell(r, "miou_avg")] + [cell(r, f"iou_{h}") for h in heads] + [cell(r, "iou_avg")]))
    lines += _ci_note(reports)
    lines += _input_note(reports)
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
                + [cell(r, f"{l2key}_{h}") for h in heads] + [cell(r, f"{l2key}_avg")]
                + [cell(r, f"{cbox}_{h}") for h in heads] + [cell(r, f"{cbox}_avg")]
                + [cell(r, f"{cpt}_{h}") for h in heads] + [cell(r, f"{cpt}_avg")]
            ))
        if l2key == "l2_at":
            lines += _ci_note(reports)
            lines += _input_note(reports)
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
        *_input_note([rep]),
        "",
        "Static-class agreement between each generated frame and the previous frame warped by the commanded "
        f"motion (static classes: {', '.join(rep['static_classes'])}); \"wrong command\": the same frames against "
        "the warp by every other command (an obedient generator scores far lower there).",
        "",
        _row(["Command", "static mIoU (%) mean", "wrong command: static mIoU (%) mean", "static IoU (%) mean"]
             + [f"static mIoU {s:g} s" for s in steps] + ["traj L2 (m) last"]),
        _row(["---"] * (5 + len(steps))),
    ]
    for key, e in rep["commands"].items():
        l2 = e.get("traj_l2")
        lines.append(_row([key, fmt(e["static_miou_mean"]), fmt(e.get("static_miou_wrong_mean")),
                           fmt(e["static_iou_mean"])]
                          + [fmt(v) for v in e["static_miou"]] + [fmt(l2[-1] if l2 else None)]))
    return "\n".join(lines) + "\n"


def longterm_markdown(rep: dict[str, Any]) -> str:
    steps = rep["step_seconds"]
    lines = [
        f"## Long-term rollout ({rep['predictor']}, {rep.get('poses', '?')} poses, {rep['num_windows']} windows, "
        f"history {rep['history']}, "
        f"{rep['future']} frames in chunks of {rep['chunk']}{_frames(rep)})",
        *_input_note([rep]),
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


# row key -> (label, the latency JSON's "variant", the preset suffix its "preset" must end with or None)
ABLATION_ROWS: dict[str, tuple[str, str, str | None]] = {
    "tens": ("TENS (temporal next-scale)", "tens", None),
    "ntp": ("NTP (next-token)", "ntp", None),
    "nondecomposed": ("Non-decomposed", "nondecomposed", None),
    "no-pose": ("No pose aggregation", "tens+no-pose", None),
    **{f"scales{n}": (f"{n} scales", "tens", f"scales{n}") for n in (2, 4, 6, 8)},
}


def _is_latency(rep: dict[str, Any]) -> bool:
    return "total_s" in rep and "variant" in rep


def ablation_rows(entries: Sequence[tuple[str, str, dict[str, Any]]]) -> dict[str, dict[str, dict[str, Any]]]:
    """(row key, file name, report) triples -> {row: {"forecast": rep, "latency": rep}} in the paper's row order.

    A report with ``total_s`` is a latency figure (``occtens bench latency --json``), one with
    ``miou`` a forecast report. Refused, naming the file: an unknown row, a second report of a
    kind for one row, a report of neither kind, and a latency figure of another variant or preset
    than its row (so a mislabelled file cannot land in the wrong row), and forecast reports that
    differ in protocol / history / future / windows.
    """
    rows: dict[str, dict[str, dict[str, Any]]] = {}
    for key, name, rep in entries:
        if key not in ABLATION_ROWS:
            raise ValueError(f"{name}: unknown ablation row {key!r} (rows: {', '.join(ABLATION_ROWS)})")
        kind = "latency" if _is_latency(rep) else "forecast" if "miou" in rep else None
        if kind is None:
            raise ValueError(f"{name}: neither a forecast report (miou) nor a latency JSON (total_s, variant)")
        if kind in rows.setdefault(key, {}):
            raise ValueError(f"{name}: a second {kind} report for row {key!r}")
        if kind == "latency":
            _, variant, suffix = ABLATION_ROWS[key]
            if rep["variant"] != variant or (suffix and not str(rep.get("preset", "")).endswith(suffix)):
                raise ValueError(f"{name}: latency of variant {rep['variant']!r} at preset {rep.get('preset')!r} "
                                 f"given for row {key!r} (expects variant {variant!r}"
                                 + (f", preset *{suffix})" if suffix else ")"))
        rows[key][kind] = rep
    forecasts = [r["forecast"] for r in rows.values() if "forecast" in r]
    if len({(r.get("protocol"), r.get("history"), r.get("future"), r.get("num_windows")) for r in forecasts}) > 1:
        raise ValueError("forecast reports differ in protocol / history / future / number of windows: not one table")
    return {k: rows[k] for k in ABLATION_ROWS if k in rows}


def _latency_setting(lat: dict[str, Any]) -> str:
    """Preset, dtype, threads, batch and device; on a CPU its vector capability too (AVX2 or AVX512: bf16 is
    fast on one CPU and a fallback on another), where the JSON records it."""
    cap = f" ({lat['cpu_capability']})" if lat.get("cpu_capability") and lat.get("device") == "cpu" else ""
    return (f"{lat.get('preset', '?')} {lat.get('dtype', '?')}, {lat.get('threads', '?')} threads, "
            f"batch {lat.get('batch', 1)}, {lat.get('device', '?')}{cap}")


def ablation_markdown(rows: dict[str, dict[str, dict[str, Any]]]) -> str:
    """The paper's ablation layout from :func:`ablation_rows`: mIoU / IoU at each headline step and
    their averages, then the 6-frame forecast latency (median total seconds) and its setting; a
    variant with a latency figure but no forecast report reads "not trained"."""
    forecasts = [r["forecast"] for r in rows.values() if "forecast" in r]
    heads = _heads(forecasts[0]) if forecasts else ["1s", "2s", "3s"]
    if forecasts:
        f0 = forecasts[0]
        title = (f"## Ablations ({f0['protocol']} protocol, history {f0['history']}, future {f0['future']}, "
                 f"{f0['num_windows']} windows)")
    else:
        title = "## Ablations (latency only: no variant trained)"
    n_metrics = 2 * (len(heads) + 1)
    lines = [
        title,
        "",
        _row(["Method"] + [f"mIoU (%) {h}" for h in heads] + ["mIoU Avg."] + [f"IoU (%) {h}" for h in heads]
             + ["IoU Avg.", "Latency (s)", "Latency setting"]),
        _row(["---"] * (3 + n_metrics)),
    ]
    for key, r in rows.items():
        fc, lat = r.get("forecast"), r.get("latency")
        if fc is None:
            metrics = ["not trained"] + ["-"] * (n_metrics - 1)
        else:
            metrics = ([fmt(fc.get(f"miou_{h}")) for h in heads] + [fmt(fc.get("miou_avg"))]
                       + [fmt(fc.get(f"iou_{h}")) for h in heads] + [fmt(fc.get("iou_avg"))])
        latency = [fmt(lat["total_s"], 3), _latency_setting(lat)] if lat else ["-", "-"]
        lines.append(_row([ABLATION_ROWS[key][0]] + metrics + latency))
    return "\n".join(lines) + "\n"


def compare_markdown(cmp: dict[str, Any]) -> str:
    """The table of ``occtens eval compare``: per figure and headline step A, B, A - B with its paired
    95 % CI, and "A above B" / "A below B" only where the CI excludes zero."""
    a, b = cmp["a"], cmp["b"]
    lines = [
        f"## Paired difference A - B ({cmp.get('protocol')} protocol, history {cmp.get('history')}, future "
        f"{cmp.get('future')}, {cmp.get('num_windows')} windows in {cmp['scenes']} scenes)",
        "",
        f"A = {a.get('predictor')} ({a.get('poses')} poses, {a['file']}); "
        f"B = {b.get('predictor')} ({b.get('poses')} poses, {b['file']})",
        "",
        _row(["Figure", "A", "B", "A - B", "95 % CI of A - B", "Verdict"]),
        _row(["---"] * 6),
    ]
    for key, f in cmp["figures"].items():
        lo, hi = f["ci"]
        lines.append(_row([key, fmt(f["a"]), fmt(f["b"]), fmt(f["diff"]), f"[{fmt(lo)}, {fmt(hi)}]", f["verdict"]]))
    lines += ["", f"{cmp['resamples']} paired resamples of the {cmp['scenes']} scenes (seed {cmp['seed']}): both "
                  "reports recomputed on the same draws. For L2 and collisions, above = worse."]
    return "\n".join(lines) + "\n"
