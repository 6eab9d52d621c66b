"""Gravity alignment, the floor-plane fallback and grid filters against exact geometry."""

import numpy as np
import pytest

from operators.geometry import filters
from operators.geometry.errors import GeometryError
from operators.geometry.gravity import (
    R_world_from_gravity,
    angle_between_deg,
    fit_floor_plane,
    g_cam_from_geocalib,
    g_cam_from_perspective_fields,
    roll_pitch_from_g_cam,
    world_frame,
)
from operators.geometry.lift import lift_depth
from operators.geometry.projection import backproject_map
from operators.geometry.synthetic import SceneObject, make_scene

K = np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]])


def g_from_tilt(pitch_down_deg, roll_deg=0.0):
    """Gravity of a camera pitched down and rolled (built by rotating the upright g)."""
    p, r = np.radians(pitch_down_deg), np.radians(roll_deg)
    Rx = np.array([[1, 0, 0], [0, np.cos(p), -np.sin(p)], [0, np.sin(p), np.cos(p)]])
    Rz = np.array([[np.cos(r), -np.sin(r), 0], [np.sin(r), np.cos(r), 0], [0, 0, 1]])
    return Rz @ Rx @ np.array([0, 1.0, 0])


def floor_scene(g, height=1.5, h=240, w=320, table=None):
    """Planar depth of a floor (and optionally a table top) seen by a camera at `height`."""
    R = R_world_from_gravity(g)
    jj, ii = np.meshgrid(np.arange(w), np.arange(h))
    rays = np.stack([(jj - K[0, 2]) / K[0, 0], (ii - K[1, 2]) / K[1, 1], np.ones_like(jj, float)], -1)
    rz = rays @ R[2]
    with np.errstate(divide="ignore"):
        depth = np.where(rz < -1e-6, height / -rz, 0.0)
        if table is not None:  # a horizontal top at table_h covering the image's lower-centre region
            table_h, (r0, r1, c0, c1) = table
            dt = np.where(rz < -1e-6, (height - table_h) / -rz, 0.0)
            region = np.zeros((h, w), bool)
            region[r0:r1, c0:c1] = True
            depth = np.where(region & (dt > 0), dt, depth)
    depth[depth > 30] = 0
    return depth.astype(np.float32)


def test_R_is_rotation_with_z_up_and_x_from_camera_right():
    g = g_from_tilt(25, 10)
    R = R_world_from_gravity(g)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(R @ g, [0, 0, -1], atol=1e-12)
    cam_x_world = R @ np.array([1.0, 0, 0])
    assert cam_x_world[1] == pytest.approx(0, abs=1e-12) and cam_x_world[0] > 0
    # upright, level camera: forward is world +y
    np.testing.assert_allclose(R_world_from_gravity([0, 1, 0]) @ [0, 0, 1], [0, 1, 0], atol=1e-12)


def test_R_stays_defined_when_camera_rolled_90_degrees():
    R = R_world_from_gravity([1.0, 0, 0])
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(R @ [1.0, 0, 0], [0, 0, -1], atol=1e-12)


def test_geocalib_and_perspective_fields_conventions():
    # roll = pitch = 0: gravity points down the image (+y); GeoCalib's vec3d (up) is its negation.
    np.testing.assert_allclose(g_cam_from_geocalib(0, 0), [0, 1, 0], atol=1e-12)
    # pitch > 0 looks up: gravity gains a backward (−z) component
    assert g_cam_from_geocalib(0, np.radians(10))[2] < 0
    np.testing.assert_allclose(
        g_cam_from_perspective_fields(12.0, -7.0), g_cam_from_geocalib(np.radians(12), np.radians(-7))
    )
    for r, p in [(0.3, -0.2), (-1.0, 0.5), (2.5, 0.1)]:
        rr, pp = roll_pitch_from_g_cam(g_cam_from_geocalib(r, p))
        assert (rr, pp) == pytest.approx((r, p), abs=1e-12)
    # a camera tilted down by 20° has GeoCalib pitch −20°
    assert np.degrees(roll_pitch_from_g_cam(g_from_tilt(20))[1]) == pytest.approx(-20)


@pytest.mark.parametrize("pitch,roll", [(15, 0), (30, 8), (5, -12)])
def test_gravity_given_puts_floor_at_z0_and_records_height(pitch, roll):
    g = g_from_tilt(pitch, roll)
    depth = floor_scene(g, height=1.6, table=(0.75, (140, 200, 100, 220)))
    pmap = backproject_map(depth, K)
    valid = depth > 0
    normals, ok = filters.normals_from_points(pmap, valid)
    pts, nrm = pmap[valid & ok], normals[valid & ok]
    frame = world_frame(pts, nrm, g)
    assert frame.origin_method == "floor"
    assert frame.camera_height_m == pytest.approx(1.6, abs=1e-3)
    z = pts @ frame.R[2] + frame.t[2]
    floor = np.abs(z) < 0.01
    assert np.abs(z[floor]).max() < 1e-3
    assert np.median(z[~floor]) == pytest.approx(0.75, abs=1e-3)  # the table top


