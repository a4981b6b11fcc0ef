"""Numpy software renderer for occupancy grids: an isometric voxel view and a bird's-eye view.

No display, OpenGL or matplotlib: pictures are made on headless training machines and in CI, so
the renderer is plain vectorised numpy (plus Pillow for the few lines and labels drawn on top).

Conventions (docs/architecture.md: Conventions): label grids are ``(X, Y, Z)`` uint8 indexed ``[x, y, z]`` in the ego
frame, x forward, y left, z up, ego at the centre of the x-y plane; the ``GridSpec`` gives the
metric extent, the free class and the palette.

* **BEV** (:func:`render_bev`): one pixel block per column, coloured by the top-most non-free
  class; x forward points **up** in the image and y left points **left** (as seen from above with
  the ego facing up), so ``image[r, c]`` shows column ``x = X - 1 - r``, ``y = Y - 1 - c``.
* **Isometric** (:func:`render_iso`): an orthographic view from a camera swung ``azimuth`` degrees
  around the vertical axis from straight behind the ego and raised ``elevation`` degrees. Every
  visible voxel face (a face whose neighbour is free and that looks at the camera) is rasterised
  as a parallelogram; a z-buffer with exact per-pixel plane depth resolves occlusion. All faces of
  one orientation are translated copies of one parallelogram, so rasterisation is a broadcast over
  (faces x pixels-of-the-bounding-box) with one shared inverse 2x2 map: no Python loop per voxel.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
from PIL import Image, ImageDraw

from occtens.grid import GridSpec

__all__ = [
    "EGO_SIZE",
    "EGO_COLOR",
    "FACE_SHADE",
    "IsoCamera",
    "render_iso",
    "render_bev",
    "top_class_bev",
    "bev_pixel",
    "check_labels",
]

# nuScenes ego box (length along x, width along y), the size the collision metric uses (docs/evaluation.md)
EGO_SIZE = (4.084, 1.85, 1.6)
EGO_COLOR = (225, 30, 45)
EGO_NOSE_COLOR = (255, 235, 235)
BACKGROUND = (255, 255, 255)
BEV_BACKGROUND = (40, 40, 40)

# face orientations: name -> (normal, shade). Top brighter, sides darker, two side families
# distinct so that edges between neighbouring walls read.
EDGE_SHADE = 0.72  # multiplier for pixels on a face border (when edges are drawn)
FACE_SHADE = {"+z": 1.0, "-z": 0.45, "+x": 0.78, "-x": 0.78, "+y": 0.62, "-y": 0.62}
_ORIENTS = ("+z", "-z", "+x", "-x", "+y", "-y")
_NORMALS = {
    "+z": (0, 0, 1),
    "-z": (0, 0, -1),
    "+x": (1, 0, 0),
    "-x": (-1, 0, 0),
    "+y": (0, 1, 0),
    "-y": (0, -1, 0),
}


def check_labels(labels_XYZ: np.ndarray, grid: GridSpec, what: str = "labels") -> np.ndarray:
    """Validate a label grid against ``grid`` and return it as a uint8 array.

    A clear error here beats a broadcasting error deep inside the renderer.
    """
    a = np.asarray(labels_XYZ)
    if a.ndim != 3:
        raise ValueError(f"{what}: expected an (X, Y, Z) label grid, got shape {a.shape}")
    if tuple(a.shape) != tuple(grid.shape):
        raise ValueError(f"{what}: shape {a.shape} does not match grid {grid.name} {grid.shape}")
    if a.dtype != np.uint8:
        if not np.issubdtype(a.dtype, np.integer):
            raise ValueError(f"{what}: labels must be integers, got dtype {a.dtype}")
        if a.size and (a.min() < 0 or a.max() > 255):
            raise ValueError(f"{what}: class ids outside 0..255")
        a = a.astype(np.uint8)
    if a.size and int(a.max()) >= grid.num_classes:
        raise ValueError(
            f"{what}: class id {int(a.max())} out of range for grid {grid.name} "
            f"({grid.num_classes} classes)"
        )
    return a


def _occupancy(labels_XYZ: np.ndarray, grid: GridSpec, mask_XYZ: np.ndarray | None) -> np.ndarray:
    occ = labels_XYZ != grid.free_index
    if mask_XYZ is not None:
        m = np.asarray(mask_XYZ)
        if m.shape != labels_XYZ.shape:
            raise ValueError(f"mask shape {m.shape} does not match labels {labels_XYZ.shape}")
        occ &= m.astype(bool)
    return occ


# ====================================================================== BEV
def top_class_bev(
    labels_XYZ: np.ndarray, grid: GridSpec, mask_XYZ: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Top-most non-free class of every column.

    Returns ``(cls_XY uint8, ztop_XY int64)``; empty columns get ``cls = free_index`` and
    ``ztop = -1``.
    """
    occ = _occupancy(labels_XYZ, grid, mask_XYZ)
    Z = occ.shape[2]
    # argmax over the z-reversed axis finds the highest occupied voxel
    rev = occ[:, :, ::-1]
    any_ = rev.any(axis=2)
    ztop = Z - 1 - rev.argmax(axis=2)
    ztop = np.where(any_, ztop, -1)
    cls = np.take_along_axis(labels_XYZ, np.clip(ztop, 0, Z - 1)[..., None], axis=2)[..., 0]
    cls = np.where(any_, cls, grid.free_index).astype(np.uint8)
    return cls, ztop


