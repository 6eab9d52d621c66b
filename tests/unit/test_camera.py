"""operators.geometry.camera against synthetic ground truth: known K, known 3D points, images
rendered from them and transformed with cv2, and the conventions written in docs/conventions.md."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from operators.geometry.camera import (
    FULL_FRAME_DIAGONAL_MM,
    K_as_3x3,
    K_crop,
    K_from_fov,
    K_from_height_relative,
    K_from_normalized,
    K_pad,
    K_resize,
    K_to_normalized,
    K_to_original,
    ResizePlan,
    focal_from_fov,
    fov_deg_of_K,
    fov_from_focal,
    make_K,
    plan_resize_pad,
)
from operators.geometry.errors import GeometryError

RNG = np.random.default_rng(7)


def project(P: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(N, 3) camera-frame points → (N, 2) pixel coordinates."""
    q = P @ K.T
    return q[:, :2] / q[:, 2:]


def points_in_view(K: np.ndarray, wh: tuple[int, int], n: int, margin: float = 12.0) -> np.ndarray:
    """n random 3D points at random depths whose projections lie at least `margin` px inside a
    W×H image, one per cell of a coarse grid (so rendered blobs do not overlap)."""
    w, h = wh
    cols = int(math.ceil(math.sqrt(n * w / h)))
    rows = int(math.ceil(n / cols))
    cw, ch = (w - 1 - 2 * margin) / cols, (h - 1 - 2 * margin) / rows
    cells = RNG.permutation(rows * cols)[:n]
    uv = np.stack(
        [
            margin + (cells % cols + RNG.uniform(0.3, 0.7, n)) * cw,
            margin + (cells // cols + RNG.uniform(0.3, 0.7, n)) * ch,
        ],
        1,
    )
    z = RNG.uniform(1.0, 9.0, n)
    rays = np.linalg.solve(K, np.concatenate([uv, np.ones((n, 1))], 1).T).T
    return rays * z[:, None]


def render_blobs(wh: tuple[int, int], uv: np.ndarray, sigma: float) -> np.ndarray:
    """Float32 image with a Gaussian blob centred (in OpenCV pixel coordinates) at each uv."""
    w, h = wh
    jj, ii = np.meshgrid(np.arange(w), np.arange(h))
    img = np.zeros((h, w), np.float64)
    for u, v in uv:
        img += np.exp(-((jj - u) ** 2 + (ii - v) ** 2) / (2 * sigma**2))
    return img.astype(np.float32)


def centroid(img: np.ndarray, uv_guess: np.ndarray, radius: int) -> np.ndarray:
    """Intensity-weighted centroid of a window around uv_guess, in OpenCV pixel coordinates."""
    u0, v0 = np.round(uv_guess).astype(int)
    win = img[v0 - radius : v0 + radius + 1, u0 - radius : u0 + radius + 1].astype(np.float64)
    jj, ii = np.meshgrid(np.arange(u0 - radius, u0 + radius + 1), np.arange(v0 - radius, v0 + radius + 1))
    return np.array([(win * jj).sum() / win.sum(), (win * ii).sum() / win.sum()])


K0 = make_K(415.3, 412.9, 318.7, 243.1)
WH0 = (640, 480)


# --- construction and validation ---------------------------------------------------------------


def test_make_K_layout_and_K_as_3x3_accepts_both_forms():
    assert np.array_equal(K0, [[415.3, 0, 318.7], [0, 412.9, 243.1], [0, 0, 1]])
    assert np.array_equal(K_as_3x3([415.3, 412.9, 318.7, 243.1]), K0)
    assert np.array_equal(K_as_3x3(K0.tolist()), K0)
    out = K_as_3x3(K0)
    assert out is not K0 and out.dtype == np.float64


@pytest.mark.parametrize(
    "value, message",
    [
        ([1.0, 2.0, 3.0], "shape"),
        (np.eye(4), "shape"),
        ("abc", "numeric"),
        ([500.0, math.nan, 320.0, 240.0], "non-finite"),
        ([500.0, 500.0, math.inf, 240.0], "non-finite"),
        ([-500.0, 500.0, 320.0, 240.0], "positive"),
        ([500.0, 0.0, 320.0, 240.0], "positive"),
        ([[500, 0, 320], [0, 500, 240], [0, 0, 2]], "upper triangular"),
        ([[500, 0, 320], [3, 500, 240], [0, 0, 1]], "upper triangular"),
    ],
)
def test_K_as_3x3_rejects_with_specific_message(value, message):
    with pytest.raises(GeometryError, match=message):
        K_as_3x3(value)


# --- field of view -----------------------------------------------------------------------------


def test_fov_focal_exact_values_and_roundtrip():
    assert focal_from_fov(90.0, 640) == pytest.approx(320.0)
    assert focal_from_fov(60.0, 480) == pytest.approx(240.0 / math.tan(math.radians(30)))
    for fov in (3.0, 47.0, 90.0, 150.0):
        assert fov_from_focal(focal_from_fov(fov, 777), 777) == pytest.approx(fov, abs=1e-10)
    with pytest.raises(GeometryError, match="field of view"):
        focal_from_fov(180.0, 640)
    with pytest.raises(GeometryError, match="focal_px"):
        fov_from_focal(0.0, 640)


@pytest.mark.parametrize("axis, size", [("x", 640.0), ("y", 480.0), ("diagonal", 800.0)])
def test_K_from_fov_axes_and_centre(axis, size):
    K = K_from_fov(70.0, 640, 480, axis=axis)
    assert K[0, 0] == K[1, 1] == pytest.approx(0.5 * size / math.tan(math.radians(35.0)))
    assert (K[0, 2], K[1, 2]) == (319.5, 239.5)  # geometric centre ((W-1)/2, (H-1)/2)
    # The ray through the left image EDGE (u = -0.5) is at half the FoV from the axis.
    if axis == "x":
        assert math.degrees(math.atan((K[0, 2] + 0.5) / K[0, 0])) == pytest.approx(35.0)
    h, v, d = fov_deg_of_K(K, 640, 480)
    assert {"x": h, "y": v, "diagonal": d}[axis] == pytest.approx(70.0)
    with pytest.raises(GeometryError, match="axis"):
        K_from_fov(70.0, 640, 480, axis="z")


def test_K_from_fov_along_the_long_side_is_the_same_for_portrait_and_landscape():
    """QA: with axis x, one camera's portrait photo (480 x 640) got a focal 25 % shorter than its
    landscape one; `long` measures the FoV across the longer side of either."""
    f = 0.5 * 640 / math.tan(math.radians(35.0))
    assert K_from_fov(70.0, 640, 480, axis="long")[0, 0] == pytest.approx(f)
    assert K_from_fov(70.0, 480, 640, axis="long")[0, 0] == pytest.approx(f)
    assert K_from_fov(70.0, 480, 640, axis="x")[0, 0] == pytest.approx(0.75 * f)


# --- model conventions -------------------------------------------------------------------------


def test_K_from_normalized_moge_convention():
    W, H = 640, 480
    Kn = np.array([[0.6, 0.0, 0.5], [0.0, 0.8, 0.5], [0.0, 0.0, 1.0]])
    K = K_from_normalized(Kn, W, H)
    assert np.allclose(K, [[384.0, 0, 319.5], [0, 384.0, 239.5], [0, 0, 1]])
    # A normalised coordinate u_n (edges at 0 and 1) is pixel u = u_n*W - 0.5: check on projections.
    Kn2 = np.array([[0.71, 0.0, 0.46], [0.0, 0.93, 0.55], [0.0, 0.0, 1.0]])
    P = points_in_view(K_from_normalized(Kn2, W, H), (W, H), 50)
    uv_n, uv = project(P, Kn2), project(P, K_from_normalized(Kn2, W, H))
    assert np.allclose(uv, uv_n * [W, H] - 0.5, atol=1e-9)
    assert np.allclose(K_to_normalized(K_from_normalized(Kn2, W, H), W, H), Kn2, atol=1e-15)
    assert np.allclose(K_from_normalized([0.71, 0.93, 0.46, 0.55], W, H), K_from_normalized(Kn2, W, H))


def test_K_from_height_relative_matches_perspective_fields_targets():
    W, H = 640, 480
    K = make_K(500.0, 500.0, 350.25, 201.75)
    # PerspectiveFields' dataset mapper, in its coordinates (edges at 0 and w, centre w/2):
    pp_upstream = np.array([K[0, 2] + 0.5, K[1, 2] + 0.5])
    rel_cx, rel_cy = (pp_upstream - [W / 2, H / 2]) / [W, H]
    rel_focal = K[0, 0] / H
    assert np.allclose(K_from_height_relative(rel_focal, rel_cx, rel_cy, W, H), K, atol=1e-12)
    # No principal-point head → rel_cx = rel_cy = 0 → the geometric centre.
    Kc = K_from_height_relative(1.2, 0.0, 0.0, W, H)
    assert np.allclose(Kc, [[576.0, 0, 319.5], [0, 576.0, 239.5], [0, 0, 1]])
    # The outputs are resolution-free: the same numbers on a half-size copy give K_resize's K.
    assert np.allclose(
        K_from_height_relative(rel_focal, rel_cx, rel_cy, W // 2, H // 2),
        K_resize(K, (W, H), (W // 2, H // 2)),
    )
    with pytest.raises(GeometryError, match="finite"):
        K_from_height_relative(math.nan, 0.0, 0.0, W, H)


# --- resize / crop / pad -------------------------------------------------------------------------


def test_K_resize_formula():
    K2 = K_resize(K0, (640, 480), (320, 200))
    sx, sy = 0.5, 200 / 480
    assert np.allclose(
        K2, [[415.3 * sx, 0, (318.7 + 0.5) * sx - 0.5], [0, 412.9 * sy, (243.1 + 0.5) * sy - 0.5], [0, 0, 1]]
    )
    assert np.allclose(K_resize(K2, (320, 200), (640, 480)), K0, atol=1e-12)


@pytest.mark.parametrize(
    "dst_wh, interp",
    [
        ((173, 131), cv2.INTER_AREA),
        ((200, 150), cv2.INTER_AREA),
        ((333, 190), cv2.INTER_AREA),
        ((517, 611), cv2.INTER_LINEAR),
        ((800, 600), cv2.INTER_LINEAR),
    ],
)
def test_K_resize_lands_on_resized_image_content(dst_wh, interp):
    src_wh = (400, 300)
    K = make_K(321.0, 318.0, 205.3, 147.8)
    P = points_in_view(K, src_wh, 6, margin=40)
    img = render_blobs(src_wh, project(P, K), sigma=4.0)
    small = cv2.resize(img, dst_wh, interpolation=interp)
    K2 = K_resize(K, src_wh, dst_wh)
    expected = project(P, K2)
    sigma_dst = 4.0 * max(dst_wh[0] / src_wh[0], dst_wh[1] / src_wh[1])
    found = np.array([centroid(small, e, int(math.ceil(4 * sigma_dst))) for e in expected])
    err = np.abs(found - expected)
    assert err.max() < 0.03, err
    uv = project(P, K)
    # The naive convention (u' = u·s) would be off by 0.5·|s − 1| px: the test can tell.
    naive = uv * np.array(dst_wh) / np.array(src_wh)
    assert np.abs(naive - expected).max() > 0.1


def test_K_crop_and_pad_exact_on_pixels():
    wh = (120, 90)
    K = make_K(100.0, 101.0, 60.2, 44.9)
    uv_int = np.array([[10, 20], [70, 40], [100, 80]], float)
    z = np.array([2.0, 3.0, 5.0])
    P = np.linalg.solve(K, np.c_[uv_int, np.ones(3)].T).T * z[:, None]
    img = np.zeros(wh[::-1], np.int32)
    img[uv_int[:, 1].astype(int), uv_int[:, 0].astype(int)] = [1, 2, 3]
    x0, y0 = 7, 13
    crop = img[y0:, x0:]
    uv_c = np.round(project(P, K_crop(K, x0, y0))).astype(int)
    assert list(crop[uv_c[:, 1], uv_c[:, 0]]) == [1, 2, 3]
    left, top = 11, 4
    padded = np.pad(img, ((top, 3), (left, 9)))
    uv_p = np.round(project(P, K_pad(K, left, top))).astype(int)
    assert list(padded[uv_p[:, 1], uv_p[:, 0]]) == [1, 2, 3]
    assert np.allclose(K_pad(K_crop(K, x0, y0), x0, y0), K)


# --- resize-and-pad plans --------------------------------------------------------------------


def test_plan_resize_pad_fit_and_center():
    plan = plan_resize_pad((640, 480), (518, 518))
    assert plan.resized_wh == (518, round(480 * 518 / 640)) == (518, 388)
    assert plan.model_wh == (518, 518)
    assert (plan.pad_left, plan.pad_top, plan.pad_right, plan.pad_bottom) == (0, 65, 0, 65)
    assert plan.scale == (518 / 640, 388 / 480)
    portrait = plan_resize_pad((480, 640), (518, 518), center=False)
    assert portrait.resized_wh == (388, 518) and (portrait.pad_left, portrait.pad_top) == (0, 0)
    assert portrait.pad_right == 130


def test_plan_multiple_of_and_stretch():
    plan = plan_resize_pad((1000, 750), (518, 518), multiple_of=14)
    assert plan.resized_wh == (518, 388)
    assert plan.model_wh == (518, 392) and plan.model_wh[0] % 14 == 0 and plan.model_wh[1] % 14 == 0
    assert (plan.pad_left, plan.pad_top) == (0, 2)
    stretch = plan_resize_pad((1000, 750), (512, 512), keep_ratio=False)
    assert stretch.resized_wh == stretch.model_wh == (512, 512) and stretch.scale == (0.512, 512 / 750)
    with pytest.raises(GeometryError, match="multiple_of"):
        plan_resize_pad((10, 10), (8, 8), multiple_of=0)
    with pytest.raises(GeometryError, match="does not fit"):
        ResizePlan(original_wh=(10, 10), resized_wh=(9, 9), model_wh=(8, 8), pad_left=0, pad_top=0)


@pytest.mark.parametrize("original_wh, target_wh", [((400, 300), (224, 224)), ((300, 400), (518, 392))])
def test_plan_maps_K_consistently_with_the_pixels(original_wh, target_wh):
    K = make_K(350.0, 352.0, original_wh[0] / 2 + 3.3, original_wh[1] / 2 - 5.1)
    plan = plan_resize_pad(original_wh, target_wh)
    K_model = plan.K_to_model(K)
    assert np.allclose(K_to_original(K_model, plan), K, atol=1e-10)
    assert np.array_equal(K_to_original(K_model, plan), plan.K_to_original(K_model))
    P = points_in_view(K, original_wh, 4, margin=40)
    uv = project(P, K)
    assert np.allclose(plan.uv_to_model(uv), project(P, K_model), atol=1e-9)
    assert np.allclose(plan.uv_to_original(plan.uv_to_model(uv)), uv, atol=1e-9)

    img = render_blobs(original_wh, uv, sigma=5.0)[..., None]
    model_in = plan.apply_to_image(img)
    assert model_in.shape == (plan.model_wh[1], plan.model_wh[0], 1)
    radius = int(math.ceil(4 * 5.0 * max(plan.scale)))
    found = np.array([centroid(model_in[..., 0], e, radius) for e in project(P, K_model)])
    assert np.abs(found - project(P, K_model)).max() < 0.03
    # A prediction made at model resolution, unpadded and resized back, lands on the original pixels.
    back = cv2.resize(plan.unpad(model_in[..., 0]), original_wh, interpolation=cv2.INTER_LINEAR)
    found_back = np.array([centroid(back, e, 20) for e in uv])
    assert np.abs(found_back - uv).max() < 0.05


def test_plan_rejects_wrong_image_size():
    plan = plan_resize_pad((40, 30), (20, 20))
    with pytest.raises(GeometryError, match="plan expects"):
        plan.apply_to_image(np.zeros((40, 30)))
    with pytest.raises(GeometryError, match="plan expects"):
        plan.unpad(np.zeros((30, 40)))


def test_full_frame_diagonal():
    assert FULL_FRAME_DIAGONAL_MM == pytest.approx(43.2666, abs=1e-4)


def test_a_K_that_cannot_be_the_images_camera_is_refused():
    """QA committed scenes of 1e28 m from K [277, 277, 1e30, 1e30], and read [true, true, true, true]
    as fx = 1 (objects 426 m tall): booleans are refused, and the lift refuses a K whose rays through
    the image's edges lie over 85° off the optical axis (a field of view over 170°). A crop's K, with
    its principal point far outside the small image, is a real camera and passes."""
    from operators.geometry.camera import check_K_fits
    from operators.geometry.lift import FilterConfig, lift_depth

    with pytest.raises(GeometryError, match="not booleans"):
        K_as_3x3([True, True, True, True])
    with pytest.raises(GeometryError, match="not booleans"):
        K_as_3x3(np.array([[True, 0, 1], [0, 1, 1], [0, 0, 1]], dtype=object))
    check_K_fits(K_as_3x3([500, 500, 320, 240]), 640, 480)
    check_K_fits(K_as_3x3([29, 22, 319.5, 239.5]), 640, 480)  # 169.6° and 169.5°: wide, but a pinhole
    corner_crop = K_crop([3000, 3000, 2000, 1500], 3800, 2800)  # a 200×200 crop at the corner
    assert corner_crop[0, 2] == -1800
    check_K_fits(corner_crop, 200, 200)
    with pytest.raises(GeometryError, match=r"horizontal rays reach 89.8° off the optical axis \(focal 1 px"):
        check_K_fits(K_as_3x3([1, 500, 320, 240]), 640, 480)
    with pytest.raises(GeometryError, match="vertical rays reach"):
        check_K_fits(K_as_3x3([500, 20, 320, 240]), 640, 480)
    with pytest.raises(GeometryError, match=r"principal point cx=1e\+30 px\), over 85°"):
        check_K_fits(K_as_3x3([277, 277, 1e30, 1e30]), 640, 480)
    with pytest.raises(GeometryError, match="principal point cy=-6000"):
        check_K_fits(K_as_3x3([500, 500, 320, -6000]), 640, 480)  # 85.4° at the bottom edge
    with pytest.raises(GeometryError, match=r"horizontal field of view is 7.3e-27° \(focal 1e\+30 px\), under 0.1°"):
        check_K_fits(K_as_3x3([1e30, 1e30, 64, 48]), 128, 96)  # QA: a scene 4.7 cm wide, all on one ray
    check_K_fits(K_as_3x3([25000, 25000, 3000, 2000]), 6000, 4000)  # a 1200 mm lens at 24 MP: 13.7°
    with pytest.raises(GeometryError, match="differ 100-fold"):
        check_K_fits(K_as_3x3([100, 1e4, 64, 48]), 128, 96)
    check_K_fits(K_as_3x3([500, 1000, 320, 240]), 640, 480)  # a 2× anamorphic squeeze
    depth = np.full((48, 64), 2.0, np.float32)
    K = K_as_3x3([277, 277, 1e30, 1e30])
    with pytest.raises(GeometryError, match="K does not fit the 64x48 image"):
        lift_depth(np.zeros((48, 64, 3), np.uint8), depth, depth > 0, K, None, FilterConfig())
