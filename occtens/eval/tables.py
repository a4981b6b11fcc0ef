"""Markdown tables laid out like the papers' (OccWorld / OccTENS Table 1 and the planning table).

One row per method; a list of reports renders a comparison table. Every row says whether the
method was given the ground-truth future poses (column "Poses": predicted / ground-truth).
The ablation table (OccTENS's variants: rows by variant, forecast metrics and latency) joins
each variant's forecast report with its ``occtens bench latency --json`` figure.

The rows of the demo's HTML report (``forecast_rows`` ...) are built here too, as dicts of raw
values: :func:`rows_markdown` renders them as Markdown, ``occtens.viz.report.table_html`` (given
``cell=value_text``) as HTML, both through the one cell formatter :func:`value_text` and its number
formatter :func:`fmt`. The README's headline results
(:func:`headline_markdown`) are generated from the JSON reports of ``docs/results/headline/``
and written between the ``<!-- results:headline -->`` markers (:func:`replace_block`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

__all__ = ["forecast_markdown", "planning_markdown", "control_markdown", "longterm_markdown", "fmt", "cell",
           "compare_markdown", "difference_cell",
           "ABLATION_ROWS", "ablation_rows", "ablation_markdown",
           "method_label", "forecast_rows", "planning_rows", "control_rows", "per_class_rows", "recon_row",
           "rows_markdown",
           "HEADLINE_SETS", "HEADLINE_FORECAST", "HEADLINE_PLANNING", "HEADLINE_COMPARE", "HEADLINE_BLOCK",
           "HEADLINE_REAL", "real_recon_lines", "read_report", "headline_reports", "headline_markdown",
           "replace_block", "block_difference"]


def fmt(v: Any, digits: int | str = 2) -> str:
    """The one number formatter of every table (Markdown and the HTML report): ``digits`` decimals,
    or a format spec such as ``".3g"``; None and NaN read ``-``; a non-number is its text."""
    if v is None:
        return "-"
    try:
        f = float(v)
    except (TypeError, ValueError):
        return str(v)
    if f != f:  # nan
        return "-"
    return format(f, digits) if isinstance(digits, str) else f"{f:.{digits}f}"


def cell(rep: dict[str, Any], key: str, digits: int = 2, sep: str = ", ") -> str:
    """``rep[key]`` with its scene-bootstrap 95 % CI where the report has one: ``21.12 [19.80, 22.41]``
    (a percentile interval is not symmetric, so both ends are printed rather than a ``±``; ``sep``
    between them: ``"–"`` gives the compact ``21.1 [19.8–22.4]``)."""
    v = fmt(rep.get(key), digits)
    ci = (rep.get("ci") or {}).get(key)
    if v == "-" or not ci or ci[0] is None or ci[1] is None:
        return v
    return f"{v} [{fmt(ci[0], digits)}{sep}{fmt(ci[1], digits)}]"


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
    """Preset, dtype, threads, batch and device; on a CPU its model name and vector capability too (AVX2 or
    AVX512: bf16 is fast on one CPU and a fallback on another), where the JSON records them."""
    cpu = [lat[k] for k in ("cpu_model", "cpu_capability") if lat.get(k)] if lat.get("device") == "cpu" else []
    cap = f" ({', '.join(cpu)})" if cpu else ""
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
        f"B = {b.get('predictor')} ({b.get('poses')} poses, {b['file']})"
        + (f"; mIoU over {', '.join(cmp['classes'])} only" if cmp.get("classes") else ""),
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


# ---------------------------------------------------------------------------------------------
# rows of raw values (the demo's HTML report; rows_markdown renders them as Markdown)

MAX_ITEMS = 8  # a list cell longer than this shows its first items and how many there are


def value_text(v: Any, digits: int | str = 2, none: str = "-") -> tuple[str, bool]:
    """A row cell's text and whether it is a number (right-aligned in HTML): numbers through
    :func:`fmt`, lists as ``a, b, c`` (long ones cut to their first items and a count), dicts as
    ``key: value; ...`` (never a raw JSON dump), booleans as yes / no, None as ``none``."""
    if hasattr(v, "tolist") and not isinstance(v, (int, float)):  # a numpy array or scalar
        v = v.tolist()
    if v is None:
        return none, False
    if isinstance(v, bool):
        return ("yes" if v else "no"), False
    if isinstance(v, int):
        return str(v), True
    if isinstance(v, float):
        return fmt(v, digits), True
    if isinstance(v, (list, tuple)):
        items = [value_text(x, digits)[0] for x in v[:MAX_ITEMS]]
        more = f", ... ({len(v)} values)" if len(v) > MAX_ITEMS else ""
        return ", ".join(items) + more, False
    if isinstance(v, dict):
        return "; ".join(f"{k}: {value_text(x, digits)[0]}" for k, x in v.items()), False
    return str(v), False


def row_columns(rows: Sequence[dict[str, Any]]) -> list[str]:
    """The columns of a list of row dicts: their keys in first-seen order."""
    cols: list[str] = []
    for r in rows:
        if not isinstance(r, dict):
            raise ValueError(f"table rows must be dicts, got {type(r).__name__}")
        cols += [k for k in r if k not in cols]
    return cols


def rows_markdown(rows: Sequence[dict[str, Any]], columns: Sequence[str] | None = None,
                  digits: int | str = 2) -> str:
    """A list of row dicts -> a Markdown table (columns: the keys in first-seen order, or ``columns``)."""
    rows = list(rows)
    cols = row_columns(rows) if columns is None else list(columns)
    lines = [_row(cols), _row(["---"] * len(cols))]
    for r in rows:
        lines.append(_row([value_text(r.get(c), digits)[0].replace("|", "\\|").replace("\n", " ") for c in cols]))
    return "\n".join(lines) + "\n"


def method_label(rep: dict[str, Any]) -> str:
    """A report's method as the report tables name it; a method given the GT future poses says so."""
    name = str(rep.get("predictor", "?"))
    if name.startswith("tensformer:"):
        name = f"OccTENS world model ({name.split(':', 1)[1]})"
    return name + (" (GT poses)" if rep.get("poses") == "ground-truth" else "")


