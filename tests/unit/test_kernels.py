"""The compiled kernels against plain NumPy/OpenCV statements of the same rules (tests/reference_numpy.py)."""

from __future__ import annotations

import numpy as np
import pytest

from operators.geometry import annotations as ann_geo
from operators.geometry import filters, kernels
from operators.geometry.errors import GeometryError
from operators.geometry.fusion import calibrate
from operators.geometry.gravity import R_world_from_gravity, floor_height
from operators.geometry.lift import FilterConfig, lift_depth
from operators.geometry.projection import ray_grid
from operators.geometry.synthetic import make_scene, noisy_metric
from tests import reference_numpy as ref
from tests import rgbd_frames as rf

SIZES = [(1, 1), (1, 7), (2, 2), (3, 3), (4, 9), (5, 5), (17, 23), (40, 31)]


def _rough_depth(rng, h, w):
    """Depth with steps, spikes, holes and non-finite values where invalid."""
    d = rng.uniform(0.5, 4.0, (h, w)).astype(np.float32)
    d[rng.random((h, w)) < 0.15] *= 2.5
    d[rng.random((h, w)) < 0.05] = rng.choice([0.0, -1.0, np.nan, np.inf], size=1)[0]
    valid = rng.random((h, w)) < 0.8
    return d, valid


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("shape", SIZES)
def test_planar_edges_equal_reference(shape, seed):
    rng = np.random.default_rng(seed)
    d, valid = _rough_depth(rng, *shape)
    np.testing.assert_array_equal(filters.depth_edges(d, valid, 0.04), ref.planar_edges(d, valid, 0.04))


@pytest.mark.parametrize("ksize", [3, 5])
@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("shape", SIZES)
def test_flying_pixels_equal_opencv_median(shape, seed, ksize):
    rng = np.random.default_rng(seed)
    d, valid = _rough_depth(rng, *shape)
    valid &= ref.finite_positive(d)  # the lifting stage only asks about finite positive depths
    got = filters.flying_pixels(d, valid, 0.1, ksize)
    np.testing.assert_array_equal(got, ref.flying_pixels(d, valid, 0.1, ksize))


@pytest.mark.parametrize("invalid_frac", [0.0, 0.002, 0.02, 0.3])
def test_flying_pixels_equal_opencv_median_at_any_hole_density(invalid_frac):
    # Rows with few holes fill them pixel by pixel, others by running maxima: both must agree.
    rng = np.random.default_rng(7)
    d = rng.uniform(0.5, 4.0, (60, 200)).astype(np.float32)
    d[rng.random(d.shape) < 0.1] *= 2.0
    valid = rng.random(d.shape) >= invalid_frac
    valid[5, :] = False  # one empty row
    valid[:, 0] = False  # one empty column, at the border
    np.testing.assert_array_equal(filters.flying_pixels(d, valid, 0.1), ref.flying_pixels(d, valid, 0.1))
    np.testing.assert_array_equal(filters.flying_pixels(d, valid, 0.1, 3), ref.flying_pixels(d, valid, 0.1, 3))


@pytest.mark.parametrize("ksize", [3, 5])
@pytest.mark.parametrize("density", [0.05, 0.3, 0.9])
def test_flying_pixels_kernel_judges_every_pixel_and_the_filter_only_those_with_data(density, ksize):
    """The kernel's median rule everywhere (sparse windows too); the filter leaves unjudged the
    pixels whose window holds too few valid depths (its median is then the fill's)."""
    rng = np.random.default_rng(int(density * 100) + ksize)
    d = rng.uniform(0.5, 4.0, (50, 70)).astype(np.float32)
    d[rng.random(d.shape) < 0.2] *= 3.0
    valid = rng.random(d.shape) < density
    raw = np.empty(d.shape, bool)
    kernels.flying_pixels(d, valid, 0.1, ksize, raw)
    np.testing.assert_array_equal(raw, ref.flying_pixels(d, valid, 0.1, ksize, min_valid=0))
    got = filters.flying_pixels(d, valid, 0.1, ksize)
    np.testing.assert_array_equal(got, ref.flying_pixels(d, valid, 0.1, ksize))
    if density < 0.1:  # most windows hold fewer valid depths than a judgement needs
        assert got.sum() < raw.sum() / 2