def bev_pixel(xy_N2: np.ndarray, grid: GridSpec, scale: int) -> np.ndarray:
    """Metric ego-frame points (x forward, y left) -> (N, 2) float (col, row) pixel coordinates.

    Row 0 is the far-forward edge (x = x_max); column 0 is the far-left edge (y = y_max).
    """
    xy = np.asarray(xy_N2, dtype=np.float64).reshape(-1, 2)
    xmax, ymax = grid.range_max[0], grid.range_max[1]
    row = (xmax - xy[:, 0]) / grid.voxel_size[0] * scale
    col = (ymax - xy[:, 1]) / grid.voxel_size[1] * scale
    return np.stack([col, row], axis=1)


def render_bev(
    labels_XYZ: np.ndarray,
    grid: GridSpec,
    scale: int = 3,
    height_shade: bool = True,
    ego: bool = True,
    trajectories: Sequence[tuple[np.ndarray, tuple[int, int, int]]] = (),
    mask_XYZ: np.ndarray | None = None,
    background: tuple[int, int, int] = BEV_BACKGROUND,
) -> np.ndarray:
    """Bird's-eye view: ``(X * scale, Y * scale, 3)`` uint8, x forward up, y left left.

    ``height_shade`` darkens low columns (so kerbs, cars and walls separate from the road);
    without it every pixel is exactly the palette colour of its column's top-most class.
    ``trajectories``: ``(points_N2 metres in the ego frame, rgb)`` pairs drawn as polylines from
    the ego origin with a dot per point.
    """
    labels_XYZ = check_labels(labels_XYZ, grid)
    if scale < 1:
        raise ValueError(f"render_bev: scale must be >= 1, got {scale}")
    cls_XY, ztop_XY = top_class_bev(labels_XYZ, grid, mask_XYZ)
    lut = grid.palette_array().astype(np.float32)
    img = lut[cls_XY]  # (X, Y, 3)
    if height_shade:
        Z = grid.shape[2]
        f = 0.65 + 0.35 * np.clip(ztop_XY, 0, Z - 1) / max(Z - 1, 1)
        img = img * f[..., None]
    empty = ztop_XY < 0
    img[empty] = background
    # x forward up, y left left: flip both axes
    img = np.ascontiguousarray(img[::-1, ::-1])
    img = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    if scale > 1:
        img = np.repeat(np.repeat(img, scale, axis=0), scale, axis=1)
    if ego or trajectories:
        img = _draw_bev_overlays(img, grid, scale, ego, trajectories)
    return img