def _headline_cells(rep: dict[str, Any], metrics: Sequence[tuple[str, str]]) -> dict[str, Any]:
    """``{"LABEL H": rep["KEY_H"]}`` for each (KEY, LABEL) of ``metrics`` and each headline horizon H plus "avg"."""
    horizons = _heads(rep) + ["avg"]
    return {f"{label} {h}": rep.get(f"{key}_{h}") for key, label in metrics for h in horizons}


def forecast_rows(reports: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """The paper's Table 1 layout: mIoU and IoU (%) at each headline horizon and their average."""
    return [{"method": method_label(r), "poses": r.get("poses"),
             **_headline_cells(r, (("miou", "mIoU"), ("iou", "IoU")))} for r in reports]


def planning_rows(reports: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """L2 (m) and box-collision rate (%) at each headline horizon (the UniAD / OccWorld "at t" convention)."""
    return [{"method": method_label(r), **_headline_cells(r, (("l2_at", "L2 (m)"), ("collision_box", "collision (%)")))}
            for r in reports]


def _mean(values: Sequence[float]) -> float | None:
    return sum(values) / len(values) if values else None


def control_rows(reports: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Static-world agreement (mean static mIoU over the future steps, %) under each command."""
    rows = []
    for r in reports:
        row: dict[str, Any] = {"method": method_label(r)}
        for cmd, e in r.get("commands", {}).items():
            row[cmd] = e.get("static_miou_mean")
        row["trajectory L2 at 3 s (m)"] = _mean([float(e["traj_l2"][-1]) for e in r.get("commands", {}).values()
                                                 if e.get("traj_l2")])
        rows.append(row)
    return rows


def per_class_rows(reports: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per-class IoU (%), averaged over the headline horizons where the class occurs in the GT."""
    rows: list[dict[str, Any]] = []
    classes = list(reports[0].get("per_class_iou", {})) if reports else []
    for c in classes:
        row: dict[str, Any] = {"class": c}
        for r in reports:
            vals = r["per_class_iou"][c]
            present = r.get("class_present", {}).get(c, [True] * len(vals))
            got = [float(vals[k]) for k in r.get("headline_steps", {}).values() if present[k] and vals[k] is not None]
            row[method_label(r)] = _mean(got) if got else "absent"
        rows.append(row)
    return rows


def recon_row(rec: dict[str, Any]) -> dict[str, Any]:
    """One row of the tokenizer's reconstruction figures; codebook usage as short text per scale."""
    usage = rec.get("codebook_usage")
    cells: dict[str, Any] = {"frames": rec.get("num_frames"), "mIoU": rec.get("miou"),
                             "mIoU (present classes)": rec.get("miou_present"), "IoU": rec.get("iou")}
    if isinstance(usage, dict):
        if "usage" in usage:
            cells["codebook usage per scale (%)"] = [100.0 * float(u) for u in usage["usage"]]
        if "perplexity" in usage:
            cells["perplexity per scale"] = [round(float(p)) for p in usage["perplexity"]]
    elif usage is not None:
        cells["codebook usage"] = usage
    return cells


# ---------------------------------------------------------------------------------------------
# the README's headline results, generated from docs/results/headline/{default,unseen}/*.json

HEADLINE_BLOCK = "headline"  # README markers: <!-- results:headline --> ... <!-- /results:headline -->

# the evaluation sets, each a folder and its name in the table: default = the val split of `occtens synth`
# with its defaults; unseen = `occtens synth --unseen --val-scenes 12` (configs/unseen_worlds.yaml)
HEADLINE_SETS = ("default", "unseen")
# forecast_NAME.json -> (row label, poses label, the report's "poses", its "predictor": None = a world
# model, KEEP_EXACT = a world model with the exact-keep output (the shipped default), else that name)
# (poses: "own" = predicted by the model, "GT" = the ground truth given, "CV" = constant velocity)
KEEP_EXACT = "+keep-exact"  # the suffix of a world model's name with the exact-keep output
PAPER = "tensformer:paper"  # the paper-options-only model (scripts/measure_headline.py --paper RUN/paper)
SHIPPED = "**OccTENS** `weights/cpu`*"
PLAIN = "OccTENS `weights/cpu`, no exact keep"
PAPER_LABEL = "OccTENS, paper's options only†"
HEADLINE_FORECAST: dict[str, tuple[str, str, str, str | None]] = {
    "model-keep-exact": (SHIPPED, "own", "predicted", KEEP_EXACT),
    "model-gt-poses-keep-exact": (SHIPPED, "GT", "ground-truth", KEEP_EXACT),
    "model": (PLAIN, "own", "predicted", None),
    "model-gt-poses": (PLAIN, "GT", "ground-truth", None),
    "paper": (PAPER_LABEL, "own", "predicted", PAPER),
    "paper-gt-poses": (PAPER_LABEL, "GT", "ground-truth", PAPER + "+gt-poses"),
    "tokenized-ego-warp-cv": ("ego-warp-cv, tokenized", "CV", "predicted", "tokenized:ego-warp-cv"),
    "tokenized-ego-warp-gt": ("ego-warp-gt, tokenized", "GT", "ground-truth", "tokenized:ego-warp-gt"),
    "copy-last": ("copy-last", "none", "predicted", "copy-last"),
    "ego-warp-cv": ("ego-warp-cv", "CV", "predicted", "ego-warp-cv"),
    "ego-warp-gt": ("ego-warp-gt", "GT", "ground-truth", "ego-warp-gt"),
}
# planning_NAME.json -> (row label, the report's "poses", its "predictor"; None: a world model)
HEADLINE_PLANNING: dict[str, tuple[str, str, str | None]] = {
    "model": ("**OccTENS** `weights/cpu`", "predicted", None),
    "paper": (PAPER_LABEL, "predicted", PAPER),
    "cv-planner": ("cv-planner", "predicted", "cv-planner"),
}
COMPACT = "–"  # between a headline cell's interval ends: 21.1 [19.8–22.4]
# the paired differences under the tables: (file, A's forecast row, B's forecast row)
HEADLINE_COMPARE = (("compare_model-keep-exact_vs_ego-warp-cv.json", "model-keep-exact", "ego-warp-cv"),
                    ("compare_model_vs_ego-warp-cv.json", "model", "ego-warp-cv"),
                    ("compare_paper_vs_ego-warp-cv.json", "paper", "ego-warp-cv"),
                    ("compare_model_vs_paper.json", "model", "paper"),
                    ("compare_model-keep-exact_vs_model.json", "model-keep-exact", "model"))
# the shipped tokenizer's reconstruction of the two real Occ3D-nuScenes fixture frames (`occtens eval
# recon --checkpoint weights/cpu/tokenizer --data REAL.json`, REAL.json from scripts/real_fixture_index.py)
HEADLINE_REAL = "real/recon.json"
_RECON_KEYS = ("miou_present", "iou", "per_class_iou", "classes_present", "num_frames", "camera_mask", "checkpoint")
_PROTOCOL = ("protocol", "history", "future", "num_windows", "headline_steps", "frame_seconds", "keyframe_stride",
             "camera_mask", "split")


# every baseline's name (occtens.eval.baselines.BASELINE_NAMES, without importing torch for a table)
BASELINE_PREDICTORS = frozenset({"copy-last", "ego-warp-gt", "ego-warp-cv", "cv-planner", "gt-traj"})


def _is_world_model(name: Any, keep_exact: bool | None = None) -> bool:
    """A world model's name (not a baseline's); with ``keep_exact`` True / False also whether it
    carries the exact-keep output."""
    name = str(name)
    world = name not in BASELINE_PREDICTORS and not name.startswith("tokenized:")
    return world and (keep_exact is None or name.endswith(KEEP_EXACT) == keep_exact)


def _row_expects(spec: str | None) -> str:
    """What a row's predictor spec (HEADLINE_FORECAST's fourth field) accepts, in words."""
    if spec in (None, KEEP_EXACT):
        return "the shipped world model " + ("with" if spec == KEEP_EXACT else "without") + " the exact-keep output"
    return repr(spec)


def _row_accepts(spec: str | None, got: Any) -> bool:
    """Whether a report of predictor ``got`` belongs in a row of predictor spec ``spec``: the
    shipped model's rows take any world model but the paper-options one (with or without the
    exact-keep output), every other row its own name only."""
    if spec in (None, KEEP_EXACT):
        return _is_world_model(got, spec == KEEP_EXACT) and not str(got).startswith(PAPER)
    return got == spec


def _check_row(path: str, rep: dict[str, Any], kind: str, poses: str, predictor: str | None) -> None:
    """Refused, naming the file: a report of the wrong kind, poses or predictor for its row (so a
    mislabelled file cannot land in the wrong row)."""
    key = "l2_at" if kind == "planning" else "miou"
    if key not in rep:
        raise ValueError(f"{path}: not a {kind} report (no {key!r})")
    if rep.get("poses") != poses:
        raise ValueError(f"{path}: a report with {rep.get('poses')!r} poses, its row expects {poses!r}")
    got = rep.get("predictor")
    if not _row_accepts(predictor, got):
        raise ValueError(f"{path}: predictor {got!r}, its row expects {_row_expects(predictor)}")


def _check_protocol(reps: dict[str, dict[str, Any]], where: str) -> None:
    """The reports of one table part share their windows and how they are scored."""
    seen: tuple[str, dict[str, Any]] | None = None
    for name, rep in reps.items():
        if seen is None:
            seen = (name, rep)
            continue
        diff = [k for k in _PROTOCOL if rep.get(k) != seen[1].get(k)]
        if diff:
            k = diff[0]
            raise ValueError(f"{where}: {name} and {seen[0]} differ in {', '.join(diff)} "
                             f"({k}: {rep.get(k)!r} vs {seen[1].get(k)!r}): not one table")


def read_report(path: str | Path) -> dict[str, Any]:
    """A JSON report of the tables' folders (a JSON object), refused naming the file when it is not one."""
    from occtens.io import read_json

    rep = read_json(path, "JSON report", ValueError)
    if not isinstance(rep, dict):
        raise ValueError(f"{path}: not a report (a JSON object)")
    return rep


def headline_reports(folder: str | Path) -> dict[str, Any]:
    """Every headline report under ``folder`` (``SET/forecast_NAME.json``, ``SET/planning_NAME.json``,
    ``SET/compare_model_vs_ego-warp-cv.json`` for each set of :data:`HEADLINE_SETS`, and
    :data:`HEADLINE_REAL` as ``"real"``, None when absent), checked, and the files that are not there
    (``"missing"``, relative to ``folder``): their rows or cells are left out. Refused: no forecast
    report at all, a report in the wrong row, reports of one set and kind that differ in protocol or
    windows, a comparison of other predictors or windows, a real-frame entry that is not an every-voxel
    recon report."""
    folder = Path(folder)
    out: dict[str, Any] = {"forecast": {}, "planning": {}, "compare": {}, "real": None, "missing": []}

    def read(rel: str) -> dict[str, Any] | None:
        path = folder / rel
        if not path.is_file():
            out["missing"].append(rel)
            return None
        return read_report(path)

    for s in HEADLINE_SETS:
        fc, pl = {}, {}
        for name, (_, _, poses, predictor) in HEADLINE_FORECAST.items():
            rel = f"{s}/forecast_{name}.json"
            if (rep := read(rel)) is not None:
                _check_row(str(folder / rel), rep, "forecast", poses, predictor)
                fc[name] = rep
        for name, (_, poses, predictor) in HEADLINE_PLANNING.items():
            rel = f"{s}/planning_{name}.json"
            if (rep := read(rel)) is not None:
                _check_row(str(folder / rel), rep, "planning", poses, predictor)
                pl[name] = rep
        _check_protocol(fc, f"{folder / s} forecast reports")
        _check_protocol(pl, f"{folder / s} planning reports")
        for file, a, b in HEADLINE_COMPARE:
            rel = f"{s}/{file}"
            if (cmp := read(rel)) is None:
                continue
            _check_compare(str(folder / rel), cmp, a, b, fc.get(a) or fc.get(b))
            out["compare"].setdefault(file, {})[s] = cmp
        if fc:
            out["forecast"][s] = fc
        if pl:
            out["planning"][s] = pl
    if (rec := read(HEADLINE_REAL)) is not None:
        _check_real_recon(str(folder / HEADLINE_REAL), rec)
        out["real"] = rec
    if not out["forecast"]:
        raise ValueError(f"{folder}: no forecast report (expected SET/forecast_NAME.json, SET one of "
                         f"{', '.join(HEADLINE_SETS)}, NAME one of {', '.join(HEADLINE_FORECAST)})")
    heads = {tuple(_heads(r)) for part in ("forecast", "planning") for reps in out[part].values()
             for r in reps.values()}
    if len(heads) != 1:
        raise ValueError(f"{folder}: the reports have different headline steps ({sorted(heads)}): not one table")
    return out


def _check_real_recon(where: str, rec: dict[str, Any]) -> None:
    """Refuse, naming the file, a real-frame entry that is not an ``occtens eval recon`` report of
    every voxel (the camera-masked figures are docs/datasets.md's, not the README's)."""
    lacking = [k for k in _RECON_KEYS if k not in rec]
    if lacking:
        raise ValueError(f"{where}: not an `occtens eval recon` report (no {', '.join(map(repr, lacking))})")
    if rec["camera_mask"]:
        raise ValueError(f"{where}: a --camera-mask report; the README's real-frame line scores every voxel")
    unknown = [c for c in rec["classes_present"] if c not in rec["per_class_iou"]]
    if unknown:
        raise ValueError(f"{where}: classes present without a per-class IoU: {', '.join(unknown)}")


def real_recon_lines(rec: dict[str, Any]) -> list[str]:
    """The headline block's real-frame line: the tokenizer's reconstruction of the real fixture
    frames, its present-class mIoU and IoU and the IoU of each class present, in class order (a
    sentence, not a table: 13 columns would not fit the README)."""
    per_class = ", ".join(f"{c.replace('_', ' ')} {fmt(rec['per_class_iou'][c], 1)}" for c in rec["classes_present"])
    n = rec["num_frames"]
    return ["", f"Tokenizer (`{rec['checkpoint']}`, trained on synthetic frames only) on {n} real Occ3D-nuScenes "
                f"frame{'s' if n != 1 else ''}: mIoU {fmt(rec['miou_present'], 1)} over the "
                f"{len(rec['classes_present'])} classes present, IoU {fmt(rec['iou'], 1)}; per class: "
                f"{per_class}."]


def _check_compare(where: str, cmp: dict[str, Any], a: str, b: str, ref: dict[str, Any] | None) -> None:
    """Refuse a headline comparison (``occtens eval compare --out``) that is not of forecast row
    ``a`` (the world model) against row ``b`` on the windows of its set's forecast report ``ref``."""
    if "figures" not in cmp or cmp.get("kind", "forecast") != "forecast":
        raise ValueError(f"{where}: not a forecast comparison (`occtens eval compare --out`)")
    spec_a, spec_b = HEADLINE_FORECAST[a][3], HEADLINE_FORECAST[b][3]
    if not (_row_accepts(spec_a, cmp["a"].get("predictor")) and _row_accepts(spec_b, cmp["b"].get("predictor"))):
        raise ValueError(f"{where}: compares {cmp['a'].get('predictor')!r} with {cmp['b'].get('predictor')!r}, "
                         f"expected {_row_expects(spec_a)} with {_row_expects(spec_b)}")
    if cmp["a"].get("poses") != HEADLINE_FORECAST[a][2]:
        raise ValueError(f"{where}: A has {cmp['a'].get('poses')!r} poses, expected {HEADLINE_FORECAST[a][2]!r}")
    if ref is not None and (cmp.get("num_windows"), cmp.get("protocol")) != (ref.get("num_windows"),
                                                                            ref.get("protocol")):
        raise ValueError(f"{where}: {cmp.get('num_windows')} {cmp.get('protocol')} windows, the set's "
                         f"forecast reports {ref.get('num_windows')} {ref.get('protocol')}: other windows")


def _scenes(rep: dict[str, Any]) -> Any:
    return (rep.get("ci") or {}).get("scenes") or len((rep.get("per_scene") or {}).get("scenes", ())) or "?"


def _signed(v: Any, digits: int) -> str:
    """A difference with its sign: ``+0.5``, ``-1.2``, and ``0.0`` for what rounds to zero."""
    text = fmt(v, digits)
    if text == "-":
        return text
    if float(text) == 0:
        return text.lstrip("-")
    return "+" + text if float(text) > 0 else text


def headline_markdown(reps: dict[str, Any], iou: bool = False) -> str:
    """The README's headline block from :func:`headline_reports`: one line per evaluation set, the
    forecasting table (rows: :data:`HEADLINE_FORECAST` with a report in some set; columns: mIoU and
    with ``iou`` IoU, at each headline step per set; the README's block has mIoU only, to stay
    short), the planning table, and the paired differences of
    :data:`HEADLINE_COMPARE` with whether their 95 % CIs exclude zero (:func:`_compare_lines`), and
    the tokenizer on the real fixture frames (:data:`HEADLINE_REAL`, :func:`real_recon_lines`)."""
    fc_sets, pl_sets = reps["forecast"], reps["planning"]
    first = next(iter(next(iter(fc_sets.values())).values()))
    heads = _heads(first)
    sets = "; ".join(f"{s}: {next(iter(fc.values()))['num_windows']} windows in "
                     f"{_scenes(next(iter(fc.values())))} scenes" for s, fc in fc_sets.items())
    frames = f" at {first['frame_seconds']:g} s" if first.get("frame_seconds") is not None else ""
    metrics = (("miou", "mIoU"), ("iou", "IoU")) if iou else (("miou", "mIoU"),)
    lines = [f"Forecasting, {' / '.join(t for _, t in metrics)} (%), {first['protocol']} protocol, "
             f"{first['history']} history + "
             f"{first['future']} future frames{frames} ({sets}):", ""]
    fc_rows = []
    for name, (label, poses, _, _) in HEADLINE_FORECAST.items():
        if not any(name in fc for fc in fc_sets.values()):
            continue
        row = {"predictor": label, "poses": poses}
        for s, fc in fc_sets.items():
            r = fc.get(name, {})
            for metric, title in metrics:
                for h in heads:
                    row[f"{s} {title} {h}"] = cell(r, f"{metric}_{h}", 1, COMPACT)
        fc_rows.append(row)
    lines.append(rows_markdown(fc_rows).rstrip("\n"))
    cis = [r["ci"] for part in (fc_sets, pl_sets) for reps_ in part.values() for r in reps_.values() if r.get("ci")]
    if cis:
        draws = sorted({(c.get("resamples"), c.get("seed"), c.get("level")) for c in cis}, key=str)
        how = "; ".join(f"{n} resamples, seed {seed}" for n, seed, _ in draws)
        level = ", ".join(f"{100 * lv:g} %" for lv in sorted({d[2] for d in draws if d[2] is not None})) or "95 %"
        lines += ["", f"`x [lo{COMPACT}hi]`: the figure and its {level} scene-bootstrap interval ({how})."]
    if any(HEADLINE_FORECAST[r][3] == KEEP_EXACT for fc in fc_sets.values() for r in fc):
        lines += ["", "`*` exact keep (`world.ego_priors.keep_exact`, not in the paper; the shipped default, "
                      "`--no-keep-exact` turns it off): the last history frame, exactly re-rendered from each "
                      "generated pose, wherever the decoded frame equals the decoded warp prior."]
    if any(HEADLINE_FORECAST[r][3] in (PAPER, PAPER + "+gt-poses") for fc in fc_sets.values() for r in fc):
        lines += ["", "`†` the paper's TENSFormer alone: `weights/cpu`'s sizes, tokenizer, data and steps with "
                      "every option not in the paper off (`world.ego_priors` null)."]
    if pl_sets:
        lines += ["", "Planning, L2 (m) at t:", ""]
        pl_rows = []
        for name, (label, _, _) in HEADLINE_PLANNING.items():
            if not any(name in pl for pl in pl_sets.values()):
                continue
            row = {"planner": label}
            for s, pl in pl_sets.items():
                for h in heads:
                    row[f"{s} L2 {h}"] = cell(pl.get(name, {}), f"l2_at_{h}", 2, COMPACT)
            pl_rows.append(row)
        lines.append(rows_markdown(pl_rows).rstrip("\n"))
    lines += _compare_lines(reps["compare"], heads)
    if reps.get("real") is not None:
        lines += real_recon_lines(reps["real"])
    return "\n".join(lines) + "\n"


def difference_cell(fig: dict[str, Any] | None, digits: int = 1) -> str:
    """One figure of an ``occtens eval compare`` report as a table cell: ``+1.2 [+0.3, +2.0]``, the
    difference in bold where its CI excludes zero; ``-`` when there is none. A bold cell whose CI
    bound would round to zero (``[-0.8, 0.0]`` for ``[-0.82, -0.02]``) gets more digits, so that
    the printed interval excludes zero as its verdict says."""
    if fig is None:
        return "-"
    resolved = fig.get("verdict") in ("A above B", "A below B")
    lo, hi = fig["ci"]
    if resolved:
        while digits < 3 and 0.0 in (float(fmt(lo, digits)), float(fmt(hi, digits))):
            digits += 1
    d = _signed(fig["diff"], digits)
    if resolved:
        d = f"**{d}**"
    return f"{d} [{_signed(lo, digits)}, {_signed(hi, digits)}]"


def _compare_lines(compares: dict[str, dict[str, Any]], heads: list[str]) -> list[str]:
    """The paired differences of :data:`HEADLINE_COMPARE` that have reports, as one table: a row per
    comparison, a column per set and headline step, each cell ``diff [lo, hi]``, the difference in
    bold where its 95 % CI excludes zero."""
    sets = [s for s in HEADLINE_SETS if any(s in c for c in compares.values())]
    rows = []
    for file, a, b in HEADLINE_COMPARE:
        if file not in compares:
            continue
        row = {"A - B": f"{a} - {b}"}
        for s in sets:
            figs = (compares[file].get(s) or {}).get("figures", {})
            for h in heads:
                row[f"{s} {h}"] = difference_cell(figs.get(f"miou_{h}"))
        rows.append(row)
    if not rows:
        return []
    return ["", "Paired differences A - B, mIoU (bold: the 95 % CI excludes zero):", "",
            rows_markdown(rows).rstrip("\n")]


def _markers(name: str) -> tuple[str, str]:
    return f"<!-- results:{name} -->", f"<!-- /results:{name} -->"


def _block_span(text: str, name: str, where: str) -> tuple[int, int]:
    """(start, end) character offsets of the block's body: after its opening marker's line, up to its closing marker."""
    start, end = _markers(name)
    if text.count(start) != 1 or text.count(end) != 1:
        raise ValueError(f"{where}: expected one {start} and one {end} line (found {text.count(start)} and "
                         f"{text.count(end)})")
    i, j = text.index(start), text.index(end)
    if j < i:
        raise ValueError(f"{where}: {end} comes before {start}")
    body = text.index("\n", i) + 1 if "\n" in text[i:j] else i + len(start)
    return body, j


def replace_block(text: str, name: str, body: str, where: str = "the file") -> str:
    """``text`` with the lines between ``<!-- results:NAME -->`` and ``<!-- /results:NAME -->`` replaced by ``body``."""
    i, j = _block_span(text, name, where)
    prefix = text[:i] if text[:i].endswith("\n") else text[:i] + "\n"
    return prefix + body.rstrip("\n") + "\n" + text[j:]


def block_difference(text: str, name: str, body: str, where: str = "the file") -> tuple[int, str, str] | None:
    """None when the block holds ``body``; else (line number in ``text``, that line, the line ``body``
    gives there) of the first differing line (an empty string past either's end)."""
    if replace_block(text, name, body, where) == text:
        return None
    i, j = _block_span(text, name, where)
    have, want = text[i:j].rstrip("\n").split("\n"), body.rstrip("\n").split("\n")
    first = text.count("\n", 0, i) + 1
    for k in range(max(len(have), len(want))):
        a = have[k] if k < len(have) else ""
        b = want[k] if k < len(want) else ""
        if a != b or k >= len(have) or k >= len(want):
            return first + k, a, b
    return first, "", ""  # unreachable: the texts differ, so some line does
