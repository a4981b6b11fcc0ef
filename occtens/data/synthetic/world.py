"""The static world as 2-D rasters in global coordinates, painted once per scene.

Per cell (``RES`` = 0.2 m, half an Occ3D voxel, so a gather at voxel spacing never aliases a
0.4 m object away) the world stores:

- ``gcls`` / ``gh``: ground class (drivable, sidewalk, terrain, other_flat) and the absolute
  height of the ground surface (a per-world offset, a gentle slope and waves, curbs, hills);
- ``ocls`` / ``obot`` / ``otop``: one ground-standing object (building, hedge, trunk, pole,
  barrier, cone, bench, parked vehicle), heights relative to the ground (255 = none);
- ``cbot`` / ``ctop``: tree canopy, relative heights (ctop <= cbot = none).

Frames are then a vectorized gather of these rasters at the ego grid's cell centres (frames.py).
"""

from __future__ import annotations

import math

from dataclasses import dataclass, field

import numpy as np

from .network import PARK_W, Network, Street
from .traffic import C, StaticAgent, agent_size

__all__ = ["RES", "WorldRaster", "paint_world", "vehicle_top_profile"]

RES = 0.2
NONE = 255  # no object in the cell
NO_GROUND = 255  # no ground either (building interiors)
KERB = 0.16  # m, sidewalk above the road
HEDGE_TOP = 0.25  # m, +- the top of a hedge wanders from cell to cell (paint_world)
SHELL_CELLS = 3  # facade thickness in raster cells (0.6 m > one voxel: never missed by the gather)


