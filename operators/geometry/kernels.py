"""Compiled per-pixel passes of the lifting stage (numba).

The lifting stage touches every pixel of every image, so its per-pixel work is written as a few
fused loops here instead of ~30 whole-image NumPy passes (`make bench`, docs/benchmarks.md: the
stage without annotations went from 130–166 to 21–26 ms per megapixel per core on a quiet
machine). The 3D-box kernels live in boxes.py beside their rule. Each function is one rule stated
once; the modules that own the rules (filters, gravity, fusion, annotations, lift) call these and
document them.
`tests/unit/test_kernels.py` checks every kernel against a plain NumPy/OpenCV statement of the
same rule (tests/reference_numpy.py), bit for bit where the arithmetic allows.

Conventions: (H, W) C-contiguous arrays, float32 depths in metres (0 or non-finite = none),
bool masks with True = keep. Loops are written row by row with branch-free inner loops so LLVM
vectorises them; float32 arithmetic is kept float32 (no fastmath: results equal NumPy's, except
the reassociated sums below). Compiled code is cached on disk next to this file (or in numba's
user-wide cache where that is not writable), so only the first process on a machine pays the
compile (~10 s here, 30–40 s with the 3D boxes' kernels; `lift3d doctor` compiles them all ahead).
"""

from __future__ import annotations

import functools
import os
import time

import numpy as np
from numba import njit

# NumPy sorts and selects with SIMD (x86-simd-sort on AVX2 / AVX-512, Highway's vqsort on Arm); numba's
# np.sort, np.median and np.partition are scalar code, 5-10x slower on this project's Xeon (AVX-512):
# 16 k float64, numba's median 132 µs against np.partition's 26; 21 k uint64 keys, numba's sort 1 390
# µs against NumPy's 130. Kernels that need a sort or a median hand their values back to Python for it.
_JIT = {"cache": True, "nogil": True, "error_model": "numpy"}
# Sums may be reassociated (vectorised): they then differ from a sequential or NumPy's pairwise
# sum in the last bits, as those two differ from each other.
_JIT_SUMS = {**_JIT, "fastmath": {"reassoc"}}


SORT_NS_FAST = 8.0
"""NumPy sorts this fast or faster per value (16 k random float32) where its SIMD kernels run: ~3 ns on
this project's Xeon (AVX-512); its AMD EPYC (Zen 4) ran them at a scalar sort's 18-22 ns although
NumPy found AVX512_ICL there, so a CPU-feature check cannot tell."""


@functools.cache
def sort_is_fast() -> bool:
    """Whether NumPy's sort runs at SIMD speed in this process: measured once (the best of three
    sorts of 16 k values, under a millisecond) and kept. Decides speed only: both ways that use it
    (boxes._trim) give the same result bit for bit. LIFT3D_SORT=simd or =select fixes the answer."""
    forced = os.environ.get("LIFT3D_SORT", "").strip().lower()
    if forced in ("simd", "select"):
        return forced == "simd"
    x = np.random.default_rng(0).random(16384, dtype=np.float32)
    best = np.inf
    for _ in range(3):
        t = time.perf_counter()
        np.sort(x)
        best = min(best, time.perf_counter() - t)
    return best / x.size * 1e9 <= SORT_NS_FAST


def median(values: np.ndarray) -> float:
    """np.median(values) bit for bit, for a 1-D float array with no NaN: the middle order statistic,
    or the two middle ones' mean (a + b) / 2 as np.median computes it. One single-rank np.partition
    (SIMD; np.median's two ranks take NumPy's scalar path, ~5x slower) and a max below it."""
    n = values.shape[0]
    if n == 0:
        raise ValueError("median of no values")
    half = n // 2
    part = np.partition(values, half)
    if n % 2:
        return float(part[half]) + 0.0  # + 0.0: np.median's mean turns −0.0 into 0.0
    return float((part[:half].max() + part[half]) / 2) + 0.0


@njit(**_JIT)
def keep_mask(depth, valid, near_m, far_m, keep):
    """keep ← valid & finite & depth > 0 & near ≤ depth ≤ far. Returns (n_invalid, n_out_of_range)."""
    H, W = depth.shape
    n_invalid = 0
    n_range = 0
    for i in range(H):
        di, vi, ki = depth[i], valid[i], keep[i]
        for j in range(W):
            d = di[j]
            ok = vi[j] & (d > 0) & (d < np.inf)
            inside = (d >= near_m) & (d <= far_m)
            n_invalid += not ok
            n_range += ok & (not inside)
            ki[j] = ok & inside
    return n_invalid, n_range


