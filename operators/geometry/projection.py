"""Back-projection and projection between pixels and the OpenCV camera frame.

OpenCV conventions throughout: pixel (row i, col j) has its centre at (u, v) = (j, i); the camera
frame has x right, y down, z forward, in metres; depth is the planar z coordinate.
"""

from __future__ import annotations

import numpy as np

from operators.geometry.camera import K_as_3x3
from operators.geometry.errors import GeometryError


def _check_K(K: np.ndarray) -> np.ndarray:
    return K_as_3x3(K)


def ray_grid(K: np.ndarray, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Normalised ray coordinates of every pixel.

    Returns (x, y): (W,) and (H,) float32 with x[j] = (j − cx)/fx and y[i] = (i − cy)/fy, so the
    ray of pixel (i, j) is (x[j], y[i], 1) in the OpenCV camera frame. Assumes zero skew.
    """
    K = _check_K(K)
    x = ((np.arange(width, dtype=np.float64) - K[0, 2]) / K[0, 0]).astype(np.float32)
    y = ((np.arange(height, dtype=np.float64) - K[1, 2]) / K[1, 1]).astype(np.float32)
    return x, y


def backproject_map(depth_m: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Back-project a whole depth map.

    depth_m: (H, W) planar depth in metres. K: (3, 3) intrinsics in pixels of this map.
    Returns (H, W, 3) float32 points in the OpenCV camera frame: P = d · K⁻¹ [u v 1]ᵀ.
    Non-finite depths give non-finite points; callers mask them.
    """
    depth = np.asarray(depth_m, dtype=np.float32)
    if depth.ndim != 2:
        raise GeometryError(f"depth must be (H, W), got shape {depth.shape}")
    x, y = ray_grid(K, *depth.shape)
    out = np.empty(depth.shape + (3,), dtype=np.float32)
    np.multiply(depth, x[None, :], out=out[..., 0])
    np.multiply(depth, y[:, None], out=out[..., 1])
    out[..., 2] = depth
    return out


def backproject(
    depth_m: np.ndarray, K: np.ndarray, mask: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Back-project the selected pixels of a depth map.

    depth_m: (H, W) planar depth in metres; K: (3, 3) in pixels of this map; mask: (H, W) bool of
    pixels to keep (default: all finite, positive depths).
    Returns (points (N, 3) float32 in the OpenCV camera frame, rows (N,) int32, cols (N,) int32),
    in row-major pixel order, so colours and labels follow with `image[rows, cols]`.
    """
    depth = np.asarray(depth_m, dtype=np.float32)
    if depth.ndim != 2:
        raise GeometryError(f"depth must be (H, W), got shape {depth.shape}")
    if mask is None:
        mask = np.isfinite(depth) & (depth > 0)
    elif mask.shape != depth.shape:
        raise GeometryError(f"mask shape {mask.shape} does not match depth shape {depth.shape}")
    x, y = ray_grid(K, *depth.shape)
    flat = np.flatnonzero(mask)
    rows, cols = np.divmod(flat, depth.shape[1])
    d = depth.ravel()[flat]
    points = np.empty((flat.size, 3), dtype=np.float32)
    np.multiply(d, x[cols], out=points[:, 0])
    np.multiply(d, y[rows], out=points[:, 1])
    points[:, 2] = d
    return points, rows.astype(np.int32), cols.astype(np.int32)


def project(points_cam: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project camera-frame points to pixels.

    points_cam: (N, 3) in the OpenCV camera frame (metres). Returns (uv (N, 2) float64 with
    u = column and v = row in the OpenCV pixel convention, z (N,) depth). Points with z ≤ 0 get
    non-finite uv.
    """
    K = _check_K(K)
    p = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.where(z > 0, 1.0 / z, np.nan)
    uv = np.stack([K[0, 0] * p[:, 0] * inv + K[0, 1] * p[:, 1] * inv + K[0, 2], K[1, 1] * p[:, 1] * inv + K[1, 2]], 1)
    return uv, z


def transform(points: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Apply P' = R · P + t to (N, 3) points; returns float32 (N, 3)."""
    R = np.asarray(R, dtype=np.float32)
    t = np.asarray(t, dtype=np.float32).reshape(1, 3)
    out = np.asarray(points, dtype=np.float32) @ R.T
    out += t
    return out
