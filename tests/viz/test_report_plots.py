"""Per-horizon line charts of the report (Pillow): ticks, where a line is drawn, gaps, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from occtens.viz.plots import SERIES_COLORS, line_chart, nice_ticks


def test_nice_ticks_hand_cases():
    assert nice_ticks(0, 23.4) == [0, 10, 20, 30]
    assert nice_ticks(0.01, 0.07) == [0.0, 0.02, 0.04, 0.06, 0.08]
    assert nice_ticks(0.5, 3.0) == [0.0, 1.0, 2.0, 3.0]
    assert nice_ticks(0, 0) == [0.0, 0.5, 1.0]  # an all-zero rate still gets an axis
    with pytest.raises(ValueError, match="finite"):
        nice_ticks(0, float("nan"))


def _mask(img: np.ndarray, color) -> np.ndarray:
    return np.all(img == np.asarray(color, np.uint8), axis=-1)


def test_constant_series_is_one_horizontal_line_with_a_gap():
    # y ticks 0, 5, .., 20 (from the series b): a's value 10 lies exactly half-way up the plot box
    img = line_chart({"a": [10.0, 10.0, None, 10.0, 10.0], "b": [20.0] * 5}, xs=[1, 2, 3, 4, 5], title="t",
                     xlabel="x", ylabel="y", size=(400, 300))
    assert img.shape == (300, 400, 3) and img.dtype == np.uint8
    on = _mask(img, SERIES_COLORS[0])
    on[250:] = False  # the legend swatch is below the plot
    rows = np.nonzero(on.any(axis=1))[0]
    top, ph = 44, 300 - 44 - (44 + 18)
    assert abs(rows.mean() - (top + ph / 2)) <= 2
    # x ticks 1..5 span the plot box: 58 .. 400-16; the gap around x = 3 has no line
    left, pw = 58, 400 - 58 - 16
    x = lambda v: int(round(left + (v - 1) / 4 * pw))  # noqa: E731
    cols = on.any(axis=0)
    assert cols[x(1.5)] and cols[x(4.5)]
    assert not cols[x(2) + 6 : x(4) - 6].any()


def test_series_must_match_xs():
    with pytest.raises(ValueError, match="'b' has 2 values for 3"):
        line_chart({"a": [1, 2, 3], "b": [1, 2]}, xs=[1, 2, 3], title="t", xlabel="x", ylabel="y")
    with pytest.raises(ValueError, match="no series"):
        line_chart({}, xs=[1], title="t", xlabel="x", ylabel="y")