@njit(**_JIT)
def planar_edges(depth, valid, rtol, out):
    """out ← the planar depth-edge rule of `filters.depth_edges` on valid pixels. Returns the count.

    s = 1/depth on valid pixels with a finite positive depth (0 elsewhere); a pixel is an edge when
    the three values of its row, or of its column, are defined and |s₋ + s₊ − 2s| > rtol · s.
    """
    H, W = depth.shape
    s = np.empty((H, W), np.float32)
    zero, one, two = np.float32(0), np.float32(1), np.float32(2)
    r = np.float32(rtol)
    for i in range(H):
        di, vi, si = depth[i], valid[i], s[i]
        for j in range(W):
            d = di[j]
            si[j] = one / d if vi[j] & (d > 0) & (d < np.inf) else zero
    n = 0
    for i in range(H):
        si, oi = s[i], out[i]
        for j in range(W):
            oi[j] = False
        for j in range(1, W - 1):
            a, c, b = si[j - 1], si[j], si[j + 1]
            oi[j] = (a > zero) & (b > zero) & (c > zero) & (abs(a + b - two * c) > r * c)
        if 0 < i < H - 1:
            su, sd = s[i - 1], s[i + 1]
            for j in range(W):
                a, c, b = su[j], si[j], sd[j]
                oi[j] |= (a > zero) & (b > zero) & (c > zero) & (abs(a + b - two * c) > r * c)
        for j in range(W):
            n += oi[j]
    return n


@njit(**_JIT, inline="always")
def _max_into(dst, src, off, n):
    for j in range(n):
        x = src[j + off]
        dst[j] = x if x > dst[j] else dst[j]


@njit(**_JIT, inline="always")
def _min_into(dst, src, off, n):
    for j in range(n):
        x = src[j + off]
        dst[j] = x if x < dst[j] else dst[j]


