"""Plain NumPy/OpenCV statements of the rules the compiled kernels implement (test-only).

Each function is the straightforward whole-array version of one rule in
operators/geometry/kernels.py — as the lifting stage computed it before the kernels — so
tests/unit/test_kernels.py can check the kernels against an independent statement of the same
rule. Slow on purpose: clarity over speed.
"""

from __future__ import annotations

import cv2
import numpy as np


def finite_positive(d: np.ndarray) -> np.ndarray:
    return np.isfinite(d) & (d > 0)


def planar_edges(depth: np.ndarray, valid: np.ndarray, rtol: float) -> np.ndarray:
    """|s(i−1) + s(i+1) − 2 s(i)| > rtol · s(i), s = 1/d, along rows or columns of valid pixels."""
    v = np.asarray(valid, dtype=bool) & finite_positive(depth)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(v, 1.0 / np.asarray(depth, dtype=np.float32), 0).astype(np.float32)
    edge = np.zeros(v.shape, bool)
    c = s[:, 1:-1]
    both = v[:, :-2] & v[:, 2:] & v[:, 1:-1]
    edge[:, 1:-1] |= both & (np.abs(s[:, :-2] + s[:, 2:] - 2 * c) > rtol * c)
    c = s[1:-1, :]
    both = v[:-2, :] & v[2:, :] & v[1:-1, :]
    edge[1:-1, :] |= both & (np.abs(s[:-2, :] + s[2:, :] - 2 * c) > rtol * c)
    return edge


