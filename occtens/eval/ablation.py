"""The ablation table at one budget, from the folder ``scripts/ablation.py`` fills.

Layout of the folder (``OUT``)::

    budget.json                          the one budget of every row (steps, preset, overrides, data, val sets)
    NAME/forecast_ROW.json               each val set NAME's forecast report of each row (+ .md)
    NAME/planning_ROW.json               its planning report (not for the no-pose row: it forecasts only)
    NAME/compare_ROW_vs_tens.json        the paired difference ROW - TENS (``occtens eval compare``)
    NAME/compare_planning_ROW_vs_tens.json
    latency/ROW.json                     ``occtens bench latency --json`` at the row's sizes, all in one pass
    NAME/forecast_shipped.json           optional: the shipped model (its own, larger budget) on the same windows,
    NAME/planning_shipped.json             a separate line below the rows (``scripts/ablation.py --shipped``),
    NAME/compare_shipped_vs_tens.json      with its paired difference against TENS
    NAME/forecast_LINE.json              optional: the baselines on the same windows (``--baselines``), LINE one of
    NAME/planning_cv.json                  :data:`BASELINE_LINES` (copy-last; cv: ego-warp-cv and cv-planner), with
    NAME/compare_LINE_vs_tens.json         their paired differences against TENS

:func:`ablation_reports` reads and checks it (a report in the wrong row, reports of one set that
differ in protocol or windows, a latency figure of another variant or scale count are refused,
naming the file); :func:`ablation_markdown_folder` lays it out as the paper's ablation table, per
val set mIoU with its 95 % scene-bootstrap CI, IoU, planning L2 and the latency, then the paired
differences against TENS, bold where the CI excludes zero. ``occtens eval table --ablation OUT``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from occtens.eval.tables import ABLATION_ROWS, COMPACT, _check_protocol, _heads, _latency_setting, cell, \
    difference_cell, fmt, read_report, rows_markdown

__all__ = ["ABLATION_BLOCK", "BASELINE_LINES", "ROW_SCALES", "SHIPPED", "ablation_markdown_folder", "ablation_reports",
           "line_tasks"]

# the folder's row names -> the scale count of their tokenizer; "tens" is the 6-scale row (ABLATION_ROWS' labels)
ROW_SCALES = {"tens": 6, "ntp": 6, "nondecomposed": 6, "no-pose": 6, "scales2": 2, "scales4": 4, "scales8": 8}
BUDGET_FILE = "budget.json"
# the optional line of a model trained elsewhere at its own budget (the shipped one), measured on the same windows
SHIPPED = "shipped"
ABLATION_BLOCK = "ablation"  # docs markers: <!-- results:ablation --> ... <!-- /results:ablation -->
# the optional baseline lines, measured on the same windows (scripts/ablation.py --baselines): the line's file name ->
# {task: the baseline predictor (occtens.eval.baselines) whose report it is}. "cv" is constant-velocity physics:
# the last frame warped along the constant-velocity ego motion, and that same trajectory as the plan
BASELINE_LINES: dict[str, dict[str, str]] = {"copy-last": {"forecast": "copy-last"},
                                             "cv": {"forecast": "ego-warp-cv", "planning": "cv-planner"}}
# the lines below the rows, in the table's order: each is optional, and where it is there, a missing file is a gap
EXTRA_LINES = (SHIPPED, *BASELINE_LINES)
BASELINE_LABELS = {"copy-last": "copy-last (baseline: the last frame held)",
                   "cv": "ego-warp-cv / cv-planner (baseline: constant velocity)"}


def line_tasks(row: str) -> tuple[str, ...]:
    """The reports a row or line has: the no-pose row forecasts only (no pose token to plan with), a baseline line
    has its :data:`BASELINE_LINES` tasks, every other row both."""
    if row in BASELINE_LINES:
        return tuple(BASELINE_LINES[row])
    return ("forecast",) if row == "no-pose" else ("forecast", "planning")


def _check_latency(path: Path, row: str, lat: dict[str, Any], scale_lists: dict[str, Any]) -> None:
    if "total_s" not in lat or "variant" not in lat:
        raise ValueError(f"{path}: not a latency figure (`occtens bench latency --json`: total_s, variant)")
    variant = ABLATION_ROWS[row][1]
    want = scale_lists.get(str(ROW_SCALES[row]))
    if lat["variant"] != variant or (want is not None and lat.get("scales") != want):
        raise ValueError(f"{path}: latency of variant {lat['variant']!r} with scales {lat.get('scales')} given for row "
                         f"{row!r} (expects variant {variant!r}, scales {want})")


def ablation_reports(folder: str | Path) -> dict[str, Any]:
    """``{"budget", "sets": {NAME: {"forecast", "planning", "compare", "compare_planning": {ROW: rep}}},
    "latency": {ROW: rep}, "missing": [...]}`` from ``folder`` (module docstring), checked. The sets
    are the budget's val sets in its order; a row without a file is left out of that part (named in
    ``"missing"``). Refused: no budget.json, no forecast report at all, a report whose ``row`` is not
    its file's, reports of one set that differ in protocol or windows, a comparison of other windows."""
    folder = Path(folder)
    if not (folder / BUDGET_FILE).is_file():
        raise ValueError(f"{folder}: no {BUDGET_FILE} (the folder of scripts/ablation.py --out)")
    budget = read_report(folder / BUDGET_FILE)
    rows = [r for r in budget.get("rows", {}) if r in ROW_SCALES]
    out: dict[str, Any] = {"budget": budget, "sets": {}, "latency": {}, "missing": []}

    def read(rel: str, row: str, task: str | None = None) -> dict[str, Any] | None:
        path = folder / rel
        if not path.is_file():
            out["missing"].append(rel)
            return None
        rep = read_report(path)
        if "row" in rep and rep["row"] != row:
            raise ValueError(f"{path}: the report of row {rep['row']!r}, its file names row {row!r}")
        if row in BASELINE_LINES and task in BASELINE_LINES[row] and rep.get("predictor") != BASELINE_LINES[row][task]:
            raise ValueError(f"{path}: the {task} report of {rep.get('predictor')!r}; line {row!r} is "
                             f"{BASELINE_LINES[row][task]!r}'s")
        return rep

    for name in budget.get("val", {}):
        part: dict[str, dict[str, Any]] = {"forecast": {}, "planning": {}, "compare": {}, "compare_planning": {}}
        # the optional lines: one that is not there is no gap (its first report names it)
        extras = [x for x in EXTRA_LINES if (folder / name / f"{line_tasks(x)[0]}_{x}.json").is_file()]
        for row in rows + extras:
            files = {"forecast": f"forecast_{row}", "planning": f"planning_{row}"}
            if row != "tens":
                files.update(compare=f"compare_{row}_vs_tens", compare_planning=f"compare_planning_{row}_vs_tens")
            for kind, stem in files.items():
                task = "planning" if kind.endswith("planning") else "forecast"
                if task not in line_tasks(row):
                    continue  # the no-pose row and copy-last forecast only
                if (rep := read(f"{name}/{stem}.json", row, None if kind.startswith("compare") else task)) is not None:
                    part[kind][row] = rep
        for kind in ("forecast", "planning"):
            _check_protocol(part[kind], f"{folder / name} {kind} reports")
        ref = part["forecast"].get("tens")
        for row, cmp in part["compare"].items():
            if ref is not None and cmp.get("num_windows") != ref.get("num_windows"):
                raise ValueError(f"{folder / name}/compare_{row}_vs_tens.json: {cmp.get('num_windows')} windows, "
                                 f"the TENS report {ref.get('num_windows')}: other windows")
        out["sets"][name] = part
    for row in rows:
        if (lat := read(f"latency/{row}.json", row)) is not None:
            _check_latency(folder / "latency" / f"{row}.json", row, lat, budget.get("scale_lists", {}))
            out["latency"][row] = lat
    if not any(p["forecast"] for p in out["sets"].values()):
        raise ValueError(f"{folder}: no forecast report (expected NAME/forecast_ROW.json for the val sets "
                         f"{', '.join(budget.get('val', {})) or '(none in budget.json)'})")
    return out


