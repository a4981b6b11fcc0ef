"""Composite pictures: titled tiles in a grid, a class legend, frame views and forecast panels.

The renderers in :mod:`occtens.viz.render` make one image per frame; this module lays them out
(GT vs prediction, history then future) with Pillow text, so a single PNG or one GIF frame tells
the whole story without a plotting library.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Sequence

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from occtens.grid import GridSpec
from occtens.viz.render import IsoCamera, render_bev, render_iso

__all__ = [
    "VIEWS",
    "TRAJ_GT_COLOR",
    "TRAJ_PRED_COLOR",
    "classes_present",
    "legend_image",
    "compose_grid",
    "render_view",
    "forecast_panel",
    "forecast_frames",
]

VIEWS = ("iso", "bev", "both")
TRAJ_GT_COLOR = (40, 220, 60)
TRAJ_PRED_COLOR = (30, 120, 255)
_BG = (255, 255, 255)
_TEXT = (20, 20, 20)


@lru_cache(maxsize=8)
def _font(size: int):

    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # pragma: no cover - Pillow < 10.1 has no sized default font
        return ImageFont.load_default()


def _text_size(text: str, size: int) -> tuple[int, int]:
    box = _font(size).getbbox(text or " ")
    return int(box[2] - min(box[0], 0)), int(size * 1.3)


def classes_present(label_arrays: Sequence[np.ndarray], grid: GridSpec) -> list[int]:
    """Sorted non-free class ids that occur in any of ``label_arrays`` (for the legend)."""
    seen = np.zeros(grid.num_classes, dtype=bool)
    for a in label_arrays:
        if a is None:
            continue
        seen |= np.bincount(np.asarray(a, dtype=np.uint8).ravel(), minlength=grid.num_classes)[: grid.num_classes] > 0
    seen[grid.free_index] = False
    return [int(c) for c in np.nonzero(seen)[0]]


def legend_image(grid: GridSpec, classes: Sequence[int] | None = None, width: int = 800, font_size: int = 13) -> np.ndarray:
    """A colour swatch and name per class, wrapped into rows ``width`` pixels wide."""

    classes = list(grid.occupied_classes if classes is None else classes)
    sw = font_size
    items = []
    for c in classes:
        tw, _ = _text_size(grid.class_names[c], font_size)
        items.append((c, sw + 4 + tw + 14))
    line_h = int(font_size * 1.6)
    rows: list[list[tuple[int, int]]] = [[]]
    x = 0
    for c, w in items:
        if rows[-1] and x + w > width:
            rows.append([])
            x = 0
        rows[-1].append((c, w))
        x += w
    h = max(1, len(rows)) * line_h + 4
    im = Image.new("RGB", (width, h), _BG)
    d = ImageDraw.Draw(im)
    pal = grid.palette
    for r, row in enumerate(rows):
        x = 4
        y = 2 + r * line_h
        for c, w in row:
            d.rectangle([x, y + 2, x + sw, y + 2 + sw], fill=tuple(pal[c]), outline=(0, 0, 0))
            d.text((x + sw + 4, y), grid.class_names[c], fill=_TEXT, font=_font(font_size))
            x += w
    return np.asarray(im)


def _wrap(text: str, width: int, font_size: int) -> list[str]:
    """Greedy word wrap of ``text`` into lines at most ``width`` pixels wide (a narrow panel keeps its whole
    header instead of cutting it at the image edge); a single word wider than ``width`` gets a line of its own."""
    lines: list[str] = []
    for word in text.split(" "):
        if lines and _text_size(lines[-1] + " " + word, font_size)[0] <= width:
            lines[-1] += " " + word
        else:
            lines.append(word)
    return [line.strip() for line in lines if line.strip()] or [text]


def _cell_sizes(cells: Sequence[Sequence[np.ndarray | None]], n_cols: int) -> tuple[list[int], list[int]]:
    """Column widths (widest image in each) and row heights (tallest), 32 pixels where a column or row is all blank."""
    col_w = [0] * n_cols
    row_h = [0] * len(cells)
    for i, row in enumerate(cells):
        for j, im in enumerate(row):
            if im is not None:
                col_w[j] = max(col_w[j], im.shape[1])
                row_h[i] = max(row_h[i], im.shape[0])
    return [w or 32 for w in col_w], [h or 32 for h in row_h]


@dataclass(frozen=True)
class _GridLayout:
    """The measured layout of :func:`compose_grid`'s tile area, shared by its drawing helper."""

    col_w: list[int]
    row_h: list[int]
    title_h: int
    label_w: int
    pad: int
    font_size: int


