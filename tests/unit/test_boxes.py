"""3D object boxes: exact synthetic ground truth, injected outliers, yaw, and the frustum rule."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from operators.geometry.boxes import Trim, frustum_box, inlier_mask, object_boxes, sorted_percentile, yaw_box_xy
from operators.geometry.errors import GeometryError

RNG_SEED = 1234


def _uniform_box(rng, n, lo, hi):
    return rng.uniform(lo, hi, (n, 3)).astype(np.float32)


def _angle_diff(a, b, period):
    d = (a - b + period / 2) % period - period / 2
    return abs(d)


def test_clean_boxes_are_exact_min_max_and_grouping_ignores_order():
    rng = np.random.default_rng(RNG_SEED)
    a = _uniform_box(rng, 3000, [0, 0, 0], [2.0, 1.0, 0.5])
    b = _uniform_box(rng, 500, [5, -3, 1], [5.4, -2.2, 1.9])
    none = _uniform_box(rng, 700, [-50, -50, -50], [50, 50, 50])  # instance −1: must be ignored
    pts = np.vstack([a, b, none])
    inst = np.r_[np.full(3000, 7), np.full(500, 2), np.full(700, -1)]
    perm = rng.permutation(len(pts))
    boxes = object_boxes(pts[perm], inst[perm])
    assert [bx["instance"] for bx in boxes] == [2, 7]
    for bx, p in zip(boxes, [b, a], strict=True):
        lo, hi = p.min(0).astype(np.float64), p.max(0).astype(np.float64)
        assert bx["n_points"] == bx["n_inliers"] == len(p)
        np.testing.assert_allclose(bx["aabb"]["center"], (lo + hi) / 2, atol=1e-6)
        np.testing.assert_allclose(bx["aabb"]["size"], hi - lo, atol=1e-6)
        assert bx["height_m"] == pytest.approx(hi[2] - lo[2], abs=1e-6)
        # Axis-aligned points: the yaw box is the same box, its yaw along the long side (b: along y).
        ext = hi - lo
        long_yaw = 0.0 if ext[0] >= ext[1] else np.pi / 2
        assert _angle_diff(bx["yaw_box"]["yaw"], long_yaw, np.pi) < 0.01
        np.testing.assert_allclose(bx["yaw_box"]["size"][:2], sorted(ext[:2], reverse=True), atol=5e-3)
        assert bx["reason"] is None


def test_box_contains_all_inliers_and_outliers_do_not_stretch_it():
    rng = np.random.default_rng(RNG_SEED)
    clean = _uniform_box(rng, 4000, [0, 0, 0], [1.0, 0.6, 0.8])
    true_lo, true_hi = clean.min(0), clean.max(0)
    cases = {
        "one stray 50 m away": np.array([[50.0, 0.3, 0.4]], np.float32),
        "one stray below the floor": np.array([[0.5, 0.3, -3.0]], np.float32),
        # 10 % background bleed 1.5 m behind: beyond any percentile rule, cut by the gap rule.
        "10% bleed behind": _uniform_box(rng, 400, [0, 2.0, 0], [1.0, 2.2, 0.8]),
        "1% far scatter": _uniform_box(rng, 40, [-30, -30, -30], [30, 30, 30]) + np.float32(40),
    }
    for name, out in cases.items():
        pts = np.vstack([clean, out])
        inst = np.zeros(len(pts), np.int32)
        (bx,) = object_boxes(pts, inst)
        lo = np.asarray(bx["aabb"]["center"]) - np.asarray(bx["aabb"]["size"]) / 2
        hi = np.asarray(bx["aabb"]["center"]) + np.asarray(bx["aabb"]["size"]) / 2
        # Contains every inlier, reaches no further than 1 cm beyond them.
        assert np.all(lo <= true_lo + 1e-6) and np.all(hi >= true_hi - 1e-6), name
        assert np.all(lo >= true_lo - 0.01) and np.all(hi <= true_hi + 0.01), name
        assert bx["n_points"] == len(pts) and bx["n_inliers"] == len(clean), name
    # Sensitivity check: with the fence opened fully the stray does stretch the box.
    pts = np.vstack([clean, cases["one stray 50 m away"]])
    (loose,) = object_boxes(pts, np.zeros(len(pts), np.int32), trim=Trim(lo_pct=0, hi_pct=100, gap_frac=100))
    assert loose["aabb"]["size"][0] > 49


def test_small_objects_on_the_pixel_grid_keep_their_extent_and_still_lose_bleed():
    """A clean planar object of R pixel rows at 2.5 m (f = 110.85 px: 2.26 cm a pixel) has its
    heights in R levels one pixel apart. With fewer than ~21 rows the spread-relative gap fell
    below that spacing and one row survived (height 0); narrow objects lost their width so.
    Given the camera, gaps of up to 4 footprints are kept, and bleed 0.3 m behind is still cut."""
    f, d = 110.85, 2.5
    step = d / f
    cam = dict(camera_center=[0.3, 0.0, 0.3], pixel_angle_rad=1 / f)
    for rows, cols in ((10, 30), (20, 30), (60, 10), (60, 20), (4, 4)):
        r, c = np.mgrid[0:rows, 0:cols]
        pts = np.stack([c.ravel() * step, np.full(r.size, d), (rows - 1 - r.ravel()) * step], 1).astype(np.float32)
        inst = np.zeros(len(pts), np.int32)
        (bx,) = object_boxes(pts, inst, min_points=1, **cam)
        assert bx["n_inliers"] == len(pts) and bx["reason"] is None, (rows, cols)
        np.testing.assert_allclose(bx["aabb"]["size"], [(cols - 1) * step, 0, (rows - 1) * step], atol=1e-6)
        if rows == 20:
            (old,) = object_boxes(pts, inst, min_points=1)  # without the camera: the old collapse
            assert old["height_m"] == 0
            bleed = pts[: cols * 5] + np.float32([0, 0.3, 0])  # the top 5 rows seen again 0.3 m behind
            (cut,) = object_boxes(np.vstack([pts, bleed]), np.zeros(len(pts) + len(bleed), np.int32), **cam)
            assert cut["n_inliers"] == len(pts) and cut["aabb"]["size"][1] == 0
    with pytest.raises(GeometryError, match="go together"):
        object_boxes(pts, inst, camera_center=[0, 0, 0])
    with pytest.raises(GeometryError, match="pixel_angle_rad > 0"):
        object_boxes(pts, inst, camera_center=[0, 0, 0], pixel_angle_rad=0.0)


def test_trail_of_chained_strays_is_capped():
    rng = np.random.default_rng(RNG_SEED)
    clean = _uniform_box(rng, 4000, [0, 0, 0], [1.0, 1.0, 1.0])
    zeros = np.zeros(4040, np.int32)
    # 40 strays leaving the object along +x with 15 cm gaps (> g ≈ 5 cm): cut at the first gap.
    sparse = np.c_[1.0 + 0.15 * np.arange(1, 41), np.full(40, 0.5), np.full(40, 0.5)].astype(np.float32)
    (bx,) = object_boxes(np.vstack([clean, sparse]), zeros)
    assert bx["n_inliers"] == 4000 and bx["aabb"]["size"][0] < 1.0
    # 40 strays 2 cm apart (a flying-pixel trail): chained, but never past the cap.
    dense = np.c_[1.0 + 0.02 * np.arange(1, 41), np.full(40, 0.5), np.full(40, 0.5)].astype(np.float32)
    pts = np.vstack([clean, dense])
    (bx,) = object_boxes(pts, zeros)
    q_lo, q_hi = np.percentile(pts[:, 0].astype(np.float64), [2, 98])
    bound = q_hi + Trim().cap * (q_hi - q_lo)
    hi_x = bx["aabb"]["center"][0] + bx["aabb"]["size"][0] / 2
    assert bound - 0.02 < hi_x <= bound < dense[:, 0].max()


def test_table_with_thin_legs_keeps_its_full_height():
    rng = np.random.default_rng(RNG_SEED)
    top = np.c_[rng.uniform(0, 1.2, 3600), rng.uniform(0, 0.8, 3600), 0.72 + rng.normal(0, 0.002, 3600)]
    legs = np.c_[rng.choice([0.02, 1.18], 400), rng.choice([0.02, 0.78], 400), rng.uniform(0, 0.72, 400)]
    pts = np.vstack([top, legs]).astype(np.float32)
    (bx,) = object_boxes(pts, np.zeros(len(pts), np.int32))
    assert bx["height_m"] == pytest.approx(pts[:, 2].max() - pts[:, 2].min(), abs=1e-6)
    # A plain 2nd–98th percentile clip would lose the bottom of the legs.
    assert np.percentile(pts[:, 2], 2) > 0.1


def test_min_points_and_non_finite_points():
    rng = np.random.default_rng(RNG_SEED)
    pts = _uniform_box(rng, 30, [0, 0, 0], [1, 1, 1])
    pts[:12] = np.nan
    inst = np.r_[np.zeros(25, np.int32), np.ones(5, np.int32)]
    b0, b1 = object_boxes(pts, inst, min_points=10)
    assert b0["n_points"] == 25 and b0["aabb"] is not None and b0["n_inliers"] == 13
    assert b1["aabb"] is None and "min_points" in b1["reason"]
    assert object_boxes(pts, np.full(30, -1)) == []
    with pytest.raises(GeometryError, match="instance has"):
        object_boxes(pts, inst[:-1])
    with pytest.raises(GeometryError, match="integer"):
        object_boxes(pts, inst.astype(np.float32))
    assert inlier_mask(pts[12:14]).all()


@pytest.mark.parametrize("yaw", [0.0, 0.3, 0.6, 1.2, 1.5, -0.4, -1.3, np.pi / 2 - 0.01])
def test_rotated_rectangle_gives_yaw_and_size(yaw):
    rng = np.random.default_rng(RNG_SEED)
    length, width, height = 2.0, 0.7, 1.1
    local = rng.uniform([-length / 2, -width / 2], [length / 2, width / 2], (5000, 2))
    c, s = np.cos(yaw), np.sin(yaw)
    xy = local @ np.array([[c, s], [-s, c]]) + np.array([12.0, -7.5])  # far from the origin
    pts = np.c_[xy, rng.uniform(0.2, 0.2 + height, 5000)].astype(np.float32)
    (bx,) = object_boxes(pts, np.zeros(5000, np.int32))
    yb = bx["yaw_box"]
    assert -np.pi / 2 <= yb["yaw"] < np.pi / 2
    assert _angle_diff(yb["yaw"], yaw, np.pi) < 0.01  # a box is symmetric under a half turn
    np.testing.assert_allclose(yb["size"], [length, width, height], atol=0.01)
    np.testing.assert_allclose(yb["center"], [12.0, -7.5, 0.2 + height / 2], atol=0.01)


def test_square_yaw_is_defined_modulo_quarter_turn():
    rng = np.random.default_rng(RNG_SEED)
    yaw = 0.35
    local = rng.uniform(-0.5, 0.5, (4000, 2))
    c, s = np.cos(yaw), np.sin(yaw)
    xy = local @ np.array([[c, s], [-s, c]])
    center, size, got = yaw_box_xy(xy)
    assert _angle_diff(got, yaw, np.pi / 2) < 0.01
    np.testing.assert_allclose(size, [1.0, 1.0], atol=0.01)
    np.testing.assert_allclose(center, [0, 0], atol=0.01)


# Level camera: world x = cam x, world y = cam z (forward), world z = −cam y (up).
K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
R_LEVEL = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])
T = np.array([0.3, -0.2, 1.5])
BBOX = [100.5, 50.5, 200, 100]  # OpenCV edges u ∈ [100, 300], v ∈ [50, 150]


def test_frustum_box_on_a_constant_depth_plane_matches_hand_computed_corners():
    depth = np.full((480, 640), 4.0, np.float32)
    box, reason = frustum_box(BBOX, depth, np.ones_like(depth, bool), K, R_LEVEL, T)
    assert reason is None
    # u0 = 100 → x_cam = (100 − 320)/500·4 = −1.76; u1 = 300 → −0.16;
    # v0 = 50 → y_cam = (50 − 240)/500·4 = −1.52 → z_w = 1.52 + 1.5 = 3.02; v1 = 150 → −0.72 → 2.22.
    expected_near = [[-1.46, 3.8, 3.02], [0.14, 3.8, 3.02], [0.14, 3.8, 2.22], [-1.46, 3.8, 2.22]]
    np.testing.assert_allclose(box["corners_world"][:4], expected_near, atol=1e-5)
    np.testing.assert_allclose(box["corners_world"][4:], expected_near, atol=1e-5)  # d_min = d_max
    np.testing.assert_allclose(box["aabb"]["center"], [-0.66, 3.8, 2.62], atol=1e-5)
    np.testing.assert_allclose(box["aabb"]["size"], [1.6, 0.0, 0.8], atol=1e-5)
    assert box["height_m"] == pytest.approx(0.8, abs=1e-5)
    assert box["depth_min_m"] == box["depth_max_m"] == 4.0
    assert box["n_valid"] == 200 * 100


def test_frustum_box_between_two_depths_and_robust_percentiles():
    depth = np.full((480, 640), 2.0, np.float32)
    depth[:, 200:] = 6.0
    depth[60, 120] = 100.0  # a lone bad depth inside the box: beyond the 95th percentile
    depth[70, 130] = 0.01
    box, _ = frustum_box(BBOX, depth, np.ones_like(depth, bool), K, R_LEVEL, T, lo_pct=1, hi_pct=99)
    assert box["depth_min_m"] == pytest.approx(2.0) and box["depth_max_m"] == pytest.approx(6.0)
    # Near (d=2): x_cam ∈ [−0.88, −0.08], z_w ∈ [1.86, 2.26]; far (d=6): x_cam ∈ [−2.64, −0.24],
    # z_w ∈ [2.58, 3.78]; y_w = d − 0.2.
    lo = np.array([-2.64 + 0.3, 1.8, 1.86])
    hi = np.array([-0.08 + 0.3, 5.8, 3.78])
    np.testing.assert_allclose(box["aabb"]["center"], (lo + hi) / 2, atol=1e-5)
    np.testing.assert_allclose(box["aabb"]["size"], hi - lo, atol=1e-5)
    assert box["yaw_box"]["size"][2] == pytest.approx(1.92, abs=1e-5)


def test_frustum_corners_project_back_onto_the_box_for_a_tilted_camera():
    # Pitched down by 20° and rolled by 5°: corners must reproject to the box edges at d_min/d_max.
    def rot_x(a):
        return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])

    def rot_z(a):
        return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])

    R = R_LEVEL @ rot_x(np.deg2rad(-20)) @ rot_z(np.deg2rad(5))
    depth = np.linspace(1.0, 9.0, 480 * 640, dtype=np.float32).reshape(480, 640)
    valid = np.ones_like(depth, bool)
    box, _ = frustum_box(BBOX, depth, valid, K, R, T, lo_pct=5, hi_pct=95)
    inside = depth[50:150, 100:300]
    d_lo, d_hi = np.percentile(inside.astype(np.float64), [5, 95])
    cw = np.asarray(box["corners_world"])
    cam = (cw - T) @ R  # R is orthonormal: P_cam = Rᵀ (P_world − t)
    uv = cam[:, :2] / cam[:, 2:3] * 500 + np.array([320, 240])
    np.testing.assert_allclose(uv[:4], [[100, 50], [300, 50], [300, 150], [100, 150]], atol=1e-3)
    np.testing.assert_allclose(uv[4:], uv[:4], atol=1e-3)
    np.testing.assert_allclose(cam[:4, 2], d_lo, rtol=1e-5)
    np.testing.assert_allclose(cam[4:, 2], d_hi, rtol=1e-5)
    aabb_lo = np.asarray(box["aabb"]["center"]) - np.asarray(box["aabb"]["size"]) / 2
    np.testing.assert_allclose(aabb_lo, cw.min(0), atol=1e-6)


def test_frustum_depth_bounds_are_numpy_percentiles_bit_for_bit():
    # The bounds come from a selection of the needed ranks, not a float64 copy and np.percentile:
    # they must still be exactly np.percentile's over the box's valid, finite, positive depths.
    from operators.geometry.annotations import coco_bbox_to_pixel_slice

    rng = np.random.default_rng(RNG_SEED)
    depth = rng.uniform(0.5, 9.0, (480, 640)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.05] = np.nan
    depth[rng.random(depth.shape) < 0.05] = 0.0
    depth[rng.random(depth.shape) < 0.01] = np.inf
    valid = rng.random(depth.shape) < 0.9
    # A band of whole rows with every depth kept, which _box_depths copies without a per-value test.
    clean = depth.copy()
    clean[100:300] = rng.uniform(0.5, 9.0, (200, 640)).astype(np.float32)
    clean_valid = valid.copy()
    clean_valid[100:300] = True
    for trial in range(200):
        bbox = [*rng.uniform(-20, 600, 2).tolist(), *rng.uniform(0.5, 200, 2).tolist()]
        lo, hi = sorted(rng.uniform(0, 100, 2))
        d, v = (clean, clean_valid) if trial % 4 >= 2 else (depth, valid)
        d = d.astype(np.float64) if trial % 2 else d
        box, reason = frustum_box(bbox, d, v, K, R_LEVEL, T, lo_pct=lo, hi_pct=hi)
        rs, cs = coco_bbox_to_pixel_slice(bbox, *depth.shape)
        win = d[rs, cs][v[rs, cs] & np.isfinite(d[rs, cs]) & (d[rs, cs] > 0)]
        if win.size == 0:  # outside the image, or no valid depth there
            assert box is None and reason is not None
            continue
        want = np.percentile(win.astype(np.float64), [lo, hi])
        assert [box["depth_min_m"], box["depth_max_m"]] == want.tolist(), trial
        assert box["n_valid"] == win.size


def test_frustum_box_reasons_and_errors():
    depth = np.full((48, 64), 3.0, np.float32)
    valid = np.ones_like(depth, bool)
    box, reason = frustum_box([10, 10, 5, 5], depth, np.zeros_like(valid), K, R_LEVEL, T)
    assert box is None and "no valid depth" in reason
    depth_nan = depth.copy()
    depth_nan[:] = np.nan
    box, reason = frustum_box([10, 10, 5, 5], depth_nan, valid, K, R_LEVEL, T)
    assert box is None and "no valid depth" in reason
    box, reason = frustum_box([100, 10, 5, 5], depth, valid, K, R_LEVEL, T)
    assert box is None and "covers no pixel" in reason
    with pytest.raises(GeometryError, match="finite"):
        frustum_box([np.nan, 10, 5, 5], depth, valid, K, R_LEVEL, T)
    with pytest.raises(GeometryError, match="same shape"):
        frustum_box([10, 10, 5, 5], depth, valid[:10], K, R_LEVEL, T)
    with pytest.raises(GeometryError, match="K must"):
        frustum_box([10, 10, 5, 5], depth, valid, np.eye(2), R_LEVEL, T)
    # A box overhanging the image is clipped to the image edge (u = W − 0.5).
    box, _ = frustum_box([60, 10, 20, 5], depth, valid, K, R_LEVEL, T)
    assert box["n_valid"] == 4 * 5
    assert max(c[0] for c in box["corners_world"]) == pytest.approx((63.5 - 320) / 500 * 3 + 0.3, abs=1e-5)


def test_split_object_whose_axis_runs_do_not_overlap_still_gets_a_box():
    # Two equal clusters plus one point that makes the x and y medians fall in different clusters:
    # the per-axis runs intersect in a single point, so the percentile core is used instead.
    rng = np.random.default_rng(0)
    a = rng.uniform([0, 0, 0], [0.2, 0.2, 0.2], (50, 3))
    b = rng.uniform([1, 1, 1], [1.2, 1.2, 1.2], (50, 3))
    pts = np.vstack([a, b, [[0.1, 1.1, 0.1]]]).astype(np.float32)
    [box] = object_boxes(pts, np.zeros(len(pts), np.int32))
    assert box["reason"] and "percentile" in box["reason"]
    assert box["n_inliers"] >= 85 and box["height_m"] > 0.9  # the 2nd-98th percentile core of 101 points


def _reference_inliers(points, trim=Trim()):
    """The trimming rule of the module doc, written out plainly: float64, np.sort, np.percentile."""
    p = np.asarray(points, dtype=np.float64)
    n = len(p)
    if n < 3:
        return np.ones(n, bool)
    keep = np.ones(n, bool)
    for a in range(3):
        s = np.sort(p[:, a])
        q_lo, q_hi = np.percentile(s, [trim.lo_pct, trim.hi_pct])
        spread = q_hi - q_lo
        g = max(max(trim.gap_frac, trim.gap_k / n) * spread, trim.min_gap_m)
        big = np.flatnonzero(np.diff(s) > g)  # gap j lies between s[j] and s[j + 1]
        below, above = big[big < n // 2], big[big >= n // 2]
        lo = s[below[-1] + 1] if below.size else s[0]
        hi = s[above[0]] if above.size else s[-1]
        lo, hi = max(lo, q_lo - trim.cap * spread), min(hi, q_hi + trim.cap * spread)
        keep &= (p[:, a] >= lo) & (p[:, a] <= hi)
    return keep


def _object_with_strays(rng, n):
    """A rotated box's visible faces with depth noise, plus background bleed, a flying-pixel trail
    and far scatter, far from the origin (float32)."""
    faces = rng.integers(0, 3, n)
    u = rng.uniform(-0.5, 0.5, (n, 3)) * rng.uniform(0.1, 2.0, 3)
    half = np.abs(u).max(axis=0)
    u[faces == 0, 2] = half[2]
    u[faces == 1, 1] = -half[1]
    u[faces == 2, 0] = -half[0]
    u += rng.normal(0, 0.003, u.shape)
    k = n // 10
    u[:k] += [0.0, 1.5, 0.0] + rng.normal(0, rng.uniform(0.01, 0.5), (k, 3))  # bleed behind
    u[k : 2 * k] = u[k] + np.outer(np.arange(k), rng.normal(0, 0.01, 3))  # trail
    u[2 * k : 2 * k + 5] = rng.uniform(-30, 30, (5, 3))  # scatter
    yaw = rng.uniform(-np.pi, np.pi)
    c, s = np.cos(yaw), np.sin(yaw)
    u[:, :2] = u[:, :2] @ np.array([[c, s], [-s, c]])
    if rng.random() < 0.3:
        u = np.round(u, 2)  # ties and collinear runs
    return (u + rng.uniform(-100, 100, 3)).astype(np.float32)


def test_sorted_percentile_equals_numpy_linear_bit_for_bit():
    rng = np.random.default_rng(RNG_SEED)
    for n in [1, 2, 3, 7, 50, 1001, 25000]:
        for dtype in (np.float32, np.float64):
            values = np.sort(rng.normal(0, 10, n).astype(dtype))
            for pct in [0.0, 2.0, 50.0, 98.0, 100.0, *rng.uniform(0, 100, 5)]:
                assert sorted_percentile(values, pct) == np.percentile(values.astype(np.float64), pct), (n, pct)


@pytest.mark.parametrize("simd_sort", [True, False])
def test_inlier_mask_equals_the_plain_reference_of_the_rule(simd_sort, monkeypatch):
    """Both of _trim's ways (NumPy's sort where it is SIMD, the sort-free selection elsewhere)."""
    from operators.geometry import kernels

    monkeypatch.setattr(kernels, "sort_is_fast", lambda: simd_sort)
    rng = np.random.default_rng(RNG_SEED)
    trims = [Trim(), Trim(lo_pct=5, hi_pct=95, gap_frac=0.02, gap_k=4, min_gap_m=0.005, cap=0.2)]
    trimmed = 0
    for trial in range(60):
        pts = _object_with_strays(rng, int(rng.integers(3, 6000)))
        trim = trims[trial % 2]
        expected = _reference_inliers(pts, trim)
        np.testing.assert_array_equal(inlier_mask(pts, trim), expected)
        trimmed += not expected.all()
        (bx,) = object_boxes(pts, np.zeros(len(pts), np.int32), min_points=1, trim=trim)
        if bx["reason"] is None:
            kept = pts[expected].astype(np.float64)
            assert bx["n_inliers"] == expected.sum()
            assert bx["aabb"]["size"] == (kept.max(0) - kept.min(0)).tolist()
    assert trimmed > 40  # the strays are mostly cut, so the comparison covers real trimming


def _inside_rect(xy, center, size, yaw, tol):
    """Whether every point of xy (N, 2) lies in the rectangle (center, (length, width), yaw) within tol."""
    c, s = np.cos(yaw), np.sin(yaw)
    d = xy - center
    u, v = d @ [c, s], d @ [-s, c]
    return np.all(np.abs(u) <= size[0] / 2 + tol) and np.all(np.abs(v) <= size[1] / 2 + tol)


def test_yaw_box_is_the_exact_minimum_area_rectangle_of_all_points():
    # The rectangle is computed from the points that can lie on the convex hull only; it must be the
    # one cv2.minAreaRect finds from all of them where that minimum is unique (a uniform rectangle of
    # points, rounded ones, a line). Where other orientations tie within RECT_TIE (a disc, a cross of
    # two thin bars: no one orientation is right) the rectangle holds every point and its area is
    # within RECT_TIE of the minimum.
    from operators.geometry.boxes import RECT_TIE

    rng = np.random.default_rng(RNG_SEED)
    for trial in range(50):
        n = int(rng.integers(1, 20000))
        local = rng.uniform(-0.5, 0.5, (n, 2)) * rng.uniform(0.01, 3.0, 2)
        if trial % 5 == 1:
            local = local[np.hypot(*local.T) < 0.25 * np.abs(local).max()]  # a disc: a hull of many points
        if trial % 5 == 2:
            local = np.round(local, 2)  # duplicates and collinear hull edges
        if trial % 5 == 3:
            local[:, 1] = 0.5 * local[:, 0]  # all on one line
        if trial % 5 == 4:
            # Two vertical faces of a box seen from a corner: an L of points 1 mm thick, which leaves
            # the hull filter almost nothing to drop (the monotone-chain path).
            half = n // 2
            local[:half, 1] = rng.normal(0, 0.001, half)
            local[half:, 0] = rng.normal(0, 0.001, n - half)
        yaw = rng.uniform(-np.pi, np.pi)
        c, s = np.cos(yaw), np.sin(yaw)
        xy = local @ np.array([[c, s], [-s, c]]) + rng.uniform(-1000, 1000, 2)
        if len(xy) == 0:
            continue
        mean = xy.mean(axis=0)
        rel = (xy - mean).astype(np.float32)
        (cx, cy), (w, h), _ = cv2.minAreaRect(rel)
        center, size, yaw = yaw_box_xy(xy)
        if trial % 5 in (1, 4):
            assert size[0] * size[1] <= w * h * (1 + RECT_TIE) + 1e-9
            assert _inside_rect(xy, center, size, yaw, 1e-4)
            continue
        np.testing.assert_allclose(center, [cx + mean[0], cy + mean[1]], atol=1e-6)
        np.testing.assert_allclose(size, [max(w, h), min(w, h)], atol=1e-6)


def test_caliper_rectangles_are_the_hull_extents_along_each_edge():
    """The O(h) rotating calipers against a brute-force projection of every hull vertex on every edge,
    and their smallest rectangle against cv2.minAreaRect's area."""
    from operators.geometry.boxes import _calipers, convex_hull

    rng = np.random.default_rng(RNG_SEED)
    for trial in range(300):
        n = int(rng.integers(3, 400))
        pts = rng.normal(0, 1, (n, 2)) * rng.uniform(0.01, 3, 2)
        if trial % 3 == 1:
            pts = np.round(pts, 1)  # collinear runs, duplicates
        if trial % 3 == 2:  # an ellipse: a hull of hundreds of vertices
            a = rng.uniform(0, 2 * np.pi, n)
            pts = np.c_[3 * np.cos(a), np.sin(a)]
        hull = convex_hull(pts.astype(np.float32)).astype(np.float64)
        hx, hy = np.ascontiguousarray(hull[:, 0]), np.ascontiguousarray(hull[:, 1])
        rows = _calipers(hx, hy)
        assert len(rows) == len(hull)
        for area, ux, uy, u0, u1, v0, v1 in rows:
            u, v = hx * ux + hy * uy, hy * ux - hx * uy
            np.testing.assert_allclose([u.min(), u.max(), v.min(), v.max()], [u0, u1, v0, v1], atol=1e-12)
            assert area == pytest.approx((u1 - u0) * (v1 - v0))
        (_, _), (w, h), _ = cv2.minAreaRect(pts.astype(np.float32))
        assert rows[:, 0].min() == pytest.approx(w * h, rel=1e-5)


