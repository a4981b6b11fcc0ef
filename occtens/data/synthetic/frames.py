"""One ego-centric Occ3D frame from the world rasters: semantics, mask_lidar, mask_camera.

Labels, two ways. ``observed`` (the default, Occ3D-style): the ego grid takes the scene's
accumulated lidar returns (lidar.py) that fall into it, each with the class of the surface it
hit (``static_codes``, once per scene), plus every agent's box-frame returns placed at its
current box; all other voxels are free. ``semantics`` (``style="clean"``): the ego grid's cell
centres gather the world rasters (nearest cell, 0.2 m), moving agents are rasterized as
oriented boxes, columns are filled by height (ground surface voxel, canopy, object, agent, in
that order of precedence), so every surface is labelled, seen or not.

Visibility is a 2.5-D ray cast from the lidar, vectorized over 1440 azimuths x 0.4 m range
steps. Per column the occupancy reduces to a *floor* (the top of the occupied run that reaches
down to sensor height: ground, cars, buildings) and a *ceiling* (the bottom of anything hanging
above it: tree crowns). Along each ray the running maximum of the floor's elevation slope is the
horizon and the running minimum of the ceiling's is the overhang; a voxel is observed when part
of it lies between them, inside the lidar's vertical field of view (-30.67 .. +10.67 deg) and
range, and the ray through it goes on to hit something (rays into the sky return nothing, which
is why real Occ3D masks leave most of the air unobserved). ``mask_camera`` is the observed set
inside the union of six nuScenes-like camera frustums (mounting positions, yaws and fields of
view of the real rig), so it is a subset of ``mask_lidar`` as in the release. (With
``observed`` labels, generate.py adds every labelled voxel to ``mask_lidar``: each was hit by
some sweep of the scene, as Occ3D's accumulated lidar visibility has it.)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from occtens.grid import GridSpec

from .traffic import C
from .world import NO_GROUND, NONE, WorldRaster, vehicle_top_profile

__all__ = ["CAMERAS", "LIDAR", "AGENT_CELL", "AgentPose", "FrameRenderer", "StaticCodes"]

# (name, x, y, yaw deg, horizontal fov deg, vertical fov deg), ego frame, nuScenes-like rig
CAMERAS = (
    ("CAM_FRONT", 1.70, 0.00, 0.0, 64.6, 39.3),
    ("CAM_FRONT_LEFT", 1.52, 0.49, 55.0, 64.6, 39.3),
    ("CAM_FRONT_RIGHT", 1.55, -0.49, -55.0, 64.6, 39.3),
    ("CAM_BACK_LEFT", 1.03, 0.48, 110.0, 64.6, 39.3),
    ("CAM_BACK_RIGHT", 1.04, -0.48, -110.0, 64.6, 39.3),
    ("CAM_BACK", 0.03, 0.00, 180.0, 90.0, 58.5),
)
CAMERA_HEIGHT = 1.51  # m above the ground under the ego
# lidar: position in the ego frame, height above ground, vertical fov, max range
# lidar: position in the ego frame, height above ground, vertical fov and beams (a Velodyne
# HDL-32E, as on the nuScenes car), max range; azimuths per sweep and range step of the
# simulated sweeps (lidar.py)
LIDAR = dict(
    x=0.94, y=0.0, height=1.84, fov_down=-30.67, fov_up=10.67, max_range=60.0, beams=32, azimuths=1080, dr=0.35,
)

# label codes of the static returns (FrameRenderer.static_codes): class | 32 for ground, | 64 for
# anything else, 0 for nothing, so the largest code of merged cells is the label to keep
_CLASS_BITS, _GROUND_CODE, _OBJECT_CODE = 31, 32, 64
AGENT_CELL = 0.2  # m, resolution of an agent's accumulated lidar returns in its box frame


@dataclass
class StaticCodes:
    """Per world raster cell, a row of ``codes`` ((K + 1, Z) uint8; row K: no returns)."""

    row: np.ndarray  # (NX * NY,) intp
    codes: np.ndarray

    def columns(self, cells: np.ndarray) -> np.ndarray:
        """(*cells.shape, Z) uint8: the code columns of raster cells ``cells`` (flat indices). A
        column is gathered as one Z-byte item, ~10x faster than indexing rows of ``codes``."""
        Z = self.codes.shape[1]
        items = np.ascontiguousarray(self.codes).view(f"V{Z}").ravel()
        return np.take(items, self.row[cells]).view(np.uint8).reshape(*cells.shape, Z)


@dataclass
class AgentPose:
    label: int
    x: float  # world
    y: float
    yaw: float
    size: tuple[float, float, float]
    z0: float  # ground height under the box (world)


def voxel_span(bot: np.ndarray, top: np.ndarray, zmin: float, vz: float) -> tuple[np.ndarray, np.ndarray]:
    """Voxel levels [lo, hi) that a body from height ``bot`` to ``top`` (world z) occupies:
    rounded to the nearest voxel boundary, at least one voxel. The one rounding rule of every
    non-ground layer (the labels, the lidar's faces and where its returns land)."""
    lo = np.floor((bot - zmin) / vz + 0.5)
    return lo, np.maximum(np.floor((top - zmin) / vz + 0.5), lo + 1)


def ground_level(gh: np.ndarray, zmin: float, vz: float) -> np.ndarray:
    """The voxel level holding the ground surface at height ``gh``."""
    return np.floor((gh - zmin) / vz)


class FrameRenderer:
    """Precomputes everything that depends only on the grid geometry, then renders frames."""

    def __init__(self, grid: GridSpec, n_azimuth: int = 1440):
        self.grid = grid
        X, Y, Z = grid.shape
        self.vx, self.vy, self.vz = grid.voxel_size
        self.xc = grid.voxel_centers(0)
        self.yc = grid.voxel_centers(1)
        self.z_lo = grid.range_min[2] + np.arange(Z) * self.vz
        self.z_hi = self.z_lo + self.vz
        self.zmin = grid.range_min[2]
        self.Z = Z
        # static return code -> label: its class bits, free where the code is 0 (no return)
        self._code_label = (np.arange(256) & _CLASS_BITS).astype(np.uint8)
        self._code_label[0] = grid.free_index
        self.cx = np.repeat(self.xc, Y).reshape(X, Y)
        self.cy = np.tile(self.yc, X).reshape(X, Y)
        # ---- lidar polar sampling
        lx, ly = LIDAR["x"], LIDAR["y"]
        self.dr = 0.4
        self.na = n_azimuth
        rmax = float(np.hypot(np.abs(grid.range_min[0]) + abs(lx), np.abs(grid.range_min[1]))) + 1.0
        r_s = (np.arange(int(rmax / self.dr)) + 1.0) * self.dr  # (R,)
        az = (np.arange(n_azimuth) + 0.5) * (2 * np.pi / n_azimuth) - np.pi
        sx = lx + np.cos(az)[:, None] * r_s[None, :]
        sy = ly + np.sin(az)[:, None] * r_s[None, :]
        ix = np.floor((sx - grid.range_min[0]) / self.vx).astype(np.int64)
        iy = np.floor((sy - grid.range_min[1]) / self.vy).astype(np.int64)
        ok = (ix >= 0) & (ix < X) & (iy >= 0) & (iy < Y)
        # (R, A): range-major so that the running max/min along range is a row-wise ufunc
        self.ray_flat = np.ascontiguousarray(np.where(ok, ix * Y + iy, X * Y).T)  # X*Y: "outside"
        self.r_s = r_s
        self.inv_rs = (1.0 / r_s).astype(np.float32)[:, None]
        self.tan_down = float(np.tan(np.radians(LIDAR["fov_down"])))
        self.tan_up = float(np.tan(np.radians(LIDAR["fov_up"])))
        # ---- per column: polar coordinates from the lidar
        dx, dy = self.cx - lx, self.cy - ly
        self.col_r = np.hypot(dx, dy)
        a_idx = np.floor((np.arctan2(dy, dx) + np.pi) / (2 * np.pi / n_azimuth)).astype(np.int64) % n_azimuth
        # horizon strictly before the column: last ray sample at least 0.45 m nearer
        r_idx = np.floor((self.col_r - 0.45) / self.dr).astype(np.int64) - 1
        self.col_rprev = r_idx  # -1: nothing before
        self.col_rhere = np.clip(np.floor(self.col_r / self.dr).astype(np.int64) - 1, 0, len(r_s) - 1)
        # the same as flat indices into the (R, A) ray arrays: one 1-D take per lookup instead of a
        # 2-D fancy index (several times faster)
        self.col_prev_flat = np.maximum(r_idx, 0) * n_azimuth + a_idx
        self.col_here_flat = self.col_rhere * n_azimuth + a_idx
        # ---- cameras: per column, the largest vertical half-extent (m per m of depth) among the
        # cameras that see it horizontally; all cameras share one height, so the union of their
        # vertical intervals is the widest one.
        half = np.zeros((X, Y))
        for _, cxm, cym, yaw, hfov, vfov in CAMERAS:
            ddx, ddy = self.cx - cxm, self.cy - cym
            c, s = np.cos(np.radians(yaw)), np.sin(np.radians(yaw))
            fwd = c * ddx + s * ddy
            lat = -s * ddx + c * ddy
            inh = (fwd > 0.3) & (np.abs(lat) <= np.tan(np.radians(hfov / 2)) * fwd)
            half = np.maximum(half, np.where(inh, np.tan(np.radians(vfov / 2)) * fwd, 0.0))
        self.cam_half = half  # (X, Y) metres; 0 = seen by no camera
        self.kz = np.arange(Z)
        self.kz8 = np.arange(Z, dtype=np.int8)

    # ------------------------------------------------------------------ semantics
    def semantics(
        self, world: WorldRaster, ego_x: float, ego_y: float, ego_yaw: float, agents: list[AgentPose]
    ) -> tuple[np.ndarray, float]:
        """(X, Y, Z) uint8 labels in the ego frame, and the ground height under the ego (world z)."""
        wx, wy = self._world_xy(ego_x, ego_y, ego_yaw)
        flat = world.cell_of(wx, wy)
        hts, cls2 = world.packed()
        h = hts[flat]  # (X, Y, 5): one row gather instead of five
        c2 = cls2[flat]
        gcls, ocls = c2[..., 0], c2[..., 1]
        gh = h[..., 0]
        obot, otop = h[..., 1] + gh, h[..., 2] + gh
        cbot, ctop = h[..., 3] + gh, h[..., 4] + gh
        dcls, dbot, dtop = self._agent_layer(gcls.shape, ego_x, ego_y, ego_yaw, agents)
        sem = self._fill_columns(gh, gcls, (
            (np.uint8(C["vegetation"]), cbot, ctop, ctop > cbot),
            (ocls, obot, otop, ocls != NONE),
            (dcls, dbot, dtop, dcls != NONE),
        ))
        g_ego = world.ground_at(ego_x, ego_y)
        return sem, g_ego

    def _agent_layer(
        self, shape: tuple[int, int], ego_x: float, ego_y: float, ego_yaw: float, agents: list[AgentPose]
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The moving agents as one dynamic layer of :meth:`semantics`: per column the class, bottom
        and top (world z) of the oriented box covering it (NONE where none does)."""
        c, s = np.cos(ego_yaw), np.sin(ego_yaw)
        dcls = np.full(shape, NONE, np.uint8)
        dbot = np.zeros(shape, np.float32)
        dtop = np.zeros(shape, np.float32)
        for a in agents:
            ddx, ddy = a.x - ego_x, a.y - ego_y
            ex = c * ddx + s * ddy
            ey = -s * ddx + c * ddy
            r = 0.5 * float(np.hypot(a.size[0], a.size[1])) + 0.4
            i0 = int(np.floor((ex - r - self.grid.range_min[0]) / self.vx))
            i1 = int(np.ceil((ex + r - self.grid.range_min[0]) / self.vx))
            j0 = int(np.floor((ey - r - self.grid.range_min[1]) / self.vy))
            j1 = int(np.ceil((ey + r - self.grid.range_min[1]) / self.vy))
            i0, j0 = max(i0, 0), max(j0, 0)
            i1, j1 = min(i1, len(self.xc)), min(j1, len(self.yc))
            if i0 >= i1 or j0 >= j1:
                continue
            yl = a.yaw - ego_yaw
            px = self.xc[i0:i1][:, None] - ex
            py = self.yc[j0:j1][None, :] - ey
            cl, sl = np.cos(yl), np.sin(yl)
            lx = cl * px + sl * py
            ly = -sl * px + cl * py
            m = (np.abs(lx) <= a.size[0] / 2) & (np.abs(ly) <= a.size[1] / 2)
            if not m.any():
                continue
            top = vehicle_top_profile(a.label, lx, a.size[0], a.size[2])
            dc = dcls[i0:i1, j0:j1]
            dc[m] = a.label
            dbot[i0:i1, j0:j1][m] = a.z0
            dtop[i0:i1, j0:j1][m] = a.z0 + top[m]
        return dcls, dbot, dtop

    def _fill_columns(self, gh: np.ndarray, gcls: np.ndarray, layers: tuple) -> np.ndarray:
        """Labels of every column from its ground surface and ``layers`` of (class, bottom, top, present).

        Per column one voxel-index span per layer, as a 16-bit mask (cheap (X, Y) integer ops),
        expanded once per layer; later layers overwrite earlier ones, so the order of ``layers``
        is the order of precedence.
        """
        Z = self.Z
        sem = np.full((*gcls.shape, Z), self.grid.free_index, np.uint8)
        # ground: the voxel holding the surface
        kg = ground_level(gh, self.zmin, self.vz).astype(np.int32)
        g_bits = np.where((kg >= 0) & (kg < Z) & (gcls != NO_GROUND), np.int32(1) << np.clip(kg, 0, Z - 1), 0)
        np.copyto(sem, gcls[..., None], where=_unpack(g_bits, Z).view(bool))
        # canopy, object, agent: voxels k with round(bot) <= k < max(round(top), round(bot) + 1)
        for cls_, bot, top, present in layers:
            lo, hi = voxel_span(bot, top, self.zmin, self.vz)
            lo = np.clip(lo, -1, Z + 1).astype(np.int32)
            hi = np.where(present, np.clip(hi, -1, Z + 1), -1).astype(np.int32)
            m = _unpack(_range_bits(lo, hi - 1, Z), Z).view(bool)
            np.copyto(sem, cls_[..., None] if np.ndim(cls_) else cls_, where=m)
        return sem

    def _world_xy(self, ego_x: float, ego_y: float, ego_yaw: float) -> tuple[np.ndarray, np.ndarray]:
        """World coordinates of the ego grid's (X, Y) cell centres."""
        c, s = np.cos(ego_yaw), np.sin(ego_yaw)
        return ego_x + c * self.cx - s * self.cy, ego_y + s * self.cx + c * self.cy

    def static_codes(self, world: WorldRaster, static_hits: np.ndarray) -> "StaticCodes":
        """The labels of a scene's static returns, worked out once per scene for the raster cells
        that hold any: per (cell, level) the class by the layer rules of :meth:`semantics` (object
        over crown over ground), coded so that a larger code wins when cells are merged.

        ``static_hits`` is (NX * NY,) uint16 (bit k: a return in level k)."""
        cells = np.flatnonzero(static_hits)
        row = np.full(len(static_hits), len(cells), np.intp)  # the last row of codes is all "nothing"
        row[cells] = np.arange(len(cells), dtype=np.intp)
        j, k = np.nonzero(_unpack(static_hits[cells], self.Z))
        hts, cls2 = world.packed()
        h, c2 = hts[cells[j]], cls2[cells[j]]
        gh = h[:, 0]
        o_lo, o_hi = voxel_span(h[:, 1] + gh, h[:, 2] + gh, self.zmin, self.vz)
        c_lo, c_hi = voxel_span(h[:, 3] + gh, h[:, 4] + gh, self.zmin, self.vz)
        in_obj = (c2[:, 1] != NONE) & (k >= o_lo) & (k < o_hi)
        in_crown = (h[:, 4] > h[:, 3]) & (k >= c_lo) & (k < c_hi)
        on_ground = (c2[:, 0] != NO_GROUND) & (k == ground_level(gh, self.zmin, self.vz))
        code = np.where(
            in_obj, _OBJECT_CODE + c2[:, 1].astype(np.int32),
            np.where(in_crown, _OBJECT_CODE + C["vegetation"], np.where(on_ground, _GROUND_CODE + c2[:, 0].astype(np.int32), 0)),
        )
        codes = np.zeros((len(cells) + 1, self.Z), np.uint8)
        codes[j, k] = code
        return StaticCodes(row, codes)

    def observed(
        self, world: WorldRaster, static: "StaticCodes", agent_hits: dict[int, np.ndarray],
        ego_x: float, ego_y: float, ego_yaw: float, agents: list[tuple[int, AgentPose]],
    ) -> tuple[np.ndarray, float]:
        """Occ3D-style labels: the static world's class at the voxels the scene's lidar returns fell
        into, the agents' accumulated returns at their current boxes, everything else free; and
        the ground height under the ego (world z).

        An ego voxel takes the returns of the four 0.2 m raster cells it covers (``static``, from
        :meth:`static_codes`); where they disagree, a non-ground class wins over a ground one.
        ``agent_hits[i]``: (K, 3) box-frame cells of agent i."""
        wx, wy = self._world_xy(ego_x, ego_y, ego_yaw)
        half = 0.25 * self.vx  # the four raster cells around the voxel centre
        code = np.zeros((*self.cx.shape, self.Z), np.uint8)
        for ox in (-half, half):
            for oy in (-half, half):
                np.maximum(code, static.columns(world.cell_of(wx + ox, wy + oy)), out=code)
        sem = np.take(self._code_label, code)  # code & _CLASS_BITS, free where no return (2x np.where)
        for idx, a in agents:
            cells = agent_hits.get(idx)
            if cells is not None:
                self._place_agent(sem, cells, a, ego_x, ego_y, ego_yaw)
        return sem, world.ground_at(ego_x, ego_y)

    def _place_agent(self, sem: np.ndarray, cells: np.ndarray, a: AgentPose, ego_x: float, ego_y: float, ego_yaw: float) -> None:
        """Write an agent's box-frame return cells into ``sem`` at its pose (ego frame)."""
        loc = (cells.astype(np.float32) + 0.5) * AGENT_CELL
        c, s = np.cos(a.yaw - ego_yaw), np.sin(a.yaw - ego_yaw)
        ce, se = np.cos(ego_yaw), np.sin(ego_yaw)
        ex = ce * (a.x - ego_x) + se * (a.y - ego_y)
        ey = -se * (a.x - ego_x) + ce * (a.y - ego_y)
        X, Y, Z = sem.shape
        ix = np.floor((ex + c * loc[:, 0] - s * loc[:, 1] - self.grid.range_min[0]) / self.vx).astype(np.int64)
        iy = np.floor((ey + s * loc[:, 0] + c * loc[:, 1] - self.grid.range_min[1]) / self.vy).astype(np.int64)
        iz = np.floor((a.z0 + loc[:, 2] - self.zmin) / self.vz).astype(np.int64)
        ok = (ix >= 0) & (ix < X) & (iy >= 0) & (iy < Y) & (iz >= 0) & (iz < Z)
        sem[ix[ok], iy[ok], iz[ok]] = a.label

    # ------------------------------------------------------------------ visibility
    def masks(self, sem: np.ndarray, ground_ego: float) -> tuple[np.ndarray, np.ndarray]:
        """(mask_lidar, mask_camera), each (X, Y, Z) uint8 0/1, from the labels alone.

        Work is per column: each column's occupancy is packed into a 16-bit word, every slope
        test becomes a voxel-index threshold (voxel k is above a line of slope s at range r iff
        z_hi(k) > zs + s r), the visible set of a column is a bit mask built from those
        thresholds, and one ``unpackbits`` expands the masks to voxels.
        """
        X, Y, Z = sem.shape
        if Z != 16:  # pragma: no cover - Occ3D grids have 16 levels
            raise ValueError(f"visibility model packs columns into 16 bits, grid has Z={Z}")
        zs = ground_ego + LIDAR["height"]
        occ = sem != self.grid.free_index
        occ_w = _pack_columns(occ)  # (X, Y) int32, bit k = voxel k occupied
        floor_z, ceil_z = self._floor_ceiling(occ_w, zs, Z)
        lidar_w = self._lidar_bits(floor_z, ceil_z, occ_w, zs, Z)
        # cameras: |z_mid - zc| <= half-extent of the widest camera seeing the column
        zc = ground_ego + CAMERA_HEIGHT
        c_lo = np.ceil(self._kidx(zc - self.cam_half, Z) - 0.5).astype(np.int32)
        c_hi = np.floor(self._kidx(zc + self.cam_half, Z) - 0.5).astype(np.int32)
        c_hi = np.where(self.cam_half > 0, c_hi, -1)
        cam_w = lidar_w & _range_bits(c_lo, c_hi, Z)
        return _unpack(lidar_w, Z), _unpack(cam_w, Z)

    def _kidx(self, z: np.ndarray, Z: int) -> np.ndarray:
        """Metric height -> fractional voxel index, clipped: the unit of every threshold in :meth:`masks`.

        (No NaN can reach here: every input is finite or a same-signed infinity.)"""
        inv = 1.0 / self.vz
        return np.clip((z - self.zmin) * inv, -2.0, Z + 2.0)

    def _floor_ceiling(self, occ_w: np.ndarray, zs: float, Z: int) -> tuple[np.ndarray, np.ndarray]:
        """Per column the *floor* (top of the occupied run reaching down to sensor height ``zs``,
        -inf if none) and the *ceiling* (bottom of what hangs above it, +inf if nothing), float32."""
        full = (1 << Z) - 1
        high, low = _HIGH_BIT, _LOW_BIT
        # the occupied run that reaches down to the sensor height: its top is the floor
        ks = int(np.clip(np.floor((zs - self.zmin) / self.vz), -1, Z - 1))
        below = occ_w & ((1 << (ks + 1)) - 1)
        kb = high[below]  # highest occupied voxel at or below the sensor, -1 if none
        free_above = (~occ_w & full) & ~((1 << (kb + 1)) - 1)
        run_top = low[free_above]  # first free voxel above the run (Z if none)
        has_below = below > 0
        floor_z = np.where(has_below, self.zmin + run_top * self.vz, -np.inf).astype(np.float32)
        above = occ_w & ~((1 << run_top) - 1)
        ceil_z = np.where(above > 0, self.zmin + low[above] * self.vz, np.inf).astype(np.float32)
        return floor_z, ceil_z

    def _lidar_bits(self, floor_z: np.ndarray, ceil_z: np.ndarray, occ_w: np.ndarray, zs: float, Z: int) -> np.ndarray:
        """Per column the bit mask of voxels the lidar observes: between the horizon and the overhang
        of the rays before it, inside the vertical field of view and range, on a ray that goes on
        to hit something (or occupied)."""
        # rays (R, A): floor / ceiling elevation slopes, running horizon / overhang along range
        fz = np.take(np.concatenate([floor_z.ravel(), np.float32([-np.inf])]), self.ray_flat)
        cz = np.take(np.concatenate([ceil_z.ravel(), np.float32([np.inf])]), self.ray_flat)
        s_floor = (fz - np.float32(zs)) * self.inv_rs
        s_ceil = (cz - np.float32(zs)) * self.inv_rs
        horizon = _running(np.maximum, s_floor)
        overhang = _running(np.minimum, s_ceil)
        # does a ray go on to hit something at or beyond range step i? (reverse accumulations)
        far_floor = _running(np.maximum, s_floor, reverse=True)
        far_ceil = _running(np.minimum, s_ceil, reverse=True)
        rp, prev, here = self.col_rprev, self.col_prev_flat, self.col_here_flat
        H = np.where(rp >= 0, np.take(horizon, prev), -np.inf)
        O = np.where(rp >= 0, np.take(overhang, prev), np.inf)
        FF = np.take(far_floor, here)
        FC = np.take(far_ceil, here)
        r = self.col_r
        with np.errstate(invalid="ignore"):
            # lowest visible voxel: z_hi(k) > zs + max(H, tan(down)) r  <=>  k >= floor(kidx)
            k_lo = np.floor(self._kidx(zs + np.maximum(H, self.tan_down) * r, Z)).astype(np.int32)
            # highest visible voxel: z_lo(k) < zs + min(O, tan(up)) r  <=>  k <= ceil(kidx) - 1
            k_hi = np.ceil(self._kidx(zs + np.minimum(O, self.tan_up) * r, Z)).astype(np.int32) - 1
            # the ray goes on to hit a floor (z_lo(k) <= zs + FF r) or a ceiling (z_hi(k) >= zs + FC r)
            k_hf = np.floor(self._kidx(zs + FF * r, Z)).astype(np.int32)
            k_hc = np.ceil(self._kidx(zs + FC * r, Z)).astype(np.int32) - 1
        k_hi = np.where(r <= LIDAR["max_range"], k_hi, -1)
        vis_w = _range_bits(k_lo, k_hi, Z)
        hit_w = _range_bits(np.zeros_like(k_hf), k_hf, Z) | _range_bits(k_hc, np.full_like(k_hc, Z - 1), Z) | occ_w
        return vis_w & hit_w


_GATHER_BITS = np.uint64(0x0102040810204080)  # multiplying 8 bytes of 0/1 by this gathers them in the top byte


def _pack_columns(occ: np.ndarray) -> np.ndarray:
    """(X, Y, 16) bool -> (X, Y) int32 with bit k set where voxel k is True (8x faster than packbits)."""
    X, Y, Z = occ.shape
    v = np.ascontiguousarray(occ).view(np.uint8).view("<u8")  # (X, Y, 2): 8 voxels per word
    b = ((v * _GATHER_BITS) >> np.uint64(56)).astype(np.int32)
    return b[..., 0] | (b[..., 1] << 8)


def _running(op: np.ufunc, x_RA: np.ndarray, reverse: bool = False) -> np.ndarray:
    """Running ``op`` (max/min) along axis 0. A row loop beats ``op.accumulate(axis=0)`` by ~15x
    here: each step is one vectorized op over the 1440 azimuths."""
    out = np.empty_like(x_RA)
    order = range(len(x_RA) - 1, -1, -1) if reverse else range(len(x_RA))
    prev = None
    for i in order:
        if prev is None:
            out[i] = x_RA[i]
        else:
            op(out[prev], x_RA[i], out=out[i])
        prev = i
    return out


def _bit_tables() -> tuple[np.ndarray, np.ndarray]:
    w = np.arange(1 << 16)
    high = np.full(1 << 16, -1, np.int32)
    low = np.full(1 << 16, 16, np.int32)
    for k in range(16):
        has = (w >> k) & 1 == 1
        high[has] = k  # increasing k: the last write is the highest bit
    for k in range(15, -1, -1):
        has = (w >> k) & 1 == 1
        low[has] = k
    return high, low


_HIGH_BIT, _LOW_BIT = _bit_tables()


def _range_bits(lo: np.ndarray, hi: np.ndarray, Z: int) -> np.ndarray:
    """Per column, the bit mask of voxels lo..hi inclusive (empty when hi < lo), as int32."""
    lo = np.clip(lo, 0, Z)
    hi = np.clip(hi, -1, Z - 1)
    upto_hi = (np.int32(1) << (hi + 1)) - 1
    below_lo = (np.int32(1) << lo) - 1
    return upto_hi & ~below_lo


def _unpack(w: np.ndarray, Z: int) -> np.ndarray:
    """(X, Y) int32 bit masks -> (X, Y, Z) uint8 0/1."""
    b = np.ascontiguousarray(w.astype("<u2")).view(np.uint8).reshape(*w.shape, 2)
    return np.unpackbits(b, axis=-1, bitorder="little")[..., :Z]