def test_flying_pixels_leave_sparse_lidar_alone(shared_data):
    """KITTI 000008's LiDAR (4 % of the pixels): the filled median is the background's, and the
    rule flagged 1069 of its pixels, every one nearer than that median (QA); 25 stay judged now."""
    f = rf.load_frame(shared_data, "mmdet3d_kitti_demo", "000008")
    raw = ref.flying_pixels(f.depth_m, f.valid, 0.1, min_valid=0)
    got = filters.flying_pixels(f.depth_m, f.valid, 0.1)
    assert raw.sum() > 1000 and got.sum() < 50


def test_flying_pixels_equal_opencv_on_real_depth(shared_data):
    f = rf.load_frame(shared_data, "metric3d_kitti_nyu_demo", "rgb_00050.jpg")
    valid = f.valid & ref.finite_positive(f.depth_m)
    got = filters.flying_pixels(f.depth_m, valid, 0.02)
    want = ref.flying_pixels(f.depth_m, valid, 0.02)
    assert want.sum() > 50  # the rule has work to do on a real Kinect frame at 2 %
    np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("shape", SIZES)
def test_normal_planes_equal_reference(shape):
    rng = np.random.default_rng(0)
    h, w = shape
    X = rng.normal(0, 1, (h, w)).astype(np.float32)
    Y = rng.normal(0, 1, (h, w)).astype(np.float32)
    Z = rng.uniform(1, 3, (h, w)).astype(np.float32)
    valid = rng.random((h, w)) < 0.9
    for got, want in zip(filters.normal_planes(X, Y, Z, valid), ref.normal_planes(X, Y, Z, valid), strict=True):
        np.testing.assert_array_equal(got, want)


def _check_lift(rgb, depth, valid, K, g_cam):
    res = lift_depth(rgb, depth, valid, K, g_cam, FilterConfig(edge_rtol=0.04, flying_rtol=0.1))
    R = R_world_from_gravity(g_cam)
    coord, normal, color, rows, cols, ok = ref.lift(rgb, depth, valid, K, R)
    np.testing.assert_array_equal(res.rows, rows)
    np.testing.assert_array_equal(res.cols, cols)
    np.testing.assert_array_equal(res.color, color)
    np.testing.assert_array_equal(res.normal, normal)
    t = np.float32(res.world.t[2])
    np.testing.assert_array_equal(res.coord[:, :2], coord[:, :2])
    np.testing.assert_array_equal(res.coord[:, 2], coord[:, 2] + t)
    np.testing.assert_array_equal(
        res.depth_m, np.where(np.isin(np.arange(depth.size), res.pixel).reshape(depth.shape), depth, 0)
    )
    # The origin: the floor rule on the heights of the points whose normal faces up (all points
    # when too few normals exist); the median there is strided beyond 16 k points.
    up = ok & (normal[:, 2] > np.float32(np.cos(np.radians(15.0))))
    h = ref.floor_height(coord[:, 2], up if ok.sum() >= 0.2 * len(ok) else None)
    assert res.world.origin_method == "floor" and h is not None
    assert abs(res.world.t[2] + h) < (5e-4 if up.sum() > 16384 else 1e-12)
    return res


@pytest.mark.parametrize("r", [1, 2, 3])
@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("shape", SIZES)
def test_normal_depth_equals_box_filtered_disparity(shape, seed, r):
    """The sliding-window harmonic mean against cv2.boxFilter over 1/d: windows with a dropped pixel,
    the image's border rows and columns and images smaller than the window keep their own depth."""
    rng = np.random.default_rng(seed + 7 * r)
    d = rng.uniform(0.5, 4.0, shape).astype(np.float32)
    keep = rng.random(shape) < (0.97 if seed else 1.0)  # seed 0: everything kept
    got = filters.normal_depth(d, keep, r)
    np.testing.assert_allclose(got, ref.normal_depth(d, keep, r), rtol=2e-7, atol=0)
    assert np.array_equal(filters.normal_depth(d, keep, 0), d)


