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

from dataclasses import dataclass, field

import numpy as np

from .network import PARK_W, Network, Street
from .traffic import C, StaticAgent, agent_size

__all__ = ["RES", "WorldRaster", "paint_world", "vehicle_top_profile"]

RES = 0.2
NONE = 255  # no object in the cell
NO_GROUND = 255  # no ground either (building interiors)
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
        return float(self.gh.ravel()[self.cell_of(np.array([x]), np.array([y]))[0]])


def vehicle_top_profile(label: int, lx: np.ndarray, ly: np.ndarray, size: tuple[float, float, float]) -> np.ndarray:
    """Height of a vehicle's body over local point (lx along the heading, ly across; the box is
    the full footprint, so ly does not change the height).

    Cars have a lower bonnet and boot than cabin (the real frames show car voxel counts falling
    with height); trucks a lower cab over the front; everything else is a box.
    """
    length, _, h = size
    top = np.full(lx.shape, h, dtype=np.float32)
    if label == C["car"]:
        top = np.where(np.abs(lx + 0.05 * length) > 0.27 * length, 0.62 * h, top)
    elif label == C["truck"]:
        top = np.where(lx > 0.3 * length, 0.8 * h, top)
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
        q2 = d2 / crown_r**2
        m = q2 < 1.0
        e = np.sqrt(np.clip(1 - q2, 0, 1))
        bot = crown_base + 0.5 * crown_h * (1 - e)
        top = crown_base + crown_h - 0.35 * crown_h * (1 - e)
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
        top = vehicle_top_profile(a.label, lx, ly, a.size)
        self.obj(s, m, a.label, 0.0, top)

    # -------------------------------------------------------------- streets
    def street_band(self, st: Street):
        """Slices of the band a street can touch, signed perpendicular distance there, and u."""
        w = st.outer + st.amp + 1.0
        if st.axis == 0:
            s = self.sl(self.X[0] - 1, self.X[-1] + 1, st.base - w, st.base + w)
            if s is None:
                return None
            u = self.X[s[0]]
            c = st.centre(u)
            k = 1 / np.sqrt(1 + st.slope(u) ** 2)
            sp = (self.Y[s[1]][None, :] - c[:, None]) * k[:, None]
        else:
            s = self.sl(st.base - w, st.base + w, self.Y[0] - 1, self.Y[-1] + 1)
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
    X, Y = P.X, P.Y
    # ---------------------------------------------------------------- ground surface
    # the road surface lands at voxel index 0, 1 or 2 depending on the world (real frames differ too)
    g0 = float(rng.uniform(-0.9, 0.05))
    sx, sy = rng.uniform(-0.0015, 0.0015, 2)
    base = (g0 + sx * (X - X.mean()))[:, None].astype(np.float32) + (sy * (Y - Y.mean()))[None, :].astype(np.float32)
    base += _smooth_noise(rng, X, Y, 90.0, 0.18)
    base = np.clip(base, -0.95, 0.15)
    hills = np.maximum(_smooth_noise(rng, X, Y, 25.0, 1.2), 0.0)  # used on park/garden terrain only
    P.lift[:] = 0.12
    # ---------------------------------------------------------------- streets
    bands = []
    for st in net.streets:
        b = P.street_band(st)
        if b is not None:
            bands.append((st, b[0], b[1]))
    for st, s, sp in bands:  # verges, sidewalks, edge distance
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
            lf[walk] = 0.16
            out = d - (e + st.verge + st.sidewalk)
            ed = P.edge[s]
            sel = d >= 0 if side > 0 else d < 0
            np.minimum(ed, np.where(sel, out, np.inf).astype(np.float32), out=ed)
            P.edge[s] = ed
    for st, s, sp in bands:  # roads on top
        m = (sp >= -st.edge(-1)) & (sp <= st.edge(1))
        P.gcls[s][m] = C["driveable_surface"]
        P.lift[s][m] = 0.0
        P.road[s][m] += 1
        P.edge[s][m] = -1.0
    for st, s, sp in bands:  # medians where only this road is
        if st.median <= 0:
            continue
        m = (np.abs(sp) < st.median / 2) & (P.road[s] == 1)
        P.gcls[s][m] = C["other_flat"]
        P.lift[s][m] = 0.15
        if rng.random() < 0.5:  # a barrier or hedge along the median
            if rng.random() < 0.5:
                mm = m & (np.abs(sp) < 0.3)
                P.obj(s, mm, C["barrier"], 0.0, 0.9)
            else:
                mm = m & (np.abs(sp) < 0.5)
                P.obj(s, mm, C["vegetation"], 0.0, float(rng.uniform(0.8, 1.4)))
    # ---------------------------------------------------------------- blocks
    xs = sorted([s for s in net.streets if s.axis == 1], key=lambda s: s.base)
    ys = sorted([s for s in net.streets if s.axis == 0], key=lambda s: s.base)
    for a, b in zip(xs[:-1], xs[1:]):
        xa, xb = a.base + a.outer - a.amp, b.base - b.outer + b.amp
        if xb < X[0] - 5 or xa > X[-1] + 5:
            continue
        for c, d in zip(ys[:-1], ys[1:]):
            ya, yb = c.base + c.outer - c.amp, d.base - d.outer + d.amp
            if yb < Y[0] - 5 or ya > Y[-1] + 5:
                continue
            brng = np.random.default_rng([int(rng.integers(2**31)), a.sid, c.sid])
            _paint_block(P, brng, xa, xb, ya, yb, hills, statics)
    # ---------------------------------------------------------------- street furniture
    zone_set = {(z[0], z[1]): z for z in zones}
    for st, s, sp in bands:
        u_all = X if st.axis == 0 else Y
        ulo, uhi = float(u_all[0]), float(u_all[-1])
        for side in (-1, 1):
            e = st.edge(side)
            walk_in = e + st.verge
            # trees along the sidewalk (in the verge when there is one)
            if st.trees:
                off = e + (st.verge / 2 if st.verge >= 1.0 else 0.9)
                u = ulo + float(rng.uniform(0, 10))
                while u < uhi:
                    p = float(st.centre(u)) + side * off
                    x, y = st.to_world(np.array([u]), np.array([p]))[0]
                    if _clear(net, st, u, 2.0) and rng.random() < 0.85:
                        P.tree(x, y, rng)
                    u += float(rng.uniform(7.0, 14.0))
            # poles (manmade) near the curb, bins / benches (others) on the sidewalk
            u = ulo + float(rng.uniform(0, 20))
            while u < uhi:
                if _clear(net, st, u, 1.0):
                    p = float(st.centre(u)) + side * (walk_in + 0.35)
                    x, y = st.to_world(np.array([u]), np.array([p]))[0]
                    P.rect(x - 0.2, x + 0.2, y - 0.2, y + 0.2, C["manmade"], -0.4, float(rng.uniform(4.5, 8.0)))
                u += float(rng.uniform(18.0, 35.0))
            u = ulo + float(rng.uniform(0, 25))
            while u < uhi:
                if _clear(net, st, u, 1.0):
                    p = float(st.centre(u)) + side * (walk_in + st.sidewalk - float(rng.uniform(0.5, 1.0)))
                    x, y = st.to_world(np.array([u]), np.array([p]))[0]
                    w = float(rng.uniform(0.5, 1.6))
                    P.rect(x - w / 2, x + w / 2, y - w / 2, y + w / 2, C["others"], 0.0, float(rng.uniform(0.6, 1.3)))
                u += float(rng.uniform(12.0, 40.0))
            # a run of barriers at the road edge now and then
            if rng.random() < 0.2:
                ua = float(rng.uniform(ulo, uhi))
                ub = ua + float(rng.uniform(10.0, 40.0))
                m = (side * sp > e - 0.5) & (side * sp < e - 0.05)
                uu = (X[s[0]] if st.axis == 0 else Y[s[1]])
                inrun = (uu > ua) & (uu < ub)
                m &= inrun[:, None] if st.axis == 0 else inrun[None, :]
                m &= P.road[s] == 1
                P.obj(s, m, C["barrier"], 0.0, 1.0)
            # construction zone on this side's parking lane: cones, barriers, a fence
            z = zone_set.get((st.sid, side))
            if z is not None:
                _, _, za, zb = z
                inner = st.travel_half + 0.35
                u = za
                while u <= zb:
                    p = float(st.centre(u)) + side * inner
                    x, y = st.to_world(np.array([u]), np.array([p]))[0]
                    P.rect(x - 0.2, x + 0.2, y - 0.2, y + 0.2, C["traffic_cone"], 0.0, 0.75)
                    u += 2.5
                for ue in (za - 1.0, zb + 1.0):
                    pa = float(st.centre(ue)) + side * (st.travel_half + 0.3)
                    pb = float(st.centre(ue)) + side * (st.travel_half + PARK_W - 0.1)
                    (xa_, ya_), (xb_, yb_) = st.to_world(np.array([ue, ue]), np.array([pa, pb]))
                    P.rect(min(xa_, xb_) - 0.25, max(xa_, xb_) + 0.25, min(ya_, yb_) - 0.25, max(ya_, yb_) + 0.25, C["barrier"], 0.0, 1.0)
    # a few stray cones at the curbs
    for _ in range(int(rng.integers(2, 8))):
        st = bands[int(rng.integers(len(bands)))][0] if bands else None
        if st is None:
            break
        u = float(rng.uniform(X[0], X[-1]) if st.axis == 0 else rng.uniform(Y[0], Y[-1]))
        side = int(rng.choice([-1, 1]))
        p = float(st.centre(u)) + side * (st.edge(side) - 0.4)
        x, y = st.to_world(np.array([u]), np.array([p]))[0]
        for k in range(int(rng.integers(1, 4))):
            P.rect(x - 0.2 + 1.2 * k, x + 0.2 + 1.2 * k, y - 0.2, y + 0.2, C["traffic_cone"], 0.0, 0.75)
    # ---------------------------------------------------------------- parked vehicles
    kept = []
    for a in statics:
        if P.inside(a.x, a.y, margin=-1.0):
            P.vehicle(a)
            kept.append(a)
    # ---------------------------------------------------------------- finalize ground
    park_like = np.isin(P.gcls, [C["terrain"]]) & (P.edge > 2.0)
    gh = base + P.lift + np.where(park_like, hills, 0.0)
    return WorldRaster(
        x0=x0, y0=y0, gcls=P.gcls, gh=gh.astype(np.float32), ocls=P.ocls, obot=P.obot, otop=P.otop,
        cbot=P.cbot, ctop=P.ctop, statics=kept,
    )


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