@pytest.mark.parametrize("yaw", np.linspace(-np.pi / 2, np.pi / 2, 13, endpoint=False))
@pytest.mark.parametrize("length, width", [(3.0, 1.5), (1.0, 0.9), (4.0, 0.5)])
def test_two_faces_without_their_top_give_the_box_yaw(yaw, length, width):
    """A box seen from beside, top hidden (an object taller than the camera, or far): its points lie on
    two vertical faces, an L whose hull is a right triangle. The rectangles along the legs (the box)
    and along the hypotenuse have the same area, and cv2.minAreaRect took the hypotenuse's in most
    cases: yaw 13-27° off, the box 10 % longer (QA, a 3 × 1.5 m box at 40 m)."""
    rng = np.random.default_rng(RNG_SEED)
    n = 4000
    # The faces y = −width/2 (the long one) and x = −length/2, in the box's frame, 2 mm of noise.
    t = rng.uniform(0, 1, n)
    face = t < length / (length + width)
    local = np.where(
        face[:, None],
        np.c_[rng.uniform(-length / 2, length / 2, n), np.full(n, -width / 2)],
        np.c_[np.full(n, -length / 2), rng.uniform(-width / 2, width / 2, n)],
    ) + rng.normal(0, 0.002, (n, 2))
    c, s = np.cos(yaw), np.sin(yaw)
    xy = local @ np.array([[c, s], [-s, c]]) + np.array([30.0, -12.0])
    pts = np.c_[xy, rng.uniform(0.0, 2.0, n)].astype(np.float32)
    (bx,) = object_boxes(pts, np.zeros(n, np.int32))
    yb = bx["yaw_box"]
    period = np.pi / 2 if abs(length - width) < 0.2 else np.pi
    assert _angle_diff(yb["yaw"], yaw, period) < np.radians(0.5)
    np.testing.assert_allclose(yb["size"][:2], [length, width], atol=0.02)


