"""Line charts drawn with Pillow: a metric against the forecast horizon, one line per method.

The project has no plotting dependency (numpy + Pillow draw every picture, see
:mod:`occtens.viz.panels`), and the report needs only a handful of small per-horizon charts, so
this draws them directly: axes with round-number ticks, one coloured polyline with markers per
series, a legend below. Missing values (None / NaN) leave a gap in their line instead of being
drawn as zero.

    img_HW3 = line_chart({"copy-last": [21.3, 14.2, 9.8]}, xs=[1, 2, 3], title="mIoU",
                         xlabel="horizon (s)", ylabel="%")
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np
from PIL import Image, ImageDraw

from occtens.viz.panels import _font

__all__ = ["SERIES_COLORS", "nice_ticks", "line_chart"]

# distinguishable on white and in grey-scale print (dark to light alternate)
SERIES_COLORS = ((31, 119, 180), (214, 39, 40), (44, 160, 44), (148, 103, 189), (255, 127, 14), (23, 190, 207),
                 (140, 86, 75), (127, 127, 127))
_AXIS = (60, 60, 60)
_GRIDLINE = (225, 225, 225)
_LEGEND_COLUMNS = 2  # method names run to ~30 characters


def nice_ticks(lo: float, hi: float, count: int = 5) -> list[float]:
    """Round-number ticks covering [lo, hi] (steps of 1, 2 or 5 times a power of ten)."""
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise ValueError(f"nice_ticks: the range must be finite, got [{lo}, {hi}]")
    if hi < lo:
        lo, hi = hi, lo
    if hi == lo:  # one value: a range around it (from it up when it is 0, e.g. a rate that is all zero)
        pad = abs(lo) * 0.1 or 1.0
        lo, hi = (lo, lo + pad) if lo == 0 else (lo - pad, hi + pad)
    raw = (hi - lo) / max(1, count - 1)
    mag = 10 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1, 2, 5, 10) if m * mag >= raw)
    first = math.floor(lo / step) * step
    ticks = []
    t = first
    while t < hi + step * 0.5:
        ticks.append(round(t, 10))
        t += step
    if ticks[-1] < hi:
        ticks.append(round(ticks[-1] + step, 10))
    return ticks


def _tick_label(v: float, step: float) -> str:
    digits = max(0, -math.floor(math.log10(step))) if step < 1 else 0
    return f"{v:.{digits}f}"


@dataclass(frozen=True)
class _PlotArea:
    """Where the axes box sits in the image and the data range it shows: maps data to pixels."""

    left: float
    top: float
    pw: float
    ph: float
    x0: float
    x1: float
    y0: float
    y1: float

    def px(self, x: float) -> float:
        return self.left + (x - self.x0) / (self.x1 - self.x0) * self.pw

    def py(self, y: float) -> float:
        return self.top + self.ph - (y - self.y0) / (self.y1 - self.y0) * self.ph


def _check_series(series: Mapping[str, Sequence[float | None]], xs: list[float]) -> None:
    """Refuse a chart with nothing to draw or a series whose length does not match ``xs``."""
    if not series:
        raise ValueError("line_chart: no series to draw")
    if len(xs) < 1:
        raise ValueError("line_chart: no x values")
    for name, ys in series.items():
        if len(ys) != len(xs):
            raise ValueError(f"line_chart: series {name!r} has {len(ys)} values for {len(xs)} x values")


def _draw_axes(d: ImageDraw.ImageDraw, area: _PlotArea, xt: list[float], yt: list[float], xlabel: str,
               ylabel: str, small) -> None:
    """Horizontal gridlines with y tick labels, x ticks with labels, the axes box and both axis labels."""
    left, top, pw, ph = area.left, area.top, area.pw, area.ph
    ystep = yt[1] - yt[0] if len(yt) > 1 else 1.0
    for t in yt:
        y = area.py(t)
        d.line([(left, y), (left + pw, y)], fill=_GRIDLINE)
        lab = _tick_label(t, ystep)
        d.text((left - 6 - small.getlength(lab), y - 7), lab, fill=_AXIS, font=small)
    xstep = xt[1] - xt[0] if len(xt) > 1 else 1.0
    for t in xt:
        x = area.px(t)
        d.line([(x, top + ph), (x, top + ph + 4)], fill=_AXIS)
        lab = _tick_label(t, xstep)
        d.text((x - small.getlength(lab) / 2, top + ph + 6), lab, fill=_AXIS, font=small)
    d.rectangle([left, top, left + pw, top + ph], outline=_AXIS)
    d.text((left + pw / 2 - small.getlength(xlabel) / 2, top + ph + 22), xlabel, fill=_AXIS, font=small)
    d.text((4, top - 18), ylabel, fill=_AXIS, font=small)


def _draw_line(d: ImageDraw.ImageDraw, area: _PlotArea, xs: list[float], ys: Sequence[float | None],
               color: tuple[int, int, int]) -> None:
    """One series as a polyline with a marker per value; a missing value (None / NaN) breaks the line."""
    run: list[tuple[float, float]] = []
    for x, v in zip(xs, ys):
        if v is None or not math.isfinite(float(v)):
            if len(run) > 1:
                d.line(run, fill=color, width=2)
            run = []
            continue
        p = (area.px(x), area.py(float(v)))
        run.append(p)
        d.ellipse([p[0] - 3, p[1] - 3, p[0] + 3, p[1] + 3], fill=color)
    if len(run) > 1:
        d.line(run, fill=color, width=2)


def line_chart(series: Mapping[str, Sequence[float | None]], xs: Sequence[float], title: str, xlabel: str,
               ylabel: str, size: tuple[int, int] = (560, 360), y_from_zero: bool = True) -> np.ndarray:
    """An (H, W, 3) uint8 chart of each series' values at ``xs`` (module docstring)."""
    W, H = size
    xs = [float(x) for x in xs]
    _check_series(series, xs)
    vals = [float(v) for ys in series.values() for v in ys if v is not None and math.isfinite(float(v))]
    lo, hi = (min(vals), max(vals)) if vals else (0.0, 1.0)
    if y_from_zero:
        lo = min(lo, 0.0)
    yt = nice_ticks(lo, hi)
    xt = nice_ticks(min(xs), max(xs)) if len(xs) > 1 else [xs[0]]
    font, small = _font(15), _font(12)
    legend_rows = math.ceil(len(series) / _LEGEND_COLUMNS)
    left, right, top, bottom = 58, 16, 44, 44 + 18 * legend_rows
    pw, ph = W - left - right, H - top - bottom
    x0, x1 = xt[0], xt[-1] if xt[-1] != xt[0] else xt[0] + 1.0
    area = _PlotArea(left, top, pw, ph, x0, x1, yt[0], yt[-1])

    img = Image.new("RGB", (W, H), (255, 255, 255))
    d = ImageDraw.Draw(img)
    d.text((8, 6), title, fill=_AXIS, font=font)
    _draw_axes(d, area, xt, yt, xlabel, ylabel, small)
    for k, (name, ys) in enumerate(series.items()):
        color = SERIES_COLORS[k % len(SERIES_COLORS)]
        _draw_line(d, area, xs, ys, color)
        lx = left + (k % _LEGEND_COLUMNS) * (pw / _LEGEND_COLUMNS)
        ly = H - 18 * legend_rows + 18 * (k // _LEGEND_COLUMNS) - 4
        d.line([(lx, ly + 7), (lx + 18, ly + 7)], fill=color, width=3)
        d.text((lx + 24, ly), name, fill=_AXIS, font=small)
    return np.asarray(img, dtype=np.uint8)