def _paint_block(P: _Painter, rng: np.random.Generator, xa: float, xb: float, ya: float, yb: float, hills: np.ndarray, statics: list[StaticAgent]) -> None:
    """Fill one block (the nominal rectangle inside its four streets' sidewalks)."""
    if xb - xa < 12 or yb - ya < 12:
        return
    r = rng.random()
    kind = "urban" if r < 0.5 else "residential" if r < 0.72 else "park" if r < 0.87 else "lot"
    if kind in ("urban", "residential"):
        small = kind == "residential"
        # buildings along each of the four sides
        for side in range(4):
            horizontal = side in (0, 1)  # along x
            a0, a1 = (xa, xb) if horizontal else (ya, yb)
            t = a0 + float(rng.uniform(0, 4))
            while t < a1 - 6:
                w = float(rng.uniform(7, 14) if small else rng.uniform(10, 30))
                depth = float(rng.uniform(7, 12) if small else rng.uniform(14, 32))
                setback = float(rng.uniform(3.0, 7.0) if small else rng.uniform(0.0, 2.5))
                h = float(rng.uniform(3.5, 8.0) if small else rng.choice([rng.uniform(4, 8), rng.uniform(8, 40)]))
                t1 = min(t + w, a1)
                if horizontal:
                    yy = (ya + setback, ya + setback + depth) if side == 0 else (yb - setback - depth, yb - setback)
                    P.building(t, t1, yy[0], yy[1], h, setback - 0.01)
                    if small and rng.random() < 0.6:  # hedge or fence in the front garden
                        yh = (ya + 0.6, ya + 1.4) if side == 0 else (yb - 1.4, yb - 0.6)
                        cls = C["vegetation"] if rng.random() < 0.6 else C["manmade"]
                        P.rect(t, t1 - 1.5, yh[0], yh[1], cls, 0.0, float(rng.uniform(0.9, 1.8)), setback=0.2)
                    if small and rng.random() < 0.5:
                        P.tree((t + t1) / 2, (yy[0] + ya) / 2 if side == 0 else (yy[1] + yb) / 2, rng, 0.8)
                else:
                    xx = (xa + setback, xa + setback + depth) if side == 2 else (xb - setback - depth, xb - setback)
                    P.building(xx[0], xx[1], t, t1, h, setback - 0.01)
                    if small and rng.random() < 0.6:
                        xh = (xa + 0.6, xa + 1.4) if side == 2 else (xb - 1.4, xb - 0.6)
                        cls = C["vegetation"] if rng.random() < 0.6 else C["manmade"]
                        P.rect(xh[0], xh[1], t, t1 - 1.5, cls, 0.0, float(rng.uniform(0.9, 1.8)), setback=0.2)
                t = t1 + float(rng.choice([0.0, rng.uniform(0.0, 6.0)]) if not small else rng.uniform(2.0, 8.0))
        if not small:
            # urban interiors: paved courtyards (other_flat) and more buildings behind the front row
            s = P.sl(xa + 8, xb - 8, ya + 8, yb - 8)
            if s is not None and rng.random() < 0.6:
                g = P.gcls[s]
                m = (g == C["terrain"]) & (P.ocls[s] == NONE)
                g[m] = C["other_flat"]
                P.lift[s][m] = 0.05
            for _ in range(int(rng.integers(1, 5))):
                w, dpt = float(rng.uniform(10, 30)), float(rng.uniform(10, 25))
                cx, cy = float(rng.uniform(xa + 20, max(xa + 21, xb - 20))), float(rng.uniform(ya + 20, max(ya + 21, yb - 20)))
                P.building(cx - w / 2, cx + w / 2, cy - dpt / 2, cy + dpt / 2, float(rng.uniform(6, 40)), 2.0)
        # courtyard trees
        for _ in range(int(rng.integers(0, 6))):
            P.tree(float(rng.uniform(xa + 15, max(xa + 16, xb - 15))), float(rng.uniform(ya + 15, max(ya + 16, yb - 15))), rng)
        return
    if kind == "park":
        # hedge ring with gaps, many trees, benches
        for (x_a, x_b, y_a, y_b) in ((xa, xb, ya + 0.5, ya + 1.5), (xa, xb, yb - 1.5, yb - 0.5), (xa + 0.5, xa + 1.5, ya, yb), (xb - 1.5, xb - 0.5, ya, yb)):
            if rng.random() < 0.7:
                P.rect(x_a, x_b, y_a, y_b, C["vegetation"], 0.0, float(rng.uniform(0.8, 1.6)), setback=0.2)
        n = int((xb - xa) * (yb - ya) / float(rng.uniform(60, 160)))
        for _ in range(min(n, 150)):
            P.tree(float(rng.uniform(xa + 3, xb - 3)), float(rng.uniform(ya + 3, yb - 3)), rng, float(rng.uniform(0.8, 1.3)))
        for _ in range(int(rng.integers(0, 5))):
            x, y = float(rng.uniform(xa + 5, xb - 5)), float(rng.uniform(ya + 5, yb - 5))
            P.rect(x - 0.9, x + 0.9, y - 0.3, y + 0.3, C["others"], 0.0, 0.8)
        return
    # parking lot: other_flat with rows of parked vehicles, lamp poles, a barrier edge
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
