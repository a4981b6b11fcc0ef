"""Occ3D-style labelling: a simulated spinning lidar decides which voxels get a label.

Occ3D labels a voxel only when some lidar return of the sequence fell into it: the static
scene's returns are accumulated over every sweep of the scene in the global frame, each agent's
in its own box frame, and everything else is free. That is what makes real frames sparse (empty
columns behind buildings and far away, fragmented facades, scan rings on the ground, agents
seen from one side). This module simulates that.

A sweep is cast in the world: ``LIDAR["azimuths"]`` azimuths x range samples every
``LIDAR["dr"]`` metres; at every sample the 2.5-D world gives a *floor* (the top face of the
ground-standing stack: ground, buildings, poles, parked and moving vehicles) and a *canopy*
interval (tree crowns). Beam b (32 beams, uniform in elevation, as a Velodyne HDL-32E) is stopped
at a sample when its height there is below the floor or inside the canopy. With the beams as the
bits of one 64-bit word per sample, "which beams are stopped here" is a table lookup of the
elevation slope, and "which beams stop here first" is one running OR along the range: the whole
sweep is a handful of vectorised array operations.

Static returns are set in a per-world-cell (0.2 m) x 16-level boolean accumulator; agent returns
as 0.2 m cells of the agent's box frame. ``FrameRenderer.semantics`` then keeps only the labels
the accumulators hold (generate.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from occtens.grid import GridSpec

from .frames import AGENT_CELL, LIDAR, AgentPose, ground_level, voxel_span
from .traffic import C, SIZES
from .world import NO_GROUND, NONE, RES, WorldRaster, vehicle_top_profile

__all__ = ["ScanHits", "Scanner", "scan_scene", "sweep_times"]

SILENT_FACADE = 0.45  # chance that a facade voxel (0.4 m block x level) never returns (glass, dark cladding)
SILENT_CROWN = 0.35  # same for a tree crown voxel
SILENT_GLASS = 0.5  # chance that an agent's cell above 55 % of its height (windows) never returns
SILENT_BODY = 0.15  # same below (dark paint, wheels)
GRAZING_SLOPE = 0.11  # beam slope (6.3 deg down, the ground 17 m off) below which ground echoes fade (Scanner.sweep)
# raster cells (0.8 m) per side of a ground patch of one darkness (Scanner._ground_dark): road
# surfaces change at metre scale (patches, repairs, wet and worn stretches), so the far ground a
# grazing beam returns from comes in clumps, not in lone voxels
GROUND_PATCH = 4
# per class id, the class's mean height (m) for the vehicle classes (0: not a vehicle): where a
# parked vehicle's glass begins (_silent_surfaces)
_VEHICLE_HEIGHT = np.zeros(256, np.float32)
for _lab, ((_l, _w, _h), _) in SIZES.items():
    if _lab != C["pedestrian"]:
        _VEHICLE_HEIGHT[_lab] = _h
_LEVELS = 64  # face levels of the beam table (25.6 m above the grid floor: above every beam in range)


def sweep_times(frames: int, sweeps_per_frame: int) -> np.ndarray:
    """Sweep times in keyframe units: every keyframe and ``sweeps_per_frame - 1`` between each pair."""
    t = np.arange((frames - 1) * sweeps_per_frame + 1) / sweeps_per_frame
    return t


@dataclass
class ScanHits:
    """What the lidar saw over a whole scene.

    ``static``: (NX * NY,) uint16 over the world raster's cells, bit k = a return in z level k;
    ``agents``: per moving-agent index, (K, 3) int16 unique cells of the box frame (0.2 m; x along
    the heading, y across, z above the ground under the box centre)."""

    static: np.ndarray
    agents: dict[int, np.ndarray]


class Scanner:
    """Precomputes the sweep geometry and the world's per-cell floor / canopy levels, then casts sweeps.

    Every face a beam can be stopped by is a voxel boundary (the world is labelled in voxels), so
    per cell three small level numbers describe it (floor top, canopy bottom and top) and, per
    sweep, one (range sample, level) table of beam bits answers "which beams pass below this
    face here". The sensor sits at its raster cell's centre (0.1 m at most from the true mount),
    so a sample's raster cell is the sensor's plus a precomputed offset."""

    def __init__(self, world: WorldRaster, grid: GridSpec):
        self.world = world
        self.Z = grid.shape[2]
        self.zmin = grid.range_min[2]
        self.vz = grid.voxel_size[2]
        A, dr = int(LIDAR["azimuths"]), float(LIDAR["dr"])
        self.r = (np.arange(int(LIDAR["max_range"] / dr)) + 1.0) * dr
        az = (np.arange(A) + 0.5) * (2 * np.pi / A)
        ox = np.cos(az)[None, :] * self.r[:, None]
        oy = np.sin(az)[None, :] * self.r[:, None]
        ny = world.shape[1]
        # index arrays are intp throughout: numpy gathers with int32 indices ~4x slower (it casts them first)
        self.off = (np.floor(ox / RES + 0.5).astype(np.intp) * ny + np.floor(oy / RES + 0.5).astype(np.intp))
        self.ox, self.oy = ox.astype(np.float32), oy.astype(np.float32)
        self.row = (np.arange(len(self.r), dtype=np.intp) * _LEVELS)[:, None]
        self.tan_b = np.tan(np.radians(np.linspace(LIDAR["fov_down"], LIDAR["fov_up"], int(LIDAR["beams"]))))
        self._cell_levels()

    def _cell_levels(self) -> None:
        """Per world cell, with the voxel rounding of ``FrameRenderer.semantics`` (so a return lands on
        a labelled voxel): ``word`` packs floor top + 1, canopy bottom, canopy top + 1 (levels, 0 =
        none) for the beam test; ``levels`` = (ground or stack bottom, floor top, canopy bottom,
        canopy top, each + 1 in a byte of one word) for placing a return."""
        w = self.world
        gh = w.gh.ravel()
        has_g = w.gcls.ravel() != NO_GROUND
        kg = ground_level(gh, self.zmin, self.vz)
        has_o = w.ocls.ravel() != NONE
        olo, ohi = voxel_span(w.obot.ravel() + gh, w.otop.ravel() + gh, self.zmin, self.vz)
        none = -1.0
        ktop = np.maximum(np.where(has_g, kg, none), np.where(has_o, ohi - 1, none))
        kbot = np.where(has_g, kg, olo)
        has_c = w.ctop.ravel() > w.cbot.ravel()
        clo, chi = voxel_span(w.cbot.ravel() + gh, w.ctop.ravel() + gh, self.zmin, self.vz)
        chi = chi - 1
        top_l = np.clip(ktop + 1, 0, _LEVELS - 1)  # 0: nothing stands here (building interiors)
        c_lo = np.where(has_c, np.clip(clo, 1, _LEVELS - 1), 0)
        c_hi = np.where(has_c, np.clip(chi + 1, 1, _LEVELS - 1), 0)
        self.word = (top_l.astype(np.uint32) | (c_lo.astype(np.uint32) << 8) | (c_hi.astype(np.uint32) << 16))
        # levels + 1 in one byte each (a return below the grid or above level 254 is dropped anyway)
        lv = [np.clip(v + 1, 0, 255).astype(np.uint32) for v in (kbot, ktop, clo, chi)]
        self.levels = lv[0] | (lv[1] << 8) | (lv[2] << 16) | (lv[3] << 24)

    def _table(self, zs: float) -> np.ndarray:
        """(R * _LEVELS,) uint64: bit b set where beam b passes at or below level face k at range r."""
        face = self.zmin + np.arange(_LEVELS) * self.vz
        slope = (face[None, :] - zs) / self.r[:, None]
        n = np.searchsorted(self.tan_b, slope, side="right").astype(np.uint64)
        t = np.left_shift(np.uint64(1), n) - np.uint64(1)
        t[:, 0] = 0  # level 0 is "no face"
        return t.ravel()

    def sweep(
        self, sx: float, sy: float, zs: float, agents: list[tuple[int, AgentPose]], acc: np.ndarray, agent_hits: dict,
        seed: int = 0,
    ) -> None:
        """Cast one sweep from sensor (sx, sy, zs) (world) and record its first returns.

        A ground return at a grazing beam comes back only where (slope / GRAZING_SLOPE)^2 exceeds the
        darkness of the ground patch it falls on (the laser's echo off asphalt fades with incidence;
        ``_ground_dark``, a hash of (``seed``, patch): pass the same seed for every sweep of a scene)."""
        w = self.world
        nx, ny = w.shape
        i0 = min(max(int((sx - w.x0) / RES), 0), nx - 1)
        j0 = min(max(int((sy - w.y0) / RES), 0), ny - 1)
        sxq, syq = w.x0 + (i0 + 0.5) * RES, w.y0 + (j0 + 0.5) * RES
        cell = self.off + (i0 * ny + j0)
        np.clip(cell, 0, nx * ny - 1, out=cell)
        word = self.word[cell]
        floor_l = (word & np.uint32(0xFF)).astype(np.int32)
        owner = self._agents_into_floor(floor_l, sxq, syq, agents)
        table = self._table(zs)
        floor_bits = table[self.row + floor_l]
        hit = floor_bits
        canopy = np.flatnonzero(word > np.uint32(0xFF))  # most samples have no tree crown over them
        if len(canopy):
            wc = word.ravel()[canopy]
            rc = self.row.ravel()[canopy // word.shape[1]]
            c_lo = ((wc >> np.uint32(8)) & np.uint32(0xFF)).astype(np.int32)
            c_hi = (wc >> np.uint32(16)).astype(np.int32)
            hit = floor_bits.copy()
            hit.ravel()[canopy] |= table[rc + c_hi] & ~table[rc + c_lo]
        first = _first_hits(hit)
        flat = np.flatnonzero(first)
        if not len(flat):
            return
        row, beam = _set_bits(first.ravel()[flat])
        fr = flat[row]  # flat (range, azimuth) sample of each return: 1-D gathers below (2-D ones are slower)
        z = zs + self.tan_b[beam] * self.r[fr // first.shape[1]]
        on_floor = (floor_bits.ravel()[fr] >> beam.astype(np.uint64)) & np.uint64(1) == 1
        who = np.where(on_floor, owner.ravel()[fr], -1)
        st = who < 0
        c = cell.ravel()[fr[st]]
        lv = self.levels[c]
        lo = np.where(on_floor[st], lv, lv >> np.uint32(16))  # (bottom, top) of the stack or the crown
        k = np.floor((z[st] - self.zmin) / self.vz).astype(np.intp)
        k = np.clip(k, (lo & np.uint32(0xFF)).astype(np.int32) - 1, ((lo >> np.uint32(8)) & np.uint32(0xFF)).astype(np.int32) - 1)
        ok = (k >= 0) & (k < self.Z)
        ground = on_floor[st] & (k == (lv & np.uint32(0xFF)).astype(np.int32) - 1)
        if ground.any():
            slope = self.tan_b[beam[st][ground]]
            ok[ground] &= self._ground_dark(c[ground], seed) < np.minimum((slope / GRAZING_SLOPE) ** 2, 1.0)
        np.put(acc, c[ok] * acc.shape[1] + k[ok], True)  # acc[c, k] = True
        if not st.all():
            ag = ~st
            fa = fr[ag]
            self._agent_returns(who[ag], sxq + self.ox.ravel()[fa], syq + self.oy.ravel()[fa], z[ag], agents, agent_hits)

    def _ground_dark(self, cells: np.ndarray, seed: int) -> np.ndarray:
        """Per ground cell, how dark its patch is (uniform in [0, 1), fixed over the scene): a
        grazing beam's echo comes back when (slope / GRAZING_SLOPE)^2 exceeds it. The patch (a
        ``GROUND_PATCH`` block of the raster: worn or fresh asphalt, a wet or oily stretch, grass
        or gravel) is the same surface for every sweep, so one that is too dark for a 3 deg beam
        stays dark for every other 3 deg beam: accumulating sweeps does not fill in the far ground,
        only driving closer does (a per-sweep coin would, which a real lidar does not)."""
        ny = self.world.shape[1]
        ii, jj = np.divmod(cells.astype(np.int64), ny)
        block = ((ii // GROUND_PATCH) * (ny // GROUND_PATCH + 1) + jj // GROUND_PATCH).astype(np.uint64)
        u = _mix64(block ^ _mix64(np.full(1, seed, np.uint64))) >> np.uint64(11)
        return u.astype(np.float64) / 2.0**53

    def _agents_into_floor(self, floor_l: np.ndarray, sx: float, sy: float, agents: list[tuple[int, AgentPose]]) -> np.ndarray:
        """Raise the floor levels to the agents' tops inside their footprints; (R, A) int32 owner
        (the agent's slot in ``agents``, -1 where the static world is the floor).

        All agents of the sweep at once: every (range, azimuth) sample of each agent's angular
        window is one element, and where footprints overlap the highest top wins (the earliest slot
        among equal tops), what raising the floor agent by agent would leave."""
        owner = np.full(floor_l.shape, -1, np.int32)
        win = self._agent_windows(sx, sy, agents, floor_l.shape)
        if win is None:
            return owner
        flat, slot, p = win
        px = self.ox.ravel()[flat] - p["ex"]  # float32, as the agent's offset is
        py = self.oy.ravel()[flat] - p["ey"]
        lx = p["c"] * px + p["s"] * py  # float64 (the heading's cosine and sine are)
        ly = -p["s"] * px + p["c"] * py
        m = (np.abs(lx) <= p["half_l"]) & (np.abs(ly) <= p["half_w"])
        flat, slot, lx = flat[m], slot[m], lx[m]
        top = p["z0"][m] + vehicle_top_profile(p["label"][m], lx, p["length"][m], p["height"][m])
        lev = np.clip(np.floor((top - self.zmin) / self.vz + 0.5), 1, _LEVELS - 1).astype(np.int32)
        fl = floor_l.ravel()
        up = lev > fl[flat]
        flat, slot, lev = flat[up], slot[up], lev[up]
        if not len(flat):
            return owner
        order = np.lexsort((slot, -lev, flat))  # per sample: highest top first, then the earliest slot
        flat, slot, lev = flat[order], slot[order], lev[order]
        first = np.ones(len(flat), bool)
        first[1:] = flat[1:] != flat[:-1]
        fl[flat[first]] = lev[first]
        owner.ravel()[flat[first]] = slot[first]
        return owner

    def _agent_windows(
        self, sx: float, sy: float, agents: list[tuple[int, AgentPose]], shape: tuple[int, int],
    ) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]] | None:
        """The (range, azimuth) samples that may fall on each agent's footprint: the angular window
        of its bounding circle (one azimuth of margin each side) over the ranges the circle spans
        (one range step of margin). Returns the flat sample index, the agent's slot and its
        parameters per element (None when no agent is in reach)."""
        if not agents:
            return None
        R, A = shape
        da = 2 * np.pi / A
        dr = float(LIDAR["dr"])
        pose = [a for _, a in agents]
        ex = np.array([a.x for a in pose]) - sx
        ey = np.array([a.y for a in pose]) - sy
        size = np.array([a.size for a in pose], np.float64)
        d = np.hypot(ex, ey)
        rad = 0.5 * np.hypot(size[:, 0], size[:, 1])
        r0 = np.maximum(((d - rad) / dr).astype(np.int64) - 1, 0)
        r1 = np.minimum(((d + rad) / dr).astype(np.int64) + 1, R)
        seen = (d - rad <= self.r[-1]) & (d > rad + 0.5) & (r1 > r0)
        if not seen.any():
            return None
        slot = np.flatnonzero(seen)
        ex, ey, size, d, rad, r0, r1 = ex[slot], ey[slot], size[slot], d[slot], rad[slot], r0[slot], r1[slot]
        half = np.arcsin(np.minimum(rad / d, 1.0))
        centre = np.arctan2(ey, ex) % (2 * np.pi)
        a_lo = np.floor((centre - half) / da).astype(np.int64)
        na = np.ceil((centre + half) / da).astype(np.int64) + 1 - a_lo
        n = na * (r1 - r0)
        start = np.cumsum(n) - n
        agent = np.repeat(np.arange(len(slot)), n)
        k = np.arange(n.sum()) - start[agent]
        flat = (r0[agent] + k // na[agent]) * A + (a_lo[agent] + k % na[agent]) % A
        yaw = [pose[i].yaw for i in slot]
        per = {
            "ex": ex.astype(np.float32),  # the offset as the float32 sample grid is shifted by it
            "ey": ey.astype(np.float32),
            "c": np.array([np.cos(y) for y in yaw]),  # scalar calls: one agent's heading, as a pose has it
            "s": np.array([np.sin(y) for y in yaw]),
            "half_l": size[:, 0] / 2,
            "half_w": size[:, 1] / 2,
            "length": size[:, 0],
            "height": size[:, 2],
            "z0": np.array([pose[i].z0 for i in slot], np.float64).astype(np.float32),
            "label": np.array([pose[i].label for i in slot], np.int64),
        }
        return flat, slot.astype(np.int32)[agent], {key: v[agent] for key, v in per.items()}

    def _agent_returns(self, who: np.ndarray, x: np.ndarray, y: np.ndarray, z: np.ndarray, agents, agent_hits: dict) -> None:
        """Append each hit agent's returns of this sweep, as (K, 3) int16 cells of its box frame."""
        slots, inv = np.unique(who, return_inverse=True)
        pose = [agents[int(k)][1] for k in slots]
        c = np.array([np.cos(a.yaw) for a in pose])[inv]
        s = np.array([np.sin(a.yaw) for a in pose])[inv]
        px = x - np.array([a.x for a in pose], np.float64).astype(x.dtype)[inv]
        py = y - np.array([a.y for a in pose], np.float64).astype(y.dtype)[inv]
        zr = np.clip(z - np.array([a.z0 for a in pose])[inv], 0.0, np.array([a.size[2] for a in pose])[inv])
        cells = np.floor(np.stack([c * px + s * py, -s * px + c * py, zr], -1) / AGENT_CELL).astype(np.int16)
        order = np.argsort(inv, kind="stable")
        for k, part in zip(slots, np.split(cells[order], np.cumsum(np.bincount(inv, minlength=len(slots)))[:-1])):
            agent_hits.setdefault(agents[int(k)][0], []).append(part)


_BIT_OF_POW2_MOD67 = np.full(67, -1, np.int64)  # 2**k mod 67 is distinct for k < 64
_BIT_OF_POW2_MOD67[[(1 << k) % 67 for k in range(64)]] = np.arange(64)


def _set_bits(words: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(word index, bit index) of every set bit of uint64 ``words``: peel the lowest set bit per
    round (a first-return word holds a few beams, so a few rounds over a shrinking array)."""
    idx = np.arange(len(words))
    w = words.copy()
    rows, bits = [], []
    while len(w):
        low = w & (~w + np.uint64(1))
        rows.append(idx)
        bits.append(_BIT_OF_POW2_MOD67[(low % np.uint64(67)).astype(np.int64)])
        w ^= low
        keep = w != 0
        w, idx = w[keep], idx[keep]
    return np.concatenate(rows), np.concatenate(bits)


def _first_hits(hit: np.ndarray) -> np.ndarray:
    """Per azimuth, the bits that are set at a range sample and at no nearer one."""
    first = np.empty_like(hit)
    seen = np.zeros(hit.shape[1], hit.dtype)
    for i in range(len(hit)):
        np.bitwise_and(hit[i], ~seen, out=first[i])
        seen |= hit[i]
    return first


def _interp_poses(xy: np.ndarray, yaw: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
    """Positions (N, 2) and headings (N,) at fractional keyframe time ``t`` (linear, shortest turn)."""
    i0 = min(int(np.floor(t)), xy.shape[1] - 1)
    i1 = min(i0 + 1, xy.shape[1] - 1)
    w = t - i0
    dyaw = np.arctan2(np.sin(yaw[:, i1] - yaw[:, i0]), np.cos(yaw[:, i1] - yaw[:, i0]))
    return xy[:, i0] * (1 - w) + xy[:, i1] * w, yaw[:, i0] + w * dyaw


def scan_scene(
    scanner: Scanner, rng: np.random.Generator, labels: np.ndarray, sizes: np.ndarray, xy: np.ndarray, yaw: np.ndarray,
    sweeps_per_frame: int,
) -> ScanHits:
    """Every sweep of a scene. Row 0 of the (N, T, ...) trajectories is the ego (the sensor, never
    hit); rows 1.. are the moving agents, hit in their own box frames."""
    w = scanner.world
    acc = np.zeros((w.shape[0] * w.shape[1], scanner.Z), bool)
    raw: dict[int, list[np.ndarray]] = {}
    reach = float(LIDAR["max_range"]) + 10.0
    seed = int(rng.integers(2**40))
    for i, t in enumerate(sweep_times(xy.shape[1], sweeps_per_frame)):
        p, h = _interp_poses(xy, yaw, float(t))
        c, s = np.cos(h[0]), np.sin(h[0])
        sx = p[0, 0] + c * LIDAR["x"] - s * LIDAR["y"]
        sy = p[0, 1] + s * LIDAR["x"] + c * LIDAR["y"]
        zs = w.ground_at(p[0, 0], p[0, 1]) + LIDAR["height"]
        near = np.nonzero(np.hypot(p[1:, 0] - sx, p[1:, 1] - sy) < reach)[0] + 1
        z0 = w.gh.ravel()[w.cell_of(p[near, 0], p[near, 1])]
        agents = [
            (int(i), AgentPose(int(labels[i]), float(p[i, 0]), float(p[i, 1]), float(h[i]), tuple(sizes[i]), float(z)))
            for i, z in zip(near, z0)
        ]
        scanner.sweep(float(sx), float(sy), float(zs), agents, acc, raw, seed)
    _silent_surfaces(w, seed, acc, scanner.zmin, scanner.vz)
    words = np.packbits(acc, axis=1, bitorder="little").view("<u2")[:, 0]
    agents = {i: _glass_removed(_unique_cells(np.concatenate(v)), float(sizes[i][2]), seed + i) for i, v in raw.items()}
    return ScanHits(words, agents)


def _glass_removed(cells: np.ndarray, height: float, seed: int) -> np.ndarray:
    """Drop the box-frame cells of an agent that return nothing: windows (the upper part of the
    body, ``SILENT_GLASS``) and dark paint (``SILENT_BODY`` elsewhere), by a hash of the cell.
    Real agents are labelled in pieces for that reason, not only because of the scan pattern."""
    z = (cells[:, 2] + 0.5) * AGENT_CELL
    p = np.where(z > 0.55 * height, SILENT_GLASS, SILENT_BODY)
    key = (cells.astype(np.int64) + 2**15).astype(np.uint64)
    h = _mix64((key[:, 0] << np.uint64(32)) ^ (key[:, 1] << np.uint64(16)) ^ key[:, 2] ^ (np.uint64(seed) << np.uint64(48)))
    return cells[(h >> np.uint64(11)).astype(np.float64) / 2.0**53 >= p]


def _unique_cells(c: np.ndarray) -> np.ndarray:
    """Unique rows of (K, 3) int16 cells (one 1-D unique over packed keys: far faster than axis=0)."""
    k = (c[:, 0].astype(np.int64) + 2**15) << 32 | (c[:, 1].astype(np.int64) + 2**15) << 16 | (c[:, 2].astype(np.int64) + 2**15)
    u = np.unique(k)
    return np.stack([(u >> 32) - 2**15, ((u >> 16) & 0xFFFF) - 2**15, (u & 0xFFFF) - 2**15], -1).astype(np.int16)


def _silent_surfaces(world: WorldRaster, seed: int, acc: np.ndarray, zmin: float, vz: float) -> None:
    """Clear the returns of facade, crown and parked-vehicle voxels that send nothing back to any sweep.

    Glass, dark paint and the gaps of a tree crown return nothing, whatever the angle, so real
    facades and crowns are fragmented (their highest labelled voxel changes from column to
    column), and so are parked vehicles, like the moving ones (``_glass_removed``: ``SILENT_GLASS``
    above 55 % of the class's mean height, ``SILENT_BODY`` below). Decided per 0.4 m block of the
    raster and level (a voxel is silent as a whole) by a hash of (seed, block, level): only the
    facade, crown and vehicle cells are visited."""
    ny = world.shape[1]
    ocls = world.ocls.ravel()
    shell = ((world.ocls == C["manmade"]) & (world.otop > 2.5)).ravel()
    crown = (world.ctop > world.cbot).ravel()
    vehicle = _VEHICLE_HEIGHT[ocls] > 0
    cells = np.flatnonzero(shell | crown | vehicle)
    if not len(cells):
        return
    Z = acc.shape[1]
    p = np.broadcast_to(np.where(shell[cells], SILENT_FACADE, SILENT_CROWN)[:, None], (len(cells), Z))
    veh = vehicle[cells]
    if veh.any():  # a vehicle cell's levels (a crown over a parked car is rare: the vehicle decides)
        z_rel = zmin + (np.arange(Z) + 0.5) * vz - world.gh.ravel()[cells[veh]][:, None]
        p = p.copy()
        p[veh] = np.where(z_rel > 0.55 * _VEHICLE_HEIGHT[ocls[cells[veh]]][:, None], SILENT_GLASS, SILENT_BODY)
    ii, jj = np.divmod(cells, ny)
    block = ((ii // 2) * ((ny + 1) // 2) + jj // 2).astype(np.uint64)
    key = (block[:, None] * np.uint64(Z) + np.arange(Z, dtype=np.uint64)[None, :]) ^ np.uint64(seed)
    u = _mix64(key).astype(np.float64) / 2.0**64
    acc[cells] &= ~(u < p)


def _mix64(x: np.ndarray) -> np.ndarray:
    """A 64-bit integer hash (splitmix64's finaliser): uniform bits from consecutive keys."""
    x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return x ^ (x >> np.uint64(31))
