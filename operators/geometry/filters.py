"""Invalid-point filters and normals, computed on the depth grid.

Grid operations (3×3 neighbourhoods) cost a few passes over the image, so they keep up with GPU
stages at tens of images per second; KD-tree work is kept to small, downsampled clouds.
All masks are (H, W) bool with True = keep; all depths are planar metres.
"""

from __future__ import annotations

import cv2
import numpy as np

from operators.geometry import kernels
from operators.geometry.errors import GeometryError

_K3 = np.ones((3, 3), np.uint8)


def finite_positive(depth: np.ndarray) -> np.ndarray:
    """(H, W) bool: finite and > 0."""
    d = np.asarray(depth)
    return np.isfinite(d) & (d > 0)


def range_mask(depth_m: np.ndarray, near_m: float = 0.05, far_m: float = 100.0) -> np.ndarray:
    """(H, W) bool: near_m ≤ depth ≤ far_m (non-finite depths fail)."""
    d = np.asarray(depth_m)
    with np.errstate(invalid="ignore"):
        return (d >= near_m) & (d <= far_m)


def depth_edges(depth: np.ndarray, valid: np.ndarray, rtol: float = 0.04, method: str = "planar") -> np.ndarray:
    """(H, W) bool: True on depth discontinuities. Works on metric or relative DEPTH (not disparity).

    method "planar" (default): a pixel is an edge when the disparity 1/d of its row or column
    neighbours departs from a straight line by more than rtol · (1/d): |s(i−1) + s(i+1) − 2 s(i)| >
    rtol · s(i) with s = 1/d. Disparity is affine in (u, v) on any plane, so a plane is never an
    edge at any viewing angle or resolution, while a depth step of about rtol is.
    method "ratio": MoGe's CLI rule (`depth_map_edge`): (max − min) / d > rtol over the valid 3×3
    neighbours. It also removes planes seen at grazing angles (a floor within ~2/(f·rtol) rad of
    the horizon, 26° at f = 110 px), which is why it is not the default.
    Invalid neighbours are ignored by both.
    """
    if method == "planar":
        return _planar_edges(depth, valid, rtol)
    if method != "ratio":
        raise GeometryError(f"edge method must be 'planar' or 'ratio', got {method!r}")
    d = np.asarray(depth, dtype=np.float32)
    v = np.asarray(valid, dtype=bool)
    hi = cv2.dilate(np.where(v, d, 0.0).astype(np.float32), _K3)
    lo = cv2.erode(np.where(v, d, np.float32(np.finfo(np.float32).max)).astype(np.float32), _K3)
    with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
        return v & ((hi - lo) > rtol * d)


def _planar_edges(depth: np.ndarray, valid: np.ndarray, rtol: float) -> np.ndarray:
    out = np.empty(np.shape(depth), bool)
    kernels.planar_edges(_f32(depth), _mask(valid, out.shape), float(rtol), out)
    return out


def _f32(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float32)


def _mask(m: np.ndarray, shape: tuple) -> np.ndarray:
    m = np.ascontiguousarray(m, dtype=bool)
    if m.shape != shape:
        raise GeometryError(f"mask {m.shape} and map {shape} must be the same (H, W)")
    return m


FLYING_MIN_VALID = {3: 3, 5: 7}
"""flying_pixels judges a pixel only when its ksize×ksize window holds at least this many valid depths."""


def flying_pixels(depth_m: np.ndarray, valid: np.ndarray, rtol: float = 0.1, ksize: int = 5) -> np.ndarray:
    """(H, W) bool: True on isolated pixels whose depth differs from the local median by > rtol.

    A grid stand-in for statistical outlier removal. The median is OpenCV's `medianBlur` (ksize
    3 or 5, replicated border) of the depth with every invalid pixel filled by the largest valid
    depth of its ksize×ksize neighbourhood (0 when there is none), so holes do not pull the median
    down; computed without sorting (kernels.flying_pixels). A pixel whose window holds fewer than
    FLYING_MIN_VALID valid depths (counted with the median's replicated border) is not judged: there
    the median is the fill's, the far side's largest depth, and sparse depth (LiDAR) lost its near
    points to it (QA: on KITTI 000008 6 % of the LiDAR pixels, every one nearer than that median, 9.5 %
    inside the cars' boxes; with the rule 25 of them). Dense sensor depth keeps its judgement: on
    the Kinect frames of ../shared/data 0–11 flagged pixels a frame are left unjudged (TUM, NYU, SUN).
    """
    if ksize not in (3, 5):
        raise GeometryError(f"ksize must be 3 or 5 (OpenCV's float median), got {ksize}")
    out = np.empty(np.shape(depth_m), bool)
    v = _mask(valid, out.shape)
    if kernels.flying_pixels(_f32(depth_m), v, float(rtol), ksize, out):
        kernels.unjudge_sparse(out, v, np.flatnonzero(out), ksize, FLYING_MIN_VALID[ksize])
    return out