@njit(**_JIT)
def flying_pixels(depth, valid, rtol, ksize, out):
    """out ← valid & |d − med| > rtol · med, med the ksize×ksize median. Returns the count.

    The rule of `filters.flying_pixels`, equal to OpenCV's `medianBlur` (replicated border) over
    the depth with invalid pixels filled by the largest valid depth of their ksize×ksize
    neighbourhood (0 when there is none). No median is sorted: with m = (k² + 1)/2 the median
    rank, d is flying iff at least m window values x are "low" (d − x > rtol·x) or m are "high"
    (x − d > rtol·x); each test is monotone in x, so this is exactly the median test. Pixels whose
    window minimum is not low and maximum not high (almost all of them) are decided by a
    separable min/max without counting.
    """
    H, W = depth.shape
    p = ksize // 2
    rank = (ksize * ksize + 1) // 2
    zero = np.float32(0)
    r = np.float32(rtol)
    # The filled map f, replicate-padded by p (medianBlur's border), built row by row: the
    # dilation is a vertical then a horizontal running maximum of the valid depths (0 elsewhere;
    # 0 never beats a valid depth, and the zero padding makes the dilation ignore the border).
    f = np.empty((H + 2 * p, W + 2 * p), np.float32)
    col = np.zeros(W + 2 * p, np.float32)
    dil = np.empty(W, np.float32)
    # Only invalid pixels need the dilation: a row with a few of them (at most W/16) fills each
    # from its own window, the same maximum. With the branch-free count below, the kernel went
    # 1.4 → 0.85 ms on the bench's scene (most rows whole or short of a few edge pixels) and
    # 2.5 → 2.0 ms on a real Kinect frame with 25 % holes (alternating calls).
    sparse = max(W // 16, 1)
    for i in range(H):
        di, vi, fi = depth[i], valid[i], f[i + p]
        n_bad = 0
        for j in range(W):
            n_bad += not vi[j]
        if n_bad <= sparse:
            fr = fi[p : p + W]
            for j in range(W):
                fr[j] = di[j]
            a0, a1 = max(i - p, 0), min(i + p + 1, H)
            for j in range(W if n_bad else 0):  # whole rows: nothing to fill
                if vi[j]:
                    continue
                m = zero
                for a in range(a0, a1):
                    da, va = depth[a], valid[a]
                    for b in range(max(j - p, 0), min(j + p + 1, W)):
                        x = da[b] if va[b] else zero
                        m = x if x > m else m
                fr[j] = m
        else:
            cm = col[p : p + W]
            cm[:] = zero
            for a in range(max(i - p, 0), min(i + p + 1, H)):
                da, va = depth[a], valid[a]
                for j in range(W):
                    x = da[j] if va[j] else zero
                    cm[j] = x if x > cm[j] else cm[j]
            dil[:] = col[:W]
            for b in range(1, ksize):
                _max_into(dil, col, b, W)
            for j in range(W):
                fi[j + p] = di[j] if vi[j] else dil[j]
        for b in range(p):
            fi[b] = fi[p]
            fi[W + p + b] = fi[W + p - 1]
    for b in range(p):
        f[b] = f[p]
        f[H + p + b] = f[H + p - 1]
    vlo = np.empty(W + 2 * p, np.float32)
    vhi = np.empty(W + 2 * p, np.float32)
    lo = np.empty(W, np.float32)
    hi = np.empty(W, np.float32)
    maybe = np.empty(W, np.bool_)
    n = 0
    for i in range(H):
        di, vi, oi = depth[i], valid[i], out[i]
        if ksize == 5:  # one pass down the window's rows, one across: the minima and maxima stay in registers
            f0, f1, f2, f3, f4 = f[i], f[i + 1], f[i + 2], f[i + 3], f[i + 4]
            for j in range(W + 2 * p):
                a0, a1, a2, a3, a4 = f0[j], f1[j], f2[j], f3[j], f4[j]
                vlo[j] = min(min(min(a0, a1), min(a2, a3)), a4)
                vhi[j] = max(max(max(a0, a1), max(a2, a3)), a4)
            for j in range(W):
                lo[j] = min(min(min(vlo[j], vlo[j + 1]), min(vlo[j + 2], vlo[j + 3])), vlo[j + 4])
                hi[j] = max(max(max(vhi[j], vhi[j + 1]), max(vhi[j + 2], vhi[j + 3])), vhi[j + 4])
        else:
            vlo[:] = f[i]
            vhi[:] = f[i]
            for a in range(1, ksize):
                _min_into(vlo, f[i + a], 0, W + 2 * p)
                _max_into(vhi, f[i + a], 0, W + 2 * p)
            lo[:] = vlo[:W]
            hi[:] = vhi[:W]
            for b in range(1, ksize):
                _min_into(lo, vlo, b, W)
                _max_into(hi, vhi, b, W)
        for j in range(W):
            d = di[j]
            maybe[j] = vi[j] & (((d - lo[j]) > r * lo[j]) | ((hi[j] - d) > r * hi[j]))
            oi[j] = False
        for j in range(W):
            if maybe[j]:
                d = di[j]
                n_low = 0
                n_high = 0
                for a in range(ksize):
                    fa = f[i + a]
                    for b in range(ksize):
                        x = fa[j + b]
                        le = x <= d  # branch-free: which side a value falls is unpredictable at an edge
                        n_low += le & ((d - x) > r * x)
                        n_high += (not le) & ((x - d) > r * x)
                bad = (n_low >= rank) | (n_high >= rank)
                oi[j] = bad
                n += bad
    return n


@njit(**_JIT)
def unjudge_sparse(out, valid, flagged, ksize, min_valid):
    """out.flat[p] ← False for the flagged pixels p (flat indices) whose ksize×ksize window (replicated
    border, as the median's) holds fewer than min_valid valid pixels. Returns how many: a window
    count per flagged pixel (hundreds a frame), not a box filter over the image."""
    H, W = out.shape
    r = ksize // 2
    n = 0
    for p in flagged:
        i, j = p // W, p % W
        c = 0
        for a in range(-r, r + 1):
            ii = min(max(i + a, 0), H - 1)
            for b in range(-r, r + 1):
                c += valid[ii, min(max(j + b, 0), W - 1)]
        if c < min_valid:
            out[i, j] = False
            n += 1
    return n


@njit(**_JIT, inline="always")
def _normal(ax, ay, az, bx, by, bz, px, py, pz, ok):
    """Unit normal (nx, ny, nz, ok) from the u- and v-differences a, b at point p (camera frame).

    n = a × b, flipped to face the camera (n · p < 0); (0, 0, −1) where ok is False or a × b
    vanishes. The one statement of the grid-normal convention (filters.normal_planes).
    """
    cx = ay * bz - az * by
    cy = az * bx - ax * bz
    cz = ax * by - ay * bx
    norm = np.sqrt(cx * cx + cy * cy + cz * cz)
    ok = ok & (norm > np.float32(1e-12))
    inv = (np.float32(-1) if cx * px + cy * py + cz * pz > 0 else np.float32(1)) / norm
    zero = np.float32(0)
    return (cx * inv if ok else zero), (cy * inv if ok else zero), (cz * inv if ok else np.float32(-1)), ok


@njit(**_JIT)
def normal_planes(X, Y, Z, valid, nx, ny, nz, ok):
    """Grid normals of camera-frame coordinate planes X, Y, Z (H, W) into nx, ny, nz, ok.

    Central differences: a = P(i, j+1) − P(i, j−1), b = P(i+1, j) − P(i−1, j); ok needs the pixel
    and its four neighbours valid (so never on the border).
    """
    H, W = X.shape
    for i in range(H):
        for j in range(W):
            nx[i, j] = 0
            ny[i, j] = 0
            nz[i, j] = -1
            ok[i, j] = False
    for i in range(1, H - 1):
        for j in range(1, W - 1):
            v = valid[i, j] & valid[i, j - 1] & valid[i, j + 1] & valid[i - 1, j] & valid[i + 1, j]
            nx[i, j], ny[i, j], nz[i, j], ok[i, j] = _normal(
                X[i, j + 1] - X[i, j - 1],
                Y[i, j + 1] - Y[i, j - 1],
                Z[i, j + 1] - Z[i, j - 1],
                X[i + 1, j] - X[i - 1, j],
                Y[i + 1, j] - Y[i - 1, j],
                Z[i + 1, j] - Z[i - 1, j],
                X[i, j],
                Y[i, j],
                Z[i, j],
                v,
            )


@njit(**_JIT, inline="always")
def _add_row(col_inv, col_n, d, kept, sign):
    """col_inv += sign · 1/d and col_n += sign over the kept pixels of one depth row (normal_depth's window)."""
    for j in range(d.shape[0]):
        if kept[j]:
            col_inv[j] += sign / np.float64(d[j])
            col_n[j] += sign


@njit(**_JIT)
def normal_depth(depth, keep, r, out):
    """out ← the depth grid normals are taken on (filters.normal_depth): at a pixel whose whole
    (2r + 1)² window is kept, the harmonic mean of the window's depths (the mean of their disparity,
    which is affine in (u, v) on any plane, so planes stay exact); elsewhere its own depth. Returns
    how many pixels were averaged.

    Box sums by a sliding window: per row the column sums of the window's rows (float64 disparity,
    int counts), then a sliding sum along the row."""
    H, W = depth.shape
    k = 2 * r + 1
    full = k * k
    col_inv = np.zeros(W, np.float64)
    col_n = np.zeros(W, np.int64)
    for q in range(min(r, H)):  # the window of row 0 holds rows 0 … r; row r enters below
        _add_row(col_inv, col_n, depth[q], keep[q], 1)
    n_avg = 0
    for i in range(H):
        oi, di = out[i], depth[i]
        for j in range(W):
            oi[j] = di[j]
        if i + r < H:  # the row entering the window
            _add_row(col_inv, col_n, depth[i + r], keep[i + r], 1)
        if i - r - 1 >= 0:  # the row leaving it
            _add_row(col_inv, col_n, depth[i - r - 1], keep[i - r - 1], -1)
        if i < r or i >= H - r:
            continue
        s_inv = 0.0
        s_n = 0
        for j in range(k - 1):
            s_inv += col_inv[j]
            s_n += col_n[j]
        for j in range(r, W - r):
            s_inv += col_inv[j + r]
            s_n += col_n[j + r]
            if s_n == full and s_inv > 0:
                oi[j] = np.float32(full / s_inv)
                n_avg += 1
            s_inv -= col_inv[j - r]
            s_n -= col_n[j - r]
    return n_avg


@njit(**_JIT)
def lift_points(depth, keep, xr, yr, R, rgb, cos_up, coord, normal, color, pixel, normal_class, ndepth, up_z):
    """Back-project, rotate and gather the kept pixels, in row-major order. Returns (count, count up).

    depth (H, W) float32 metres; keep (H, W) bool; xr (W,), yr (H,) float32 normalised rays
    (projection.ray_grid); R (3, 3) float32, P_world = R · P_cam; rgb (H, W, 3) uint8; ndepth
    (H, W) float32: the depth the normals are taken on (depth itself, or normal_depth's).
    Writes, for the k-th kept pixel: coord[k] = R · d·(xr, yr, 1), normal[k] = R · grid normal
    (the `normal_planes` rule on the kept pixels of ndepth), color[k], pixel[k] = i·W + j, and
    normal_class[k] = 0 (no normal), 1 (a normal), 2 (a normal with world z > cos_up: facing
    up). up_z[:count up] ← the world z of the points of class 2, in the same order: the heights the
    floor is searched among (`gravity.floor_height`), gathered here while the row is in cache
    instead of a strided pass over coord afterwards. Outputs must be C-contiguous and hold
    count(keep) rows, up_z one more (each pixel's z is stored, the next one overwrites it unless
    it faces up).
    """
    H, W = depth.shape
    r00, r01, r02 = R[0, 0], R[0, 1], R[0, 2]
    r10, r11, r12 = R[1, 0], R[1, 1], R[1, 2]
    r20, r21, r22 = R[2, 0], R[2, 1], R[2, 2]
    rows = np.empty((7, W), np.float32)
    class_row = np.zeros(W, np.uint8)
    no_depth = np.zeros(W, np.float32)
    no_keep = np.zeros(W, np.bool_)
    coord_flat, normal_flat, color_flat = coord.reshape(-1), normal.reshape(-1), color.reshape(-1)
    k = 0
    u = 0
    for i in range(H):
        di, ki, ni = depth[i], keep[i], ndepth[i]
        inner = 0 < i < H - 1
        du, dd = (ndepth[i - 1], ndepth[i + 1]) if inner else (no_depth, no_depth)
        ku, kd = (keep[i - 1], keep[i + 1]) if inner else (no_keep, no_keep)
        y = yr[i]
        yu, yd = (yr[i - 1], yr[i + 1]) if inner else (y, y)
        wx, wy, wz, mx, my, mz = rows[0], rows[1], rows[2], rows[3], rows[4], rows[5]
        for j in range(W):
            d = di[j]
            px, py = d * xr[j], d * y
            wx[j] = r00 * px + r01 * py + r02 * d
            wy[j] = r10 * px + r11 * py + r12 * d
            wz[j] = r20 * px + r21 * py + r22 * d
            mx[j], my[j], mz[j] = -r02, -r12, -r22  # R · (0, 0, −1): no normal
            class_row[j] = 0
        for j in range(1, W - 1):
            d, dl, dr = ni[j], ni[j - 1], ni[j + 1]
            ok = ki[j] & ki[j - 1] & ki[j + 1] & ku[j] & kd[j]
            nx, ny, nz, ok = _normal(
                dr * xr[j + 1] - dl * xr[j - 1],
                dr * y - dl * y,
                dr - dl,
                dd[j] * xr[j] - du[j] * xr[j],
                dd[j] * yd - du[j] * yu,
                dd[j] - du[j],
                d * xr[j],
                d * y,
                d,
                ok,
            )
            mx[j] = r00 * nx + r01 * ny + r02 * nz
            my[j] = r10 * nx + r11 * ny + r12 * nz
            mz[j] = r20 * nx + r21 * ny + r22 * nz
            class_row[j] = np.uint8(ok) + np.uint8(ok & (mz[j] > cos_up))
        for j in range(1, W - 1):  # class 2 implies kept (ok needs keep): no test of ki here
            up_z[u] = wz[j]
            u += class_row[j] == 2
        # The kept pixels, run by run (the bench's scene has ~2.4 runs a row, of ~260 pixels), copied
        # by loops over views that start at 0: those vectorise, where one `if keep` loop over the row
        # stored value by value (this kernel 2.6 → 2.0 ms on that scene, alternating calls).
        ci = rgb[i].reshape(-1)
        base = i * W
        n_row = 0
        for j in range(W):
            n_row += ki[j]
        j = 0
        while j < W:
            if not ki[j]:
                j += 1
                continue
            e = W if n_row == W else j + 1
            while e < W and ki[e]:
                e += 1
            n = e - j
            _interleave3(coord_flat[3 * k : 3 * (k + n)], wx[j:e], wy[j:e], wz[j:e])
            _interleave3(normal_flat[3 * k : 3 * (k + n)], mx[j:e], my[j:e], mz[j:e])
            _copy_into(color_flat[3 * k : 3 * (k + n)], ci[3 * j : 3 * e])
            _copy_into(normal_class[k : k + n], class_row[j:e])
            px = pixel[k : k + n]
            for q in range(n):
                px[q] = base + j + q
            k += n
            j = e
    return k, u


@njit(**_JIT, inline="always")
def _interleave3(out, x, y, z):
    """out[3q], out[3q + 1], out[3q + 2] ← x[q], y[q], z[q]."""
    for q in range(x.shape[0]):
        out[3 * q] = x[q]
        out[3 * q + 1] = y[q]
        out[3 * q + 2] = z[q]


@njit(**_JIT, inline="always")
def _copy_into(out, src):
    for q in range(src.shape[0]):
        out[q] = src[q]


@njit(**_JIT)
def kept_depth(depth, keep, depth_out):
    """depth_out ← depth where keep, else 0."""
    H, W = depth.shape
    for i in range(H):
        di, ki, oi = depth[i], keep[i], depth_out[i]
        for j in range(W):
            oi[j] = di[j] if ki[j] else np.float32(0)


@njit(**_JIT)
def depth_millimetres(depth, out):
    """out (uint16) ← round-half-even(depth · 1000) where that is ≤ 65535, else 0 (never clipped)."""
    H, W = depth.shape
    thousand = np.float32(1000)
    for i in range(H):
        di, oi = depth[i], out[i]
        for j in range(W):
            mm = np.rint(di[j] * thousand)
            oi[j] = np.uint16(mm) if mm <= 65535 else np.uint16(0)


@njit(**_JIT)
def floor_height(z, up, bin_m, window_bins, min_frac, min_points, median_sample):
    """The points `gravity.floor_height` takes the median of, over the finite z[k] with up[k] (float64,
    empty where it finds no floor): its caller selects the median (`median`).

    Bin q = floor(z / bin_m) (one division per point; monotone in z, so the lowest bin is that of
    the lowest point), counts per bin, the first window of `window_bins` bins holding ≥ need
    points, its fullest bin, and the median of the points within 1.5 bins of that bin's centre
    (of every step-th of them in input order, so that at most `median_sample` are sorted).
    """
    zs = np.empty(z.shape[0], np.float64)
    n = 0
    for k in range(z.shape[0]):
        v = np.float64(z[k])
        zs[n] = v
        n += up[k] & (v > -np.inf) & (v < np.inf)
    if n < min_points:
        return np.empty(0)
    q = np.empty(n, np.int64)
    for k in range(n):
        q[k] = np.int64(np.floor(zs[k] / bin_m))
    q_lo = q[0]
    q_hi = q[0]
    for k in range(n):
        q_lo = min(q_lo, q[k])
        q_hi = max(q_hi, q[k])
    # Four interleaved histograms: most points fall in a few bins, and one counter would make
    # every increment wait for the previous one.
    nb = q_hi - q_lo + 1
    part = np.zeros((4, nb), np.int64)
    for k in range(0, n - 3, 4):
        part[0, q[k] - q_lo] += 1
        part[1, q[k + 1] - q_lo] += 1
        part[2, q[k + 2] - q_lo] += 1
        part[3, q[k + 3] - q_lo] += 1
    for k in range(n - n % 4, n):
        part[0, q[k] - q_lo] += 1
    counts = part[0] + part[1] + part[2] + part[3]
    need = max(min_points, int(min_frac * n))
    window = 0
    for c in range(min(window_bins, nb)):
        window += counts[c]
    start = -1
    for b in range(nb):  # window = counts[b : b + window_bins].sum()
        if b > 0:
            window -= counts[b - 1]
            if b + window_bins - 1 < nb:
                window += counts[b + window_bins - 1]
        if window >= need:
            start = b
            break
    if start < 0:
        return np.empty(0)
    peak = start
    for b in range(start, min(start + window_bins, nb)):
        if counts[b] > counts[peak]:
            peak = b
    centre = (np.float64(q_lo) + peak + 0.5) * bin_m
    # The near points lie in bins peak − 1 … peak + 1 (up to rounding at their edges): their count
    # sets the stride, so one pass picks every step-th of them.
    m = 0
    for b in range(max(peak - 1, 0), min(peak + 2, nb)):
        m += counts[b]
    step = max((m + median_sample - 1) // median_sample, 1)
    near = np.empty(median_sample + 2, np.float64)
    i = 0
    skip = 0  # near points still to pass over before the next pick
    for k in range(n):
        v = zs[k]
        if abs(v - centre) < 1.5 * bin_m:
            if skip == 0 and i < near.shape[0]:
                near[i] = v
                i += 1
                skip = step
            skip -= 1
    return near[:i]


@njit(**_JIT_SUMS)
def plane_moments(p, nrm, has_normal, n, d, inlier_m, cos_fit, origin):
    """(k, Σq (3,), Σqqᵀ (3, 3)) of the points p[i] (N, 3) float32 within inlier_m of the plane
    n·x + d = 0 that have a normal (has_normal[i]) within acos(cos_fit) of n; q = p − origin, float64
    (`gravity.polish_floor`)."""
    nx, ny, nz = n[0], n[1], n[2]
    ox, oy, oz = origin[0], origin[1], origin[2]
    k = 0
    sx = sy = sz = 0.0
    sxx = sxy = sxz = syy = syz = szz = 0.0
    for i in range(p.shape[0]):
        x, y, z = np.float64(p[i, 0]), np.float64(p[i, 1]), np.float64(p[i, 2])
        facing = has_normal[i] and (nx * nrm[i, 0] + ny * nrm[i, 1] + nz * nrm[i, 2] > cos_fit)
        if facing and abs(nx * x + ny * y + nz * z + d) < inlier_m:
            qx, qy, qz = x - ox, y - oy, z - oz
            k += 1
            sx += qx
            sy += qy
            sz += qz
            sxx += qx * qx
            sxy += qx * qy
            sxz += qx * qz
            syy += qy * qy
            syz += qy * qz
            szz += qz * qz
    return k, np.array([sx, sy, sz]), np.array([[sxx, sxy, sxz], [sxy, syy, syz], [sxz, syz, szz]])


# The relative kinds, as the fusion kernels take them (`kind` below).
SCALE_INVARIANT_DEPTH, AFFINE_DEPTH, AFFINE_DISPARITY = 0, 1, 2


@njit(**_JIT, inline="always")
def _defined_rel(r, kind):
    """A relative value the calibration can map: finite, and > 0 for scale-invariant depth. With an
    unknown shift (affine depth or disparity) any sign can map to a positive depth; the fitted
    value decides."""
    return (abs(r) < np.inf) & ((r > 0) if kind == SCALE_INVARIANT_DEPTH else True)


@njit(**_JIT, inline="always")
def _fit_pixel(rel, met, valid, i, j, kind):
    """(is a fit pixel, r, m) of pixel (i, j) as float64: a defined relative value, a finite
    metric > 0, and valid."""
    r = np.float64(rel[i, j])
    m = np.float64(met[i, j])
    return valid[i, j] & (m > 0) & (m < np.inf) & _defined_rel(r, kind), r, m


@njit(**_JIT)
def fit_mask(rel, met, valid, kind, out):
    """out ← the fit pixels (`_fit_pixel`), for the fits that need the pixels themselves."""
    H, W = rel.shape
    for i in range(H):
        for j in range(W):
            out[i, j] = _fit_pixel(rel, met, valid, i, j, kind)[0]


@njit(**_JIT_SUMS)
def fit_moments(rel, met, valid, kind, centred):
    """Sums over the fit pixels (`_fit_pixel`): (n, Σr, Σt, Σ(r − r̄)², Σ(r − r̄)(t − t̄), Σr², Σr·m)
    with t = 1/m for disparity, else m; float64. The centred sums take a second pass, only when
    `centred` (else 0)."""
    disparity = kind == AFFINE_DISPARITY
    H, W = rel.shape
    n = 0
    sr = 0.0
    st = 0.0
    srr = 0.0
    srm = 0.0
    for i in range(H):
        for j in range(W):
            ok, r, m = _fit_pixel(rel, met, valid, i, j, kind)
            if ok:
                n += 1
                sr += r
                st += 1.0 / m if disparity else m
                srr += r * r
                srm += r * m
    if n == 0 or not centred:
        return n, sr, st, 0.0, 0.0, srr, srm
    r_mean, t_mean = sr / n, st / n
    cvv = 0.0
    cvt = 0.0
    for i in range(H):
        for j in range(W):
            ok, r, m = _fit_pixel(rel, met, valid, i, j, kind)
            if ok:
                dr = r - r_mean
                cvv += dr * dr
                cvt += dr * ((1.0 / m if disparity else m) - t_mean)
    return n, sr, st, cvv, cvt, srr, srm


@njit(**_JIT_SUMS)
def apply_calibration(rel, met, valid, rel_valid, scale, shift, kind, out, out_valid):
    """out ← the calibrated depth (s·r + b, or 1/(s·r + b) for disparity; float64 maths, stored
    float32; 0 where undefined, ≤ 0 or not rel_valid), out_valid its mask. Returns (Σ |fit − m|/m
    over the fit pixels, number of fit pixels, number of fit pixels left valid)."""
    disparity = kind == AFFINE_DISPARITY
    H, W = rel.shape
    abs_rel = 0.0
    n_fit = 0
    n_fit_valid = 0
    for i in range(H):
        for j in range(W):
            fit, r, m = _fit_pixel(rel, met, valid, i, j, kind)
            defined = rel_valid[i, j] & _defined_rel(r, kind)
            v = scale * r + shift
            if disparity:
                v = 1.0 / v if v > 0 else 0.0
            d = np.float32(v) if defined else np.float32(0)
            ok = defined & (d > 0) & (d < np.inf)
            out[i, j] = d if ok else np.float32(0)
            out_valid[i, j] = ok
            if fit:
                n_fit += 1
                n_fit_valid += ok
                abs_rel += abs(v - m) / m
    return abs_rel, n_fit, n_fit_valid


@njit(**_JIT)
def label_pixels(instance_map, ignore, pixel, table, instance, segment):
    """instance[k], segment[k] ← the labels of flat pixel pixel[k] (−1 none; −1 both on ignored
    pixels); segment = table[instance]. Returns False, the outputs incomplete, at the first pixel index
    outside the map (checked here, in the one pass, rather than by a min and a max before it)."""
    imap = instance_map.ravel()
    ign = ignore.ravel()
    size = imap.shape[0]
    for k in range(pixel.shape[0]):
        p = pixel[k]
        if p < 0 or p >= size:
            return False
        inst = np.int32(-1) if ign[p] else imap[p]
        instance[k] = inst
        segment[k] = table[inst] if inst >= 0 else np.int32(-1)
    return True


# rle_runs' errors, in the order they are reported when a string has several.
RLE_ALPHABET, RLE_ENDS_IN_RUN, RLE_LONG_RUN = 1, 2, 3


@njit(**_JIT)
def rle_runs(raw):
    """(runs (M,) int64, error) of a compressed COCO RLE string given as its bytes raw (n,) uint8.

    pycocotools' `rleFrString`: each char c − 48 holds 5 data bits (least significant first) and
    0x20 when more chars of the same value follow; 0x10 on a value's last char makes it negative
    (minus 2^(5·chars)); from the fourth value on, each is a difference to the run two before.
    error: 0, or RLE_ALPHABET (a char outside 48…111), RLE_ENDS_IN_RUN (the last char asks for
    more), RLE_LONG_RUN (a value of more than 8 chars: 40 bits, past any image), the first of these
    in that order when several apply; runs is then empty. One pass, ~1 µs for a COCO mask's few
    hundred chars (the NumPy statement of the rule, tests/reference_numpy.py, took ~80 µs).
    """
    n = raw.shape[0]
    out = np.empty(n, np.int64)
    bad_char = False
    long_run = False
    m = 0
    x = np.int64(0)
    k = 0  # chars of the value read so far
    more = False
    for i in range(n):
        c = np.int64(raw[i]) - 48
        if c < 0 or c > 63:
            bad_char = True
            c = np.int64(0)
        more = (c & 0x20) != 0
        if k < 8:
            x |= (c & 0x1F) << (5 * k)
        k += 1
        if not more:
            long_run |= k > 8
            if c & 0x10:
                x -= np.int64(1) << (5 * min(k, 8))
            if m > 2:
                x += out[m - 2]
            out[m] = x
            m += 1
            x = np.int64(0)
            k = 0
    error = RLE_ALPHABET if bad_char else RLE_ENDS_IN_RUN if (n > 0 and more) else RLE_LONG_RUN if long_run else 0
    return (out[:0].copy(), error) if error else (out[:m].copy(), 0)


@njit(**_JIT)
def paint_runs(out, runs, value):
    """out[mask] ← value for the mask of COCO run lengths `runs` (column-major, from zeros) on the
    (H, W) C-order array out. Touches only the mask's pixels; runs past H·W are ignored."""
    H, W = out.shape
    p = 0
    for k in range(runs.shape[0]):
        n = runs[k]
        if k % 2 == 1 and n > 0:
            c = p // H
            r = p - c * H
            left = n
            while left > 0 and c < W:
                m = min(left, H - r)
                for rr in range(r, r + m):
                    out[rr, c] = value
                left -= m
                r = 0
                c += 1
        p += n
