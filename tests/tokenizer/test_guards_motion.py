"""Zero-centred motion bins for ranges that do not contain zero, by hand.

With a zero bin centre, bins over a range that lies on one side of zero reach zero anyway, so
for a non-empty range not widening it to contain zero gives the same bins; the widening is seen
only on a range of one value away from zero (a component that never changes: constant speed),
which it turns from "empty" into the bins from zero to that value. The fit widens to zero
*before* adding its margin, which changes the bins of every one-sided component.
"""

from __future__ import annotations

import numpy as np
import pytest

from occtens.tokenizer import MotionTokenizerConfig
from occtens.tokenizer.motion import MotionTokenizer, zero_centred_bins


@pytest.mark.parametrize("lo,hi,V,w,z", [
    (0.5, 0.5, 4, 0.5 / 3.5, 0),  # covers [0, 0.5]: zero bin first, 3.5 bins above its centre
    (-2.0, -2.0, 5, 2.0 / 4.5, 4),  # covers [-2, 0]: zero bin last, 4.5 bins below its centre
    (7.0, 7.0, 1, 14.0, 0),  # one bin centred at 0 reaching 7: width 14
])
def test_a_single_value_away_from_zero_gets_bins_from_zero_to_it(lo, hi, V, w, z):
    got_w, got_z = zero_centred_bins(lo, hi, V)
    assert got_z == z and got_w == pytest.approx(w, rel=1e-12)
    assert -(got_z + 0.5) * got_w <= min(lo, 0.0) + 1e-12 and (V - got_z - 0.5) * got_w >= max(hi, 0.0) - 1e-12


@pytest.mark.parametrize("lo,hi,V,w,z", [
    (0.3, 5.0, 64, 5.0 / 63.5, 0),
    (1.0, 3.0, 5, 3.0 / 4.5, 0),
    (-3.0, -0.5, 16, 3.0 / 15.5, 15),
])
def test_one_sided_ranges_by_hand(lo, hi, V, w, z):
    got_w, got_z = zero_centred_bins(lo, hi, V)
    assert got_z == z and got_w == pytest.approx(w, rel=1e-12)


def test_the_zero_range_is_refused():
    with pytest.raises(ValueError, match="empty"):
        zero_centred_bins(0.0, 0.0, 4)


def test_fit_widens_a_one_sided_component_to_zero_before_its_margin():
    """dx in [1, 3] (never zero), dy in [-2, -1]: with the 0th / 100th percentiles and a margin of a
    quarter of the span, dx's range is [0, 3] widened to [-0.75, 3.75] and dy's [-2, 0] to
    [-2.5, 0.5]. By hand for 8 bins: dx w(z) = max(0.75 / (z + 0.5), 3.75 / (7.5 - z)) is
    smallest at z = 1 (3.75 / 6.5; z = 0 gives 1.5, z = 2 3.75 / 5.5); dy w(z) = max(2.5 / (z + 0.5),
    0.5 / (7.5 - z)) at z = 6 (2.5 / 6.5; z = 5 gives 2.5 / 5.5, z = 7 0.5 / 0.5). Fitting the
    margin to the unwidened span would give dx [0.5, 3.5] -> w = 3.5 / 7.5 at z = 0."""
    n = 201
    m = np.stack([np.linspace(1.0, 3.0, n), np.linspace(-2.0, -1.0, n), np.linspace(-0.1, 0.1, n)], 1)
    cfg = MotionTokenizerConfig(num_bins=(8, 8, 8), fit_percentile=0.0, fit_margin=0.25)
    tok = MotionTokenizer(cfg).fit(m)
    assert tok.zero_bin[:2].tolist() == [1, 6]
    np.testing.assert_allclose(tok.bin_width[:2], [3.75 / 6.5, 2.5 / 6.5], rtol=1e-12)
    assert tok.range_min[0] <= -0.75 + 1e-12 and tok.range_max[0] >= 3.75 - 1e-12
    assert tok.range_min[1] <= -2.5 + 1e-12 and tok.range_max[1] >= 0.5 - 1e-12