@pytest.mark.parametrize("pattern", ["all", "none", "random", "runs"])
@pytest.mark.parametrize("shape", SIZES + [(6, 64)])
def test_lift_points_kernel_on_any_keep_pattern(shape, pattern):
    """lift_points copies the kept pixels run by run: rows kept whole, rows with none, single pixels
    and runs that touch either end of a row all give the whole-array statement's points."""
    rng = np.random.default_rng(len(pattern) + shape[0] * 31 + shape[1])
    h, w = shape
    depth = rng.uniform(0.5, 4.0, (h, w)).astype(np.float32)
    keep = {
        "all": np.ones((h, w), bool),
        "none": np.zeros((h, w), bool),
        "random": rng.random((h, w)) < 0.5,
        "runs": np.cumsum(rng.random((h, w)) < 0.1, axis=1) % 2 == 0,
    }[pattern]
    K = np.array([[0.9 * w + 1, 0, w / 2], [0, 0.9 * w + 1, h / 2], [0, 0, 1]])
    R = R_world_from_gravity(np.array([0.1, 0.95, 0.2])).astype(np.float32)
    rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    n = int(keep.sum())
    coord, normal = np.empty((n, 3), np.float32), np.empty((n, 3), np.float32)
    color, pixel, cls = np.empty((n, 3), np.uint8), np.empty(n, np.int32), np.empty(n, np.uint8)
    xr, yr = ray_grid(K, h, w)
    cos_up = np.float32(0.5)
    up_z = np.empty(n + 1, np.float32)
    got = kernels.lift_points(depth, keep, xr, yr, R, rgb, cos_up, coord, normal, color, pixel, cls, depth, up_z)
    assert got == (n, np.count_nonzero(cls == 2))
    d = np.where(keep, depth, 0).astype(np.float32)
    X, Y, Z = d * xr[None, :], d * yr[:, None], d
    nx, ny, nz, ok = ref.normal_planes(X, Y, Z, keep)
    p = np.stack([X[keep], Y[keep], Z[keep]], 1)
    m = np.stack([nx[keep], ny[keep], nz[keep]], 1)
    rot = lambda v: np.stack([R[k, 0] * v[:, 0] + R[k, 1] * v[:, 1] + R[k, 2] * v[:, 2] for k in range(3)], 1)  # noqa: E731
    np.testing.assert_array_equal(coord, rot(p))
    np.testing.assert_array_equal(normal, rot(m))
    np.testing.assert_array_equal(color, rgb[keep])
    np.testing.assert_array_equal(pixel, np.flatnonzero(keep))
    np.testing.assert_array_equal(cls, ok[keep].astype(np.uint8) + (ok[keep] & (rot(m)[:, 2] > cos_up)))
    np.testing.assert_array_equal(up_z[: got[1]], coord[cls == 2, 2])  # the up-facing heights, in order


def test_lift_points_equal_reference_on_a_synthetic_scene():
    s = make_scene(seed=5, width=160, height=120, n_objects=3)
    depth = noisy_metric(s.depth_m, s.valid, rel_noise=0.002, blur_px=1.0, rng=1)
    res = _check_lift(s.rgb, depth, s.valid, s.K, s.g_cam)
    assert res.counts["edges"] > 0 and len(res.coord) > 0.5 * depth.size


def test_lift_points_equal_reference_on_a_real_frame(shared_data):
    f = rf.load_frame(shared_data, "metric3d_kitti_nyu_demo", "rgb_00000.jpg")
    g = f.g_cam if f.g_cam is not None else np.array([0.0, 1.0, 0.0])
    _check_lift(f.rgb, f.depth_m, f.valid, f.K, g)