def flying_pixels(depth: np.ndarray, valid: np.ndarray, rtol: float, ksize: int = 5, min_valid: int | None = None):
    """valid & |d − median| > rtol · median, the median by cv2.medianBlur over the depth with invalid
    pixels filled by the cv2.dilate (largest) of the valid depths around them; only where the window
    (replicated border) holds at least min_valid valid pixels (default: 7 of 25, 3 of 9; 0: everywhere)."""
    d = np.asarray(depth, dtype=np.float32)
    v = np.asarray(valid, dtype=bool)
    filled = np.where(v, d, cv2.dilate(np.where(v, d, 0).astype(np.float32), np.ones((ksize, ksize), np.uint8)))
    med = cv2.medianBlur(filled.astype(np.float32), ksize)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = v & (np.abs(d - med) > rtol * med)
    min_valid = {3: 3, 5: 7}[ksize] if min_valid is None else min_valid
    padded = np.pad(v, ksize // 2, mode="edge").astype(np.int32)
    H, W = v.shape
    count = sum(padded[a : a + H, b : b + W] for a in range(ksize) for b in range(ksize))
    return out & (count >= min_valid)


def normal_depth(depth, keep, r):
    """Where the (2r + 1)² window around a pixel is all kept: k² / (box sum of 1/d over it) (cv2.boxFilter,
    float64); elsewhere the depth itself."""
    k = 2 * r + 1
    keep = np.asarray(keep, dtype=bool)
    d = np.asarray(depth, dtype=np.float64)
    with np.errstate(divide="ignore"):
        inv = np.where(keep, 1.0 / d, 0.0)
    box = dict(ddepth=-1, ksize=(k, k), normalize=False, borderType=cv2.BORDER_CONSTANT)
    s_inv = cv2.boxFilter(inv, **box)
    s_n = cv2.boxFilter(keep.astype(np.float64), **box)
    full = np.zeros(keep.shape, bool)
    full[r : keep.shape[0] - r, r : keep.shape[1] - r] = True  # the window inside the image
    full &= np.rint(s_n) == k * k
    with np.errstate(divide="ignore"):
        return np.where(full, (k * k / s_inv).astype(np.float32), np.asarray(depth, np.float32))


def normal_planes(X, Y, Z, valid):
    """Central-difference cross product facing the camera; (0, 0, −1) and ok False where undefined."""
    v = np.asarray(valid, dtype=bool)
    H, W = v.shape
    nx = np.zeros((H, W), np.float32)
    ny = np.zeros((H, W), np.float32)
    nz = np.full((H, W), -1.0, np.float32)
    ok = np.zeros((H, W), bool)
    if H < 3 or W < 3:
        return nx, ny, nz, ok
    c = (slice(1, -1), slice(1, -1))
    ok[c] = v[1:-1, 2:] & v[1:-1, :-2] & v[2:, 1:-1] & v[:-2, 1:-1] & v[c]
    ax, ay, az = (A[1:-1, 2:] - A[1:-1, :-2] for A in (X, Y, Z))
    bx, by, bz = (A[2:, 1:-1] - A[:-2, 1:-1] for A in (X, Y, Z))
    cx = ay * bz - az * by
    cy = az * bx - ax * bz
    cz = ax * by - ay * bx
    norm = np.sqrt(cx * cx + cy * cy + cz * cz)
    good = ok[c] & (norm > 1e-12)
    ok[c] = good
    facing = cx * X[c] + cy * Y[c] + cz * Z[c]
    with np.errstate(invalid="ignore", divide="ignore"):
        inv = np.where(facing > 0, -1.0, 1.0).astype(np.float32) / norm
        nx[c] = np.where(good, cx * inv, 0.0)
        ny[c] = np.where(good, cy * inv, 0.0)
        nz[c] = np.where(good, cz * inv, -1.0)
    return nx, ny, nz, ok


def floor_height(z, up_facing=None, bin_m=0.02, window_bins=5, min_frac=0.02, min_points=200):
    """Lowest 2 cm-binned window with enough up-facing points; the median of ALL points near its peak."""
    zz = np.asarray(z, dtype=np.float64)
    if up_facing is not None:
        zz = zz[np.asarray(up_facing, dtype=bool)]
    zz = zz[np.isfinite(zz)]
    if len(zz) < min_points:
        return None
    lo = np.floor(zz.min() / bin_m)
    idx = (np.floor(zz / bin_m) - lo).astype(np.int64)
    counts = np.bincount(idx)
    window = np.convolve(counts, np.ones(window_bins, np.int64), mode="full")[window_bins - 1 :]
    need = max(min_points, int(min_frac * len(zz)))
    hits = np.flatnonzero(window >= need)
    if len(hits) == 0:
        return None
    start = hits[0]
    peak = start + int(np.argmax(counts[start : start + window_bins]))
    centre = (lo + peak + 0.5) * bin_m
    return float(np.median(zz[np.abs(zz - centre) < 1.5 * bin_m]))


def fit(method: str, r: np.ndarray, m: np.ndarray) -> tuple[float, float]:
    """(scale, shift) of each calibration model over 1-D float64 relative r and metric m."""
    if method == "mean_ratio":
        return float(m.mean() / r.mean()), 0.0
    if method == "median_ratio":
        return float(np.median(m / r)), 0.0
    if method == "least_squares":
        return float(np.dot(r, m) / np.dot(r, r)), 0.0
    target = 1.0 / m if method == "disparity_scale_shift" else m
    scale = float(np.mean((r - r.mean()) * (target - target.mean())) / np.mean((r - r.mean()) ** 2))
    return scale, float(target.mean() - scale * r.mean())


def lift(rgb, depth_m, valid, K, R, near_m=0.05, far_m=80.0, edge_rtol=0.04, flying_rtol=0.1):
    """Filters, back-projection, grid normals, rotation by R and colour gather, whole-array:
    (coord (N, 3), normal (N, 3), color (N, 3), rows, cols, normal_ok (N,)) of the kept pixels."""
    H, W = depth_m.shape
    keep = np.asarray(valid, bool) & finite_positive(depth_m)
    with np.errstate(invalid="ignore"):
        keep &= (depth_m >= near_m) & (depth_m <= far_m)
    keep &= ~planar_edges(depth_m, keep, edge_rtol)
    keep &= ~flying_pixels(depth_m, keep, flying_rtol)
    d = np.where(keep, depth_m, 0).astype(np.float32)
    xr = ((np.arange(W) - K[0, 2]) / K[0, 0]).astype(np.float32)
    yr = ((np.arange(H) - K[1, 2]) / K[1, 1]).astype(np.float32)
    X, Y, Z = d * xr[None, :], d * yr[:, None], d
    nx, ny, nz, ok = normal_planes(X, Y, Z, keep)
    R = np.asarray(R, np.float32)
    p = np.stack([X[keep], Y[keep], Z[keep]], 1)
    n = np.stack([nx[keep], ny[keep], nz[keep]], 1)
    coord = np.stack([R[k, 0] * p[:, 0] + R[k, 1] * p[:, 1] + R[k, 2] * p[:, 2] for k in range(3)], 1)
    normal = np.stack([R[k, 0] * n[:, 0] + R[k, 1] * n[:, 1] + R[k, 2] * n[:, 2] for k in range(3)], 1)
    rows, cols = np.nonzero(keep)
    return coord, normal, rgb[keep], rows, cols, ok[keep]


def rle_string_counts(counts: str | bytes) -> np.ndarray:
    """COCO's compressed RLE string decoded in whole-array NumPy steps (kernels.rle_runs' rule);
    ValueError with rle_runs' messages, checked in the same order."""
    raw = counts.encode("ascii") if isinstance(counts, str) else bytes(counts)
    v = np.frombuffer(raw, dtype=np.uint8).astype(np.int64) - 48
    if v.size == 0:
        return np.zeros(0, dtype=np.int64)
    if np.any((v < 0) | (v > 63)):
        raise ValueError("RLE string has characters outside the COCO alphabet")
    more = (v & 0x20) != 0
    if more[-1]:
        raise ValueError("RLE string ends inside a run length")
    ends = np.flatnonzero(~more)
    starts = np.concatenate([[0], ends[:-1] + 1])
    n_chars = ends - starts + 1
    if n_chars.max() > 8:
        raise ValueError("RLE string has an implausibly long run length")
    pos = np.arange(v.size) - np.repeat(starts, n_chars)
    x = np.add.reduceat((v & 0x1F) << (5 * pos), starts)
    negative = (v[ends] & 0x10) != 0
    x = np.where(negative, x - (np.int64(1) << (5 * n_chars)), x)
    out = x.copy()
    out[1::2] = np.cumsum(x[1::2])  # cnts[m] = x[m] + cnts[m - 2] for m > 2
    if x.size > 2:
        out[2::2] = np.cumsum(x[2::2])
    return out
