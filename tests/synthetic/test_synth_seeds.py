"""Every small synthetic world, not only the default set on average, lies inside the real range.

A user's first ``occtens synth`` is often a small set of another seed; its statistics must be
those of real Occ3D-nuScenes frames (``occtens.data.stats.REAL_BAND``) as much as the default set's.
Each world is ``WORLD_SIZE`` (1 train + 1 val scene of 12 frames), the size ``occtens data stats
--seeds`` measures. Slow: about 10 s a world on two cores.
"""

from __future__ import annotations

import pytest

from occtens.data.stats import band_misses, world_stats

SEEDS = range(20)


@pytest.mark.slow
@pytest.mark.parametrize("seed", SEEDS)
def test_a_small_world_of_any_seed_is_inside_the_real_range(seed):
    report = world_stats(seed)
    misses = band_misses(report.value)
    assert not misses, f"seed {seed}: " + ", ".join(f"{k} {v:.2f} outside {lo:.2f} .. {hi:.2f}" for k, v, lo, hi in misses)