def test_frame_from_heights_takes_gathered_heights_as_the_mask_s():
    """floor_z (the heights lift_points gathers) gives the frame z[up_facing] gives; both at once is refused."""
    from operators.geometry.gravity import frame_from_heights

    rng = np.random.default_rng(4)
    z = np.concatenate([rng.normal(-1.5, 0.01, 3000), rng.uniform(-1.4, 1.0, 3000)]).astype(np.float32)
    up = np.zeros(z.size, bool)
    up[:3000] = True
    up[3000::7] = True
    g, R = np.array([0.0, 1.0, 0.0]), R_world_from_gravity(np.array([0.0, 1.0, 0.0]))
    a = frame_from_heights(z, up, g, R, "input")
    b = frame_from_heights(z, None, g, R, "input", floor_z=np.ascontiguousarray(z[up]))
    assert a.origin_method == b.origin_method == "floor" and a.t[2] == b.t[2]
    with pytest.raises(GeometryError, match="give up_facing or floor_z"):
        frame_from_heights(z, up, g, R, "input", floor_z=z[up])


def test_median_is_numpy_median_bit_for_bit():
    """kernels.median (one SIMD np.partition and a max) against np.median: odd and even counts, ties,
    float32 and float64, one value; it refuses an empty array."""
    rng = np.random.default_rng(5)
    for n in (1, 2, 3, 4, 5, 100, 101, 16384, 16385):
        for x in (rng.normal(1.5, 0.01, n), np.round(rng.normal(0, 1, n), 1), rng.normal(0, 1, n).astype(np.float32)):
            assert kernels.median(x) == np.median(x), (n, x.dtype)
    with pytest.raises(ValueError):
        kernels.median(np.empty(0))
    for zeros in ([-0.0], [-0.0, -0.0], [0.0, -0.0, -0.0]):  # np.median's mean gives +0.0
        z = np.array(zeros)
        assert np.signbit(kernels.median(z)) == np.signbit(np.median(z)), zeros


def test_sort_speed_is_measured_once_and_can_be_fixed(monkeypatch):
    """The trimming's way depends on how fast NumPy sorts here (an EPYC with AVX512_ICL sorted at
    scalar speed): measured once a process, or fixed by LIFT3D_SORT."""
    kernels.sort_is_fast.cache_clear()
    try:
        assert isinstance(kernels.sort_is_fast(), bool) and kernels.sort_is_fast.cache_info().hits == 0
        kernels.sort_is_fast()
        assert kernels.sort_is_fast.cache_info().hits == 1
        for value, fast in (("simd", True), ("select", False)):
            kernels.sort_is_fast.cache_clear()
            monkeypatch.setenv("LIFT3D_SORT", value)
            assert kernels.sort_is_fast() is fast
    finally:
        kernels.sort_is_fast.cache_clear()


def test_floor_height_equals_the_full_median_rule():
    rng = np.random.default_rng(3)
    # A floor at −1.5 m (1 cm noise), a table top, walls; few points: every near point is sorted.
    z = np.concatenate([rng.normal(-1.5, 0.01, 5000), rng.normal(-0.8, 0.005, 2000), rng.uniform(-1.5, 1, 3000)])
    up = np.r_[np.ones(7000, bool), rng.random(3000) < 0.1]
    for zz in (z, z.astype(np.float32)):
        assert floor_height(zz, up) == ref.floor_height(zz, up)
        assert floor_height(zz) == ref.floor_height(zz)
    assert floor_height(z[:100]) is ref.floor_height(z[:100]) is None  # below min_points
    # 400 k floor points (1 cm noise): the strided median stays within 0.5 mm of the full one.
    big = rng.normal(-1.2, 0.01, 400_000)
    assert abs(floor_height(big) - ref.floor_height(big)) < 5e-4


CASES = [
    ("scale_invariant_depth", "mean_ratio"),
    ("scale_invariant_depth", "median_ratio"),
    ("scale_invariant_depth", "least_squares"),
    ("scale_invariant_depth", "scale_shift"),
    ("affine_invariant_depth", "scale_shift"),
    ("affine_invariant_disparity", "disparity_scale_shift"),
]