def _draw_bev_overlays(img, grid, scale, ego, trajectories) -> np.ndarray:

    im = Image.fromarray(img)
    d = ImageDraw.Draw(im)
    if ego:
        L, W, _ = EGO_SIZE
        corners = np.array([[L / 2, W / 2], [L / 2, -W / 2], [-L / 2, -W / 2], [-L / 2, W / 2]])
        pc = bev_pixel(corners, grid, scale)
        d.polygon([tuple(p) for p in pc], fill=EGO_COLOR, outline=(0, 0, 0))
        # a pale nose shows the heading
        nose = np.array([[L / 2, W / 2], [L / 2, -W / 2], [L / 2 - 0.3 * L, -W / 2], [L / 2 - 0.3 * L, W / 2]])
        d.polygon([tuple(p) for p in bev_pixel(nose, grid, scale)], fill=EGO_NOSE_COLOR)
    r = max(2, scale)
    for pts, color in trajectories:
        pts = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
        if not len(pts):
            continue
        pp = bev_pixel(np.concatenate([np.zeros((1, 2)), pts]), grid, scale)
        d.line([tuple(p) for p in pp], fill=tuple(color), width=max(2, scale // 2 + 1))
        for p in pp[1:]:
            d.ellipse([p[0] - r, p[1] - r, p[0] + r, p[1] + r], fill=tuple(color), outline=(0, 0, 0))
    return np.asarray(im)


# ====================================================================== isometric
@dataclass(frozen=True)
class IsoCamera:
    """Orthographic camera for :func:`render_iso`, fitted to a grid's bounding box.

    ``azimuth`` (degrees): how far the camera is swung around the vertical axis from straight
    behind the ego (0 = behind, looking forward, so forward is up in the image like the BEV);
    positive swings it towards the ego's right. ``elevation`` (degrees above the horizon, 90 =
    top-down). The scale and offset are chosen so the whole grid box fits ``width x height`` with
    ``margin`` pixels to spare, so every frame of an animation uses the same framing.
    """

    width: int = 800
    height: int = 600
    azimuth: float = 35.0
    elevation: float = 45.0
    margin: int = 8
    # darken voxel face borders: None = automatically when a voxel is >= 6 pixels across
    edges: bool | None = None
    zoom: float = 1.0  # > 1 magnifies around the grid centre (the ego); parts may leave the frame

    def __post_init__(self) -> None:
        if not self.zoom > 0:
            raise ValueError(f"IsoCamera: zoom must be > 0, got {self.zoom}")
        if self.width < 8 or self.height < 8:
            raise ValueError(f"IsoCamera: width/height must be >= 8, got {self.width}x{self.height}")
        if not 0.0 < self.elevation <= 90.0:
            raise ValueError(f"IsoCamera: elevation must be in (0, 90] degrees, got {self.elevation}")

    def basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(right, up, view direction) unit vectors in the ego frame."""
        az = math.radians(self.azimuth)
        el = math.radians(self.elevation)
        # camera position direction: behind (-x) rotated towards -y (right) by az, raised by el
        c = np.array([-math.cos(el) * math.cos(az), -math.cos(el) * math.sin(az), math.sin(el)])
        d = -c  # looking into the scene
        if abs(d[2]) > 1 - 1e-9:  # straight down: keep forward up in the image
            right = np.array([math.sin(az), -math.cos(az), 0.0])
        else:
            right = np.cross(d, [0.0, 0.0, 1.0])
            right /= np.linalg.norm(right)
        up = np.cross(right, d)
        return right, up, d

    def fit(self, grid: GridSpec) -> "IsoProjection":
        right, up, d = self.basis()
        lo = np.asarray(grid.range_min, dtype=np.float64)
        hi = np.asarray(grid.range_max, dtype=np.float64)
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        u = corners @ right
        v = corners @ up
        avail_w = self.width - 2 * self.margin
        avail_h = self.height - 2 * self.margin
        s = min(avail_w / max(u.max() - u.min(), 1e-9), avail_h / max(v.max() - v.min(), 1e-9)) * self.zoom
        # centre the box in the image
        ox = self.width / 2 - s * (u.max() + u.min()) / 2
        oy = self.height / 2 + s * (v.max() + v.min()) / 2
        return IsoProjection(right=right, up=up, view=d, scale=s, ox=ox, oy=oy, width=self.width, height=self.height)


@dataclass(frozen=True)
class IsoProjection:
    """A fitted camera: metric ego-frame point -> (col, row) pixel, plus depth along the view."""

    right: np.ndarray
    up: np.ndarray
    view: np.ndarray
    scale: float
    ox: float
    oy: float
    width: int
    height: int

    def project(self, p_N3: np.ndarray) -> np.ndarray:
        """(N, 3) metres -> (N, 2) float (col, row); pixel (c, r) covers [c, c+1) x [r, r+1)."""
        p = np.asarray(p_N3, dtype=np.float64).reshape(-1, 3)
        return np.stack([self.scale * (p @ self.right) + self.ox, -self.scale * (p @ self.up) + self.oy], axis=1)

    def project_vec(self, v3: np.ndarray) -> np.ndarray:
        v = np.asarray(v3, dtype=np.float64)
        return np.array([self.scale * (v @ self.right), -self.scale * (v @ self.up)])

    def depth(self, p_N3: np.ndarray) -> np.ndarray:
        return np.asarray(p_N3, dtype=np.float64).reshape(-1, 3) @ self.view


@dataclass(frozen=True)
class _FaceShape:
    """What all translated copies of one projected parallelogram share, worked out once per group.

    ``Einv`` maps pixel offsets to face coordinates (a along e1, b along e2); ``off_K2`` are the
    pixel offsets of the candidate bounding box; ``de1`` / ``de2`` the depth change along each
    edge; ``h_a`` / ``h_b`` the pixel distances between opposite edges (for the edge flag).
    """

    Einv: np.ndarray
    off_K2: np.ndarray
    de1: float
    de2: float
    h_a: float
    h_b: float


def _raster_group(
    proj: IsoProjection,
    origins_N3: np.ndarray,
    e1: np.ndarray,
    e2: np.ndarray,
    cid_N: np.ndarray,
    edge_px: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rasterise N translated copies of the parallelogram (origin, origin+e1, origin+e2, ...).

    Returns (flat pixel index, depth, 2 * colour id + edge flag) of every covered pixel centre.
    A pixel is covered when its centre maps to (a, b) in [0, 1)^2 of the face's own coordinates,
    so faces that tile a plane neither overlap nor leave gaps. The edge flag marks pixels within
    ``edge_px`` pixels of the face's border (drawn darker, so single voxels read when large).
    """
    empty = (np.zeros(0, np.int64), np.zeros(0, np.float64), np.zeros(0, np.int32))
    if len(origins_N3) == 0:
        return empty
    E = np.stack([proj.project_vec(e1), proj.project_vec(e2)], axis=1)  # (2, 2) columns = edges
    det = np.linalg.det(E)
    if abs(det) < 1e-6:  # face seen edge-on: covers no pixel centres
        return empty
    Einv = np.linalg.inv(E)
    o_N2 = proj.project(origins_N3)
    ext = np.stack([np.zeros(2), E[:, 0], E[:, 1], E[:, 0] + E[:, 1]])  # (4, 2) corner offsets
    dmin, dmax = ext.min(0), ext.max(0)
    kw = int(math.ceil(dmax[0] - dmin[0])) + 1
    kh = int(math.ceil(dmax[1] - dmin[1])) + 1
    base_N2 = np.floor(o_N2 + dmin).astype(np.int64)
    # faces whose bounding box misses the image (zoomed views) cost nothing further
    keep = (
        (base_N2[:, 0] + kw > 0) & (base_N2[:, 0] < proj.width) & (base_N2[:, 1] + kh > 0) & (base_N2[:, 1] < proj.height)
    )
    if not keep.all():
        origins_N3, o_N2, base_N2, cid_N = origins_N3[keep], o_N2[keep], base_N2[keep], cid_N[keep]
    gx, gy = np.meshgrid(np.arange(kw), np.arange(kh), indexing="xy")
    off_K2 = np.stack([gx.ravel(), gy.ravel()], axis=1)
    shape = _FaceShape(
        Einv=Einv, off_K2=off_K2, de1=float(e1 @ proj.view), de2=float(e2 @ proj.view),
        h_a=abs(det) / max(np.linalg.norm(E[:, 1]), 1e-9),  # pixel distance between the e2-edges
        h_b=abs(det) / max(np.linalg.norm(E[:, 0]), 1e-9),  # ... and between the e1-edges
    )
    depth0_N = proj.depth(origins_N3)
    # bound the (faces x candidate pixels) temporaries to a few million entries
    chunk = max(1, 2_000_000 // len(off_K2))
    outs = [
        _raster_chunk(proj, shape, o_N2[s0 : s0 + chunk], base_N2[s0 : s0 + chunk], depth0_N[s0 : s0 + chunk],
                      cid_N[s0 : s0 + chunk], edge_px)
        for s0 in range(0, len(o_N2), chunk)
    ]
    if not outs:
        return empty
    if len(outs) == 1:
        return outs[0]
    return tuple(np.concatenate(parts) for parts in zip(*outs))  # type: ignore[return-value]


def _raster_chunk(
    proj: IsoProjection, shape: _FaceShape, o: np.ndarray, base: np.ndarray, depth0: np.ndarray,
    cid_n: np.ndarray, edge_px: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`_raster_group` for one chunk of faces (projected origins ``o``, bounding-box corners
    ``base``), so that the (faces x candidate pixels) temporaries stay bounded."""
    off_K2 = shape.off_K2
    # position of every candidate pixel centre relative to its face origin, (n, K, 2)
    rel = (base + 0.5 - o)[:, None, :] + off_K2[None, :, :]
    ab = rel @ shape.Einv.T  # face coordinates (a along e1, b along e2)
    a, b = ab[..., 0], ab[..., 1]
    px = base[:, None, 0] + off_K2[None, :, 0]
    py = base[:, None, 1] + off_K2[None, :, 1]
    inside = (a >= 0) & (a < 1) & (b >= 0) & (b < 1)
    inside &= (px >= 0) & (px < proj.width) & (py >= 0) & (py < proj.height)
    n_idx, k_idx = np.nonzero(inside)
    a, b = a[n_idx, k_idx], b[n_idx, k_idx]
    depth = depth0[n_idx] + a * shape.de1 + b * shape.de2
    pix = py[n_idx, k_idx] * proj.width + px[n_idx, k_idx]
    cid = cid_n[n_idx].astype(np.int32) * 2
    if edge_px > 0:
        dist = np.minimum(np.minimum(a, 1 - a) * shape.h_a, np.minimum(b, 1 - b) * shape.h_b)
        cid += (dist < edge_px).astype(np.int32)
    return pix, depth, cid


def _face_specs(vs: np.ndarray) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Per orientation: (origin offset from the voxel's min corner, e1, e2), in metres."""
    vx, vy, vz = vs
    X, Y, Zv = np.array([vx, 0, 0]), np.array([0, vy, 0]), np.array([0, 0, vz])
    z0 = np.zeros(3)
    return {
        "+z": (Zv, X, Y),
        "-z": (z0, X, Y),
        "+x": (X, Y, Zv),
        "-x": (z0, Y, Zv),
        "+y": (Y, X, Zv),
        "-y": (z0, X, Zv),
    }


def _exposed(occ: np.ndarray, orient: str) -> np.ndarray:
    """Occupied voxels whose neighbour across face ``orient`` is free (or outside the grid)."""
    axis = "xyz".index(orient[1])
    nb = np.zeros_like(occ)
    src = [slice(None)] * 3
    dst = [slice(None)] * 3
    if orient[0] == "+":
        dst[axis], src[axis] = slice(0, -1), slice(1, None)
    else:
        dst[axis], src[axis] = slice(1, None), slice(0, -1)
    nb[tuple(dst)] = occ[tuple(src)]
    return occ & ~nb


def _ego_ground(occ: np.ndarray, grid: GridSpec) -> float:
    """Height (m) to stand the ego box on: the median top of the lowest occupied voxel near it.

    Datasets differ in where the ground sits in the grid (fixture b has its road higher than
    fixture a), so the ground is measured, not assumed.
    """
    cx = (np.arange(grid.shape[0]) + 0.5) * grid.voxel_size[0] + grid.range_min[0]
    cy = (np.arange(grid.shape[1]) + 0.5) * grid.voxel_size[1] + grid.range_min[1]
    sx = np.abs(cx) < 6.0
    sy = np.abs(cy) < 6.0
    win = occ[sx][:, sy]
    has = win.any(axis=2)
    if not has.any():
        return float(grid.range_min[2])
    lowest = win.argmax(axis=2)[has]
    return float(grid.range_min[2] + (np.median(lowest) + 1) * grid.voxel_size[2])


def _colour_lut(grid: GridSpec) -> np.ndarray:
    """Colour table indexed by the rasteriser's colour id ``2 * (class * 6 + orientation) + edge``.

    Classes are the grid's palette plus two for the ego box (body, nose), shaded per face
    orientation, each followed by its edge-darkened copy.
    """
    base = np.concatenate(
        [grid.palette_array().astype(np.float64), np.array([EGO_COLOR, EGO_NOSE_COLOR], dtype=np.float64)]
    )
    shades = np.array([FACE_SHADE[o] for o in _ORIENTS])
    shaded = base[:, None, :] * shades[None, :, None]  # (C, 6, 3)
    # interleave plain / edge-darkened entries: colour id 2 * (class * 6 + orient) + edge
    lut = np.stack([shaded, shaded * EDGE_SHADE], axis=2)
    return np.clip(np.rint(lut), 0, 255).astype(np.uint8).reshape(-1, 3)


def _faces_camera(orient: str, proj: IsoProjection) -> bool:
    """Whether faces of orientation ``orient`` look at the camera (back faces and edge-on ones do not)."""
    n = np.asarray(_NORMALS[orient], dtype=np.float64)
    return not n @ proj.view >= -1e-9


def _voxel_faces(proj: IsoProjection, occ: np.ndarray, labels_XYZ: np.ndarray, grid: GridSpec,
                 edge_px: float) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Rasterised exposed faces of the occupied voxels, one (pixel, depth, colour id) group per orientation."""
    vs = np.asarray(grid.voxel_size, dtype=np.float64)
    rmin = np.asarray(grid.range_min, dtype=np.float64)
    specs = _face_specs(vs)
    out = []
    for oi, orient in enumerate(_ORIENTS):
        if not _faces_camera(orient, proj):
            continue
        ex = _exposed(occ, orient)
        ijk = np.argwhere(ex)  # (N, 3)
        if not len(ijk):
            continue
        off, e1, e2 = specs[orient]
        origins = rmin + ijk * vs + off
        cls = labels_XYZ[ijk[:, 0], ijk[:, 1], ijk[:, 2]]
        cid = cls.astype(np.int64) * len(_ORIENTS) + oi
        out.append(_raster_group(proj, origins, e1, e2, cid, edge_px))
    return out


def _zbuffer(img: np.ndarray, fragments: list[tuple[np.ndarray, np.ndarray, np.ndarray]], lut: np.ndarray) -> None:
    """Paint the flat ``img`` (pixels x 3) with the nearest of the (pixel, depth, colour id) fragments per pixel."""
    if not fragments:
        return
    pix = np.concatenate([f[0] for f in fragments])
    dep = np.concatenate([f[1] for f in fragments])
    cid = np.concatenate([f[2] for f in fragments])
    if len(pix):
        # z-buffer: the nearest candidate per pixel wins
        order = np.lexsort((dep, pix))
        ps = pix[order]
        first = np.ones(len(ps), dtype=bool)
        first[1:] = ps[1:] != ps[:-1]
        win = order[first]
        img[pix[win]] = lut[cid[win]]


def render_iso(
    labels_XYZ: np.ndarray,
    grid: GridSpec,
    camera: IsoCamera | None = None,
    ego: bool = True,
    mask_XYZ: np.ndarray | None = None,
    background: tuple[int, int, int] = BACKGROUND,
    return_projection: bool = False,
):
    """Isometric (orthographic 3/4) voxel view: ``(camera.height, camera.width, 3)`` uint8.

    Only voxels that are non-free (and inside ``mask_XYZ`` when given, e.g. ``mask_camera``)
    are drawn. ``ego`` adds the ego box (red, pale nose forward) at the grid centre standing on
    the measured ground. With ``return_projection`` also returns the fitted
    :class:`IsoProjection`, so callers (and tests) can find where a 3D point lands.
    """
    labels_XYZ = check_labels(labels_XYZ, grid)
    cam = camera or IsoCamera()
    proj = cam.fit(grid)
    occ = _occupancy(labels_XYZ, grid, mask_XYZ)
    vs = np.asarray(grid.voxel_size, dtype=np.float64)
    lut = _colour_lut(grid)
    edges = cam.edges if cam.edges is not None else proj.scale * float(min(vs)) >= 6.0
    edge_px = 0.6 if edges else 0.0
    fragments = _voxel_faces(proj, occ, labels_XYZ, grid, edge_px)
    if ego:
        fragments.extend(_ego_faces(proj, occ, grid, grid.num_classes, edge_px))
    img = np.empty((cam.height * cam.width, 3), dtype=np.uint8)
    img[:] = background
    _zbuffer(img, fragments, lut)
    img = img.reshape(cam.height, cam.width, 3)
    if return_projection:
        return img, proj
    return img


def _ego_faces(proj: IsoProjection, occ: np.ndarray, grid: GridSpec, n_cls: int, edge_px: float = 0.0):
    """Rasterised faces of the ego box (colour ids n_cls = body, n_cls + 1 = nose)."""
    L, W, H = EGO_SIZE
    z0 = _ego_ground(occ, grid)
    lo = np.array([-L / 2, -W / 2, z0])
    X, Y, Zv = np.array([L, 0, 0]), np.array([0, W, 0]), np.array([0, 0, H])
    nose = 0.3 * L
    faces = [
        ("+z", lo + Zv, np.array([L - nose, 0, 0]), Y, n_cls),
        ("+z", lo + Zv + np.array([L - nose, 0, 0]), np.array([nose, 0, 0]), Y, n_cls + 1),
        ("+x", lo + X, Y, Zv, n_cls),
        ("-x", lo, Y, Zv, n_cls),
        ("+y", lo + Y, X, Zv, n_cls),
        ("-y", lo, X, Zv, n_cls),
    ]
    out = []
    for orient, origin, e1, e2, c in faces:
        if not _faces_camera(orient, proj):
            continue
        oi = _ORIENTS.index(orient)
        out.append(_raster_group(proj, origin[None], e1, e2, np.array([c * len(_ORIENTS) + oi]), edge_px))
    return out
