"""Geometry on real RGB-D frames (../shared/data; skipped when that folder is absent).

- Back-projection: `backproject` against an explicit K⁻¹ loop, Open3D, and SUN RGB-D's own
  upright point clouds (depth/N.mat), on NYU v2, TUM, SUN RGB-D and KITTI frames.
- Depth decoding: our readers of the raw TUM (/5000), SUN (3-bit circular shift), NYU (raw
  disparity) and KITTI LiDAR encodings against the derived mm PNGs, Open3D and the Velodyne scan.
- Gravity: SUN RGB-D's Rtilt as g_cam, the world frame it gives, and the floor-plane fallback
  against it; KITTI's road plane (camera height 1.72 m) from LiDAR depth.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from operators.geometry.filters import normals_from_points
from operators.geometry.gravity import angle_between_deg, fit_floor_plane, world_frame
from operators.geometry.lift import lift_depth
from operators.geometry.projection import backproject, backproject_map, project, transform
from tests import rgbd_frames as rf

SUN_IDS = ["000001", "000002", "000003", "000004"]
SUN_DIR = "mmdet3d_sunrgbd_tests"
KITTI_DIR = "mmdet3d_kitti_demo"
# Frames with a clearly visible floor. 000002 shows only a strip of it (≈5 % of the valid
# pixels within ±3 cm of the floor, mostly hidden by the bed and the bench in front of it).
SUN_FLOOR_IDS = ["000001", "000003", "000004"]
GRAVITY_SAMPLE = 20000  # the subsample size lift_depth uses for the world frame


@pytest.fixture(scope="module")
def root():
    return rf.shared_data_or_skip()


BACKPROJECT_FRAMES = [
    ("metric3d_kitti_nyu_demo", "rgb_00000.jpg"),
    ("metric3d_kitti_nyu_demo", "rgb_00050.jpg"),
    ("metric3d_kitti_nyu_demo", "rgb_00100.jpg"),
    ("open3d_other_formats", "TUM"),
    ("open3d_other_formats", "SUN"),
    *[(SUN_DIR, i) for i in SUN_IDS],
    (KITTI_DIR, "000008"),
]


def test_nyu_toolbox_intrinsics_are_read_zero_based(root):
    """NYU's toolbox states K in MATLAB's 1-based pixels (rgb_plane2rgb_world.m back-projects
    meshgrid(1:640) - cx_rgb): load_frame reads it with cx, cy - 1, as the eval's rows; other frames' K as
    the manifest has it (SUN RGB-D's rows were converted there already)."""
    raw = {(e["source"], e["id"]): np.asarray(e["K"]) for e in rf.load_manifest(root)}
    for key in [
        ("metric3d_kitti_nyu_demo", "rgb_00000.jpg"),
        ("unidepth_demo", "rgb.png"),
        ("open3d_other_formats", "NYU_raw"),
    ]:
        K = rf.load_frame(root, *key).K
        np.testing.assert_allclose(K[:2, 2], raw[key][:2, 2] - 1.0)
        assert K[0, 0] == raw[key][0, 0] and K[1, 1] == raw[key][1, 1]
    for key in [("open3d_other_formats", "TUM"), (SUN_DIR, "000001"), (KITTI_DIR, "000008")]:
        np.testing.assert_array_equal(rf.load_frame(root, *key).K, raw[key])


def _sun(root, fid: str):
    """(frame, Rtilt, K_matlab, upright-from-camera M) of one SUN RGB-D test frame."""
    frame = rf.load_frame(root, SUN_DIR, fid)
    Rtilt, K_matlab = rf.read_sunrgbd_calib(root / SUN_DIR / "calib" / f"{fid}.txt")
    return frame, Rtilt, K_matlab, rf.sunrgbd_upright_from_cam(Rtilt)


def _points_normals(depth_m: np.ndarray, K: np.ndarray, seed: int = 0):
    """A seeded subsample (as lift_depth takes) of points and normals where the normal is defined."""
    valid = depth_m > 0
    pmap = backproject_map(depth_m, K)
    nmap, ok = normals_from_points(pmap, valid)
    idx = np.flatnonzero(ok)
    idx = np.random.default_rng(seed).choice(idx, size=min(GRAVITY_SAMPLE, idx.size), replace=False)
    return pmap.reshape(-1, 3)[idx], nmap.reshape(-1, 3)[idx]


# ---------------------------------------------------------------------------------------------
# 1. Back-projection and depth decoding


@pytest.mark.parametrize("source,fid", BACKPROJECT_FRAMES)
def test_backproject_matches_per_pixel_inverse_K(root, source, fid):
    f = rf.load_frame(root, source, fid)
    pts, rows, cols = backproject(f.depth_m, f.K)
    assert len(pts) == int(f.valid.sum()) > 1000
    assert np.all(f.valid[rows, cols])
    Kinv = np.linalg.inv(f.K)
    rng = np.random.default_rng(0)
    for k in rng.choice(len(pts), size=300, replace=False):
        i, j = int(rows[k]), int(cols[k])
        d = float(f.depth_m[i, j])
        expect = d * (Kinv @ np.array([j, i, 1.0]))  # OpenCV: pixel (row i, col j) is at u = j, v = i
        assert np.abs(pts[k] - expect).max() < 1e-3, (source, fid, i, j)
    # and back: projecting the points lands on their own pixel centres
    uv, z = project(pts, f.K)
    assert np.abs(uv - np.stack([cols, rows], 1)).max() < 1e-2
    np.testing.assert_allclose(z, f.depth_m[rows, cols], atol=1e-6)


def _open3d():
    try:
        import open3d as o3d
    except (ImportError, OSError) as exc:  # a missing libusb shows up as OSError
        pytest.skip(f"open3d does not import here: {exc}")
    return o3d


@pytest.mark.parametrize(
    "source,fid",
    [(s, i) for s, i in BACKPROJECT_FRAMES if s in ("metric3d_kitti_nyu_demo", "open3d_other_formats")],
)
def test_backproject_matches_open3d(root, source, fid):
    o3d = _open3d()
    f = rf.load_frame(root, source, fid)
    H, W = f.depth_m.shape
    intr = o3d.camera.PinholeCameraIntrinsic(W, H, f.K[0, 0], f.K[1, 1], f.K[0, 2], f.K[1, 2])
    cloud = o3d.geometry.PointCloud.create_from_depth_image(
        o3d.geometry.Image(f.depth_m), intr, depth_scale=1.0, depth_trunc=1e6
    )
    theirs = np.asarray(cloud.points)
    ours, _, _ = backproject(f.depth_m, f.K)
    assert theirs.shape == ours.shape  # both keep every valid pixel, in row-major order
    assert np.abs(theirs - ours).max() < 1e-3


def test_tum_raw_decoding_matches_derived_and_open3d(root):
    d = root / "open3d_other_formats"
    raw = rf.read_uint16_png(d / "TUM_depth.png")
    ours = rf.decode_tum_depth(raw)
    derived_mm = rf.read_uint16_png(d / "derived" / "TUM_depth_mm.png").astype(np.float64)
    np.testing.assert_array_equal(ours > 0, derived_mm > 0)
    assert np.abs(ours * 1000.0 - derived_mm).max() <= 0.5  # derived is rounded to whole mm
    _check_open3d_decoder(d, "TUM", ours)


def test_sun_bitshift_decoding_matches_derived_and_open3d(root):
    d = root / "open3d_other_formats"
    raw = rf.read_uint16_png(d / "SUN_depth.png")
    mm = rf.decode_sun_depth_mm(raw)
    derived_mm = rf.read_uint16_png(d / "derived" / "SUN_depth_mm.png")
    np.testing.assert_array_equal(mm, derived_mm)  # an integer rule: exact
    m = mm.astype(np.float64) / 1000.0
    assert 1.0 < np.median(m[m > 0]) < 5.0 and m.max() < 10.0  # a corridor, metres: rule is right
    assert raw.max() > 20000  # and the raw values are not plain mm (else the rule would be moot)
    _check_open3d_decoder(d, "SUN", m.astype(np.float32))


def _check_open3d_decoder(folder, name: str, ours_m: np.ndarray) -> None:
    """Open3D's own TUM/SUN readers agree with ours wherever they keep a depth (they truncate far depth)."""
    o3d = _open3d()
    ext = {"TUM": "png", "SUN": "jpg"}[name]
    make = {"TUM": o3d.geometry.RGBDImage.create_from_tum_format, "SUN": o3d.geometry.RGBDImage.create_from_sun_format}
    rgbd = make[name](
        o3d.io.read_image(str(folder / f"{name}_color.{ext}")),
        o3d.io.read_image(str(folder / f"{name}_depth.png")),
        convert_rgb_to_intensity=False,
    )
    theirs = np.asarray(rgbd.depth)
    kept = theirs > 0
    assert kept.sum() > 0.8 * (ours_m > 0).sum()
    assert np.all(ours_m[kept] > 0)
    assert np.abs(theirs[kept] - ours_m[kept]).max() < 1e-5


def test_nyu_raw_disparity_decoding_matches_derived(root):
    d = root / "open3d_other_formats"
    raw = rf.read_nyu_raw_pgm(d / "NYU_depth.pgm")
    assert raw.shape == (480, 640) and raw.max() == 2047  # little-endian payload: 2047 = no return
    m = rf.decode_nyu_disparity(raw)
    derived_mm = rf.read_uint16_png(d / "derived" / "NYU_depth_mm.png").astype(np.float64)
    np.testing.assert_array_equal(m > 0, derived_mm > 0)
    assert np.abs(m * 1000.0 - derived_mm).max() <= 0.5


def test_nyu_raw_values_beyond_the_sensor_range_are_invalid():
    # 351.3 / (1092.5 − raw): 1057 is 9.9 m; 1058 would be 10.2 m and 1092 is 703 m (the toolbox clamps
    # those to 10 m; a false wall there is worse than a hole).
    m = rf.decode_nyu_disparity(np.array([[0, 1057, 1058, 1092, 1093, 2047]], np.uint16))
    assert m[0, 0] == pytest.approx(351.3 / 1092.5) and m[0, 1] == pytest.approx(351.3 / 35.5)
    assert (m[0, 2:] == 0).all()


@pytest.mark.parametrize("fid", SUN_IDS)
def test_sunrgbd_backproject_matches_dataset_points(root, fid):
    """Depth PNG + 0-based K + Rtilt reproduce the dataset's own upright cloud (depth/N.mat)."""
    f, Rtilt, K_matlab, M = _sun(root, fid)
    assert K_matlab[0, 2] == 365.0 and K_matlab[1, 2] == 265.0  # 1-based, as SOURCE.txt says
    np.testing.assert_allclose(rf.sunrgbd_K_opencv(K_matlab), f.K, atol=1e-9)  # manifest K is 0-based
    cloud = rf.read_sunrgbd_points(root / SUN_DIR / "depth" / f"{fid}.mat")[:, :3]
    cam = cloud @ M  # = (Mᵀ · P_upright)ᵀ: the dataset's points in our camera frame
    uv, _ = project(cam, f.K)
    assert np.abs(uv - np.round(uv)).max() < 0.01  # with 0-based K they land on pixel centres
    uv1, _ = project(cam, K_matlab)
    assert np.abs(uv1 - uv - 1.0).max() < 1e-6  # the 1-based K is off by exactly one pixel
    pts, rows, cols = backproject(f.depth_m, f.K)
    lookup = np.full(f.depth_m.size, -1)
    lookup[rows.astype(np.int64) * f.depth_m.shape[1] + cols] = np.arange(len(pts))
    ij = np.round(uv).astype(np.int64)
    k = lookup[ij[:, 1] * f.depth_m.shape[1] + ij[:, 0]]
    assert np.all(k >= 0) and len(np.unique(k)) == len(k) == len(pts)  # one to one
    err = np.linalg.norm(transform(pts[k], M, np.zeros(3)) - cloud, axis=1)
    assert err.max() < 1e-3, f"max {err.max() * 1e3:.3f} mm"


def test_kitti_lidar_depth_matches_velodyne(root):
    """The derived LiDAR depth is the cam2 z of the nearest Velodyne point per P2 pixel (/256 m)."""
    calib = json.loads((root / KITTI_DIR / "derived" / "000008_calib_and_labels.json").read_text())
    f = rf.load_frame(root, KITTI_DIR, "000008")
    P2 = np.asarray(calib["P2"], dtype=np.float64)
    np.testing.assert_allclose(P2[:3, :3], f.K)
    X = rf.kitti_velo_to_rect(rf.read_kitti_velodyne(root / KITTI_DIR / "000008.bin")[:, :3], calib)
    uvw = X @ P2[:3, :3].T + P2[:3, 3]  # uvw[:, 2] is z in the cam2 frame (rect z + 2.7 mm)
    uvw = uvw[uvw[:, 2] > 0]
    ij = np.round(uvw[:, :2] / uvw[:, 2:]).astype(np.int64)
    H, W = f.depth_m.shape
    inside = (ij[:, 0] >= 0) & (ij[:, 0] < W) & (ij[:, 1] >= 0) & (ij[:, 1] < H)
    zbuf = np.full(H * W, np.inf)
    np.minimum.at(zbuf, ij[inside, 1] * W + ij[inside, 0], uvw[inside, 2])
    hit = np.isfinite(zbuf)
    np.testing.assert_array_equal(hit, f.valid.ravel())
    assert np.abs(f.depth_m.ravel()[hit] - zbuf[hit]).max() <= 0.5 / 256 + 1e-5  # uint16 rounding


# ---------------------------------------------------------------------------------------------
# 2. SUN RGB-D gravity (Rtilt) and the floor-plane fallback


def _dataset_up_cam(M: np.ndarray) -> np.ndarray:
    """The dataset's up (upright +z) in our camera frame."""
    return M.T @ np.array([0.0, 0.0, 1.0])


@pytest.mark.parametrize("fid", SUN_IDS)
def test_sunrgbd_gravity_from_rtilt(root, fid):
    f, Rtilt, _, M = _sun(root, fid)
    g = rf.sunrgbd_g_cam(Rtilt)
    np.testing.assert_allclose(g, f.g_cam, atol=1e-5)  # our reading of calib/N.txt = the manifest's
    gj = json.loads((root / SUN_DIR / "derived" / "calib_gravity.json").read_text())[fid]
    np.testing.assert_allclose(g, gj["gravity_cam_ydown"], atol=1e-5)
    assert g[1] > 0.95  # a Kinect held upright: gravity is mostly image-down (+y)
    pts, nrm = _points_normals(f.depth_m, f.K)
    wf = world_frame(pts, nrm, f.g_cam)
    assert angle_between_deg(wf.R[2], _dataset_up_cam(M)) < 0.5
    # The world differs from SUN's upright frame only by a turn about z and a shift along z.
    A = wf.R @ M.T  # upright -> world
    assert angle_between_deg(A[2], [0.0, 0.0, 1.0]) < 0.5
    z_world = transform(pts, wf.R, wf.t)[:, 2]
    z_upright = pts @ M[2]
    assert np.std(z_world - z_upright) < 1e-3
    assert wf.origin_method == "floor"
    # the camera height agrees with the folder's floor check (its floor spreads ±5 cm in Rtilt's frame)
    assert abs(wf.camera_height_m - gj["camera_height_above_floor_m"]) < 0.05


def _depth_floor(root, fid: str, M: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, float]:
    """The depth's own floor plane, (unit normal n pointing up, camera height h): n·p + h = 0.

    Starts from Rtilt's up and the folder's camera height, then refits by least squares (SVD) to
    the points within 3 cm of the plane until it settles. Rtilt's up is 1.5-2.9° off these floors
    (SUN's tilt is a per-sequence estimate), so it is the wrong yardstick for a floor fit.
    """
    up = _dataset_up_cam(M)
    gj = json.loads((root / SUN_DIR / "derived" / "calib_gravity.json").read_text())[fid]
    n, h = up, gj["camera_height_above_floor_m"]
    for it in range(10):
        band = pts[np.abs(pts @ n + h) < (0.05 if it == 0 else 0.03)]
        c = band.mean(axis=0)
        n = np.linalg.svd(band - c, full_matrices=False)[2][2]
        n = n if n @ up > 0 else -n
        h = -float(n @ c)
    return n, h


@pytest.mark.parametrize("fid", SUN_IDS)
def test_sunrgbd_floor_fallback_finds_the_depths_floor(root, fid):
    """Without gravity, the floor plane found (for any seed, and through lift_depth) is the floor in
    the depth to < 0.5° and 1 cm, on 000002 too, where the floor is a strip (5 % of the pixels)."""
    f, _, _, M = _sun(root, fid)
    n, h = _depth_floor(root, fid, M, backproject(f.depth_m, f.K)[0])
    worlds = [world_frame(*_points_normals(f.depth_m, f.K, seed=seed), None, seed=seed) for seed in range(6)]
    worlds.append(lift_depth(f.rgb, f.depth_m, f.valid, f.K, None).world)
    for wf in worlds:
        assert wf.gravity_method == wf.origin_method == "floor_plane"
        assert angle_between_deg(wf.R[2], n) < 0.5
        assert abs(wf.camera_height_m - h) < 0.01


@pytest.mark.parametrize("fid", SUN_FLOOR_IDS)
def test_sunrgbd_floor_fallback_recovers_up(root, fid):
    """Against the dataset's own up (Rtilt), to its floors' tilt of up to 3°; the floor then lies flat."""
    f, _, _, M = _sun(root, fid)
    gj = json.loads((root / SUN_DIR / "derived" / "calib_gravity.json").read_text())[fid]
    pts, nrm = _points_normals(f.depth_m, f.K)
    wf = world_frame(pts, nrm, None)
    assert wf.gravity_method == wf.origin_method == "floor_plane"
    assert angle_between_deg(wf.R[2], _dataset_up_cam(M)) < 3.0
    assert abs(wf.camera_height_m - gj["camera_height_above_floor_m"]) < 0.07
    # The same through lift_depth (its own filters and subsample); the floor is then flat at z = 0.
    lr = lift_depth(f.rgb, f.depth_m, f.valid, f.K, None)
    assert lr.world.gravity_method == "floor_plane"
    assert angle_between_deg(lr.world.R[2], _dataset_up_cam(M)) < 3.0
    floor = _floor_heights(lr)
    assert floor.size > 1000
    assert abs(np.median(floor)) < 0.01
    assert np.mean(np.abs(floor) < 0.05) > 0.95


def _floor_heights(lr) -> np.ndarray:
    """World z of the lifted floor points: world normal within 10° of +z and less than 15 cm up.

    The band holds the lowest horizontal surface only: the lowest other ones in these rooms (bench
    and bed tops) are more than 0.3 m above the floor.
    """
    z = lr.coord[lr.normal[:, 2] > np.cos(np.radians(10.0)), 2]
    return z[z < 0.15]


# Median floor height (m) allowed with Rtilt's gravity. The floor of 000004 is tilted 2.5-3°
# against Rtilt's up (`_depth_floor`: 2.87°; our RANSAC: 2.9°), so across its
# 1.5-4.5 m of visible floor the height rises by ~10 cm towards the camera; the others lie flat
# to ~2 cm. The origin goes on the lowest well-populated part, so no floor is far below zero.
SUN_FLOOR_MEDIAN_TOL = {"000001": 0.03, "000002": 0.03, "000003": 0.03, "000004": 0.08}


@pytest.mark.parametrize("fid", SUN_IDS)
def test_sunrgbd_lift_depth_floor_at_zero(root, fid):
    f, _, _, M = _sun(root, fid)
    lr = lift_depth(f.rgb, f.depth_m, f.valid, f.K, f.g_cam)
    assert lr.counts["kept"] == len(lr.coord) > 0.8 * f.valid.sum()
    assert lr.world.origin_method == "floor"
    assert angle_between_deg(lr.world.R[2], _dataset_up_cam(M)) < 0.5
    # the lifted points are the back-projected pixels moved into the world frame
    expect = transform(backproject(f.depth_m, f.K, lr.depth_m > 0)[0], lr.world.R, lr.world.t)
    assert np.abs(lr.coord - expect).max() < 1e-4
    np.testing.assert_array_equal(lr.color, f.rgb[lr.rows, lr.cols])
    floor = _floor_heights(lr)
    assert floor.size > 1000
    assert np.percentile(floor, 5) > -0.03
    assert abs(np.median(floor)) < SUN_FLOOR_MEDIAN_TOL[fid]


# ---------------------------------------------------------------------------------------------
# 3. KITTI road plane from LiDAR depth


def test_kitti_floor_fallback_finds_road_plane(root):
    """Road plane from the projected LiDAR depth of KITTI object frame 000008.

    The depth covers 3.7 % of the pixels, in scan lines: no pixel has the four neighbours
    `normals_from_points` needs, so the fit runs without normals (normals=None).
    """
    f = rf.load_frame(root, KITTI_DIR, "000008")
    calib = json.loads((root / KITTI_DIR / "derived" / "000008_calib_and_labels.json").read_text())
    _, ok = normals_from_points(backproject_map(f.depth_m, f.K), f.valid)
    assert ok.sum() == 0
    pts, _, _ = backproject(f.depth_m, f.K)
    plane = fit_floor_plane(pts, None)
    assert plane is not None
    # 1.72 m: the folder's LiDAR road fit. ±5 cm covers the 3 cm inlier band, seed-to-seed spread
    # (1.704-1.723 m over seeds 0-4) and the 2 mm cam2-vs-cam0 offset along the road normal.
    assert abs(plane.camera_height_m - 1.72) < 0.05
    n_ref = -np.asarray(calib["ground_plane_cam"]["normal"])  # theirs points down (+y): flip to up
    assert angle_between_deg(plane.normal, n_ref) < 1.0
    assert plane.inlier_rms_m < 0.03
    wf = world_frame(pts, None, None)
    assert wf.gravity_method == "floor_plane"
    assert abs(wf.camera_height_m - 1.72) < 0.05
    road = transform(pts, wf.R, wf.t)[:, 2]
    assert np.mean(np.abs(road) < 0.05) > 0.2  # the road is a large share of the scan


def test_kitti_lift_depth_floor_fallback_on_sparse_depth(root):
    f = rf.load_frame(root, KITTI_DIR, "000008")
    lr = lift_depth(f.rgb, f.depth_m, f.valid, f.K, None)
    assert abs(lr.world.camera_height_m - 1.72) < 0.05


def test_kitti_boxes_are_named_by_class(root):
    """The derived labels give mmdet3d's class index (0 Pedestrian, 1 Cyclist, 2 Car): a box's
    category is the class name, which `lift3d report` matches to its typical heights (it was "2")."""
    from pipeline.rgbd_readers import KITTI_CLASSES, read_kitti_boxes

    calib = json.loads((root / KITTI_DIR / "derived" / "000008_calib_and_labels.json").read_text())
    assert "0 Pedestrian, 1 Cyclist, 2 Car" in calib["metainfo_classes"]
    boxes = read_kitti_boxes(calib)
    labels = [int(i["label"]) for i in calib["instances"] if int(i["label"]) >= 0]
    assert boxes and [b.category for b in boxes] == [KITTI_CLASSES[k] for k in labels]
    assert "Car" in {b.category for b in boxes}