@pytest.mark.parametrize("kind,method", CASES)
def test_calibration_fits_equal_reference(kind, method):
    rng = np.random.default_rng(11)
    h, w = 60, 80
    metric = rng.uniform(1.0, 6.0, (h, w)).astype(np.float32)
    if kind == "affine_invariant_disparity":
        rel = (0.7 / metric - 0.02).astype(np.float32)
    else:
        rel = (metric / 3.0 + (0.4 if kind == "affine_invariant_depth" else 0.0)).astype(np.float32)
    rel *= rng.normal(1, 0.02, rel.shape).astype(np.float32)
    metric[0, :5] = np.nan
    rel[1, :5] = -1
    valid = rng.random((h, w)) < 0.9
    cal = calibrate(rel, kind, metric, valid, method=method)
    ok = valid & np.isfinite(rel) & np.isfinite(metric) & (metric > 0)
    ok &= (rel > 0) if kind == "scale_invariant_depth" else np.isfinite(rel)
    r, m = rel[ok].astype(np.float64), metric[ok].astype(np.float64)
    scale, shift = ref.fit(method, r, m)
    assert cal.scale == pytest.approx(scale, rel=1e-10)
    assert cal.shift == pytest.approx(shift, rel=1e-9, abs=1e-12)
    assert cal.n_fit == ok.sum()
    v = cal.scale * rel.astype(np.float64) + cal.shift
    if kind == "affine_invariant_disparity":
        with np.errstate(divide="ignore"):
            v = np.where(v > 0, 1.0 / v, 0.0)
    want = np.where(cal.valid, v, 0).astype(np.float32)
    np.testing.assert_array_equal(cal.depth_m, want)
    fit_d = cal.scale * r + cal.shift
    if kind == "affine_invariant_disparity":  # a fit pixel whose fitted disparity is ≤ 0 has depth 0
        with np.errstate(divide="ignore"):
            fit_d = np.where(fit_d > 0, 1.0 / fit_d, 0.0)
    assert cal.abs_rel == pytest.approx(np.mean(np.abs(fit_d - m) / m), rel=1e-9)


def test_label_pixels_equal_fancy_indexing():
    rng = np.random.default_rng(2)
    imap = rng.integers(-1, 6, (30, 40)).astype(np.int32)
    ignore = rng.random((30, 40)) < 0.1
    table = np.array([3, -1, 0, 7, 2, 1], np.int32)
    pixel = np.sort(rng.choice(imap.size, 500, replace=False)).astype(np.int32)
    inst, seg = ann_geo.label_pixels(imap, ignore, pixel, table)
    want = np.where(ignore.ravel()[pixel], -1, imap.ravel()[pixel])
    np.testing.assert_array_equal(inst, want)
    np.testing.assert_array_equal(seg, np.where(want >= 0, table[np.maximum(want, 0)], -1))


@pytest.mark.parametrize("painted", [True, False])
@pytest.mark.parametrize("bad", [-1, 30 * 40])
def test_label_pixels_refuses_a_pixel_index_outside_the_map(painted, bad):
    """The kernel checks each index as it reads it (no min and max passes before it); a map with no
    mask painted (boxes-only annotations) still checks them."""
    imap = np.full((30, 40), -1, np.int32)
    if painted:
        imap[5:9, 5:9] = 0
    pixel = np.array([0, 7 * 40 + 7, bad, 100], np.int32)
    with pytest.raises(GeometryError, match="fall outside the 30x40 map"):
        ann_geo.label_pixels(imap, np.zeros_like(imap, bool), pixel, np.array([2], np.int32))


def test_depth_millimetres_rounds_half_even_and_never_clips():
    d = np.array([[0.0, 0.0004, 0.0005, 0.0015, 1.2345678, 65.535, 65.5355, 70.0, np.inf, np.nan]], np.float32)
    out = np.empty(d.shape, np.uint16)
    kernels.depth_millimetres(d, out)
    with np.errstate(invalid="ignore"):
        mm = np.round(d * 1000.0)
        want = np.where(mm <= 65535, mm, 0).astype(np.uint16)
    np.testing.assert_array_equal(out, want)
    assert out[0, 5] == 65535 and out[0, 6] == 0 and out[0, 7] == 0


