"""Renderer checks: real fixture frames, BEV colours vs an independent top-class computation,
hand-made grids for placement, orientation and occlusion in the isometric view."""

from __future__ import annotations

import math

import numpy as np
import pytest

from occtens.grid import OCC3D_NUSCENES, GridSpec
from occtens.viz.panels import compose_grid, legend_image, render_view
from occtens.viz.render import (
    BEV_BACKGROUND,
    EDGE_SHADE,
    EGO_COLOR,
    FACE_SHADE,
    IsoCamera,
    bev_pixel,
    render_bev,
    render_iso,
)

G = OCC3D_NUSCENES
FREE = G.free_index

TINY = GridSpec(
    name="tiny",
    shape=(10, 10, 5),
    voxel_size=(0.4, 0.4, 0.4),
    range_min=(-2.0, -2.0, -1.0),
    class_names=("red", "green", "blue", "free"),
    free_index=3,
    palette=((200, 0, 0), (0, 200, 0), (0, 0, 200), (255, 255, 255)),
)


def _empty(grid: GridSpec = TINY) -> np.ndarray:
    return np.full(grid.shape, grid.free_index, np.uint8)


def _shaded(rgb, orient: str) -> np.ndarray:
    return np.clip(np.rint(np.asarray(rgb, float) * FACE_SHADE[orient]), 0, 255).astype(np.uint8)


def _load(nuscenes_fixtures, which: str) -> dict[str, np.ndarray]:
    with np.load(nuscenes_fixtures / f"occ3d_frame_{which}_labels.npz") as z:
        return {k: z[k] for k in z.files}


def _top_class_loop(sem: np.ndarray, free: int) -> np.ndarray:
    """Independent top-most-class computation: sweep z upwards, later (higher) voxels overwrite."""
    top = np.full(sem.shape[:2], free, np.uint8)
    for z in range(sem.shape[2]):
        layer = sem[:, :, z]
        top = np.where(layer != free, layer, top)
    return top


# ---------------------------------------------------------------- real fixtures
@pytest.mark.parametrize("which", ["a", "b"])
def test_fixture_frames_render_iso_and_bev(nuscenes_fixtures, which):
    sem = _load(nuscenes_fixtures, which)["semantics"]
    iso = render_iso(sem, G, IsoCamera(width=640, height=480))
    assert iso.shape == (480, 640, 3) and iso.dtype == np.uint8
    # a street scene fills a good part of the picture with several colours
    assert (iso != 255).any(axis=2).mean() > 0.2
    packed = iso.reshape(-1, 3).astype(np.int64) @ np.array([65536, 256, 1])
    assert len(np.unique(packed)) > 10
    bev = render_bev(sem, G, scale=2)
    assert bev.shape == (400, 400, 3) and bev.dtype == np.uint8
    both = render_view(sem, G, "both", camera=IsoCamera(width=400, height=300))
    assert both.dtype == np.uint8 and both.shape[0] == 300 and both.shape[1] > 400 + 200


