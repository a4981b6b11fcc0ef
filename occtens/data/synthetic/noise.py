"""A "perception-noised" copy of the labels: what a camera occupancy network might predict.

Plays the role of camera-predicted occupancy (the paper's "-F" rows: forecasting from predicted
rather than ground-truth input). The corruptions grow with range, as a camera model's errors do:

- dropouts: occupied voxels vanish, in blobs (2 x 2 x 2 voxel cells) more often far away;
- class confusion: 4 m patches swap classes for a plausible neighbour (car <-> truck,
  sidewalk <-> drivable, terrain <-> vegetation, ...);
- height jitter: whole columns shift one voxel up or down;
- smearing: free voxels next to occupied ones take their class (depth bleeding), far more than near.

Deterministic for a given ``rng``.
"""

from __future__ import annotations

import numpy as np

from occtens.grid import GridSpec

from .traffic import C

__all__ = ["CONFUSION", "perceive"]

# class -> plausible confusions
CONFUSION = {
    C["car"]: (C["truck"], C["car"]),
    C["truck"]: (C["car"], C["bus"], C["trailer"]),
    C["bus"]: (C["truck"],),
    C["trailer"]: (C["truck"],),
    C["construction_vehicle"]: (C["truck"],),
    C["motorcycle"]: (C["bicycle"],),
    C["bicycle"]: (C["motorcycle"], C["pedestrian"]),
    C["pedestrian"]: (C["bicycle"], C["others"]),
    C["traffic_cone"]: (C["barrier"], C["others"]),
    C["barrier"]: (C["manmade"], C["traffic_cone"]),
    C["driveable_surface"]: (C["other_flat"], C["sidewalk"]),
    C["other_flat"]: (C["driveable_surface"], C["sidewalk"]),
    C["sidewalk"]: (C["driveable_surface"], C["terrain"]),
    C["terrain"]: (C["vegetation"], C["sidewalk"]),
    C["manmade"]: (C["others"], C["vegetation"]),
    C["vegetation"]: (C["terrain"], C["manmade"]),
    C["others"]: (C["manmade"],),
}


def _lut(rng: np.random.Generator, n: int) -> np.ndarray:
    lut = np.arange(n, dtype=np.uint8)
    for c, opts in CONFUSION.items():
        lut[c] = opts[int(rng.integers(len(opts)))]
    return lut


def perceive(sem: np.ndarray, grid: GridSpec, rng: np.random.Generator) -> np.ndarray:
    """(X, Y, Z) uint8 labels -> a noised copy of the same shape and dtype."""
    X, Y, Z = sem.shape
    free = grid.free_index
    xc, yc = grid.voxel_centers(0), grid.voxel_centers(1)
    rn = np.clip(np.hypot(xc[:, None], yc[None, :]) / 56.6, 0, 1)  # (X, Y) normalised range
    out = sem.copy()
    # class confusion in 4 m patches (10 x 10 columns), whole patch uses one lookup table
    px, py = -(-X // 10), -(-Y // 10)
    p_conf = 0.04 + 0.2 * rn[::10, ::10][:px, :py]
    swap = rng.random((px, py)) < p_conf
    lut = _lut(rng, grid.num_classes)
    swap_cols = np.repeat(np.repeat(swap, 10, 0), 10, 1)[:X, :Y]
    out = np.where(swap_cols[..., None], lut[out], out)
    # height jitter per column
    shift = rng.random((X, Y)) < 0.02 + 0.12 * rn
    up = rng.random((X, Y)) < 0.5
    shifted_up = np.concatenate([np.full((X, Y, 1), free, np.uint8), out[..., :-1]], -1)
    shifted_dn = np.concatenate([out[..., 1:], np.full((X, Y, 1), free, np.uint8)], -1)
    out = np.where((shift & up)[..., None], shifted_up, np.where((shift & ~up)[..., None], shifted_dn, out))
    # dropouts in 2x2x2 blobs
    bx, by, bz = -(-X // 2), -(-Y // 2), -(-Z // 2)
    rnb = rn[::2, ::2][:bx, :by, None]
    drop = rng.random((bx, by, bz)) < 0.03 + 0.3 * rnb**1.5
    drop = np.repeat(np.repeat(np.repeat(drop, 2, 0), 2, 1), 2, 2)[:X, :Y, :Z]
    out = np.where(drop, np.uint8(free), out)
    # smearing: free voxels take a neighbour's class along x or y
    occ = out != free
    p_smear = (0.01 + 0.15 * rn**2)[..., None]
    for axis, step in ((0, 1), (0, -1), (1, 1), (1, -1)):
        nb = np.roll(out, step, axis=axis)
        take = (~occ) & (nb != free) & (rng.random(out.shape) < p_smear)
        out = np.where(take, nb, out)
        occ = out != free
    return out.astype(np.uint8)