def test_convex_hull_is_the_opencv_hull():
    from operators.geometry.boxes import convex_hull

    rng = np.random.default_rng(RNG_SEED)
    for trial in range(40):
        pts = rng.normal(0, 1, (int(rng.integers(1, 3000)), 2)).astype(np.float32)
        if trial % 4 == 1:
            pts = np.round(pts, 1)  # ties in x, duplicates, collinear runs
        if trial % 4 == 2:
            pts[:, 1] = np.float32(0.25) * pts[:, 0]  # one line: the hull is its two ends
        if trial % 4 == 3:  # signed zeros and negative values sharing an x (the keys' sign handling)
            pts[: len(pts) // 3, 0] = rng.choice(np.float32([0.0, -0.0, -1.5, 2.0]), len(pts) // 3)
        got = convex_hull(pts)
        want = cv2.convexHull(pts).reshape(-1, 2)
        assert {tuple(p) for p in got.tolist()} == {tuple(p) for p in want.tolist()}, trial
        # counter-clockwise: every turn is to the left
        if len(got) >= 3:
            d = np.roll(got, -1, axis=0).astype(np.float64) - got
            assert (d[:, 0] * np.roll(d[:, 1], -1) - d[:, 1] * np.roll(d[:, 0], -1) > 0).all(), trial


def test_rotated_box_of_25k_points_is_accurate_and_contains_every_inlier():
    rng = np.random.default_rng(RNG_SEED)
    yaw = 0.7
    local = rng.uniform([-1.0, -0.3], [1.0, 0.3], (25000, 2))
    c, s = np.cos(yaw), np.sin(yaw)
    xy = local @ np.array([[c, s], [-s, c]]) + np.array([3000.0, -2000.0])
    pts = np.c_[xy, rng.uniform(0, 0.9, 25000)].astype(np.float32)
    (bx,) = object_boxes(pts, np.zeros(25000, np.int32))
    yb = bx["yaw_box"]
    assert bx["n_inliers"] == 25000
    assert _angle_diff(yb["yaw"], yaw, np.pi) < np.deg2rad(0.2)
    np.testing.assert_allclose(yb["size"][:2], [2.0, 0.6], atol=0.01)
    # Every point in the box's frame lies within its half-extents.
    c, s = np.cos(yb["yaw"]), np.sin(yb["yaw"])
    d = pts[:, :2].astype(np.float64) - yb["center"][:2]
    along, across = d @ [c, s], d @ [-s, c]
    assert np.abs(along).max() <= yb["size"][0] / 2 + 1e-5
    assert np.abs(across).max() <= yb["size"][1] / 2 + 1e-5


def test_grouping_does_not_depend_on_id_values_or_dtype():
    rng = np.random.default_rng(RNG_SEED)
    pts = np.vstack([_uniform_box(rng, 300, [k, 0, 0], [k + 0.5, 1, 1]) for k in range(4)])
    small = np.repeat(np.array([3, 0, 2, -1]), 300)
    expected = object_boxes(pts, small)
    assert [b["instance"] for b in expected] == [0, 2, 3]
    for ids in [small.astype(np.int8), small.astype(np.int64), np.where(small >= 0, small * 10**12 + 5, -3)]:
        got = object_boxes(pts, ids)
        assert [b["instance"] for b in got] == sorted({int(v) for v in ids if v >= 0})
        for b, e in zip(got, expected, strict=True):
            assert {**b, "instance": None} == {**e, "instance": None}
    assert object_boxes(pts, np.full(len(pts), -1)) == [] and object_boxes(pts[:0], small[:0]) == []


def test_tiny_and_degenerate_objects_get_boxes():
    # Fewer than 3 points are not trimmed.
    for n in range(3):
        assert inlier_mask(np.zeros((n, 3), np.float32)).tolist() == [True] * n
    two = np.array([[0, 0, 0], [1, 2, 3]], np.float32)
    (bx,) = object_boxes(two, np.zeros(2, np.int32), min_points=1)
    assert bx["n_inliers"] == 2 and bx["reason"] is None and bx["aabb"]["size"] == [1.0, 2.0, 3.0]
    # Every gap is cut, so each run is its axis's median point, a different point per axis; the
    # percentile core holds no point either (each one is an axis's min or max).
    three = np.array([[6, 5, 6], [2, 6, 7], [3, 4, 9]], np.float32)
    (bx,) = object_boxes(three, np.zeros(3, np.int32), min_points=1, trim=Trim(gap_k=0, min_gap_m=0))
    assert bx["n_inliers"] == 3 and "all points" in bx["reason"] and bx["aabb"]["size"] == [4.0, 2.0, 3.0]
    # Points on one vertical line: a zero-area footprint.
    line = np.c_[np.full(50, 4.0), np.full(50, -2.0), np.linspace(0, 1, 50)].astype(np.float32)
    (bx,) = object_boxes(line, np.zeros(50, np.int32))
    np.testing.assert_allclose(bx["yaw_box"]["size"], [0, 0, 1], atol=1e-6)
    np.testing.assert_allclose(bx["yaw_box"]["center"], [4, -2, 0.5], atol=1e-6)


def test_order_stats_are_the_sorted_values_at_those_ranks():
    """_order_stats (histogram selection, no sort) against np.sort: ties, float32/64, ranks in any
    order and repeated, and values so concentrated (a few far outliers) that the rank's bin holds
    nearly all of them (that bin's selection, np.partition, then does the work)."""
    from operators.geometry.boxes import _order_stats

    rng = np.random.default_rng(RNG_SEED)
    for trial in range(300):
        n = int(rng.integers(1, 40000))
        x = rng.normal(0, 1, n)
        if trial % 3 == 0:
            x[:5] = rng.choice([1e6, -1e6], 5)  # every other value lands in one or two of 4096 bins
        if trial % 3 == 1:
            x = np.round(x, 1)  # long runs of equal values
        x = x.astype(np.float32 if trial % 2 else np.float64)
        ranks = rng.integers(0, n, int(rng.integers(1, 6)))
        np.testing.assert_array_equal(_order_stats(x, ranks), np.sort(x)[ranks].astype(np.float64))


def test_trim_fences_without_sorting_equal_the_sorted_walk_bit_for_bit():
    """_trim_fences_unsorted (order statistics and a bucket walk) against _trim_fences on the sorted
    values, over objects with strays and far scatter and over rule settings; where it declines (no
    positive gap, a median outside the clamp) the caller sorts; the default rule never declines."""
    from operators.geometry.boxes import _trim_fences, _trim_fences_unsorted

    rng = np.random.default_rng(RNG_SEED)
    used = 0
    for trial in range(400):
        n = int(rng.choice([1, 2, 3, 4, 9, 100, 700, 3000, 20000]))
        pts = _object_with_strays(rng, n) if n >= 10 and trial % 2 else rng.normal(0, 1, (n, 3)) * 0.3
        cols = np.ascontiguousarray(np.asarray(pts, np.float64 if trial % 3 == 0 else np.float32).T)
        lo_pct, hi_pct = (2.0, 98.0) if trial % 4 else (float(rng.choice([0, 30, 60])), float(rng.choice([95, 100])))
        args = (lo_pct, hi_pct, *rng.choice([[0.05, 16.0, 0.02], [0.0, 4.0, 0.0], [0.01, 0.0, 0.005], [0, 0, 0]]))
        args = (*args, float(rng.choice([0.0, 0.5, 3.0])))
        want = _trim_fences(np.sort(cols, axis=1), *args)
        fences, core, ok = _trim_fences_unsorted(cols, *args)
        if ok:
            used += 1
            np.testing.assert_array_equal(fences, want[0], err_msg=str((trial, n, args)))
            np.testing.assert_array_equal(core, want[1], err_msg=str((trial, n, args)))
        else:  # the product's rule never declines on an object of any size
            assert args != (2.0, 98.0, 0.05, 16.0, 0.02, 0.5), (trial, n)
    assert used > 250


def test_convex_hull_of_face_points_thinned_by_a_sample_hull_is_unchanged():
    """Points on a box's vertical faces project onto lines: the polygon filter keeps ~90 % of them and
    convex_hull first drops those strictly inside the hull of every 16th; the hull must be the one the
    monotone chain gives on all of them, vertex for vertex."""
    from operators.geometry import boxes

    rng = np.random.default_rng(RNG_SEED)
    for trial in range(60):
        n = int(rng.integers(boxes._SAMPLE_HULL_ABOVE + 1, 30000))
        local = rng.uniform(-0.5, 0.5, (n, 2)) * rng.uniform(0.01, 3.0, 2)
        half = n // 2
        if trial % 4 == 0:  # an L of two faces with noise, as a box seen without its top
            local[:half, 1] = rng.normal(0, 0.001, half)
            local[half:, 0] = rng.normal(0, 0.001, n - half)
        if trial % 4 == 1:  # the same, exactly on the lines (within float32 rounding once rotated)
            local[:half, 1] = 0.0
            local[half:, 0] = 0.0
        if trial % 4 == 2:
            local[:, 1] = 0.5 * local[:, 0]  # one line
        if trial % 4 == 3:
            local = np.round(local, 2)  # a grid: ties and collinear hull edges
        yaw = rng.uniform(-np.pi, np.pi)
        c, s = np.cos(yaw), np.sin(yaw)
        pts = (local @ np.array([[c, s], [-s, c]]) + rng.uniform(-5, 5, 2)).astype(np.float32)
        unthinned = boxes._monotone_chain(np.sort(boxes._xy_keys(pts.view(np.uint32))))
        np.testing.assert_array_equal(boxes.convex_hull(pts), unthinned, err_msg=str(trial))
        if trial % 4 < 2:
            assert len(boxes._outside_sample_hull(pts, 16)) < n / 4  # the thinning is worth its pass


def test_convex_hull_of_a_curved_outline_skips_the_sample_hull_and_is_unchanged():
    """A cylinder's visible half projects onto an arc: nearly every point lies on the hull, so the
    sample hull holds most of its sample and the thinning returns the points untested; the hull is
    still the monotone chain's of all of them (and of the arc with interior points added), on the arc
    and on a noisy band around it."""
    from operators.geometry import boxes

    rng = np.random.default_rng(RNG_SEED)
    for trial in range(20):
        n = int(rng.integers(boxes._SAMPLE_HULL_ABOVE + 1, 20000))
        angle = np.sort(rng.uniform(0, np.pi, n))
        r = 0.22 + (rng.normal(0, 0.002, n) if trial % 2 else 0.0)
        pts = (np.c_[r * np.cos(angle), r * np.sin(angle)] + rng.uniform(-5, 5, 2)).astype(np.float32)
        if trial % 2 == 0:  # exactly on the arc (a noisy band's sample hull is its outer edge: thinned)
            assert len(boxes._outside_sample_hull(pts, 16)) == n
        unthinned = boxes._monotone_chain(np.sort(boxes._xy_keys(pts.view(np.uint32))))
        np.testing.assert_array_equal(boxes.convex_hull(pts), unthinned, err_msg=str(trial))
        filled = np.concatenate([pts, (pts[: n // 2] * 0.5 + pts[n // 2 :][: n // 2] * 0.5)])
        np.testing.assert_array_equal(boxes.convex_hull(filled), unthinned, err_msg=str(trial))


def test_non_finite_values_take_the_sorted_path():
    """A NaN or inf has no histogram bin (its bin index would be undefined, a write out of bounds):
    _order_stats sorts such values as np.sort does, and the trimming declines for the caller to sort,
    so inlier_mask of points with non-finite rows gives the sorted rule's answer, as before."""
    from operators.geometry.boxes import _order_stats, _trim_fences, _trim_fences_unsorted

    rng = np.random.default_rng(RNG_SEED)
    x = rng.normal(0, 1, 5000)
    x[[10, 2000]] = np.nan, np.inf
    ranks = np.array([0, 100, 2500, 4998, 4999])
    np.testing.assert_array_equal(_order_stats(x, ranks), np.sort(x)[ranks])
    cols = np.ascontiguousarray(rng.normal(0, 1, (3, 3000)).astype(np.float32))
    cols[1, 7] = np.nan
    args = (2.0, 98.0, 0.05, 16.0, 0.02, 0.5)
    assert not _trim_fences_unsorted(cols, *args)[2]
    want = _trim_fences(np.sort(cols, axis=1), *args)[0]
    got = inlier_mask(cols.T)
    x, y, z = cols
    inside = (want[0, 0] <= x) & (x <= want[1, 0]) & (want[0, 1] <= y) & (y <= want[1, 1])
    np.testing.assert_array_equal(got, inside & (want[0, 2] <= z) & (z <= want[1, 2]))


def test_core_and_median_equal_numpy_bit_for_bit():
    """The percentiles the trimming and the frustum boxes read, without a sort or a partition."""
    from operators.geometry.boxes import _core_and_median

    rng = np.random.default_rng(RNG_SEED)
    for trial in range(200):
        n = int(rng.integers(1, 30000))
        x = rng.gamma(2.0, 1.5, n).astype(np.float32 if trial % 2 else np.float64)
        if trial % 3 == 0:
            x = np.round(x, 1).astype(x.dtype)
        lo, hi = sorted(rng.uniform(0, 100, 2)) if trial % 4 else (5.0, 95.0)
        q_lo, q_hi, med = _core_and_median(x, lo, hi)
        w = x.astype(np.float64)
        assert (q_lo, q_hi) == (np.percentile(w, lo), np.percentile(w, hi)), trial
        assert med == np.sort(w)[n // 2], trial


def test_median_range_is_numpy_median_of_the_distances_bit_for_bit():
    """The object's median distance (its pixel footprint's scale): np.median of the float64 distances,
    for odd and even counts, repeated points and a far stray."""
    from operators.geometry.boxes import _median_range

    rng = np.random.default_rng(RNG_SEED)
    for n in (1, 2, 3, 4095, 4096, 4097, 10_000, 60_001):
        for trial in range(3):
            cols = (rng.normal(0, 0.4, (3, n)) + [[1.0], [3.0], [0.5]]).astype(np.float32)
            if trial == 1:
                cols = np.round(cols, 2)  # repeated points: equal distances
            if trial == 2:
                cols[:, 0] = 1e6  # one far stray
            c = (0.1, -0.2, 1.4)
            d = cols.astype(np.float64) - np.asarray(c)[:, None]
            assert _median_range(cols, *c) == np.median(np.sqrt((d * d).sum(axis=0))), (n, trial)