@dataclass
class WorldRaster:
    x0: float  # world x of the raster's lower edge
    y0: float
    gcls: np.ndarray  # (NX, NY) uint8, NO_GROUND = nothing (inside buildings)
    gh: np.ndarray  # (NX, NY) float32 absolute ground surface height (m)
    ocls: np.ndarray  # (NX, NY) uint8, 255 = none
    obot: np.ndarray  # (NX, NY) float32 relative to ground
    otop: np.ndarray
    cbot: np.ndarray  # (NX, NY) float32 relative to ground (canopy)
    ctop: np.ndarray
    statics: list[StaticAgent]
    _packed: tuple[np.ndarray, np.ndarray] | None = field(default=None, repr=False)

    @property
    def shape(self) -> tuple[int, int]:
        return self.gcls.shape  # type: ignore[return-value]

    def cell_of(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Flat raster index of world points (clipped to the raster)."""
        nx, ny = self.gcls.shape
        ix = np.clip(np.floor((x - self.x0) / RES).astype(np.int64), 0, nx - 1)
        iy = np.clip(np.floor((y - self.y0) / RES).astype(np.int64), 0, ny - 1)
        return ix * ny + iy

    def packed(self) -> tuple[np.ndarray, np.ndarray]:
        """(NX*NY, 5) float32 [gh, obot, otop, cbot, ctop] and (NX*NY, 2) uint8 [gcls, ocls],
        built once: a frame gathers one row per cell instead of seven arrays."""
        if self._packed is None:
            h = np.stack([self.gh, self.obot, self.otop, self.cbot, self.ctop], -1).reshape(-1, 5)
            c = np.stack([self.gcls, self.ocls], -1).reshape(-1, 2)
            self._packed = (np.ascontiguousarray(h, dtype=np.float32), np.ascontiguousarray(c))
        return self._packed

    def ground_at(self, x: float, y: float) -> float:
        """Ground height under one world point: :meth:`cell_of` in scalar arithmetic (the same
        IEEE operations, without numpy's per-call overhead on one-element arrays)."""
        nx, ny = self.gcls.shape
        ix = min(max(math.floor((x - self.x0) / RES), 0), nx - 1)
        iy = min(max(math.floor((y - self.y0) / RES), 0), ny - 1)
        return float(self.gh[ix, iy])


def vehicle_top_profile(label, lx: np.ndarray, length, height) -> np.ndarray:
    """Height of a vehicle's body (float32, like ``lx``) over local points ``lx`` along its heading;
    the box is the full footprint, so the position across does not change the height. ``label``,
    ``length`` and ``height`` are one vehicle's (scalars) or one per point (arrays like ``lx``:
    the lidar raises the floor under every agent of a sweep at once).

    Cars have a lower bonnet and boot than cabin (the real frames show car voxel counts falling
    with height); trucks a lower cab over the front; everything else is a box.
    """
    label, length, h = np.asarray(label), np.asarray(length, np.float64), np.asarray(height, np.float64)
    top = np.broadcast_to(h.astype(np.float32), np.shape(lx)).astype(np.float64)
    top = np.where((label == C["car"]) & (np.abs(lx + 0.05 * length) > 0.27 * length), 0.62 * h, top)
    top = np.where((label == C["truck"]) & (lx > 0.3 * length), 0.8 * h, top)
    return top.astype(np.float32)


class _Painter:
    def __init__(self, x0: float, y0: float, nx: int, ny: int):
        self.x0, self.y0, self.nx, self.ny = x0, y0, nx, ny
        self.X = (x0 + (np.arange(nx) + 0.5) * RES).astype(np.float64)
        self.Y = (y0 + (np.arange(ny) + 0.5) * RES).astype(np.float64)
        self.gcls = np.full((nx, ny), C["terrain"], np.uint8)
        self.lift = np.zeros((nx, ny), np.float32)  # ground above the base surface
        self.ocls = np.full((nx, ny), NONE, np.uint8)
        self.obot = np.zeros((nx, ny), np.float32)
        self.otop = np.zeros((nx, ny), np.float32)
        self.cbot = np.full((nx, ny), 99.0, np.float32)
        self.ctop = np.full((nx, ny), -99.0, np.float32)
        self.edge = np.full((nx, ny), np.inf, np.float32)  # distance beyond the nearest sidewalk
        self.road = np.zeros((nx, ny), np.int16)  # number of roads covering the cell

    # -------------------------------------------------------------- index helpers
    def sl(self, xa: float, xb: float, ya: float, yb: float) -> tuple[slice, slice] | None:
        i0 = max(0, int(np.floor((xa - self.x0) / RES)))
        i1 = min(self.nx, int(np.ceil((xb - self.x0) / RES)))
        j0 = max(0, int(np.floor((ya - self.y0) / RES)))
        j1 = min(self.ny, int(np.ceil((yb - self.y0) / RES)))
        if i0 >= i1 or j0 >= j1:
            return None
        return slice(i0, i1), slice(j0, j1)

    def inside(self, x: float, y: float, margin: float = 0.0) -> bool:
        return (
            self.x0 - margin < x < self.x0 + self.nx * RES + margin
            and self.y0 - margin < y < self.y0 + self.ny * RES + margin
        )

    def obj(self, s: tuple[slice, slice], m: np.ndarray, cls: int, bot: float | np.ndarray, top: float | np.ndarray) -> None:
        oc = self.ocls[s]
        oc[m] = cls
        ob = self.obot[s]
        ob[m] = bot if np.isscalar(bot) else np.asarray(bot)[m]
        ot = self.otop[s]
        ot[m] = top if np.isscalar(top) else np.asarray(top)[m]

    def rect(self, xa: float, xb: float, ya: float, yb: float, cls: int, bot: float, top: float, setback: float | None = None) -> None:
        s = self.sl(xa, xb, ya, yb)
        if s is None:
            return
        m = np.ones((s[0].stop - s[0].start, s[1].stop - s[1].start), bool)
        if setback is not None:
            m &= self.edge[s] > setback
        self.obj(s, m, cls, bot, top)

    def building(self, xa: float, xb: float, ya: float, yb: float, top: float, setback: float) -> None:
        """A building as Occ3D sees one: a 0.6 m facade shell (lidar only ever hits the outside),
        an interior with neither walls nor ground (never observed, so free in the labels)."""
        s = self.sl(xa, xb, ya, yb)
        if s is None:
            return
        m = self.edge[s] > setback
        k = SHELL_CELLS
        inner = np.zeros_like(m)
        if m.shape[0] > 2 * k and m.shape[1] > 2 * k:
            c = m[k:-k, k:-k].copy()
            for di in (-k, k):
                c &= m[k + di : m.shape[0] - k + di, k:-k]
            for dj in (-k, k):
                c &= m[k:-k, k + dj : m.shape[1] - k + dj]
            inner[k:-k, k:-k] = c
        shell = m & ~inner
        self.obj(s, shell, C["manmade"], -0.4, top)
        oc = self.ocls[s]
        oc[inner] = NONE
        g = self.gcls[s]
        g[inner] = NO_GROUND

    def obb(self, cx: float, cy: float, yaw: float, length: float, width: float):
        """Slices and local coordinates (lx, ly) of the cells in an oriented box's bounding square."""
        r = 0.5 * float(np.hypot(length, width)) + RES
        s = self.sl(cx - r, cx + r, cy - r, cy + r)
        if s is None:
            return None
        px = self.X[s[0]][:, None] - cx
        py = self.Y[s[1]][None, :] - cy
        c, sn = np.cos(yaw), np.sin(yaw)
        lx = c * px + sn * py
        ly = -sn * px + c * py
        m = (np.abs(lx) <= length / 2) & (np.abs(ly) <= width / 2)
        return s, m, lx, ly

    def disc(self, cx: float, cy: float, r: float):
        s = self.sl(cx - r, cx + r, cy - r, cy + r)
        if s is None:
            return None
        d2 = (self.X[s[0]][:, None] - cx) ** 2 + (self.Y[s[1]][None, :] - cy) ** 2
        return s, d2

    def tree(self, cx: float, cy: float, rng: np.random.Generator, scale: float = 1.0) -> None:
        crown_r = float(rng.uniform(1.6, 3.4)) * scale
        crown_base = float(rng.uniform(1.8, 3.2))
        crown_h = float(rng.uniform(3.0, 6.5)) * scale
        dd = self.disc(cx, cy, crown_r)
        if dd is None:
            return
        s, d2 = dd
        # an irregular outline: the radius swells and shrinks with the angle (lobes of branches)
        ang = np.arctan2(self.Y[s[1]][None, :] - cy, self.X[s[0]][:, None] - cx)
        a3, a5, p3, p5 = rng.uniform(0.0, 0.18), rng.uniform(0.0, 0.12), rng.uniform(0, 2 * np.pi), rng.uniform(0, 2 * np.pi)
        lobes = 1.0 - a3 - a5 + a3 * np.cos(3 * ang + p3) + a5 * np.cos(5 * ang + p5)
        q2 = d2 / (crown_r * lobes) ** 2
        m = q2 < 1.0
        e = np.sqrt(np.clip(1 - q2, 0, 1))
        bot = crown_base + 0.5 * crown_h * (1 - e)
        top = crown_base + crown_h - 0.35 * crown_h * (1 - e)
        top = top + rng.uniform(-0.4, 0.4, top.shape).astype(np.float32)  # a leafy, uneven top
        cb = self.cbot[s]
        ct = self.ctop[s]
        cb[m] = np.minimum(cb[m], bot[m])
        ct[m] = np.maximum(ct[m], top[m])
        trunk = d2 < 0.22**2 + 0.04
        trunk |= d2 == d2.min()
        self.obj(s, trunk & (self.ocls[s] == NONE), C["vegetation"], -0.4, crown_base + 0.6)

    def vehicle(self, a: StaticAgent) -> None:
        o = self.obb(a.x, a.y, a.yaw, a.size[0], a.size[1])
        if o is None:
            return
        s, m, lx, ly = o
        top = vehicle_top_profile(a.label, lx, a.size[0], a.size[2])
        self.obj(s, m, a.label, 0.0, top)

    # -------------------------------------------------------------- streets
    def street_band(self, st: Street):
        """Slices of the band a street can touch, and the signed perpendicular distance there."""
        if st.axis == 0:
            p_lo, p_hi = st.p_range(float(self.X[0]), float(self.X[-1]))
            s = self.sl(self.X[0] - 1, self.X[-1] + 1, p_lo - st.outer - 1.0, p_hi + st.outer + 1.0)
            if s is None:
                return None
            u = self.X[s[0]]
            c = st.centre(u)
            k = 1 / np.sqrt(1 + st.slope(u) ** 2)
            sp = (self.Y[s[1]][None, :] - c[:, None]) * k[:, None]
        else:
            p_lo, p_hi = st.p_range(float(self.Y[0]), float(self.Y[-1]))
            s = self.sl(p_lo - st.outer - 1.0, p_hi + st.outer + 1.0, self.Y[0] - 1, self.Y[-1] + 1)
            if s is None:
                return None
            u = self.Y[s[1]]
            c = st.centre(u)
            k = 1 / np.sqrt(1 + st.slope(u) ** 2)
            sp = (self.X[s[0]][:, None] - c[None, :]) * k[None, :]
        return s, sp.astype(np.float32)


def _smooth_noise(rng: np.random.Generator, X: np.ndarray, Y: np.ndarray, cell: float, amp: float) -> np.ndarray:
    """Low-frequency value noise (bilinear over a random lattice of spacing ``cell``)."""
    gx = np.arange(np.floor(X[0] / cell) - 1, np.ceil(X[-1] / cell) + 2) * cell
    gy = np.arange(np.floor(Y[0] / cell) - 1, np.ceil(Y[-1] / cell) + 2) * cell
    lat = rng.uniform(-amp, amp, (len(gx), len(gy))).astype(np.float32)
    # separable bilinear interpolation
    fx = (X - gx[0]) / cell
    ix = np.clip(np.floor(fx).astype(int), 0, len(gx) - 2)
    wx = (fx - ix).astype(np.float32)[:, None]
    tmp = lat[ix] * (1 - wx) + lat[ix + 1] * wx  # (NX, ngy)
    fy = (Y - gy[0]) / cell
    iy = np.clip(np.floor(fy).astype(int), 0, len(gy) - 2)
    wy = (fy - iy).astype(np.float32)[None, :]
    return tmp[:, iy] * (1 - wy) + tmp[:, iy + 1] * wy


def paint_world(
    net: Network, rng: np.random.Generator, lo: np.ndarray, hi: np.ndarray, statics: list[StaticAgent], zones: list
) -> WorldRaster:
    """Paint the static world inside the window [lo, hi] (world metres)."""
    x0, y0 = float(np.floor(lo[0])), float(np.floor(lo[1]))
    nx = int(np.ceil((hi[0] - x0) / RES))
    ny = int(np.ceil((hi[1] - y0) / RES))
    P = _Painter(x0, y0, nx, ny)
    base, hills = _ground_surface(P, rng)
    bands = [(st, *b) for st in net.streets if (b := P.street_band(st)) is not None]
    _paint_sidewalks(P, bands)
    _paint_roads(P, bands)
    _paint_medians(P, rng, bands)
    _paint_blocks(P, net, rng, statics)
    zone_set = {(z[0], z[1]): z for z in zones}
    for st, s, sp in bands:
        for side in (-1, 1):
            _paint_street_side(P, net, rng, st, s, sp, side, zone_set.get((st.sid, side)))
    _stray_cones(P, rng, bands)
    kept = [a for a in statics if P.inside(a.x, a.y, margin=-1.0)]
    for a in kept:
        P.vehicle(a)
    # hedges (vegetation standing on the ground; trunks start below it) are trimmed, not planed:
    # their leafy top wanders by a few decimetres from cell to cell
    hedge = (P.ocls == C["vegetation"]) & (P.obot == 0.0)
    P.otop[hedge] += rng.uniform(-HEDGE_TOP, HEDGE_TOP, int(hedge.sum())).astype(np.float32)
    park_like = (P.gcls == C["terrain"]) & (P.edge > 2.0)
    gh = base + P.lift + np.where(park_like, hills, 0.0)
    return WorldRaster(
        x0=x0, y0=y0, gcls=P.gcls, gh=gh.astype(np.float32), ocls=P.ocls, obot=P.obot, otop=P.otop,
        cbot=P.cbot, ctop=P.ctop, statics=kept,
    )


def _ground_surface(P: _Painter, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The base ground height (m, world z) and the hills of park and garden terrain.

    A per-world offset puts the road at voxel 0, 1 or 2 (real frames differ too); a slope of up to
    1 % and low-frequency undulation of about +-0.5 m move it over a frame, so the road of one
    frame spans a few levels as in real data, kept inside the grid's lowest metres (ego poses have
    z = 0, so heights are absolute)."""
    X, Y = P.X, P.Y
    g0 = float(rng.uniform(-0.9, 0.05))
    sx, sy = rng.uniform(-0.01, 0.01, 2)
    base = (g0 + sx * (X - X.mean()))[:, None].astype(np.float32) + (sy * (Y - Y.mean()))[None, :].astype(np.float32)
    base += _smooth_noise(rng, X, Y, 60.0, 0.5)
    base = np.clip(base, -0.95, 0.8)
    hills = np.maximum(_smooth_noise(rng, X, Y, 25.0, 1.2), 0.0)
    P.lift[:] = 0.12
    return base, hills


def _paint_sidewalks(P: _Painter, bands: list) -> None:
    """Verges and sidewalks (kerb height above the road), and each cell's distance beyond them."""
    for st, s, sp in bands:
        for side in (-1, 1):
            e = st.edge(side)
            d = side * sp
            verge = (d >= e) & (d < e + st.verge)
            walk = (d >= e + st.verge) & (d < e + st.verge + st.sidewalk)
            g = P.gcls[s]
            g[verge] = C["terrain"]
            g[walk] = C["sidewalk"]
            lf = P.lift[s]
            lf[verge] = 0.1
            lf[walk] = KERB
            out = d - (e + st.verge + st.sidewalk)
            ed = P.edge[s]
            sel = d >= 0 if side > 0 else d < 0
            np.minimum(ed, np.where(sel, out, np.inf).astype(np.float32), out=ed)


def _paint_roads(P: _Painter, bands: list) -> None:
    for st, s, sp in bands:
        m = (sp >= -st.edge(-1)) & (sp <= st.edge(1))
        P.gcls[s][m] = C["driveable_surface"]
        P.lift[s][m] = 0.0
        P.road[s][m] += 1
        P.edge[s][m] = -1.0


def _paint_medians(P: _Painter, rng: np.random.Generator, bands: list) -> None:
    """Raised medians where only this road is, some with a barrier or a hedge along them."""
    for st, s, sp in bands:
        if st.median <= 0:
            continue
        m = (np.abs(sp) < st.median / 2) & (P.road[s] == 1)
        P.gcls[s][m] = C["other_flat"]
        P.lift[s][m] = 0.15
        if rng.random() < 0.5:
            if rng.random() < 0.5:
                P.obj(s, m & (np.abs(sp) < 0.3), C["barrier"], 0.0, 0.9)
            else:
                P.obj(s, m & (np.abs(sp) < 0.5), C["vegetation"], 0.0, float(rng.uniform(0.8, 1.4)))


def _paint_blocks(P: _Painter, net: Network, rng: np.random.Generator, statics: list[StaticAgent]) -> None:
    """Every block between consecutive streets that the window touches: the largest axis-aligned
    rectangle inside its four streets' sidewalks (from the crossing points, so skewed streets
    leave a strip of grass beside the block, as a real skewed block's corner lots would)."""
    xs = sorted([s for s in net.streets if s.axis == 1], key=lambda s: s.base)
    ys = sorted([s for s in net.streets if s.axis == 0], key=lambda s: s.base)
    for a, b in zip(xs[:-1], xs[1:]):
        for c, d in zip(ys[:-1], ys[1:]):
            (xac, yac), (xad, yad), (xbc, ybc), (xbd, ybd) = (
                net.crossings[net.key(v.sid, h.sid)] for v, h in ((a, c), (a, d), (b, c), (b, d))
            )
            xa, xb = max(xac, xad) + a.outer - a.amp, min(xbc, xbd) - b.outer + b.amp
            ya, yb = max(yac, ybc) + c.outer - c.amp, min(yad, ybd) - d.outer + d.amp
            if xb < P.X[0] - 5 or xa > P.X[-1] + 5 or yb < P.Y[0] - 5 or ya > P.Y[-1] + 5:
                continue
            brng = np.random.default_rng([int(rng.integers(2**31)), a.sid, c.sid])
            _paint_block(P, brng, xa, xb, ya, yb, statics)


def _point(st: Street, u: float, p: float) -> tuple[float, float]:
    """World (x, y) of street coordinates (u along, p across)."""
    x, y = st.to_world(np.array([u]), np.array([p]))[0]
    return float(x), float(y)


def _paint_street_side(P: _Painter, net: Network, rng: np.random.Generator, st: Street, s, sp, side: int, zone) -> None:
    """Street furniture on one side of a street: trees, poles, bins and benches, barrier runs and
    the construction zone of its parking lane (if any)."""
    u_all = P.X if st.axis == 0 else P.Y
    ulo, uhi = float(u_all[0]), float(u_all[-1])
    e = st.edge(side)
    walk_in = e + st.verge
    if st.trees:  # along the sidewalk (in the verge when there is one)
        off = e + (st.verge / 2 if st.verge >= 1.0 else 0.9)
        for u in _along(rng, ulo, uhi, 10.0, 7.0, 14.0):
            if _clear(net, st, u, 2.0) and rng.random() < 0.85:
                P.tree(*_point(st, u, float(st.centre(u)) + side * off), rng)
    for u in _along(rng, ulo, uhi, 20.0, 18.0, 35.0):  # poles (manmade) near the kerb
        if _clear(net, st, u, 1.0):
            x, y = _point(st, u, float(st.centre(u)) + side * (walk_in + 0.35))
            P.rect(x - 0.2, x + 0.2, y - 0.2, y + 0.2, C["manmade"], -0.4, float(rng.uniform(4.5, 8.0)))
    for u in _along(rng, ulo, uhi, 25.0, 12.0, 40.0):  # bins and benches (others) on the sidewalk
        if _clear(net, st, u, 1.0):
            x, y = _point(st, u, float(st.centre(u)) + side * (walk_in + st.sidewalk - float(rng.uniform(0.5, 1.0))))
            w = float(rng.uniform(0.5, 1.6))
            P.rect(x - w / 2, x + w / 2, y - w / 2, y + w / 2, C["others"], 0.0, float(rng.uniform(0.6, 1.3)))
    if rng.random() < 0.2:  # a run of barriers at the road edge now and then
        ua = float(rng.uniform(ulo, uhi))
        ub = ua + float(rng.uniform(10.0, 40.0))
        m = (side * sp > e - 0.5) & (side * sp < e - 0.05)
        uu = P.X[s[0]] if st.axis == 0 else P.Y[s[1]]
        inrun = (uu > ua) & (uu < ub)
        m &= inrun[:, None] if st.axis == 0 else inrun[None, :]
        P.obj(s, m & (P.road[s] == 1), C["barrier"], 0.0, 1.0)
    if zone is not None:
        _construction_zone(P, st, side, zone[2], zone[3])


def _along(rng: np.random.Generator, ulo: float, uhi: float, start: float, gap_lo: float, gap_hi: float):
    """Positions along a street from a random start, at random gaps."""
    u = ulo + float(rng.uniform(0, start))
    while u < uhi:
        yield u
        u += float(rng.uniform(gap_lo, gap_hi))


def _construction_zone(P: _Painter, st: Street, side: int, za: float, zb: float) -> None:
    """Cones along the parking lane's inner edge and a barrier across each end."""
    inner = st.travel_half + 0.35
    u = za
    while u <= zb:
        x, y = _point(st, u, float(st.centre(u)) + side * inner)
        P.rect(x - 0.2, x + 0.2, y - 0.2, y + 0.2, C["traffic_cone"], 0.0, 0.75)
        u += 2.5
    for ue in (za - 1.0, zb + 1.0):
        xa, ya = _point(st, ue, float(st.centre(ue)) + side * (st.travel_half + 0.3))
        xb, yb = _point(st, ue, float(st.centre(ue)) + side * (st.travel_half + PARK_W - 0.1))
        P.rect(min(xa, xb) - 0.25, max(xa, xb) + 0.25, min(ya, yb) - 0.25, max(ya, yb) + 0.25, C["barrier"], 0.0, 1.0)


def _stray_cones(P: _Painter, rng: np.random.Generator, bands: list) -> None:
    """A few cones at the kerbs, alone or in short rows."""
    if not bands:
        return
    for _ in range(int(rng.integers(2, 8))):
        st = bands[int(rng.integers(len(bands)))][0]
        u = float(rng.uniform(P.X[0], P.X[-1]) if st.axis == 0 else rng.uniform(P.Y[0], P.Y[-1]))
        side = int(rng.choice([-1, 1]))
        x, y = _point(st, u, float(st.centre(u)) + side * (st.edge(side) - 0.4))
        for k in range(int(rng.integers(1, 4))):
            P.rect(x - 0.2 + 1.2 * k, x + 0.2 + 1.2 * k, y - 0.2, y + 0.2, C["traffic_cone"], 0.0, 0.75)


def _clear(net: Network, st: Street, u: float, margin: float) -> bool:
    """Whether u on ``st`` is away from every crossing road (no furniture in intersections)."""
    cu = net.cross_u[st.sid]
    k = int(np.searchsorted(cu, u))
    for j in (k - 1, k):
        if 0 <= j < len(cu):
            other = net.street(int(net.cross_sid[st.sid][j]))
            if abs(u - cu[j]) < other.outer + margin:
                return False
    return True


def _paint_block(P: _Painter, rng: np.random.Generator, xa: float, xb: float, ya: float, yb: float, statics: list[StaticAgent]) -> None:
    """Fill one block (the nominal rectangle inside its four streets' sidewalks)."""
    if xb - xa < 12 or yb - ya < 12:
        return
    r = rng.random()
    if r < 0.72:
        _built_block(P, rng, xa, xb, ya, yb, residential=r >= 0.5)
    elif r < 0.87:
        _park_block(P, rng, xa, xb, ya, yb)
    else:
        _parking_lot(P, rng, xa, xb, ya, yb, statics)


def _building_size(rng: np.random.Generator, residential: bool) -> tuple[float, float, float, float]:
    """(frontage, depth, setback from the sidewalk, height) of one building.

    Heights are spread: many low buildings (their roofs inside the 5.4 m grid), some mid-rise
    and tall ones (their walls leave the grid), so neighbouring roof lines differ."""
    if residential:
        return float(rng.uniform(7, 14)), float(rng.uniform(7, 12)), float(rng.uniform(3.0, 7.0)), float(rng.uniform(2.8, 7.5))
    h = float(rng.choice([rng.uniform(3.0, 6.0), rng.uniform(6.0, 12.0), rng.uniform(12.0, 40.0)], p=[0.4, 0.35, 0.25]))
    return float(rng.uniform(10, 30)), float(rng.uniform(14, 32)), float(rng.uniform(0.0, 2.5)), h


def _built_block(P: _Painter, rng: np.random.Generator, xa: float, xb: float, ya: float, yb: float, residential: bool) -> None:
    """Buildings along the four sides (with gardens for houses), courtyards and back buildings for
    urban blocks, and courtyard trees."""
    for side in range(4):
        _building_row(P, rng, xa, xb, ya, yb, side, residential)
    if not residential:
        s = P.sl(xa + 8, xb - 8, ya + 8, yb - 8)
        if s is not None and rng.random() < 0.6:  # paved courtyard (other_flat)
            g = P.gcls[s]
            m = (g == C["terrain"]) & (P.ocls[s] == NONE)
            g[m] = C["other_flat"]
            P.lift[s][m] = 0.05
        for _ in range(int(rng.integers(1, 5))):
            w, dpt = float(rng.uniform(10, 30)), float(rng.uniform(10, 25))
            cx, cy = float(rng.uniform(xa + 20, max(xa + 21, xb - 20))), float(rng.uniform(ya + 20, max(ya + 21, yb - 20)))
            P.building(cx - w / 2, cx + w / 2, cy - dpt / 2, cy + dpt / 2, float(rng.uniform(4, 40)), 2.0)
    for _ in range(int(rng.integers(0, 6))):
        P.tree(float(rng.uniform(xa + 15, max(xa + 16, xb - 15))), float(rng.uniform(ya + 15, max(ya + 16, yb - 15))), rng)


def _building_row(P: _Painter, rng: np.random.Generator, xa: float, xb: float, ya: float, yb: float, side: int, residential: bool) -> None:
    """Buildings along one side of a block (0: low y, 1: high y, 2: low x, 3: high x). Each is a
    main body and, often, a wing of another height set back from the street (L- and stepped
    shapes), in the block's own (t along the side, q into the block) coordinates."""
    horizontal = side in (0, 1)
    a0, a1 = (xa, xb) if horizontal else (ya, yb)
    q0, sign = {0: (ya, 1), 1: (yb, -1), 2: (xa, 1), 3: (xb, -1)}[side]

    def rect(t0: float, t1: float, qa: float, qb: float):  # block coordinates -> world rectangle
        lo, hi = sorted((q0 + sign * qa, q0 + sign * qb))
        return (t0, t1, lo, hi) if horizontal else (lo, hi, t0, t1)

    t = a0 + float(rng.uniform(0, 4))
    while t < a1 - 6:
        w, depth, setback, h = _building_size(rng, residential)
        t1 = min(t + w, a1)
        P.building(*rect(t, t1, setback, setback + depth), h, setback - 0.01)
        if rng.random() < 0.5:  # a wing behind part of the frontage, lower or higher
            tw = t + float(rng.uniform(0.0, 0.5)) * (t1 - t)
            P.building(*rect(tw, t1, setback + depth, setback + depth + float(rng.uniform(4, 10))),
                       max(2.8, h * float(rng.uniform(0.4, 1.4))), setback - 0.01)
        if residential:
            _front_garden(P, rng, rect, t, t1, setback)
        t = t1 + (float(rng.uniform(2.0, 8.0)) if residential else float(rng.choice([0.0, rng.uniform(0.0, 6.0)])))


def _front_garden(P: _Painter, rng: np.random.Generator, rect, t: float, t1: float, setback: float) -> None:
    """A hedge or fence along a house's front garden and a tree in it, each now and then."""
    if rng.random() < 0.6:
        cls = C["vegetation"] if rng.random() < 0.6 else C["manmade"]
        P.rect(*rect(t, t1 - 1.5, 0.6, 1.4), cls, 0.0, float(rng.uniform(0.9, 1.8)), setback=0.2)
    if rng.random() < 0.5:
        xa, xb, ya, yb = rect(t, t1, 0.0, setback)
        P.tree((xa + xb) / 2, (ya + yb) / 2, rng, 0.8)


def _park_block(P: _Painter, rng: np.random.Generator, xa: float, xb: float, ya: float, yb: float) -> None:
    """A hedge ring with gaps, many trees of varied size, benches."""
    for (x_a, x_b, y_a, y_b) in ((xa, xb, ya + 0.5, ya + 1.5), (xa, xb, yb - 1.5, yb - 0.5), (xa + 0.5, xa + 1.5, ya, yb), (xb - 1.5, xb - 0.5, ya, yb)):
        if rng.random() < 0.7:
            P.rect(x_a, x_b, y_a, y_b, C["vegetation"], 0.0, float(rng.uniform(0.8, 1.6)), setback=0.2)
    n = int((xb - xa) * (yb - ya) / float(rng.uniform(60, 160)))
    for _ in range(min(n, 150)):
        P.tree(float(rng.uniform(xa + 3, xb - 3)), float(rng.uniform(ya + 3, yb - 3)), rng, float(rng.uniform(0.6, 1.4)))
    for _ in range(int(rng.integers(0, 5))):
        x, y = float(rng.uniform(xa + 5, xb - 5)), float(rng.uniform(ya + 5, yb - 5))
        P.rect(x - 0.9, x + 0.9, y - 0.3, y + 0.3, C["others"], 0.0, 0.8)


def _parking_lot(P: _Painter, rng: np.random.Generator, xa: float, xb: float, ya: float, yb: float, statics: list[StaticAgent]) -> None:
    """other_flat with rows of parked cars, lamp poles and a barrier edge."""
    s = P.sl(xa + 1, xb - 1, ya + 1, yb - 1)
    if s is None:
        return
    m = P.edge[s] > 0.5
    P.gcls[s][m] = C["other_flat"]
    P.lift[s][m] = 0.05
    P.rect(xa + 1, xb - 1, ya + 1, ya + 1.5, C["barrier"], 0.0, 0.9, setback=0.3)
    along_x = (xb - xa) >= (yb - ya)
    rows_lo, rows_hi = (ya + 4, yb - 4) if along_x else (xa + 4, xb - 4)
    t_lo, t_hi = (xa + 4, xb - 4) if along_x else (ya + 4, yb - 4)
    row = rows_lo + 2.6
    while row < rows_hi - 2.6:
        t = t_lo + 1.3
        while t < t_hi - 1.3:
            if rng.random() < 0.65:
                size = agent_size(rng, C["car"])  # 2.7 m bays, 5 m deep: cars only
                yaw = (np.pi / 2 if along_x else 0.0) + (np.pi if rng.random() < 0.5 else 0.0) + float(rng.uniform(-0.05, 0.05))
                x, y = (t, row) if along_x else (row, t)
                statics.append(StaticAgent(C["car"], float(x), float(y), float(yaw), size))
            t += 2.7
        if rng.random() < 0.5:
            x, y = ((t_lo + t_hi) / 2, row + 3.3) if along_x else (row + 3.3, (t_lo + t_hi) / 2)
            P.rect(x - 0.2, x + 0.2, y - 0.2, y + 0.2, C["manmade"], -0.4, 6.0)
        row += 11.0
