"""A "perception-noised" copy of the labels: what a camera occupancy network might predict.

Plays the role of camera-predicted occupancy (the paper's "-F" rows: forecasting from predicted
rather than ground-truth input). The corruptions grow with range, as a camera model's errors do:

- dropouts: occupied voxels vanish, in blobs (2 x 2 x 2 voxel cells) more often far away;
- class confusion: irregular ~4 m blobs swap classes for a plausible neighbour (car <-> truck,
  sidewalk <-> drivable, terrain <-> vegetation, ...);
- height jitter: whole columns shift one voxel up or down;
- depth smearing: free voxels just behind occupied ones (seen from the ego) take their class,
  far more often far away.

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


def _smooth_field(rng: np.random.Generator, X: int, Y: int, cell: int) -> np.ndarray:
    """(X, Y) values in [0, 1]: bilinear upsampling of a random lattice, contrast-stretched so
    that thresholds at small p give blobs of a few lattice cells."""
    lat = rng.random((X // cell + 2, Y // cell + 2))
    fx = np.arange(X) / cell
    fy = np.arange(Y) / cell
    ix, iy = fx.astype(int), fy.astype(int)
    wx, wy = (fx - ix)[:, None], (fy - iy)[None, :]
    f = (
        lat[ix][:, iy] * (1 - wx) * (1 - wy)
        + lat[ix + 1][:, iy] * wx * (1 - wy)
        + lat[ix][:, iy + 1] * (1 - wx) * wy
        + lat[ix + 1][:, iy + 1] * wx * wy
    )
    return np.clip((f - 0.5) * 1.8 + 0.5, 0.0, 1.0)


def perceive(sem: np.ndarray, grid: GridSpec, rng: np.random.Generator) -> np.ndarray:
    """(X, Y, Z) uint8 labels -> a noised copy of the same shape and dtype."""
    X, Y, Z = sem.shape
    free = grid.free_index
    xc, yc = grid.voxel_centers(0), grid.voxel_centers(1)
    rn = np.clip(np.hypot(xc[:, None], yc[None, :]) / 56.6, 0, 1)  # (X, Y) normalised range
    out = sem.copy()
    # class confusion in irregular ~4 m blobs: a smooth random field thresholded by range
    field = _smooth_field(rng, X, Y, cell=10)
    p_conf = 0.04 + 0.2 * rn
    lut = _lut(rng, grid.num_classes)
    out = np.where((field < p_conf)[..., None], lut[out], out)
    # height jitter per column
    shift = rng.random((X, Y), dtype=np.float32) < 0.02 + 0.12 * rn
    up = rng.random((X, Y), dtype=np.float32) < 0.5
    shifted_up = np.concatenate([np.full((X, Y, 1), free, np.uint8), out[..., :-1]], -1)
    shifted_dn = np.concatenate([out[..., 1:], np.full((X, Y, 1), free, np.uint8)], -1)
    out = np.where((shift & up)[..., None], shifted_up, np.where((shift & ~up)[..., None], shifted_dn, out))
    # dropouts in 2x2x2 blobs
    bx, by, bz = -(-X // 2), -(-Y // 2), -(-Z // 2)
    rnb = rn[::2, ::2][:bx, :by, None]
    drop = rng.random((bx, by, bz), dtype=np.float32) < 0.03 + 0.3 * rnb**1.5
    drop = np.repeat(np.repeat(np.repeat(drop, 2, 0), 2, 1), 2, 2)[:X, :Y, :Z]
    out = np.where(drop, np.uint8(free), out)
    # depth smearing: a free voxel takes the class of its neighbour one step nearer the ego along
    # the dominant axis of the viewing ray (camera depth uncertainty stretches objects away from
    # the car), more often far away
    xg, yg = np.meshgrid(xc, yc, indexing="ij")
    ii, jj = np.meshgrid(np.arange(X), np.arange(Y), indexing="ij")
    along_x = np.abs(xg) >= np.abs(yg)
    src_i = np.clip(np.where(along_x, ii - np.sign(xg).astype(int), ii), 0, X - 1)
    src_j = np.clip(np.where(along_x, jj, jj - np.sign(yg).astype(int)), 0, Y - 1)
    nb = out[src_i, src_j]
    p_smear = (0.02 + 0.35 * rn**2)[..., None]
    take = (out == free) & (nb != free) & (rng.random(out.shape, dtype=np.float32) < p_smear)
    out = np.where(take, nb, out)
    return out.astype(np.uint8)