def test_paint_runs_equals_pycocotools_decode():
    from pycocotools import mask as mask_utils

    rng = np.random.default_rng(4)
    for h, w in [(1, 1), (1, 9), (7, 1), (13, 17), (48, 64)]:
        for _ in range(5):
            m = rng.random((h, w)) < rng.uniform(0.05, 0.95)
            rle = mask_utils.encode(np.asfortranarray(m.astype(np.uint8)))
            runs = ann_geo.rle_string_counts(rle["counts"])
            out = np.full((h, w), -1, np.int32)
            kernels.paint_runs(out, runs, np.int32(5))
            np.testing.assert_array_equal(out == 5, mask_utils.decode(rle).astype(bool))
            np.testing.assert_array_equal(out[~m], -1)
    # Runs that claim more pixels than the map has stop at its end instead of writing past it.
    out = np.zeros((3, 3), bool)
    kernels.paint_runs(out, np.array([2, 100], np.int64), True)
    assert out.sum() == 7


def _decoded_or_error(fn, counts):
    try:
        return fn(counts).tolist()
    except ValueError as e:
        return str(e)


def test_rle_runs_equal_the_numpy_decoding_of_any_string():
    """kernels.rle_runs (through ann_geo.rle_string_counts) against the whole-array NumPy decoding: the
    runs of real masks (pycocotools' strings, with the long runs of big masks), and, for random
    strings, the same runs or the same error (alphabet, a string ending inside a value, a value of
    more than 8 chars) in the same order of precedence."""
    from pycocotools import mask as mask_utils

    rng = np.random.default_rng(5)
    for h, w in [(1, 1), (13, 17), (480, 640), (3000, 4000)]:
        for _ in range(3):
            m = np.zeros((h, w), bool)
            r0, c0 = rng.integers(0, h), rng.integers(0, w)
            m[r0 : r0 + int(rng.integers(1, h + 1)), c0 : c0 + int(rng.integers(1, w + 1))] = True
            m ^= rng.random((h, w)) < 0.001
            counts = mask_utils.encode(np.asfortranarray(m.astype(np.uint8)))["counts"]
            assert ann_geo.rle_string_counts(counts).tolist() == ref.rle_string_counts(counts).tolist()
    alphabet = np.arange(48, 112, dtype=np.uint8)
    seen = set()
    for trial in range(3000):
        n = int(rng.integers(0, 40))
        raw = rng.choice(alphabet, n)
        if trial % 3 == 0:
            raw = raw & np.uint8(0x5F) | np.uint8(0x40)  # no continuation bits: one char per value
        if trial % 7 == 1 and n:
            raw[rng.integers(0, n)] = rng.choice([32, 47, 112, 200])  # outside the alphabet
        if trial % 11 == 2:
            raw = np.concatenate([raw, np.full(int(rng.integers(8, 12)), 48 + 0x20, np.uint8), [48]])  # too long
        counts = raw.tobytes()
        want = _decoded_or_error(ref.rle_string_counts, counts)
        got = _decoded_or_error(ann_geo.rle_string_counts, counts)
        assert got == want, (trial, counts)
        seen.add(want if isinstance(want, str) else "runs")
    assert len(seen) == 4  # every error and successful decodes were exercised


def test_plane_moments_equal_numpy_sums_over_the_selected_points():
    """kernels.plane_moments (gravity.polish_floor's pass) against the NumPy statement of its rule: the
    points within inlier_m of the plane whose normal (where they have one) faces it within the angle."""
    rng = np.random.default_rng(5)
    p = rng.normal(0, 1.0, (5000, 3)).astype(np.float32)
    p[:2000, 1] = rng.normal(1.3, 0.01, 2000)  # a floor 1.3 m below the camera (y down), with noise
    nrm = rng.normal(0, 1, (5000, 3)).astype(np.float32)
    nrm[:1500] = [0, -1, 0]
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    has = rng.random(5000) < 0.9
    n, d, inlier, cos_fit = np.array([0.0, -1.0, 0.0]), 1.3, 0.03, float(np.cos(np.radians(45)))
    origin = -d * n
    k, s, S = kernels.plane_moments(p, nrm, has, n, d, inlier, cos_fit, origin)
    pd = p.astype(np.float64)
    sel = has & (nrm.astype(np.float64) @ n > cos_fit) & (np.abs(pd @ n + d) < inlier)
    q = pd[sel] - origin
    assert k == int(sel.sum()) > 1000
    np.testing.assert_allclose(s, q.sum(0), rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(S, q.T @ q, rtol=1e-12, atol=1e-9)