def _label(row: str, rep: dict[str, Any] | None = None) -> str:
    if row == SHIPPED:
        b = (rep or {}).get("budget") or {}
        own = (f"tokenizer {b['tokenizer_steps']} steps, world model {b['world_steps']} steps"
               if "tokenizer_steps" in b and "world_steps" in b else "its own budget")
        return f"Shipped model (`{(rep or {}).get('run', '?')}`: {own}; not this budget)"
    if row in BASELINE_LABELS:
        return BASELINE_LABELS[row]
    return ABLATION_ROWS[row][0] if row != "tens" else "TENS (temporal next-scale, 6 scales)"


def _shipped_latency(rep: dict[str, Any], latency: dict[str, Any]) -> str:
    """The shipped line's latency: the TENS row's where the model has the TENS row's sizes (the report
    says so: ``same_sizes_as_tens``), since latency depends on the sizes, not the weights."""
    return f"{fmt(latency['tens']['total_s'], 2)} (= TENS)" if rep.get("same_sizes_as_tens") and "tens" in latency \
        else "-"


def _budget_line(b: dict[str, Any]) -> str:
    sets = ", ".join(f"`{n}` ({p})" for n, p in b.get("val", {}).items())
    over = "".join(f" `--set {o}`" for o in b.get("overrides", []))
    win = "; ".join(f"{n}: {w} windows spread evenly" for n, w in (b.get("windows") or {}).items())
    return (f"One budget for every row: each scale list's tokenizer {b['tokenizer_steps']} steps, each world model "
            f"{b['world_steps']} steps, preset `{b['preset']}`{over}, trained on `{b['data']}`; measured on {sets}"
            + (f" ({win})" if win else "") + ".")