def normal_depth(depth_m: np.ndarray, keep: np.ndarray, radius: int) -> np.ndarray:
    """The depth grid normals are taken on, (H, W) float32: at each pixel whose whole
    (2·radius + 1)² window is kept, the harmonic mean of the window's depths; elsewhere its own.

    Sensor depth quantised to millimetres (and its noise) makes 1-pixel central differences
    meaningless: over the real RGB-D frames of ../shared/data the grid normals of the dominant
    planes (floor, walls) are a median 16–44° off the plane's (TUM, NYU, SUN RGB-D), 5–13° with a
    radius of 3 (docs/benchmarks.md, "Fourteenth session"). Disparity (1/depth) is affine in the
    pixel coordinates on any plane, so its mean over a window on one plane is the plane's: exact
    planes keep exact normals. A window that reaches a dropped pixel (an edge, a hole) could span
    two surfaces, so such pixels keep their own depth. radius 0: the depth as it is.
    """
    d = _f32(depth_m)
    if radius <= 0:
        return d
    out = np.empty_like(d)
    kernels.normal_depth(d, _mask(keep, d.shape), int(radius), out)
    return out


def normal_planes(
    X: np.ndarray, Y: np.ndarray, Z: np.ndarray, valid: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per-pixel unit normals from the camera-frame coordinate planes X, Y, Z (each (H, W)).

    The rule of `normals_from_points` (the cross product of the horizontal and vertical central
    differences, facing the camera) on three (H, W) planes. Returns (nx, ny, nz, ok), each (H, W);
    where ok is False the normal is (0, 0, −1). The lifting stage computes the same normals from
    the depth and the rays inside `kernels.lift_points`.
    """
    X, Y, Z = _f32(X), _f32(Y), _f32(Z)
    v = _mask(valid, X.shape)
    nx, ny, nz = (np.empty(X.shape, np.float32) for _ in range(3))
    ok = np.empty(X.shape, bool)
    kernels.normal_planes(X, Y, Z, v, nx, ny, nz, ok)
    return nx, ny, nz, ok


def normals_from_points(points: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel unit normals from an (H, W, 3) camera-frame point map.

    The cross product of the horizontal and vertical central differences, oriented towards the
    camera (n · P < 0). Returns (normals (H, W, 3) float32, ok (H, W) bool) — ok is False where a
    neighbour needed for the differences is invalid or the cross product vanishes (those pixels
    get the normal (0, 0, −1), facing the camera, so a kept point never carries NaN).
    """
    p = np.asarray(points, dtype=np.float32)
    nx, ny, nz, ok = normal_planes(p[..., 0], p[..., 1], p[..., 2], valid)
    return np.stack([nx, ny, nz], -1), ok


def voxel_downsample_indices(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """Indices (sorted) of one point per occupied voxel of edge `voxel_m` (the first in input order)."""
    if voxel_m <= 0:
        raise GeometryError(f"voxel size must be positive, got {voxel_m}")
    p = np.asarray(points, dtype=np.float32)
    if len(p) == 0:
        return np.zeros(0, np.int64)
    q = np.floor((p - p.min(0)) / voxel_m).astype(np.int64)
    dims = q.max(0) + 1
    keys = (q[:, 0] * dims[1] + q[:, 1]) * dims[2] + q[:, 2]
    _, first = np.unique(keys, return_index=True)
    return np.sort(first)


def statistical_outliers(points: np.ndarray, k: int = 16, std_ratio: float = 2.5) -> np.ndarray:
    """(N,) bool: True for points whose mean distance to their k neighbours exceeds mean + std_ratio·std.

    The rule of open3d's `remove_statistical_outlier`, with a SciPy KD-tree; meant for small clouds
    (one object, or a voxel-downsampled scene): it is O(N log N) with a large constant.
    """
    from scipy.spatial import cKDTree

    p = np.asarray(points, dtype=np.float64)
    if len(p) <= k:
        return np.zeros(len(p), bool)
    dist, _ = cKDTree(p).query(p, k=k + 1)
    mean_d = dist[:, 1:].mean(1)
    return mean_d > mean_d.mean() + std_ratio * mean_d.std()
