"""Back-projection and scale calibration against exact synthetic ground truth."""

import numpy as np
import pytest

from operators.geometry.errors import GeometryError
from operators.geometry.fusion import calibrate
from operators.geometry.projection import backproject, backproject_map, project, transform

K = np.array([[500.0, 0, 319.5], [0, 480.0, 239.5], [0, 0, 1]])


def _depth(h=120, w=160, seed=0):
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w]
    return (2.0 + 0.01 * xx + 0.02 * yy + 0.3 * rng.random((h, w))).astype(np.float32)


def test_backproject_round_trips_to_pixels():
    d = _depth()
    pts, rows, cols = backproject(d, K)
    uv, z = project(pts, K)
    np.testing.assert_allclose(uv[:, 0], cols, atol=1e-3)
    np.testing.assert_allclose(uv[:, 1], rows, atol=1e-3)
    np.testing.assert_allclose(z, d[rows, cols], rtol=1e-6)


def test_backproject_matches_independent_formula_and_map():
    d = _depth()
    i, j = 37, 101
    expected = d[i, j] * np.linalg.inv(K) @ np.array([j, i, 1.0])
    pmap = backproject_map(d, K)
    np.testing.assert_allclose(pmap[i, j], expected, rtol=1e-6)
    mask = d > 2.5
    pts, rows, cols = backproject(d, K, mask)
    assert len(pts) == mask.sum()
    np.testing.assert_allclose(pts, pmap[rows, cols], rtol=1e-6)


def test_backproject_rejects_bad_K():
    with pytest.raises(GeometryError, match="focal lengths must be positive"):
        backproject(_depth(), np.diag([0.0, 1, 1]))


def test_transform_applies_R_then_t():
    R = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])
    t = np.array([1.0, 2, 3])
    p = np.array([[1.0, 0, 0]])
    np.testing.assert_allclose(transform(p, R, t), [[1, 3, 3]])


@pytest.mark.parametrize(
    "kind,method",
    [
        ("scale_invariant_depth", "mean_ratio"),
        ("scale_invariant_depth", "median_ratio"),
        ("scale_invariant_depth", "least_squares"),
        ("affine_invariant_depth", "scale_shift"),
        ("affine_invariant_disparity", "disparity_scale_shift"),
    ],
)
def test_calibration_recovers_true_scale_with_noisy_metric(kind, method):
    rng = np.random.default_rng(1)
    true = _depth(240, 320)
    if kind == "scale_invariant_depth":
        rel = true / 3.7
    elif kind == "affine_invariant_depth":
        rel = (true - 0.8) / 2.5
    else:
        rel = 4.0 / true + 0.2
    noisy = true * (1 + 0.05 * rng.standard_normal(true.shape)).astype(np.float32)
    cal = calibrate(rel, kind, noisy, method=method)
    err = np.abs(cal.depth_m[cal.valid] - true[cal.valid]) / true[cal.valid]
    assert cal.valid.all()
    assert np.median(err) < 0.005, (method, np.median(err))
    # the residual reports the metric noise (E|n|/(1+n) ≈ 0.05·√(2/π) ≈ 0.04), not zero
    assert 0.035 < cal.abs_rel < 0.045
    assert cal.record()["method"] == method


def test_mean_ratio_is_the_papers_rule():
    true = _depth()
    metric = true * 1.1
    cal = calibrate(true / 2.0, "scale_invariant_depth", metric)
    assert cal.scale == pytest.approx(metric.mean() / (true / 2.0).mean(), rel=1e-6)


def test_trim_rejects_gross_metric_outliers():
    true = _depth(240, 320)
    metric = true.copy()
    metric[:40] *= 5.0  # a sixth of the metric map is wildly wrong
    plain = calibrate(true / 2, "scale_invariant_depth", metric, method="least_squares")
    robust = calibrate(true / 2, "scale_invariant_depth", metric, method="least_squares", trim=0.3)
    assert abs(plain.scale - 2) > 0.3
    assert robust.scale == pytest.approx(2.0, rel=1e-4)


def test_disparity_as_depth_is_refused():
    with pytest.raises(GeometryError, match="does not fit"):
        calibrate(_depth(), "affine_invariant_disparity", _depth(), method="mean_ratio")


@pytest.mark.parametrize(
    "rel,metric,msg",
    [
        (np.full((20, 20), np.nan), np.ones((20, 20)), "at least 16 valid"),
        (np.ones((20, 20)), np.zeros((20, 20)), "at least 16 valid"),
        (np.ones((20, 20)), np.ones((20, 20)) * 2, "constant"),
    ],
)
def test_degenerate_inputs_raise_clear_errors(rel, metric, msg):
    with pytest.raises(GeometryError, match=msg):
        calibrate(rel, "affine_invariant_depth", metric)