@pytest.mark.parametrize("pitch,roll", [(20, 0), (35, 10), (10, -15)])
def test_floor_plane_fallback_recovers_gravity_and_height_ignoring_table(pitch, roll):
    g = g_from_tilt(pitch, roll)
    depth = floor_scene(g, height=1.4, table=(0.8, (120, 230, 60, 260)))
    pmap = backproject_map(depth, K)
    valid = depth > 0
    normals, ok = filters.normals_from_points(pmap, valid)
    pts, nrm = pmap[valid & ok], normals[valid & ok]
    frame = world_frame(pts, nrm, None)
    assert frame.gravity_method == "floor_plane"
    assert angle_between_deg(frame.g_cam, g) < 0.1
    assert frame.camera_height_m == pytest.approx(1.4, abs=2e-3)


def _cluttered_room(pitch_deg: float, roll_deg: float):
    """Two dining tables and a couch fill the view of a camera 1.5 m up: the floor shows only in the
    gaps (2–4 % of the pixels, 7–13 % of the up-facing ones), under large raised horizontal tops."""
    top = (170, 130, 80)
    objects = [
        SceneObject("dining table", "box", (-0.95, 2.3), 0.0, (1.8, 1.2, 0.75), top),
        SceneObject("dining table", "box", (0.95, 2.3), 0.0, (1.8, 1.2, 0.75), top),
        SceneObject("couch", "box", (0.0, 3.8), 0.0, (3.8, 1.2, 0.85), (90, 120, 90)),
    ]
    return make_scene(
        seed=1,
        width=320,
        height=240,
        camera_height_m=1.5,
        pitch_deg=pitch_deg,
        roll_deg=roll_deg,
        objects=objects,
        room_size_m=(5.0, 7.0),
        room_yaw_deg=0.0,
    )


@pytest.mark.parametrize("pitch,roll,floor_frac", [(18, 3, 0.018), (19, -4, 0.036)])
def test_floor_plane_found_under_heavy_clutter_for_every_seed(pitch, roll, floor_frac):
    """The former search (200 draws, refits on every point within 3 cm) found this floor for 2 and 7
    seeds in 20, and then 2–4 cm too high and tilted 0.5–1.1°: the bottom strips of the walls and box
    sides, within 3 cm of the floor, pulled the fit."""
    s = _cluttered_room(pitch, roll)
    assert np.mean(s.floor_mask[s.valid]) == pytest.approx(floor_frac, abs=0.002)
    for seed in range(10):
        lr = lift_depth(s.rgb, s.depth_m, s.valid, s.K, None, seed=seed)
        assert lr.world.gravity_method == "floor_plane"
        assert angle_between_deg(lr.world.g_cam, s.g_cam) < 0.05, seed
        assert lr.world.camera_height_m == pytest.approx(1.5, abs=1e-3), seed


def test_no_floor_without_gravity_is_a_clear_error():
    rng = np.random.default_rng(0)
    wall = np.column_stack([rng.uniform(-2, 2, 5000), rng.uniform(-1, 1, 5000), np.full(5000, 3.0)])
    normals = np.tile([0, 0, -1.0], (5000, 1))
    assert fit_floor_plane(wall, normals) is None
    with pytest.raises(GeometryError, match="no floor"):
        world_frame(wall, normals, None)


def test_percentile_origin_when_no_horizontal_surface():
    rng = np.random.default_rng(0)
    wall = np.column_stack([rng.uniform(-2, 2, 5000), rng.uniform(-1, 1, 5000), np.full(5000, 3.0)])
    frame = world_frame(wall, np.tile([0, 0, -1.0], (5000, 1)), np.array([0, 1.0, 0]))
    assert frame.origin_method == "percentile" and frame.camera_height_m is None
    z = wall @ frame.R[2] + frame.t[2]
    assert np.percentile(z, 1) == pytest.approx(0, abs=1e-9)


def test_normals_from_grid_face_camera_and_match_plane():
    g = g_from_tilt(25)
    depth = floor_scene(g)
    pmap = backproject_map(depth, K)
    n, ok = filters.normals_from_points(pmap, depth > 0)
    up_cam = -g
    ang = np.degrees(np.arccos(np.clip(n[ok] @ up_cam, -1, 1)))
    assert ang.max() < 0.05
    assert not ok[0].any() and not ok[:, -1].any()  # borders lack a neighbour
    assert np.isfinite(n).all()


def test_depth_edges_and_flying_pixels():
    d = np.full((50, 60), 2.0, np.float32)
    d[:, 30:] = 4.0  # a step
    d[10, 10] = 3.0  # an isolated flying pixel
    v = np.ones_like(d, bool)
    e = filters.depth_edges(d, v, rtol=0.04)  # planar: the step's two columns, the fly and its 4 neighbours
    assert e[:, 29:31].all() and e[:, :28].sum() == 5 and e[:, 31:].sum() == 0
    e = filters.depth_edges(d, v, rtol=0.04, method="ratio")  # MoGe's: the fly's whole 3x3
    assert e[:, 29:31].all() and e[:, :28].sum() == 9
    f = filters.flying_pixels(d, v, rtol=0.1)
    assert f[10, 10] and f.sum() == 1
    # invalid neighbours are ignored, not treated as depth 0
    v2 = v.copy()
    v2[20:25, 5:10] = False
    assert not filters.depth_edges(np.full_like(d, 2.0), v2).any()


