"""operators/geometry/metrics.py against values worked out by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from operators.geometry import metrics
from operators.geometry.errors import GeometryError
from operators.geometry.gravity import g_cam_from_geocalib


def test_depth_metrics_hand_computed():
    pred = np.array([[1.0, 2.0], [3.0, 0.0]])
    gt = np.array([[1.0, 1.0], [4.0, 2.0]])
    m = metrics.depth_metrics(pred, gt)
    # pixels used: (1 vs 1), (2 vs 1), (3 vs 4); the last has no prediction
    assert m["n"] == 3
    assert m["coverage"] == pytest.approx(3 / 4)
    assert m["abs_rel"] == pytest.approx((0 + 1 + 0.25) / 3)
    assert m["rmse"] == pytest.approx(math.sqrt((0 + 1 + 1) / 3))
    assert m["delta1"] == pytest.approx(1 / 3)  # ratios 1, 2, 4/3: only the first is < 1.25


def test_depth_metrics_skips_invalid_gt_and_honours_valid():
    pred = np.array([[2.0, 2.0, 2.0, 5.0]])
    gt = np.array([[2.0, 0.0, np.nan, 4.0]])
    m = metrics.depth_metrics(pred, gt)
    assert m["n"] == 2 and m["coverage"] == 1.0  # gt 0 / NaN are not ground truth
    assert m["abs_rel"] == pytest.approx(0.25 / 2)
    only_first = metrics.depth_metrics(pred, gt, valid=np.array([[True, True, True, False]]))
    assert only_first["n"] == 1 and only_first["abs_rel"] == 0.0 and only_first["delta1"] == 1.0


def test_depth_metrics_empty_and_bad_shapes():
    m = metrics.depth_metrics(np.zeros((2, 2)), np.ones((2, 2)))
    assert m["n"] == 0 and math.isnan(m["abs_rel"]) and m["coverage"] == 0.0
    with pytest.raises(GeometryError, match="same"):
        metrics.depth_metrics(np.ones((2, 2)), np.ones((2, 3)))


def test_scale_factor_error_is_the_median_ratio():
    gt = np.linspace(1.0, 5.0, 101).reshape(1, -1)
    assert metrics.scale_factor_error(1.2 * gt, gt) == pytest.approx(0.2)
    pred = gt.copy()
    pred[0, :10] *= 10.0  # a few wild pixels do not move the median
    assert metrics.scale_factor_error(pred, gt) == pytest.approx(0.0)
    assert math.isnan(metrics.scale_factor_error(np.zeros((1, 3)), np.ones((1, 3))))


def test_relative_error():
    assert metrics.relative_error(1.1, 1.0) == pytest.approx(0.1)
    assert metrics.relative_error(2.0, 4.0) == pytest.approx(-0.5)
    with pytest.raises(GeometryError):
        metrics.relative_error(1.0, 0.0)


def test_intrinsics_errors_hand_computed():
    K_gt = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
    K = np.array([[550.0, 0, 322.5], [0, 550.0, 243.5], [0, 0, 1]])
    e = metrics.intrinsics_errors(K, K_gt, 640, 480)
    assert e["fx_rel"] == pytest.approx(0.1) and e["fy_rel"] == pytest.approx(0.1)
    assert e["focal_rel"] == pytest.approx(0.1)
    assert e["pp_px"] == pytest.approx(5.0)  # (3, 4) px
    hfov = math.degrees(2 * math.atan(320 / 550)) - math.degrees(2 * math.atan(320 / 500))
    vfov = math.degrees(2 * math.atan(240 / 550)) - math.degrees(2 * math.atan(240 / 500))
    assert e["hfov_deg"] == pytest.approx(hfov) and e["hfov_deg"] < 0
    assert e["vfov_deg"] == pytest.approx(vfov)
    same = metrics.intrinsics_errors(K_gt, K_gt, 640, 480)
    assert same["focal_rel"] == 0 and same["pp_px"] == 0 and same["hfov_deg"] == 0


def test_gravity_errors_roll_pitch():
    g_gt = np.array([0.0, 1.0, 0.0])  # upright, looking at the horizon
    rolled = np.array([math.sin(math.radians(10)), math.cos(math.radians(10)), 0.0])
    e = metrics.gravity_errors(rolled, g_gt)
    assert e["angle_deg"] == pytest.approx(10.0)
    assert e["roll_deg"] == pytest.approx(10.0) and e["pitch_deg"] == pytest.approx(0.0, abs=1e-9)
    pitched = g_cam_from_geocalib(0.0, math.radians(-7.0))  # looking down 7°
    e = metrics.gravity_errors(pitched, g_gt)
    assert e["angle_deg"] == pytest.approx(7.0)
    assert e["pitch_deg"] == pytest.approx(-7.0) and e["roll_deg"] == pytest.approx(0.0, abs=1e-9)
    assert metrics.gravity_errors(2.5 * g_gt, g_gt)["angle_deg"] == pytest.approx(0.0, abs=1e-6)  # any length


def test_gravity_roll_error_wraps():
    a = g_cam_from_geocalib(math.radians(179.0), 0.0)
    b = g_cam_from_geocalib(math.radians(-179.0), 0.0)
    e = metrics.gravity_errors(a, b)
    assert e["roll_deg"] == pytest.approx(-2.0) and e["angle_deg"] == pytest.approx(2.0)


def test_voxel_centroids_anchor_at_the_origin():
    pts = np.array([[0.01, 0.01, 0.01], [0.03, 0.03, 0.05], [0.11, 0.0, 0.0], [-0.01, 0.0, 0.0]])
    c = metrics.voxel_centroids(pts, 0.1)
    got = sorted(map(tuple, np.round(c, 9)))
    assert got == sorted([(0.02, 0.02, 0.03), (0.11, 0.0, 0.0), (-0.01, 0.0, 0.0)])
    with pytest.raises(GeometryError):
        metrics.voxel_centroids(pts, 0.0)


def test_chamfer_hand_computed():
    a = np.array([[0.0, 0.0, 0.0]])
    b = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    c = metrics.chamfer_distance(a, b, voxel_m=None)
    assert c["accuracy"] == 0.0 and c["completeness"] == pytest.approx(0.5)
    assert c["chamfer"] == pytest.approx(0.25)
    assert (c["n_pred"], c["n_gt"]) == (1, 2)


def test_chamfer_identical_and_shifted_clouds():
    rng = np.random.default_rng(0)
    cloud = rng.uniform(0, 2, size=(20000, 3))
    assert metrics.chamfer_distance(cloud, cloud.copy(), voxel_m=0.05)["chamfer"] == 0.0
    # a shift far larger than the cloud (1 cm across): every nearest neighbour is the shift ± 1 cm
    small = 0.005 * cloud[:50]
    far = metrics.chamfer_distance(small, small + [10.0, 0, 0], voxel_m=None)
    assert far["chamfer"] == pytest.approx(10.0, abs=0.01)
    assert math.isnan(metrics.chamfer_distance(np.zeros((0, 3)), cloud)["chamfer"])


def test_aabb_iou_and_centres():
    one = np.ones(3)
    assert metrics.aabb_iou([0, 0, 0], one, [0, 0, 0], one) == pytest.approx(1.0)
    assert metrics.aabb_iou([0, 0, 0], one, [0.5, 0, 0], one) == pytest.approx(0.5 / 1.5)
    assert metrics.aabb_iou([0, 0, 0], one, [3, 0, 0], one) == 0.0
    assert metrics.aabb_iou([0, 0, 0], [2, 2, 2], [0, 0, 0], one) == pytest.approx(1 / 8)  # nested
    assert math.isnan(metrics.aabb_iou([0, 0, 0], [0, 1, 1], [0, 0, 0], [0, 1, 1]))
    with pytest.raises(GeometryError):
        metrics.aabb_iou([0, 0, 0], [-1, 1, 1], [0, 0, 0], one)
    assert metrics.box_center_error([3, 4, 0], [0, 0, 0]) == pytest.approx(5.0)
    c, s = metrics.aabb_of_points(np.array([[0, 0, 0], [2, 4, 6], [1, 1, 1]]))
    np.testing.assert_allclose(c, [1, 2, 3])
    np.testing.assert_allclose(s, [2, 4, 6])


def test_summarize_skips_undefined():
    s = metrics.summarize([1.0, None, float("nan"), 3.0, 5.0])
    assert s == {"mean": 3.0, "median": 3.0, "n": 3}
    empty = metrics.summarize([None])
    assert empty["n"] == 0 and math.isnan(empty["mean"])