def test_negative_disparity_fit_is_an_error():
    true = _depth()
    # depth handed over as if it were disparity: disparity falls as this map rises
    with pytest.raises(GeometryError, match="non-positive"):
        calibrate(true, "affine_invariant_disparity", true)


def test_valid_mask_and_inf_pixels_excluded():
    true = _depth()
    rel = true / 2
    metric = true.copy()
    metric[:10] = np.inf
    metric[10:20] = 1000.0
    valid = np.ones_like(true, bool)
    valid[10:20] = False
    cal = calibrate(rel, "scale_invariant_depth", metric, valid)
    assert cal.scale == pytest.approx(2.0, rel=1e-5)


def test_affine_depth_of_any_sign_is_calibrated():
    # An affine-invariant map has an unknown offset: a zero-mean one is negative on the near half,
    # and those pixels are as valid as the others.
    true = _depth()
    rel = (true - true.mean()) / 2.0
    assert (rel < 0).mean() > 0.3
    cal = calibrate(rel, "affine_invariant_depth", true)
    assert cal.scale == pytest.approx(2.0, rel=1e-5) and cal.shift == pytest.approx(true.mean(), rel=1e-5)
    assert cal.valid.all() and cal.n_fit == true.size
    np.testing.assert_allclose(cal.depth_m, true, rtol=1e-5)


@pytest.mark.parametrize("kind", ["scale_invariant_depth", "affine_invariant_depth", "affine_invariant_disparity"])
def test_pixels_the_relative_model_marks_invalid_stay_invalid(kind):
    # Model stages store 0 where the relative map is invalid; 0 is a legal disparity (and affine
    # value), so the relative mask itself must bound the output, not the value.
    true = _depth()
    rel = {"scale_invariant_depth": true / 3, "affine_invariant_depth": true / 3 - 0.5}.get(kind, 2.0 / true - 0.1)
    rel_valid = np.ones_like(true, bool)
    rel_valid[:10] = False
    rel = np.where(rel_valid, rel, 0).astype(np.float32)
    metric_valid = np.ones_like(true, bool)
    metric_valid[20:30] = False  # a metric hole: filled by the relative map
    cal = calibrate(rel, kind, true, metric_valid & rel_valid, rel_valid=rel_valid)
    assert not cal.valid[:10].any() and (cal.depth_m[:10] == 0).all()
    assert cal.valid[10:].all()
    np.testing.assert_allclose(cal.depth_m[10:], true[10:], rtol=1e-4)


def test_lift_stage_drops_what_the_relative_model_marks_invalid():
    from operators.geometry.lift import FilterConfig
    from operators.stages.base import object_column
    from operators.stages.lift import LiftStage

    true = _depth()
    h, w = true.shape
    valid = np.ones((h, w), bool)
    valid[:10] = False
    disp = np.where(valid, 2.0 / true - 0.1, 0).astype(np.float32)
    one = lambda v: object_column([v])  # noqa: E731
    batch = {
        "image_id": np.array(["x"], dtype=object),
        "image": one(np.zeros((h, w, 3), np.uint8)),
        "K": one(np.array([[150.0, 0, (w - 1) / 2], [0, 150.0, (h - 1) / 2], [0, 0, 1]])),
        "depth_rel": one(disp),
        "valid_rel": one(valid),
        "depth_rel_kind": np.array(["affine_invariant_disparity"], dtype=object),
        "depth_metric": one(true),
        "valid_metric": one(np.ones((h, w), bool)),
        "g_cam": one(np.array([0.0, 1.0, 0.0])),
        "gravity_method": np.array(["input"], dtype=object),
    }
    [(_, scene, err)] = list(LiftStage(filters=FilterConfig(edge_rtol=None, flying_rtol=None)).scenes(batch))
    assert not err
    assert not scene["depth_mm"][:10].any() and scene["depth_mm"][10:].all()


def test_the_calibration_record_says_which_trim_was_used():
    # camera.json's calibration names the trim, so `lift3d eval` fits its oracle scale the same way.
    true = _depth()
    assert calibrate(true / 2, "scale_invariant_depth", true).record()["trim"] == 0.0
    assert calibrate(true / 2, "scale_invariant_depth", true, trim=0.1).record()["trim"] == 0.1