def test_planar_edges_keep_a_grazing_floor_that_the_ratio_rule_removes():
    g = g_from_tilt(8)  # a low camera pitch: the far floor is seen at a grazing angle
    depth = floor_scene(g, height=1.5, h=96, w=128)
    valid = depth > 0
    planar = filters.depth_edges(depth, valid, 0.04, "planar")
    ratio = filters.depth_edges(depth, valid, 0.04, "ratio")
    assert planar.sum() == 0
    assert ratio.sum() > 0.2 * valid.sum()


def test_range_voxel_and_statistical_outliers():
    d = np.array([[0.01, 1.0, 200.0, np.nan]], np.float32)
    assert filters.range_mask(d, 0.05, 100).tolist() == [[False, True, False, False]]
    rng = np.random.default_rng(0)
    pts = rng.uniform(0, 1, (2000, 3)).astype(np.float32)
    idx = filters.voxel_downsample_indices(pts, 0.25)
    assert len(idx) == 64 and np.all(np.diff(idx) > 0)
    cloud = np.vstack([rng.normal(0, 0.05, (1000, 3)), [[3, 3, 3], [-4, 0, 0]]])
    out = filters.statistical_outliers(cloud)
    assert out[-2:].all() and out[:-2].mean() < 0.05


def test_a_floor_at_the_lens_is_no_floor():
    """The camera stands above the floor: a plane a few mm from the lens (what i.i.d. noise near the
    camera made of KITTI 000008's sparse LiDAR) is refused; the same patch 1.5 m down is the floor."""
    from operators.geometry.gravity import fit_floor_plane

    rng = np.random.default_rng(0)
    x, z = rng.uniform(-1, 1, 5000), rng.uniform(0.5, 3, 5000)
    up = np.tile([0.0, -1.0, 0.0], (5000, 1))
    assert fit_floor_plane(np.stack([x, np.full_like(x, 0.003), z], 1), up) is None
    plane = fit_floor_plane(np.stack([x, np.full_like(x, 1.5), z], 1), up)
    assert plane is not None and plane.d == pytest.approx(1.5)


def test_polish_floor_refits_the_plane_found_on_all_points_and_keeps_a_far_one():
    """polish_floor: a start 1° and 1 cm off a noiseless floor (with a wall and a box top in view) settles on
    the floor itself; a start that no floor point is near, or whose refit would move it by more than 2°, is
    returned as it is (the polish refines the plane the search chose, never picks another)."""
    from operators.geometry.gravity import polish_floor

    rng = np.random.default_rng(0)
    up = np.array([0.05, -0.99, 0.12])
    up /= np.linalg.norm(up)
    a = np.cross(up, [1.0, 0, 0])
    a /= np.linalg.norm(a)
    b = np.cross(up, a)
    h = 1.4
    floor = (-h * up) + rng.uniform(-3, 3, (4000, 1)) * a + rng.uniform(1, 5, (4000, 1)) * b  # n·p + h = 0
    top = floor[:800] + 0.7 * up  # a box top 70 cm up, facing up too
    wall = (-h * up) + 4 * b + rng.uniform(-3, 3, (1500, 1)) * a + rng.uniform(0, 2.5, (1500, 1)) * up
    pts = np.concatenate([floor, top, wall]).astype(np.float32)
    nrm = np.concatenate([np.tile(up, (4800, 1)), np.tile(-b, (1500, 1))]).astype(np.float32)
    tilt = np.cos(np.radians(1.0)) * up + np.sin(np.radians(1.0)) * a
    n, d = polish_floor(pts, nrm, None, tilt, h + 0.01)
    assert np.degrees(np.arccos(min(1.0, n @ up))) < 1e-4 and abs(d - h) < 1e-5
    has = np.ones(len(pts), bool)
    has[::2] = False  # rows without a normal are left out, as the search's refits leave them
    n2, d2 = polish_floor(pts, nrm, has, tilt, h + 0.01)
    assert np.degrees(np.arccos(min(1.0, n2 @ up))) < 1e-4 and abs(d2 - h) < 1e-5
    n5, _ = polish_floor(pts, None, None, tilt, h + 0.01)  # positions alone take the wall's foot in
    assert 1e-4 < np.degrees(np.arccos(min(1.0, n5 @ up))) < 0.01
    n3, d3 = polish_floor(pts, None, None, up, h - 0.35)  # halfway to the box top: no point within 3 cm
    assert (n3 == up).all() and d3 == h - 0.35
    steep = np.cos(np.radians(10.0)) * up + np.sin(np.radians(10.0)) * a  # its band cuts the floor in a strip
    n4, d4 = polish_floor(pts, None, None, steep, h)
    assert (n4 == steep).all() and d4 == h