def _draw_rows(im: Image.Image, d: ImageDraw.ImageDraw, cells: Sequence[Sequence[np.ndarray | None]],
               titles: Sequence[Sequence[str | None]] | None, row_labels: Sequence[str] | None,
               lay: _GridLayout, y: int) -> None:
    """Paste every tile under its title, row by row from height ``y``, with the row labels on the left."""
    pad, font_size, title_h = lay.pad, lay.font_size, lay.title_h
    for i, row in enumerate(cells):
        x = lay.label_w + pad
        if row_labels:
            d.text((pad, y + title_h + lay.row_h[i] // 2 - font_size // 2), row_labels[i], fill=_TEXT, font=_font(font_size))
        for j in range(len(lay.col_w)):
            tile = row[j] if j < len(row) else None
            if titles is not None and i < len(titles) and j < len(titles[i]) and titles[i][j]:
                d.text((x, y), titles[i][j], fill=_TEXT, font=_font(font_size))
            if tile is not None:
                tile = np.asarray(tile, dtype=np.uint8)
                im.paste(Image.fromarray(tile), (x, y + title_h))
            x += lay.col_w[j] + pad
        y += lay.row_h[i] + title_h + pad


def compose_grid(
    cells: Sequence[Sequence[np.ndarray | None]],
    titles: Sequence[Sequence[str | None]] | None = None,
    row_labels: Sequence[str] | None = None,
    header: str | None = None,
    legend: GridSpec | None = None,
    legend_classes: Sequence[int] | None = None,
    pad: int = 6,
    font_size: int = 14,
) -> np.ndarray:
    """Lay images out in rows and columns with per-cell titles, row labels, a header and a legend.

    ``None`` cells stay blank (e.g. no prediction under a history frame). Columns take the widest
    image in them and rows the tallest, so tiles of different views still line up.
    """

    n_rows = len(cells)
    n_cols = max((len(r) for r in cells), default=0)
    if n_rows == 0 or n_cols == 0:
        raise ValueError("compose_grid: no cells to lay out")
    col_w, row_h = _cell_sizes(cells, n_cols)
    title_h = _text_size("Hg", font_size)[1] if titles is not None else 0
    label_w = max((_text_size(s, font_size)[0] for s in row_labels), default=0) + pad if row_labels else 0
    W = label_w + pad + sum(w + pad for w in col_w)
    head_lines = _wrap(header, W - 2 * pad, font_size + 4) if header else []
    head_line_h = _text_size("Hg", font_size + 4)[1]
    head_h = len(head_lines) * head_line_h + pad if header else 0
    H_body = head_h + pad + sum(h + title_h + pad for h in row_h)
    leg = None
    if legend is not None:
        leg = legend_image(legend, legend_classes, width=max(W - 2 * pad, 200), font_size=max(font_size - 1, 8))
        W = max(W, leg.shape[1] + 2 * pad)
    H = H_body + (leg.shape[0] + pad if leg is not None else 0)
    im = Image.new("RGB", (W, H), _BG)
    d = ImageDraw.Draw(im)
    for k, line in enumerate(head_lines):
        d.text((pad, pad // 2 + k * head_line_h), line, fill=_TEXT, font=_font(font_size + 4))
    _draw_rows(im, d, cells, titles, row_labels, _GridLayout(col_w, row_h, title_h, label_w, pad, font_size), head_h + pad)
    if leg is not None:
        im.paste(Image.fromarray(leg), (pad, H_body))
    return np.asarray(im)


def render_view(
    labels_XYZ: np.ndarray,
    grid: GridSpec,
    view: str = "both",
    camera: IsoCamera | None = None,
    bev_scale: int | None = None,
    mask_XYZ: np.ndarray | None = None,
    trajectories: Sequence[tuple[np.ndarray, tuple[int, int, int]]] = (),
    ego: bool = True,
) -> np.ndarray:
    """One frame as ``iso``, ``bev`` or ``both`` (side by side, same height)."""
    if view not in VIEWS:
        raise ValueError(f"view must be one of {VIEWS}, got {view!r}")
    cam = camera or IsoCamera()
    if bev_scale is None:
        bev_scale = max(1, cam.height // grid.shape[0]) if view == "both" else 3
    parts = []
    if view in ("iso", "both"):
        parts.append(render_iso(labels_XYZ, grid, cam, ego=ego, mask_XYZ=mask_XYZ))
    if view in ("bev", "both"):
        parts.append(render_bev(labels_XYZ, grid, scale=bev_scale, ego=ego, trajectories=trajectories, mask_XYZ=mask_XYZ))
    if len(parts) == 1:
        return parts[0]
    h = max(p.shape[0] for p in parts)
    padded = []
    for p in parts:
        if p.shape[0] < h:
            extra = np.full((h - p.shape[0], p.shape[1], 3), 255, np.uint8)
            p = np.concatenate([p, extra], axis=0)
        padded.append(p)
    gap = np.full((h, 6, 3), 255, np.uint8)
    return np.concatenate([padded[0], gap, padded[1]], axis=1)


# ---------------------------------------------------------------------- forecasts
def _time_titles(n_hist: int, n_fut: int, dt: float) -> tuple[list[str], list[str]]:
    hist = [("t0" if j == n_hist - 1 else f"t{(j - n_hist + 1) * dt:+.1f}s") + " (input)" for j in range(n_hist)]
    fut = [f"t+{(i + 1) * dt:.1f}s" for i in range(n_fut)]
    return hist, fut


def _tile_size(tile: int) -> tuple[IsoCamera, int]:
    """Camera and BEV scale so a tile is about ``tile`` pixels tall."""
    return IsoCamera(width=int(tile * 4 / 3), height=tile), max(1, tile // 200)


def _traj_overlays(fc) -> list[tuple[np.ndarray, tuple[int, int, int]]]:
    out = []
    if fc.traj_gt is not None:
        out.append((fc.traj_gt, TRAJ_GT_COLOR))
    if fc.traj_pred is not None:
        out.append((fc.traj_pred, TRAJ_PRED_COLOR))
    return out


def _forecast_layout(fc, tile: int, camera: IsoCamera | None):
    """What the panel and the animation of a forecast both need: camera, BEV scale, history and
    future lengths, their time titles (from ``meta["dt"]``, default 0.5 s) and the trajectory overlays."""
    cam, scale = _tile_size(tile)
    dt = float(fc.meta.get("dt", 0.5)) if fc.meta else 0.5
    H = 0 if fc.history is None else fc.history.shape[0]
    F = fc.pred.shape[0]
    hist_t, fut_t = _time_titles(H, F, dt)
    return camera or cam, scale, H, F, hist_t, fut_t, _traj_overlays(fc)


def forecast_panel(fc, view: str = "bev", tile: int = 200, camera: IsoCamera | None = None, title: str | None = None) -> np.ndarray:
    """One PNG-able image of a :class:`~occtens.data.forecast_file.Forecast`.

    Columns are time (history frames, then the future steps); rows are GT (history + GT future)
    and prediction. Trajectories are in the last history frame's ego frame, so they are drawn on
    that frame's BEV (or on a blank BEV tile when the file has no history): drawing them on a
    future frame would put them in the wrong frame.
    """
    grid = fc.grid
    cam, scale, H, F, hist_t, fut_t, traj = _forecast_layout(fc, tile, camera)
    draw = lambda lab, tr=(): render_view(lab, grid, view, camera=cam, bev_scale=scale, trajectories=tr)  # noqa: E731

    hist_cells: list[np.ndarray | None] = []
    hist_titles: list[str | None] = []
    if H:
        for j in range(H):
            tr = traj if (j == H - 1 and view != "iso") else ()
            hist_cells.append(draw(fc.history[j], tr))
            hist_titles.append(hist_t[j])
    elif traj:
        blank = np.full(grid.shape, grid.free_index, np.uint8)
        hist_cells.append(render_bev(blank, grid, scale=scale, trajectories=traj))
        hist_titles.append("trajectory (t0 frame)")
    rows, titles, labels = [], [], []
    if fc.gt is not None:
        rows.append(hist_cells + [draw(fc.gt[i]) for i in range(F)])
        titles.append(hist_titles + fut_t)
        labels.append("GT")
        rows.append([None] * len(hist_cells) + [draw(fc.pred[i]) for i in range(F)])
        titles.append([None] * len(hist_cells) + fut_t)
        labels.append("Pred")
    else:
        rows.append(hist_cells + [draw(fc.pred[i]) for i in range(F)])
        titles.append(hist_titles + fut_t)
        labels.append("Pred")
    present = classes_present([fc.pred, fc.gt, fc.history], grid)
    header = title or _forecast_header(fc, view)
    return compose_grid(rows, titles, labels, header=header, legend=grid, legend_classes=present)


def _forecast_header(fc, view: str = "bev") -> str:
    bits = ["forecast"]
    if fc.meta:
        for k in ("model", "scene", "start"):
            if k in fc.meta:
                bits.append(f"{k}={fc.meta[k]}")
    if (fc.traj_gt is not None or fc.traj_pred is not None) and view != "iso":
        bits.append("traj: GT green, pred blue")
    return "  ".join(bits)


def forecast_frames(fc, view: str = "bev", tile: int = 300, camera: IsoCamera | None = None) -> list[np.ndarray]:
    """Animation frames of a forecast: one per time step, GT beside prediction.

    History steps show the input frame in both columns; the last one carries the trajectories.
    """
    grid = fc.grid
    cam, scale, H, F, hist_t, fut_t, traj = _forecast_layout(fc, tile, camera)
    present = classes_present([fc.pred, fc.gt, fc.history], grid)
    header = _forecast_header(fc, view)
    frames = []
    for j in range(H):
        tr = traj if (j == H - 1 and view != "iso") else ()
        im = render_view(fc.history[j], grid, view, camera=cam, bev_scale=scale, trajectories=tr)
        cells = [im, im] if fc.gt is not None else [im]
        names = ["GT " + hist_t[j], "Pred " + hist_t[j]] if fc.gt is not None else ["Pred " + hist_t[j]]
        frames.append(compose_grid([cells], [names], header=header, legend=grid, legend_classes=present))
    for i in range(F):
        p = render_view(fc.pred[i], grid, view, camera=cam, bev_scale=scale)
        if fc.gt is not None:
            g = render_view(fc.gt[i], grid, view, camera=cam, bev_scale=scale)
            cells, names = [g, p], ["GT " + fut_t[i], "Pred " + fut_t[i]]
        else:
            cells, names = [p], ["Pred " + fut_t[i]]
        frames.append(compose_grid([cells], [names], header=header, legend=grid, legend_classes=present))
    return frames