@pytest.mark.parametrize("which", ["a", "b"])
def test_bev_colour_is_palette_of_top_class(nuscenes_fixtures, which):
    sem = _load(nuscenes_fixtures, which)["semantics"]
    bev = render_bev(sem, G, scale=1, height_shade=False, ego=False)
    top = _top_class_loop(sem, FREE)
    expected = G.palette_array()[top]
    expected[top == FREE] = BEV_BACKGROUND
    # image row r shows x = X-1-r (forward up), column c shows y = Y-1-c (left left)
    np.testing.assert_array_equal(bev, expected[::-1, ::-1])
    # spot check one column by hand: the highest non-free voxel of column (x, y)
    x, y = np.argwhere(top != FREE)[len(np.argwhere(top != FREE)) // 2]
    zs = np.nonzero(sem[x, y] != FREE)[0]
    assert tuple(bev[G.shape[0] - 1 - x, G.shape[1] - 1 - y]) == G.palette[sem[x, y, zs.max()]]
    # scale repeats blocks
    bev3 = render_bev(sem, G, scale=3, height_shade=False, ego=False)
    np.testing.assert_array_equal(bev3[::3, ::3], bev)


def test_bev_camera_mask_hides_invisible_voxels(nuscenes_fixtures):
    d = _load(nuscenes_fixtures, "a")
    bev = render_bev(d["semantics"], G, scale=1, height_shade=False, ego=False, mask_XYZ=d["mask_camera"])
    masked = np.where(d["mask_camera"].astype(bool), d["semantics"], FREE).astype(np.uint8)
    top = _top_class_loop(masked, FREE)
    expected = G.palette_array()[top]
    expected[top == FREE] = BEV_BACKGROUND
    np.testing.assert_array_equal(bev, expected[::-1, ::-1])


# ---------------------------------------------------------------- BEV orientation and overlays
def test_bev_orientation_forward_up_left_left():
    sem = _empty()
    sem[8, 5, 0] = 0  # far forward (x index 8), y near centre
    sem[5, 8, 0] = 1  # far left (y index 8)
    bev = render_bev(sem, TINY, scale=1, height_shade=False, ego=False)
    X, Y, _ = TINY.shape
    r_red, c_red = np.argwhere((bev == TINY.palette[0]).all(axis=2))[0]
    r_grn, c_grn = np.argwhere((bev == TINY.palette[1]).all(axis=2))[0]
    assert r_red < X // 2  # forward is up
    assert c_grn < Y // 2  # left is left
    assert (r_red, c_red) == (X - 1 - 8, Y - 1 - 5)


def test_bev_ego_marker_and_trajectory():
    sem = np.full(G.shape, FREE, np.uint8)
    pts = np.array([[10.0, 0.0], [20.0, 0.0]])
    bev = render_bev(sem, G, scale=2, trajectories=[(pts, (0, 255, 0))])
    c, r = bev_pixel(np.array([[0.0, -0.3]]), G, 2)[0]  # a point on the ego body behind its nose
    assert tuple(bev[int(r) + 4, int(c)]) == EGO_COLOR
    c, r = bev_pixel(pts[1:], G, 2)[0]
    assert tuple(bev[int(r), int(c)]) == (0, 255, 0)
    assert r < bev.shape[0] / 2  # a forward point is above the ego


# ---------------------------------------------------------------- isometric: placement and colours
def test_iso_single_voxel_faces_at_projected_places():
    sem = _empty()
    i, j, k = 4, 6, 1
    sem[i, j, k] = 2
    cam = IsoCamera(width=300, height=240, azimuth=35.0, elevation=45.0, edges=False)
    img, proj = render_iso(sem, TINY, cam, ego=False, return_projection=True)
    vs = np.asarray(TINY.voxel_size)
    lo = np.asarray(TINY.range_min) + np.array([i, j, k]) * vs
    blue = TINY.palette[2]
    # camera behind-right: top, back (-x) and right (-y) faces are visible
    centres = {
        "+z": lo + vs * [0.5, 0.5, 1.0],
        "-x": lo + vs * [0.0, 0.5, 0.5],
        "-y": lo + vs * [0.5, 0.0, 0.5],
    }
    for orient, p in centres.items():
        c, r = proj.project(p[None])[0]
        np.testing.assert_array_equal(img[int(r), int(c)], _shaded(blue, orient), err_msg=orient)
    # nothing else is drawn: every non-background pixel is one of the three shaded colours
    drawn = img[(img != 255).any(axis=2)]
    allowed = np.stack([_shaded(blue, o) for o in centres])
    assert len(drawn) > 20
    assert (drawn[:, None, :] == allowed[None]).all(axis=2).any(axis=1).all()
    # the hidden faces' shades never appear
    assert not (drawn == _shaded(blue, "-z")).all(axis=1).any()


def test_iso_edges_darken_only_face_borders():
    sem = _empty()
    sem[4, 6, 1] = 2
    cam = IsoCamera(width=300, height=240, azimuth=35.0, elevation=45.0, edges=True)
    img, proj = render_iso(sem, TINY, cam, ego=False, return_projection=True)
    vs = np.asarray(TINY.voxel_size)
    lo = np.asarray(TINY.range_min) + np.array([4, 6, 1]) * vs
    top = _shaded(TINY.palette[2], "+z")
    edge = np.clip(np.rint(np.asarray(TINY.palette[2], float) * FACE_SHADE["+z"] * EDGE_SHADE), 0, 255).astype(np.uint8)
    c, r = proj.project((lo + vs * [0.5, 0.5, 1.0])[None])[0]
    np.testing.assert_array_equal(img[int(r), int(c)], top)  # the face centre keeps its colour
    # walking from the centre of the top face towards its far corner ends on the darker border
    c2, r2 = proj.project((lo + vs * [0.98, 0.98, 1.0])[None])[0]
    np.testing.assert_array_equal(img[int(r2), int(c2)], edge)
    # auto mode: edges on for big voxels, off for a full 200 x 200 grid at 800 x 600
    img_auto = render_iso(sem, TINY, IsoCamera(width=300, height=240), ego=False)
    np.testing.assert_array_equal(img_auto, img)
    full = np.full(G.shape, FREE, np.uint8)
    full[100, 100, 3] = 4
    drawn = render_iso(full, G, IsoCamera(), ego=False)
    shades = np.stack([_shaded(G.palette[4], o) for o in FACE_SHADE])
    px = drawn[(drawn != 255).any(axis=2)]
    assert len(px) and (px[:, None, :] == shades[None]).all(axis=2).any(axis=1).all()


def test_iso_orientation_forward_up_left_left():
    sem = _empty()
    sem[8, 5, 0] = 0  # forward
    sem[1, 5, 0] = 1  # behind
    sem[5, 8, 0] = 2  # left
    img = render_iso(sem, TINY, IsoCamera(width=300, height=300, azimuth=0.0, elevation=45.0, edges=False), ego=False)

    def centroid(cls):
        m = (img == _shaded(TINY.palette[cls], "+z")).all(axis=2)
        rc = np.argwhere(m)
        assert len(rc), f"class {cls} not drawn"
        return rc.mean(axis=0)

    fwd, back, left = centroid(0), centroid(1), centroid(2)
    assert fwd[0] < back[0]  # forward is up
    assert left[1] < fwd[1] and left[1] < back[1]  # left is left


def test_iso_occluded_voxel_is_hidden():
    # true isometric: the view direction is the voxel diagonal (1, 1, -1), so a voxel one step
    # along it sits exactly behind the first one and must vanish completely
    cam = IsoCamera(width=300, height=240, azimuth=45.0, elevation=math.degrees(math.atan(1 / math.sqrt(2))), edges=False)
    _, _, d = cam.basis()
    np.testing.assert_allclose(d, np.array([1, 1, -1]) / math.sqrt(3), atol=1e-12)
    front = (4, 4, 3)
    back = (5, 5, 2)
    only_front = _empty()
    only_front[front] = 0
    only_back = _empty()
    only_back[back] = 2
    both = only_front.copy()
    both[back] = 2
    img_front = render_iso(only_front, TINY, cam, ego=False)
    img_back = render_iso(only_back, TINY, cam, ego=False)
    img_both = render_iso(both, TINY, cam, ego=False)
    blue_shades = np.stack([_shaded(TINY.palette[2], o) for o in FACE_SHADE])
    def n_blue(img):
        return int((img.reshape(-1, 1, 3) == blue_shades[None]).all(axis=2).any(axis=1).sum())
    assert n_blue(img_back) > 20  # alone, the back voxel is visible
    assert n_blue(img_both) == 0  # behind the front voxel it is hidden
    np.testing.assert_array_equal(img_both, img_front)


def test_iso_taller_front_column_hides_lower_voxel_behind():
    # camera straight behind: a 3-voxel column at x=3 hides a single voxel just behind it at x=4
    cam = IsoCamera(width=300, height=240, azimuth=0.0, elevation=30.0, edges=False)
    sem = _empty()
    sem[3, 5, 0:3] = 0
    sem[4, 5, 0] = 2
    img = render_iso(sem, TINY, cam, ego=False)
    blue_shades = np.stack([_shaded(TINY.palette[2], o) for o in FACE_SHADE])
    assert not (img.reshape(-1, 1, 3) == blue_shades[None]).all(axis=2).any()
    sem[3, 5, 1:3] = TINY.free_index  # lower the column: the blue voxel's top now shows
    img = render_iso(sem, TINY, cam, ego=False)
    assert (img == _shaded(TINY.palette[2], "+z")).all(axis=2).any()


def test_iso_ego_marker_drawn_at_centre():
    sem = np.full(G.shape, FREE, np.uint8)
    sem[:, :, 0] = G.class_id("driveable_surface")
    img, proj = render_iso(sem, G, IsoCamera(width=400, height=300), return_projection=True)
    c, r = proj.project(np.array([[-0.5, 0.0, -0.6 + 1.6]]))[0]  # ego roof behind the nose
    np.testing.assert_array_equal(img[int(r), int(c)], _shaded(EGO_COLOR, "+z"))


def test_bad_labels_rejected_with_clear_errors():
    with pytest.raises(ValueError, match="does not match grid"):
        render_bev(np.zeros((5, 5, 5), np.uint8), TINY)
    bad = _empty()
    bad[0, 0, 0] = 200
    with pytest.raises(ValueError, match="class id 200"):
        render_iso(bad, TINY)
    with pytest.raises(ValueError, match="integers"):
        render_bev(_empty().astype(np.float32), TINY)
    with pytest.raises(ValueError, match="elevation"):
        IsoCamera(elevation=0.0)
    with pytest.raises(ValueError, match="view"):
        render_view(_empty(), TINY, "side")


def test_panel_and_legend_layout():
    a = np.zeros((30, 40, 3), np.uint8)
    b = np.full((20, 50, 3), 7, np.uint8)
    im = compose_grid([[a, b], [None, a]], titles=[["A", "B"], [None, "C"]], row_labels=["GT", "Pred"],
                      header="hdr", legend=TINY)
    assert im.dtype == np.uint8 and im.ndim == 3
    assert im.shape[1] >= 40 + 50 and im.shape[0] >= 30 + 30
    # both tiles were pasted: their exact colours appear
    assert (im == 7).all(axis=2).sum() == 20 * 50
    leg = legend_image(TINY, [0, 2], width=300)
    assert (leg == TINY.palette[0]).all(axis=2).any() and (leg == TINY.palette[2]).all(axis=2).any()
    assert not (leg == TINY.palette[1]).all(axis=2).any()


def test_long_header_wraps_inside_a_narrow_panel():
    """A header wider than the tiles is wrapped onto more lines, each drawn inside the image, not cut off."""
    from occtens.viz.panels import _text_size, _wrap

    words = "forecast model=tensformer:world scene=synth-s0-val-000 start=0 traj: GT green, pred blue"
    lines = _wrap(words, 120, 18)
    assert len(lines) > 1 and " ".join(lines) == words
    assert all(_text_size(line, 18)[0] <= 120 for line in lines if " " in line)
    a = np.zeros((30, 40, 3), np.uint8)
    one = compose_grid([[a, a]], header="hdr")
    many = compose_grid([[a, a]], header=words)
    assert many.shape[1] == one.shape[1] and many.shape[0] > one.shape[0]  # same width, taller header


@pytest.mark.parametrize("which", ["a", "b"])
def test_ego_box_stands_on_the_measured_road(nuscenes_fixtures, which):
    # fixture b has its road higher in the grid than fixture a: the ego must not float or sink
    from occtens.viz.render import _ego_ground

    sem = _load(nuscenes_fixtures, which)["semantics"]
    road = sem == G.class_id("driveable_surface")
    c = G.voxel_centers(0)
    near = np.abs(c) < 6.0
    z_road = np.bincount(np.nonzero(road[near][:, near])[2]).argmax()  # most common road level near the ego
    expected = G.range_min[2] + (z_road + 1) * G.voxel_size[2]
    assert abs(_ego_ground(sem != FREE, G) - expected) <= G.voxel_size[2] + 1e-9