def ablation_markdown_folder(reps: dict[str, Any], level: int = 2) -> str:
    """The table of :func:`ablation_reports` (module docstring), under a heading of ``level`` (2 in a file of
    its own, deeper inside a document's section: ``occtens eval table --ablation FOLDER --update FILE.md``)."""
    sets = {n: p for n, p in reps["sets"].items() if p["forecast"]}
    first = next(iter(next(iter(sets.values()))["forecast"].values()))
    heads = _heads(first)
    rows = [r for r in ROW_SCALES if any(r in p["forecast"] for p in sets.values()) or r in reps["latency"]]
    rows += [x for x in EXTRA_LINES if any(x in p[line_tasks(x)[0]] for p in sets.values())]  # below, in order
    desc = "; ".join(f"{n}: {next(iter(p['forecast'].values()))['num_windows']} windows" for n, p in sets.items())
    lines = [f"{'#' * level} Ablations ({first['protocol']} protocol, history {first['history']}, "
             f"future {first['future']}; {desc})", "", _budget_line(reps["budget"]), ""]
    shipped = next((p["forecast"][SHIPPED] for p in sets.values() if SHIPPED in p["forecast"]), None)
    table = []
    for row in rows:
        r: dict[str, Any] = {"Method": _label(row, shipped)}
        for n, p in sets.items():
            fc, pl = p["forecast"].get(row, {}), p["planning"].get(row, {})
            for h in heads:
                r[f"{n} mIoU {h}"] = cell(fc, f"miou_{h}", 1, COMPACT)
            r[f"{n} IoU avg"] = fmt(fc.get("iou_avg"), 1) if fc else "-"
            r[f"{n} L2 avg (m)"] = cell(pl, "l2_at_avg", 2, COMPACT) if pl else "-"
        lat = reps["latency"].get(row)
        r["Latency (s)"] = _shipped_latency(shipped, reps["latency"]) if row == SHIPPED else \
            fmt(lat["total_s"], 2) if lat else "-"
        table.append(r)
    lines.append(rows_markdown(table).rstrip("\n"))
    lat = next(iter(reps["latency"].values()), None)
    lines += ["", f"`x [lo{COMPACT}hi]`: the figure and its 95 % scene-bootstrap interval. " + (
        f"Latency: the {lat['future']}-frame forecast, median total seconds, {_latency_setting(lat)}, every row in "
        "one pass." if lat else "Latency: not measured yet.")]
    diffs, l2 = [], []
    for row in rows:
        if row == "tens":
            continue
        d: dict[str, Any] = {"A - TENS": _label(row, shipped)}
        e: dict[str, Any] = {"A - TENS": d["A - TENS"]}
        for n, p in sets.items():
            figs = (p["compare"].get(row) or {}).get("figures", {})
            for h in heads:
                d[f"{n} {h}"] = difference_cell(figs.get(f"miou_{h}"))
            e[f"{n} L2 avg"] = difference_cell((p["compare_planning"].get(row) or {}).get("figures", {})
                                               .get("l2_at_avg"), 2)
        diffs.append(d)
        if "planning" in line_tasks(row):
            l2.append(e)
    if diffs:
        lines += ["", "Paired differences against TENS, mIoU (bold: the 95 % CI excludes zero):", "",
                  rows_markdown(diffs).rstrip("\n")]
    if any(v != "-" for e in l2 for k, v in e.items() if k != "A - TENS"):
        lines += ["", "Paired differences against TENS, planning L2 averaged over 1 / 2 / 3 s, m (above zero: farther "
                      "from the driven trajectory than TENS):", "", rows_markdown(l2).rstrip("\n")]
    return "\n".join(lines) + "\n"
