"""Per-object 3D boxes in the z-up world frame (metres).

Two routes:

* `object_boxes(points_world, instance)`: boxes of the lifted points of each instance.
* `frustum_box(bbox, depth_m, valid, K, R, t)`: the paper's rule for boxes-only annotations —
  the part of the 2D box's viewing frustum between the robust nearest and farthest depth inside
  the box.

Each box is reported twice: axis-aligned in the world (`aabb`: center, size = (dx, dy, dz)) and
yaw-oriented (`yaw_box`: center, size = (length, width, height), yaw). Yaw is the angle of the
box's long horizontal side from world +x, counter-clockwise about +z, in radians in
[−π/2, π/2); a box is symmetric under a half turn, so that range loses nothing. For a square
footprint yaw is only defined modulo π/2.

Robust trimming (object_boxes)
------------------------------
Points lifted through a mask carry strays: mask pixels that bleed onto the background at depth
edges, flying pixels between surfaces, a lone bad depth value. Per axis (x, y, z) the points are
sorted and the box keeps the contiguous run of values around the median in which no gap between
neighbours exceeds

    g = max(gap_frac · spread, gap_k · spread / n, min_gap_m, pixel_gap_k · footprint),
    spread = q_hi − q_lo

(q the lo/hi percentiles, default 2nd/98th; n the object's point count), clamped to
[q_lo − cap · spread, q_hi + cap · spread]. A point outside the run on any axis is dropped.
footprint is the size of one pixel at the object's distance (the median distance of its points
from the camera × the angle of one pixel, 1/f), when the caller gives the camera: a surface
sampled on the pixel grid lies in levels about one footprint apart along any axis, more on a
slanted one. Without that term a small object's spread-relative g fell below the level spacing:
a clean 20-row object at 2.5 m (2.3 cm a pixel) kept one row of points and got height 0.

Why this rule and not a plain percentile clip or a median/MAD distance:
1. A dense, clean object has no gap larger than g, so its box is the exact min/max of its
   points; clipping at the 2nd/98th percentiles would shrink every box by 4 %.
2. Strays separated from the object by more than g along any axis are dropped however many
   there are (fewer than half): background bleed 1 m behind a chair is cut even when it is 10 %
   of the points, where any percentile rule breaks down at 2 %.
3. It cannot collapse on objects whose points sit mostly on one plane: a table top with thin
   legs has a near-zero MAD in z, and its 2nd z-percentile lies well up the legs, yet the legs
   form a gap-free run down to the floor, so the height comes out right.
4. Strays chained to the object by small gaps (a trail of flying pixels) can stretch the box by
   at most cap × spread beyond the percentile core. The gap_k/n term keeps sparse objects
   (tens of points, whose natural gaps are about spread/n) from being cut apart. The footprint term
   does the same for small objects on the pixel grid (a few tens of rows or columns, whose
   points sit in levels one pixel apart, with nothing between). It grows with distance: 4
   footprints are 2 cm at 2.5 m for f = 500 px, 8 cm at 10 m, 0.3 m at 37 m; bleed onto a
   background nearer behind a far object than that is no longer cut.

Objects of fewer than 3 points are not trimmed. When the per-axis runs keep fewer than 3 points
(a split object), the inliers are the points inside the percentile core on every axis, and all
points if that core holds none; `reason` says which.

Exactness and cost
------------------
Both boxes are exact for the inliers: the aabb is their min/max, the yaw box their minimum-area
rectangle, found by rotating calipers over the inliers' exact convex hull (the rectangle depends on
the hull alone; nothing is subsampled). The hull is built from the inliers that are not provably
inside it (an exact Akl–Toussaint filter); where thousands remain (straight faces project onto
lines in x/y: a box seen without its top keeps ~90 % of its points), those strictly inside the
hull of every 16th are dropped (float64 test) before a monotone chain on points sorted as integer
keys.

One tie is broken: rectangles within RECT_TIE (5 %) of the least area whose orientations differ
(modulo a quarter turn) are judged by the mean distance of the points to their nearest side, and
the closest wins. Two faces of a box seen without its top outline a right triangle, whose
rectangles along the legs (the box's) and along the hypotenuse have exactly the same area;
cv2.minAreaRect took the hypotenuse's in most cases, 13-27° of yaw off (a box taller than the
camera, or far away). The box's faces lie on the sides of its own rectangle.

The trimming matches a float64 implementation of the rule exactly, two ways with the same result
bit for bit. Where NumPy sorts at SIMD speed (kernels.sort_is_fast, measured once a process) each
axis is sorted and walked. Elsewhere nothing is sorted: the five order statistics it reads per axis (the two
around each percentile, the median) come from a histogram selection, the percentiles are
interpolated from them in float64 as np.percentile's 'linear' method does, and the gaps are found by
a walk over buckets half a gap wide (their float64 differences are those of the sorted values'
neighbours); NumPy's sort ran at scalar speed on this project's AMD EPYC (Zen 4), 18-50 ns a value,
the selection ~3. On the Xeon (AVX-512) the sort is the faster: 0.46 against 1.06 ms for the bench
scene's 3 objects (45 k points). The per-point work runs in numba kernels (compiled on first use,
cached in __pycache__); sorts and medians are NumPy's, between them (numba's are scalar code:
kernels.py). pipeline/bench.py's `3D boxes` row times the whole of it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numba
import numpy as np

from operators.geometry import kernels
from operators.geometry.annotations import coco_bbox_to_cv_xyxy, coco_bbox_to_pixel_slice
from operators.geometry.errors import GeometryError
from operators.geometry.projection import transform

_jit = numba.njit(cache=True, nogil=True)


def _wrap_half_turn(angle: float) -> float:
    """Angle in radians → [−π/2, π/2)."""
    return float((angle + np.pi / 2) % np.pi - np.pi / 2)


@_jit
def _extreme_points(xy, n_dirs):
    """The points (2, n_dirs) float64 of xy (2, k ≥ 1) farthest along n_dirs directions evenly spaced
    from +x, in counter-clockwise order of direction (so counter-clockwise along the hull of xy)."""
    angle = 2 * np.pi / n_dirs * np.arange(n_dirs)
    c, s = np.cos(angle), np.sin(angle)
    best = np.full(n_dirs, -np.inf)
    arg = np.zeros(n_dirs, np.int64)
    for i in range(xy.shape[1]):
        x = np.float64(xy[0, i])
        y = np.float64(xy[1, i])
        for d in range(n_dirs):
            p = c[d] * x + s[d] * y
            if p > best[d]:
                best[d] = p
                arg[d] = i
    v = np.empty((2, n_dirs))
    for d in range(n_dirs):
        v[0, d] = xy[0, arg[d]]
        v[1, d] = xy[1, arg[d]]
    return v


@_jit
def _outside_polygon(xy, v):
    """The points of xy (2, k) float32 that are not strictly inside the polygon v (2, n) float64, as
    (2, m) float32 in input order (Akl–Toussaint). v must be points of xy in counter-clockwise order
    (_extreme_points of xy or of some of its points): the polygon then lies inside the convex hull
    of xy, so the subset has exactly the same hull. All of xy when the polygon has no area."""
    k = xy.shape[1]
    n = v.shape[1]
    vx = np.empty(n)
    vy = np.empty(n)
    nv = 0
    for d in range(n if k >= 3 else 0):
        x, y = v[0, d], v[1, d]
        if nv == 0 or x != vx[nv - 1] or y != vy[nv - 1]:  # one corner is often extreme in several directions
            vx[nv] = x
            vy[nv] = y
            nv += 1
    while nv > 1 and vx[nv - 1] == vx[0] and vy[nv - 1] == vy[0]:
        nv -= 1
    if nv < 3:
        return xy
    # Point p is strictly inside when it is left of every edge a → a + e: e × (p − a) > 0, i.e.
    # ex·y − ey·x > ex·ay − ey·ax. The test runs in float32 (twice the SIMD width) with a margin
    # of 1e-5·(|ex| + |ey|)·max(|x|, |y|, |ax|, |ay|), over 20× a bound on its rounding error, so
    # no point on the hull is ever dropped. The edges are cycled to fill blocks of 8 (a repeated
    # edge changes nothing): the fixed-length inner loop unrolls and the loop over points vectorises.
    r = np.float32(max(np.max(np.abs(vx[:nv])), np.max(np.abs(vy[:nv]))))
    n_slots = -(-nv // 8) * 8
    ex = np.empty(n_slots, np.float32)
    ey = np.empty(n_slots, np.float32)
    c = np.empty(n_slots, np.float32)
    t = np.empty(n_slots, np.float32)
    for j in range(n_slots):
        ax, ay = vx[j % nv], vy[j % nv]
        dx, dy = vx[(j + 1) % nv] - ax, vy[(j + 1) % nv] - ay
        ex[j], ey[j] = dx, dy
        c[j] = dx * ay - dy * ax
        t[j] = 1e-5 * (abs(dx) + abs(dy))
    outside = np.zeros(k, np.bool_)
    for b in range(0, n_slots, 8):
        for i in range(k):
            x, y = xy[0, i], xy[1, i]
            s = max(r, abs(x), abs(y))
            o = outside[i]
            for j in range(b, b + 8):
                o |= ex[j] * y - ey[j] * x <= c[j] + t[j] * s
            outside[i] = o
    out = np.empty((2, np.count_nonzero(outside)), np.float32)
    m = 0
    for i in range(k):
        if outside[i]:
            out[0, m] = xy[0, i]
            out[1, m] = xy[1, i]
            m += 1
    return out


@_jit
def _hull_candidates(xy):
    """A subset of xy (2, k ≥ 1) float32 (rows x, y) with exactly the same convex hull, as (m, 2) float32:
    the points outside the polygon of the extremes, in 16 directions, of every 8th point (any points
    of xy make a valid inner polygon). That drops the bulk of the interior; typically tens of points
    remain, thousands where faces run along the hull (convex_hull then reduces them exactly; a second,
    32-direction pass here costs more than it saves, measured)."""
    return np.ascontiguousarray(_outside_polygon(xy, _extreme_points(xy[:, ::8], 16)).T)


_SIGN = np.uint32(0x80000000)


@_jit
def _xy_keys(bits):
    """uint64 keys (m,) of points given as the float32 bits (m, 2) uint32 of (x, y): unsigned order of
    the keys is lexicographic (x, y) order of the (finite) values, −0.0 taken as 0.0. Each half is
    the IEEE bits with the sign bit set (non-negative values) or all bits flipped (negative ones)."""
    keys = np.empty(bits.shape[0], np.uint64)
    for i in range(bits.shape[0]):
        k = np.uint64(0)
        for a in range(2):
            b = bits[i, a]
            if b == _SIGN:  # −0.0
                b = np.uint32(0)
            b = ~b if b & _SIGN else b | _SIGN
            k = (k << np.uint64(32)) | np.uint64(b)
        keys[i] = k
    return keys


@_jit
def _unkey(keys):
    """The points (sx, sy), float64 arrays (m,), whose _xy_keys are keys (m,): _xy_keys undone."""
    m = keys.shape[0]
    bits = np.empty((m, 2), np.uint32)
    for q in range(m):
        for a in range(2):
            b = np.uint32((keys[q] >> np.uint64(32 * (1 - a))) & np.uint64(0xFFFFFFFF))
            bits[q, a] = b ^ _SIGN if b & _SIGN else ~b
    xy = bits.view(np.float32)
    return xy[:, 0].astype(np.float64), xy[:, 1].astype(np.float64)


@_jit
def _chain(sx, sy):
    """Andrew's monotone chain over points sorted by (x, y), given as float64 arrays sx, sy (m ≥ 1,).

    Returns (hx, hy, h, n_low): the h ≥ 1 hull vertices counter-clockwise in hx[:h], hy[:h],
    starting at the first point; hx[:n_low + 1] is the lower chain, left to right, ending at the
    last point. Collinear and repeated points are dropped (cross products in float64)."""
    m = sx.shape[0]
    # The hull so far as coordinates, not indices: the inner loop loads nothing indirectly.
    hx = np.empty(2 * m + 1)
    hy = np.empty(2 * m + 1)
    h = 0
    n_low = 0
    for rnd in range(2):  # lower hull left to right, then upper hull right to left
        start = h
        for q in range(m):
            k = q if rnd == 0 else m - 1 - q
            x, y = sx[k], sy[k]
            while h >= start + 2:
                ox, oy = hx[h - 2], hy[h - 2]
                if (hx[h - 1] - ox) * (y - oy) - (hy[h - 1] - oy) * (x - ox) > 0:
                    break
                h -= 1
            hx[h] = x
            hy[h] = y
            h += 1
        h -= 1  # the last point of each chain starts the other
        if rnd == 0:
            n_low = h
    return hx, hy, max(h, 1), min(n_low, max(h, 1) - 1)


@_jit
def _strictly_inside(ax, ay, bx, by, x, y):
    """(b − a) × (p − a) > its float64 rounding bound, a comfortable 1e-13 relative: p strictly left of a → b."""
    dx, dy = bx - ax, by - ay
    px, py = x - ax, y - ay
    return dx * py - dy * px > 1e-13 * (abs(dx) + abs(dy)) * (abs(px) + abs(py))


@_jit
def _drop_inside_subhull(sx, sy, step):
    """The points of sx, sy (sorted by (x, y), float64) that are not strictly inside the hull of
    every `step`-th of them, still sorted. That hull's vertices are points of the set, so the kept
    points have the same convex hull; the test is exact up to a margin 1e-13 relative, far above
    float64 rounding and far below the float32 spacing of the inputs. Points along a straight face
    lie within rounding of one line, where a float32 filter needs a margin that keeps them all."""
    m = sx.shape[0]
    n_sub = (m - 1) // step + 1
    ux = np.empty(n_sub + 1)
    uy = np.empty(n_sub + 1)
    for q in range(n_sub):
        ux[q], uy[q] = sx[q * step], sy[q * step]
    ux[n_sub], uy[n_sub] = sx[m - 1], sy[m - 1]  # the last point: the sub-hull spans every x
    hx, hy, h, n_low = _chain(ux, uy)
    kx = np.empty(m)
    ky = np.empty(m)
    if h < 3:
        kx[:], ky[:] = sx, sy
        return kx, ky
    x_lo, x_hi = hx[0], hx[n_low]
    # Lower chain hx[0..n_low] left to right; upper chain hx[n_low..h] then hx[0], right to left.
    lo = 0
    up = h  # the upper edge a = (hx[up % h]) → b = (hx[up - 1]), walked right to left reversed
    k = 0
    for q in range(m):
        x, y = sx[q], sy[q]
        inside = False
        if x_lo < x < x_hi:
            while hx[lo + 1] < x:
                lo += 1
            while hx[up - 1] < x:
                up -= 1
            a = up % h
            inside = _strictly_inside(hx[lo], hy[lo], hx[lo + 1], hy[lo + 1], x, y) and _strictly_inside(
                hx[up - 1], hy[up - 1], hx[a], hy[a], x, y
            )
        if not inside:
            kx[k], ky[k] = x, y
            k += 1
    return kx[:k], ky[:k]


@_jit
def _monotone_chain(keys):
    """Convex hull vertices (h, 2) float32, counter-clockwise, of the points whose _xy_keys are
    `keys`, sorted ascending (monotone chain on lexicographically sorted points; beyond 512 points,
    first without those strictly inside the hull of every 16th). Collinear and repeated points are
    dropped; cross products in float64 of the float32 values."""
    m = keys.shape[0]
    sx, sy = _unkey(keys)
    if m > 512:
        sx, sy = _drop_inside_subhull(sx, sy, 16)
    hx, hy, h, _ = _chain(sx, sy)
    out = np.empty((h, 2), np.float32)
    for q in range(h):
        out[q, 0] = hx[q]
        out[q, 1] = hy[q]
    return out


@_jit
def _chain_search(hx, lo, hi, x, rising):
    """The number of hx[lo:hi] below x (rising: hx non-decreasing there) or at least x (not rising:
    non-increasing), by bisection."""
    a, b = lo, hi
    while a < b:
        c = (a + b) // 2
        if (hx[c] < x) if rising else (hx[c] >= x):
            a = c + 1
        else:
            b = c
    return a - lo


def _outside_sample_hull(pts, step):
    """The points of pts (m, 2) float32 that are not strictly inside the hull of every `step`-th of
    them, in input order (m', 2) float32: the same convex hull, since that hull's vertices are points of
    the set. The test is _drop_inside_subhull's (float64, margin 1e-13 relative), for unsorted points:
    each finds its lower and upper hull edge by bisection. Only the sample is sorted, so points along
    straight faces, which no polygon of a few extremes can drop (they lie on its edges within
    rounding), cost a sort of 1/step of them; the sample's hull hugs their rounding noise from outside,
    which leaves a few percent."""
    keys = _xy_keys(np.ascontiguousarray(pts[::step]).view(np.uint32))
    keys.sort()  # NumPy's sort (SIMD where the CPU has it), not numba's (_convex_hull)
    return _outside_chain(pts, keys)


@_jit
def _outside_chain(pts, keys):
    """_outside_sample_hull's filter of pts (m, 2) float32 by the hull of the points whose sorted
    _xy_keys are keys: each point against its lower and upper hull edge at x, found by bisection.
    A hull holding more than a quarter of the sample outlines a curve (a cylinder's visible half: 295
    of 325) whose points nearly all lie on it: they are returned untested (the test kept 4 629 of
    5 197 such points for 0.25 ms, 5x the sort it saved)."""
    m = pts.shape[0]
    sx, sy = _unkey(keys)
    hx, hy, h, n_low = _chain(sx, sy)
    if h < 3 or 4 * h > keys.shape[0]:
        return pts
    x_lo, x_hi = hx[0], hx[n_low]
    keep = np.empty(m, np.bool_)
    for q in range(m):
        x, y = np.float64(pts[q, 0]), np.float64(pts[q, 1])
        inside = False
        if x_lo < x < x_hi:
            # As _drop_inside_subhull's walks: the lower edge hx[lo] → hx[lo + 1] with hx[lo + 1] ≥ x
            # first, the upper edge hx[up - 1] → hx[up % h] with hx[up - 1] ≥ x last.
            lo = _chain_search(hx, 1, n_low + 1, x, True)
            up = n_low + _chain_search(hx, n_low, h, x, False)
            a = up % h
            inside = _strictly_inside(hx[lo], hy[lo], hx[lo + 1], hy[lo + 1], x, y) and _strictly_inside(
                hx[up - 1], hy[up - 1], hx[a], hy[a], x, y
            )
        keep[q] = not inside
    out = np.empty((np.count_nonzero(keep), 2), np.float32)
    k = 0
    for q in range(m):
        if keep[q]:
            out[k] = pts[q]
            k += 1
    return out


_SAMPLE_HULL_ABOVE = 2048  # candidate sets larger than this are first thinned by _outside_sample_hull


def _convex_hull(p):
    """convex_hull of p (m ≥ 1, 2) float32, C-contiguous.

    The keys are sorted by NumPy between compiled steps: its sort uses SIMD where the CPU has it
    (x86-simd-sort), numba's is a scalar quicksort, 10x slower here (Xeon with AVX-512: 5 k keys
    29 vs 283 µs, 21 k keys 130 vs 1 390 µs)."""
    if p.shape[0] > _SAMPLE_HULL_ABOVE:
        p = _outside_sample_hull(p, 16)
    keys = _xy_keys(p.view(np.uint32))
    keys.sort()
    return _monotone_chain(keys)


def convex_hull(pts: np.ndarray) -> np.ndarray:
    """Convex hull vertices (h, 2) float32, counter-clockwise, of finite points pts (m ≥ 1, 2) float32.

    Large sets are first thinned exactly (_outside_sample_hull); the points are sorted as uint64 keys
    that order them by (x, y) (plain integers: no index payload, no tie pass for equal x), then chained."""
    return _convex_hull(np.ascontiguousarray(pts, np.float32))


RECT_TIE = 0.05
"""Rectangles within this fraction of the minimum area count as tied (yaw_box_xy)."""
_ORIENT_BIN = np.radians(0.5)  # candidate orientations closer than this (modulo a quarter turn) are one
_SCORE_POINTS = 4096  # at most this many points judge the tied rectangles


@_jit
def _calipers(hx, hy):
    """The rectangle of the hull (hx, hy) (h ≥ 1 vertices, float64, counter-clockwise) with a side on
    each hull edge: rows (area, ux, uy, u0, u1, v0, v1), u along the edge's unit direction (ux, uy),
    v along (−uy, ux), [u0, u1] × [v0, v1] the hull's extents. The minimum-area rectangle is one of
    them (it has a side on a hull edge). One zero-size row for a single point.

    Rotating calipers: the vertices farthest along u, along −u and along v (the hull lies on the
    left of each counter-clockwise edge, so the edge itself is the least v) move forward around the
    hull as the edge does, so all rows cost O(h), not O(h²)."""
    h = hx.shape[0]
    out = np.zeros((max(h, 1), 7))
    if h < 2:
        out[0] = (0.0, 1.0, 0.0, hx[0], hx[0], hy[0], hy[0])
        return out[:1]
    far_u = far_v = near_u = -1
    n = 0
    for i in range(h):
        ex, ey = hx[(i + 1) % h] - hx[i], hy[(i + 1) % h] - hy[i]
        length = np.hypot(ex, ey)
        if length == 0:
            continue
        ux, uy = ex / length, ey / length
        if far_u < 0:  # the first edge: find the three extremes by a full scan
            far_u = far_v = near_u = i
            for q in range(h):
                if hx[q] * ux + hy[q] * uy > hx[far_u] * ux + hy[far_u] * uy:
                    far_u = q
                if hy[q] * ux - hx[q] * uy > hy[far_v] * ux - hx[far_v] * uy:
                    far_v = q
                if hx[q] * ux + hy[q] * uy < hx[near_u] * ux + hy[near_u] * uy:
                    near_u = q
        for _ in range(h):  # each extreme moves forward while that gains
            nxt = (far_u + 1) % h
            if (hx[nxt] - hx[far_u]) * ux + (hy[nxt] - hy[far_u]) * uy <= 0:
                break
            far_u = nxt
        for _ in range(h):
            nxt = (far_v + 1) % h
            if (hy[nxt] - hy[far_v]) * ux - (hx[nxt] - hx[far_v]) * uy <= 0:
                break
            far_v = nxt
        for _ in range(h):
            nxt = (near_u + 1) % h
            if (hx[nxt] - hx[near_u]) * ux + (hy[nxt] - hy[near_u]) * uy >= 0:
                break
            near_u = nxt
        u0 = hx[near_u] * ux + hy[near_u] * uy
        u1 = hx[far_u] * ux + hy[far_u] * uy
        v0 = hy[i] * ux - hx[i] * uy
        v1 = hy[far_v] * ux - hx[far_v] * uy
        out[n] = ((u1 - u0) * (v1 - v0), ux, uy, u0, u1, v0, v1)
        n += 1
    if n == 0:
        out[0] = (0.0, 1.0, 0.0, hx[0], hx[0], hy[0], hy[0])
        n = 1
    return out[:n]


@numba.njit(cache=True, nogil=True, fastmath={"reassoc"})
def _side_distance(px, py, rect):
    """Mean distance of the points (px, py) (m ≥ 1,) float64 to the nearest side of rect, a _calipers
    row (the points lie inside it). The sum may be reassociated: the loop vectorises (a sequential
    float64 sum held it to one point at a time, ~2 ns each)."""
    ux, uy, u0, u1, v0, v1 = rect[1], rect[2], rect[3], rect[4], rect[5], rect[6]
    total = 0.0
    for i in range(px.shape[0]):
        u = px[i] * ux + py[i] * uy
        v = py[i] * ux - px[i] * uy
        total += max(min(u - u0, u1 - u, v - v0, v1 - v), 0.0)
    return total / max(px.shape[0], 1)


def _best_rect(xy):
    """The _calipers row of the points xy (2, k ≥ 1) float32 that yaw_box_xy reports: the least area,
    or among the rectangles within RECT_TIE of it whose orientations differ (modulo a quarter turn,
    in bins of _ORIENT_BIN), the smallest of each orientation judged by the mean distance of the
    points to its sides (_side_distance; then by area, then by the order of first appearance).

    The rectangles depend on the hull alone: its candidates (typically tens, thousands where faces
    run along it) reduced exactly, by a monotone chain (cv2's hull sorted thousands with a slow
    comparator, ~3 ms for 25 k points). The steps are compiled but for the key sorts (_convex_hull):
    done in Python, the steps around the hull cost ~0.1 ms an object, as much as a small object's points."""
    return _rect_of_hull(_convex_hull(_hull_candidates(xy)), xy)


@_jit
def _rect_of_hull(hull, xy):
    """_best_rect's choice among the rectangles of hull (h, 2) float32, the convex hull of xy (2, k)."""
    hx = np.empty(hull.shape[0])
    hy = np.empty(hull.shape[0])
    for q in range(hull.shape[0]):
        hx[q] = hull[q, 0]
        hy[q] = hull[q, 1]
    rects = _calipers(hx, hy)
    best = int(np.argmin(rects[:, 0]))
    limit = rects[best, 0] * (1 + RECT_TIE)
    tied = np.flatnonzero(rects[:, 0] <= limit)
    n_bins = int(round(np.pi / 2 / _ORIENT_BIN))
    bins = np.empty(tied.shape[0], np.int64)
    for q in range(tied.shape[0]):
        r = rects[tied[q]]
        orient = np.mod(np.arctan2(r[2], r[1]), np.pi / 2)
        bins[q] = np.int64(np.round(orient / _ORIENT_BIN)) % n_bins
    if np.all(bins == bins[0]):
        return rects[best]
    # Two faces of a box seen without its top outline a right triangle, whose rectangle along the
    # legs (the box's) and along the hypotenuse have the same area: the one whose sides the points lie
    # on wins (the box's faces are its sides; a triangle's points fill the other).
    step = max(1, -(-xy.shape[1] // _SCORE_POINTS))
    px = xy[0, ::step].astype(np.float64)  # every step-th point, contiguous for the scoring loops
    py = xy[1, ::step].astype(np.float64)
    seen = np.zeros(n_bins, np.bool_)
    pick = -1
    pick_score = np.inf
    for q in np.argsort(rects[tied, 0], kind="mergesort"):  # stable: the first of equal areas
        if seen[bins[q]]:
            continue  # not the smallest rectangle of its orientation
        seen[bins[q]] = True
        r = rects[tied[q]]
        score = _side_distance(px, py, r)
        if pick < 0 or score < pick_score or (score == pick_score and r[0] < rects[pick, 0]):
            pick, pick_score = tied[q], score
    return rects[pick]


def _min_area_rect(xy: np.ndarray, origin: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """yaw_box_xy of the points origin + xy, from xy (2, k ≥ 1) float32 (rows x, y) relative to origin (2,) float64."""
    _, ux, uy, u0, u1, v0, v1 = _best_rect(xy)
    du, dv = u1 - u0, v1 - v0
    uc, vc = (u0 + u1) / 2, (v0 + v1) / 2
    center = np.array([uc * ux - vc * uy, uc * uy + vc * ux]) + origin
    yaw = float(np.arctan2(uy, ux)) if du >= dv else float(np.arctan2(ux, -uy))
    return center, np.array([max(du, dv), min(du, dv)]), _wrap_half_turn(yaw)


def yaw_box_xy(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Minimum-area rectangle of (N, 2) horizontal points (metres, world x/y).

    Returns (center (2,) float64, size (2,) float64 = (length, width) with length ≥ width,
    yaw: direction of the length side from +x, counter-clockwise, in [−π/2, π/2)).
    Works on float32 coordinates relative to the mean (keeps float32 precision for scenes far from
    the origin) and their exact convex hull, so the rectangle is the same as from all points; among
    rectangles tied within RECT_TIE of the least area, the one the points lie closest to the sides
    of (module doc: a box seen without its top).
    """
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    if xy.shape[0] == 0:
        raise GeometryError("yaw_box_xy needs at least one point")
    mean = xy.mean(axis=0)
    return _min_area_rect(np.ascontiguousarray((xy - mean).astype(np.float32).T), mean)


def _box_dicts(lo: np.ndarray, hi: np.ndarray, rect: tuple[np.ndarray, np.ndarray, float]) -> dict:
    """aabb, yaw_box and height_m from the per-axis bounds lo, hi (3,) float64 of the points and
    rect = (center, size, yaw) of their horizontal minimum-area rectangle (yaw_box_xy)."""
    c_xy, s_xy, yaw = rect
    zc, dz = (lo[2] + hi[2]) / 2, hi[2] - lo[2]
    return {
        "aabb": {"center": ((lo + hi) / 2).tolist(), "size": (hi - lo).tolist()},
        "yaw_box": {
            "center": [float(c_xy[0]), float(c_xy[1]), float(zc)],
            "size": [float(s_xy[0]), float(s_xy[1]), float(dz)],
            "yaw": yaw,
        },
        "height_m": float(dz),
    }


@dataclass(frozen=True)
class Trim:
    """Parameters of the robust trimming rule (module doc).

    lo_pct, hi_pct: percentiles bounding the core; gap_frac: largest allowed gap as a fraction
    of the core's spread; gap_k: the same in units of the mean gap spread / n (for sparse
    objects); min_gap_m: gaps up to this many metres are never cut; pixel_gap_k: nor gaps up to
    this many pixel footprints at the object's distance (when object_boxes knows the camera);
    cap: farthest the box may reach beyond the core, as a fraction of the spread.
    """

    lo_pct: float = 2.0
    hi_pct: float = 98.0
    gap_frac: float = 0.05
    gap_k: float = 16.0
    min_gap_m: float = 0.02
    pixel_gap_k: float = 4.0
    cap: float = 0.5

    def __post_init__(self) -> None:
        if not (0 <= self.lo_pct < self.hi_pct <= 100):
            raise GeometryError(f"Trim needs 0 ≤ lo_pct < hi_pct ≤ 100, got {self.lo_pct}, {self.hi_pct}")
        if min(self.gap_frac, self.gap_k, self.min_gap_m, self.pixel_gap_k, self.cap) < 0:
            raise GeometryError(f"Trim parameters must be ≥ 0, got {self}")


@_jit
def _percentile_of(a, b, n, pct):
    """The percentile of a sorted s from the two order statistics it reads, a = s[i], b = s[i + 1]
    (float64; i, i + 1 from _percentile_ranks): np.percentile's 'linear' arithmetic."""
    vi = (n - 1) * (pct / 100.0)
    if vi >= n - 1:
        return a
    t = vi - int(np.floor(vi))
    d = b - a
    if t >= 0.5:
        return b - d * (1.0 - t)
    return a + d * t


@_jit
def _percentile_ranks(n, pct):
    """The two sorted positions (i, i + 1, clipped to n − 1) that sorted_percentile(·, pct) reads."""
    vi = (n - 1) * (pct / 100.0)
    if vi >= n - 1:
        return n - 1, n - 1
    i = int(np.floor(vi))
    return i, i + 1


@_jit
def sorted_percentile(values, pct):
    """Percentile pct ∈ [0, 100] of a sorted, non-empty 1-D array, as float64.

    Equal to np.percentile(values.astype(np.float64), pct) with its default 'linear' method, bit for
    bit: the same virtual index (n − 1)·pct/100, weight and two-sided interpolation arithmetic.
    """
    n = values.shape[0]
    i, j = _percentile_ranks(n, pct)
    return _percentile_of(np.float64(values[i]), np.float64(values[j]), n, pct)


@_jit
def _trim_fences(srt, lo_pct, hi_pct, gap_frac, gap_k, min_gap_m, cap):
    """Bounds of the trimming rule (module doc) from srt (3, n): each axis's values sorted.

    Returns (fences, core), each (2, 3) float64 with rows (low, high) per axis: a point is an inlier
    when fences[0] ≤ p ≤ fences[1] on every axis; core holds the lo/hi percentiles. Both are
    unbounded for n < 3. The gaps are float64 differences of the sorted values, as if sorted in float64.
    """
    n = srt.shape[1]
    m = n // 2
    fences = np.empty((2, 3))
    core = np.empty((2, 3))
    if n < 3:  # too few points to trim
        fences[0] = -np.inf
        fences[1] = np.inf
        return fences, fences.copy()
    for a in range(3):
        s = srt[a]
        q_lo = sorted_percentile(s, lo_pct)
        q_hi = sorted_percentile(s, hi_pct)
        core[0, a] = q_lo
        core[1, a] = q_hi
        spread = q_hi - q_lo
        g = max(max(gap_frac, gap_k / n) * spread, min_gap_m)
        # Lower end: just above the last gap > g below the median; upper: the first one above it.
        lo = m - 1
        while lo >= 0 and not (np.float64(s[lo + 1]) - np.float64(s[lo]) > g):
            lo -= 1
        hi = m
        while hi < n - 1 and not (np.float64(s[hi + 1]) - np.float64(s[hi]) > g):
            hi += 1
        fences[0, a] = max(np.float64(s[lo + 1]), q_lo - cap * spread)
        fences[1, a] = min(np.float64(s[hi]), q_hi + cap * spread)
    return fences, core


@_jit
def _inside(cols, bounds):
    """(n,) bool: bounds[0] ≤ cols[:, i] ≤ bounds[1] on all three axes, for columns cols (3, n)."""
    n = cols.shape[1]
    keep = np.empty(n, np.bool_)
    x0, y0, z0 = bounds[0, 0], bounds[0, 1], bounds[0, 2]
    x1, y1, z1 = bounds[1, 0], bounds[1, 1], bounds[1, 2]
    for i in range(n):
        x, y, z = cols[0, i], cols[1, i], cols[2, i]
        keep[i] = (x0 <= x) & (x <= x1) & (y0 <= y) & (y <= y1) & (z0 <= z) & (z <= z1)
    return keep


_SMALL = 512  # at most this many values are sorted outright (_order_stats)
_BINS = 4096  # the most bins of _order_stats' value histogram
_SORT_BIN = 256  # _order_stats sorts bins of at most this many values, selects in larger ones


@_jit
def _order_stats(x, ranks):
    """np.sort(x)[ranks] as float64 (x (n,), ranks (k,) in [0, n), any order), without sorting x.

    A histogram of about n/4 equal bins (64 to _BINS) over [min, max] (the bin index is a monotone
    function of the value, so every value of a bin lies between those of the bins before and after
    it) tells which bin holds each rank; only the values of those bins are gathered and sorted (a
    few, a few hundred at most unless the values crowd into one bin, as a flat top face's heights or
    one far stray make them do: a bin of more than _SORT_BIN is selected in by np.partition, 10 µs
    for 4 k values where its sort took 50). Three passes over x: NumPy's sort
    ran at 18-50 ns a value on this project's AMD EPYC (Zen 4), this ~3. Values of _SMALL or fewer,
    or with a NaN or ±inf (which have no bin), are sorted outright."""
    n = x.shape[0]
    k = ranks.shape[0]
    out = np.empty(k)
    lo = hi = np.float64(x[0])
    finite = True
    if n > _SMALL:
        for i in range(n):
            w = np.float64(x[i])
            finite &= abs(w) < np.inf  # NaN fails too
            lo = min(lo, w)
            hi = max(hi, w)
    if n <= _SMALL or not finite:  # np.sort orders NaN and ±inf as NumPy does
        s = np.sort(x)
        for j in range(k):
            out[j] = s[ranks[j]]
        return out
    if lo == hi:
        out[:] = lo
        return out
    order = np.argsort(ranks)
    nb = min(_BINS, max(64, n // 4))  # about four values a bin: the tables cost no more than the data
    scale = nb / (hi - lo)
    before = np.zeros(nb + 1, np.int64)  # before[b]: the values in the bins before b
    for i in range(n):
        before[min(int((np.float64(x[i]) - lo) * scale), nb - 1) + 1] += 1
    for b in range(nb):
        before[b + 1] += before[b]
    bin_of = np.empty(k, np.int64)
    slot = np.full(nb, -1, np.int64)
    n_slots = 0
    b = 0
    for j in order:  # ascending ranks: the bins in order
        while before[b + 1] <= ranks[j]:
            b += 1
        bin_of[j] = b
        if slot[b] < 0:
            slot[b] = n_slots
            n_slots += 1
    # The values of the needed bins, gathered in one pass, each bin's run contiguous.
    start = np.zeros(n_slots + 1, np.int64)
    for b in range(nb):
        if slot[b] >= 0:
            start[slot[b] + 1] = before[b + 1] - before[b]
    for q in range(n_slots):
        start[q + 1] += start[q]
    buf = np.empty(start[n_slots], x.dtype)
    fill = start[:n_slots].copy()
    for i in range(n):
        q = slot[min(int((np.float64(x[i]) - lo) * scale), nb - 1)]
        if q >= 0:
            buf[fill[q]] = x[i]
            fill[q] += 1
    for q in range(n_slots):
        if start[q + 1] - start[q] <= _SORT_BIN:
            buf[start[q] : start[q + 1]].sort()
    for j in range(k):
        b = bin_of[j]
        seg = buf[start[slot[b]] : start[slot[b] + 1]]
        r = ranks[j] - before[b]
        # A crowded bin (a flat top face puts thousands of heights in the last one) is selected in, not sorted.
        out[j] = seg[r] if seg.shape[0] <= _SORT_BIN else np.partition(seg, r)[r]
    return out


@_jit
def _core_and_median(x, lo_pct, hi_pct):
    """(np.percentile(x, lo_pct), np.percentile(x, hi_pct), np.sort(x)[n // 2]) of x (n ≥ 1,) as
    float64, 'linear' percentiles bit for bit, from five order statistics (_order_stats)."""
    n = x.shape[0]
    i_lo, i_lo1 = _percentile_ranks(n, lo_pct)
    i_hi, i_hi1 = _percentile_ranks(n, hi_pct)
    v = _order_stats(x, np.array([i_lo, i_lo1, i_hi, i_hi1, n // 2], np.int64))
    return _percentile_of(v[0], v[1], n, lo_pct), _percentile_of(v[2], v[3], n, hi_pct), v[4]


@_jit
def _gap_fences(x, med, g, c_lo, c_hi):
    """The run of x around the median value med in which no gap between neighbours exceeds g, clamped
    to [c_lo, c_hi] (the rule's fences for one axis), as (low, high, ok), without sorting x.

    Values in [c_lo, c_hi] go into buckets g/2 wide: two values of one bucket differ by less than g,
    so every gap > g lies between the largest value of a non-empty bucket and the smallest of the next
    one (or the largest value below c_lo, the smallest above c_hi). Walking the buckets from med's
    outwards finds the same gaps as walking the sorted values: the same float64 differences of the
    same neighbours. ok is False (the caller sorts) when g is not positive, med is outside the clamp,
    the buckets would outnumber the values (a rule set with gap_frac = 0), or x holds NaN or ±inf."""
    n = x.shape[0]
    if not (g > 0 and c_lo <= med <= c_hi):
        return 0.0, 0.0, False
    width = g / 2
    span = (c_hi - c_lo) / width
    if not span < 4 * n + 64:
        return 0.0, 0.0, False
    nb = int(span) + 1
    inv = 1.0 / width
    b_min = np.full(nb, np.inf)
    b_max = np.full(nb, -np.inf)
    below = -np.inf
    above = np.inf
    finite = True
    for i in range(n):
        v = np.float64(x[i])
        if v < c_lo:
            below = max(below, v)
            finite &= v > -np.inf
        elif v > c_hi:
            above = min(above, v)
            finite &= v < np.inf
        elif v == v:
            b = min(int((v - c_lo) * inv), nb - 1)
            b_min[b] = min(b_min[b], v)
            b_max[b] = max(b_max[b], v)
        else:  # NaN: no bucket
            finite = False
    if not finite:
        return 0.0, 0.0, False
    km = min(int((med - c_lo) * inv), nb - 1)
    # Down: the lowest value reached from med without crossing a gap > g (−inf: below c_lo).
    cur = b_min[km]
    low = -np.inf
    found = False
    for b in range(km - 1, -1, -1):
        if b_max[b] > -np.inf:
            if cur - b_max[b] > g:
                low, found = cur, True
                break
            cur = b_min[b]
    if not found:
        low = cur if below == -np.inf or cur - below > g else -np.inf
    cur = b_max[km]
    high = np.inf
    found = False
    for b in range(km + 1, nb):
        if b_min[b] < np.inf:
            if b_min[b] - cur > g:
                high, found = cur, True
                break
            cur = b_max[b]
    if not found:
        high = cur if above == np.inf or above - cur > g else np.inf
    return max(low, c_lo), min(high, c_hi), True


@_jit
def _trim_fences_unsorted(cols, lo_pct, hi_pct, gap_frac, gap_k, min_gap_m, cap):
    """_trim_fences of cols (3, n) itself, not sorted: the same (fences, core), bit for bit, from
    five order statistics per axis (_core_and_median) and a bucket walk (_gap_fences). ok is False
    when an axis needs the sorted values (_gap_fences) or holds a non-finite value."""
    n = cols.shape[1]
    fences = np.empty((2, 3))
    core = np.empty((2, 3))
    if n < 3:
        fences[0] = -np.inf
        fences[1] = np.inf
        return fences, fences.copy(), True
    for a in range(3):
        q_lo, q_hi, med = _core_and_median(cols[a], lo_pct, hi_pct)
        core[0, a] = q_lo
        core[1, a] = q_hi
        spread = q_hi - q_lo
        g = max(max(gap_frac, gap_k / n) * spread, min_gap_m)
        lo, hi, ok = _gap_fences(cols[a], med, g, q_lo - cap * spread, q_hi + cap * spread)
        if not ok:
            return fences, core, False
        fences[0, a] = lo
        fences[1, a] = hi
    return fences, core, True


def _trim(cols: np.ndarray, trim: Trim, footprint_m: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(inlier mask (n,) bool, percentile core (2, 3)) of one object's columns cols (3, n) (module doc);
    footprint_m: one pixel's size at the object's distance, 0 when unknown."""
    min_gap = max(trim.min_gap_m, trim.pixel_gap_k * footprint_m)
    args = (trim.lo_pct, trim.hi_pct, trim.gap_frac, trim.gap_k, min_gap, trim.cap)
    # float32 sorts keep the order and values of a float64 sort, so nothing is lost. Where NumPy sorts
    # at SIMD speed the sort is the faster way (on this project's Xeon, 3 objects of 5-26 k points: 0.46
    # ms against the selection's 1.06); where it sorts at scalar speed (18-50 ns a value, measured on an
    # AMD EPYC), the selection is, and the sort serves the values it cannot bucket.
    ok = False
    if not kernels.sort_is_fast():
        fences, core, ok = _trim_fences_unsorted(cols, *args)
    if not ok:
        fences, core = _trim_fences(np.sort(cols, axis=1), *args)
    return _inside(cols, fences), core


@_jit
def _ranges(cols, cx, cy, cz):
    """Distances (n,) float64 of the points cols (3, n) from (cx, cy, cz)."""
    n = cols.shape[1]
    d = np.empty(n)
    for i in range(n):
        dx, dy, dz = cols[0, i] - cx, cols[1, i] - cy, cols[2, i] - cz
        d[i] = np.sqrt(dx * dx + dy * dy + dz * dz)
    return d


def _median_range(cols, cx, cy, cz):
    """Median distance of the points cols (3, n ≥ 1) from (cx, cy, cz), float64: np.median's value,
    bit for bit, selected by NumPy (kernels.median: numba's np.median cost 17-19 ns a point on 16-106 k
    points on this project's Intel VM, _order_stats 5-6, NumPy's SIMD selection ~2)."""
    return kernels.median(_ranges(cols, float(cx), float(cy), float(cz)))


def _float_points(points: np.ndarray) -> np.ndarray:
    """points as a C-contiguous float32 or float64 array (other dtypes become float64)."""
    p = np.asarray(points)
    return np.ascontiguousarray(p if p.dtype in (np.float32, np.float64) else p.astype(np.float64))


def inlier_mask(points: np.ndarray, trim: Trim = Trim()) -> np.ndarray:
    """Robust inliers of one object's points: (N, 3) finite metres → (N,) bool (rule: module doc)."""
    return _trim(np.ascontiguousarray(_float_points(points).T), trim)[0]


@_jit
def _group_by_id(inst, n_ids):
    """Stable counting sort of the points by id, ids in [0, n_ids) (negative: none).

    Returns (order, ids, starts, counts): order lists the point indices grouped by id, ascending,
    each group in point order; the group of ids[g] is order[starts[g] : starts[g] + counts[g]].
    One pass over all points (its branch is predictable on labels in pixel order, which come in
    runs), then one over the labelled ones.
    """
    sel = np.empty(inst.shape[0], np.int64)  # only the first m entries are written (and paged in)
    counts = np.zeros(n_ids, np.int64)
    m = 0
    for i in range(inst.shape[0]):
        v = inst[i]
        if v >= 0:
            sel[m] = i
            m += 1
            counts[v] += 1
    pos = np.empty(n_ids, np.int64)
    total = 0
    for v in range(n_ids):
        pos[v] = total
        total += counts[v]
    ids = np.flatnonzero(counts)
    starts = pos[ids]
    order = np.empty(m, np.int64)
    for i in sel[:m]:
        v = inst[i]
        order[pos[v]] = i
        pos[v] += 1
    return order, ids, starts, counts[ids]


def _group_sparse(inst: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """_group_by_id for ids too large for a counting table: a stable argsort of the labelled points."""
    sel = np.flatnonzero(inst >= 0)
    order = sel[np.argsort(inst[sel], kind="stable")]
    keys = inst[order]
    starts = np.flatnonzero(np.diff(keys, prepend=keys[:1] - 1))
    return order, keys[starts], starts, np.diff(np.append(starts, keys.size))


@_jit
def _gather_finite(points, idx):
    """Columns (3, m) of the rows idx of points (N, 3) whose three coordinates are all finite, in idx order."""
    cols = np.empty((3, idx.shape[0]), points.dtype)
    m = 0
    for i in idx:
        x, y, z = points[i, 0], points[i, 1], points[i, 2]
        if np.isfinite(x) and np.isfinite(y) and np.isfinite(z):
            cols[0, m] = x
            cols[1, m] = y
            cols[2, m] = z
            m += 1
    return cols if m == idx.shape[0] else cols[:, :m].copy()


@_jit
def _kept_extents(cols, keep, k):
    """Per-axis (min, max), each (3,) float64, of the k ≥ 1 kept columns of cols (3, n); their x, y
    relative to the first kept point as (2, k) float32 (the difference taken in float64, then
    rounded), and that origin (2,) float64."""
    first = 0
    while not keep[first]:
        first += 1
    ox, oy = np.float64(cols[0, first]), np.float64(cols[1, first])
    # Scalar running extents (in the input dtype: exact) stay in registers.
    x0 = x1 = cols[0, first]
    y0 = y1 = cols[1, first]
    z0 = z1 = cols[2, first]
    xy = np.empty((2, k), np.float32)
    j = 0
    for i in range(first, cols.shape[1]):
        if keep[i]:
            x, y, z = cols[0, i], cols[1, i], cols[2, i]
            x0, x1 = min(x0, x), max(x1, x)
            y0, y1 = min(y0, y), max(y1, y)
            z0, z1 = min(z0, z), max(z1, z)
            xy[0, j] = np.float64(x) - ox
            xy[1, j] = np.float64(y) - oy
            j += 1
    lo = np.array([x0, y0, z0], np.float64)
    hi = np.array([x1, y1, z1], np.float64)
    return lo, hi, xy, np.array([ox, oy])


def object_boxes(
    points_world: np.ndarray,
    instance: np.ndarray,
    min_points: int = 20,
    trim: Trim = Trim(),
    camera_center: Sequence[float] | None = None,
    pixel_angle_rad: float | None = None,
) -> list[dict]:
    """3D boxes of every instance's points.

    points_world: (N, 3) float32 points in the z-up world frame, metres (float64 is kept as is).
    instance: (N,) int instance id per point (−1 = none, ignored). min_points: instances with
    fewer (finite) points get no box. trim: the robust trimming rule (module doc).
    camera_center (3,) in the world (t of P_world = R·P_cam + t) and pixel_angle_rad (1/f, f the
    smaller focal length in pixels): with both, gaps of a few pixels' footprint at each object's
    distance are never cut (Trim.pixel_gap_k); the lift passes them.

    Returns one dict per instance id present, sorted by id: `instance`, `n_points` (all its
    points), `n_inliers`, `aabb` {center (3,), size (3,)}, `yaw_box` {center (3,),
    size (length, width, height), yaw (rad, [−π/2, π/2))}, `height_m` (top − bottom of the
    inliers), `reason` (None, or why the boxes are None or how the inliers were chosen). Points
    are grouped once (a counting sort); the per-instance work touches only that instance's points.
    The aabb is the exact min/max of the inliers, the yaw box their minimum-area rectangle (module doc:
    its one tie-break).
    """
    pts = np.asarray(points_world)
    inst = np.asarray(instance).ravel()
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise GeometryError(f"points_world must be (N, 3), got {pts.shape}")
    if inst.shape[0] != pts.shape[0]:
        raise GeometryError(f"instance has {inst.shape[0]} entries for {pts.shape[0]} points")
    if not np.issubdtype(inst.dtype, np.integer):
        raise GeometryError(f"instance must be an integer array, got {inst.dtype}")
    if min_points < 1:
        raise GeometryError(f"min_points must be ≥ 1, got {min_points}")

    top = int(inst.max(initial=-1))
    if top < 0:
        return []
    if top < inst.size + 65536:  # the counting table stays within the size of the input
        dense = inst if inst.dtype in (np.int32, np.int64) else inst.astype(np.int64)
        order, ids, starts, counts = _group_by_id(dense, top + 1)
    else:
        order, ids, starts, counts = _group_sparse(inst)
    pts = _float_points(pts)
    if (camera_center is None) != (pixel_angle_rad is None):
        raise GeometryError("camera_center and pixel_angle_rad go together")
    if pixel_angle_rad is not None:
        cc = np.asarray(camera_center, dtype=np.float64).ravel()
        if (
            cc.shape != (3,)
            or not np.all(np.isfinite(cc))
            or not (np.isfinite(pixel_angle_rad) and pixel_angle_rad > 0)
        ):
            raise GeometryError(
                f"need a finite (3,) camera_center and pixel_angle_rad > 0, got {cc}, {pixel_angle_rad}"
            )
    out: list[dict] = []
    for iid, s, n in zip(ids.tolist(), starts.tolist(), counts.tolist(), strict=True):
        entry: dict = {
            "instance": int(iid),
            "n_points": int(n),
            "n_inliers": 0,
            "aabb": None,
            "yaw_box": None,
            "height_m": None,
            "reason": None,
        }
        if n < min_points:
            entry["reason"] = f"only {n} points (< min_points={min_points})"
            out.append(entry)
            continue
        cols = _gather_finite(pts, order[s : s + n])  # (3, m), the input dtype: no float64 copy
        m = cols.shape[1]
        if m < min_points:
            entry["reason"] = f"only {m} finite points (< min_points={min_points})"
            out.append(entry)
            continue
        footprint = 0.0 if pixel_angle_rad is None else float(_median_range(cols, *cc)) * pixel_angle_rad
        keep, core = _trim(cols, trim, footprint)
        k = int(np.count_nonzero(keep))
        if k < 3 <= m:
            # The per-axis runs around the median can fail to overlap on a split object (two
            # clusters an occluder cut apart); fall back to the plain percentile core.
            keep = _inside(cols, core)
            k = int(np.count_nonzero(keep))
            entry["reason"] = "trimming runs did not overlap; used the percentile core"
            if k == 0:
                keep[:] = True
                k = m
                entry["reason"] = "trimming runs did not overlap and the percentile core is empty; used all points"
        entry["n_inliers"] = k
        # The rectangle works in float32 relative to an inlier: that resolves ~0.1 µm per metre of
        # object extent wherever the scene lies; absolute float32 coordinates would not.
        lo, hi, xy, origin = _kept_extents(cols, keep, k)
        entry.update(_box_dicts(lo, hi, _min_area_rect(xy, origin)))
        out.append(entry)
    return out


@_jit
def _box_depths(depth, valid, r0, r1, c0, c1):
    """The depths of depth[r0:r1, c0:c1] that are valid, finite and > 0, row by row, as (n,) of depth's dtype.

    A row whose every depth is kept (most rows of most boxes) is copied by a loop that vectorises;
    the others are compacted value by value."""
    w = c1 - c0
    out = np.empty((r1 - r0) * w, depth.dtype)
    n = 0
    for i in range(r0, r1):
        d, v = depth[i, c0:c1], valid[i, c0:c1]
        good = 0
        for j in range(w):
            x = d[j]
            good += v[j] & (x > 0) & (x < np.inf)
        o = out[n : n + w]
        if good == w:
            for j in range(w):
                o[j] = d[j]
        else:
            m = 0
            for j in range(w):
                x = d[j]
                o[m] = x
                m += v[j] & (x > 0) & (x < np.inf)
        n += good
    return out[:n]


def frustum_box(
    bbox_xywh_coco: Sequence[float],
    depth_m: np.ndarray,
    valid: np.ndarray,
    K: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    lo_pct: float = 5.0,
    hi_pct: float = 95.0,
) -> tuple[dict | None, str | None]:
    """3D box of a boxes-only annotation: the 2D box's frustum between robust depth bounds.

    bbox_xywh_coco: COCO [x, y, w, h] (COCO pixel coordinates, see annotations.py).
    depth_m: (H, W) planar depth in metres; valid: (H, W) bool; K: (3, 3) intrinsics in pixels
    of this depth grid; R (3, 3), t (3,): camera → world, P_world = R·P_cam + t (z up).
    lo_pct, hi_pct: percentiles of the valid depths inside the box taken as d_min and d_max.

    The eight corners are the box's continuous OpenCV edges (u0, v0, u1, v1) = (x − 0.5,
    y − 0.5, x + w − 0.5, y + h − 0.5), clipped to the image, back-projected at d_min and at
    d_max (P_cam = d · K⁻¹ [u v 1]ᵀ) and moved to the world.
    Returns (box, None) with box = {aabb, yaw_box, height_m, depth_min_m, depth_max_m,
    n_valid, corners_world (8 × 3 list: 4 near corners u0v0, u1v0, u1v1, u0v1, then the far
    ones)}, or (None, reason) when the box has no pixel in the image or no valid depth.
    Raises GeometryError for malformed inputs.
    """
    depth = np.asarray(depth_m)
    valid = np.asarray(valid, dtype=bool)
    if depth.ndim != 2 or valid.shape != depth.shape:
        raise GeometryError(f"depth_m must be (H, W) and valid the same shape, got {depth.shape}, {valid.shape}")
    K = np.asarray(K, dtype=np.float64)
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64).ravel()
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0 or K[2, 2] == 0:
        raise GeometryError(f"K must be a finite 3x3 intrinsics matrix, got {K.tolist()}")
    if R.shape != (3, 3) or t.shape != (3,) or not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        raise GeometryError(f"R must be finite 3x3 and t finite (3,), got shapes {R.shape}, {t.shape}")
    if not (0 <= lo_pct <= hi_pct <= 100):
        raise GeometryError(f"need 0 ≤ lo_pct ≤ hi_pct ≤ 100, got {lo_pct}, {hi_pct}")
    h, w = depth.shape
    rs, cs = coco_bbox_to_pixel_slice(bbox_xywh_coco, h, w)  # raises on a non-finite box
    if rs.stop == rs.start or cs.stop == cs.start:
        return None, f"bbox {list(bbox_xywh_coco)} covers no pixel of the {w}x{h} depth map"
    depth = depth if depth.dtype in (np.float32, np.float64) else depth.astype(np.float64)
    d = _box_depths(depth, valid, rs.start, rs.stop, cs.start, cs.stop)
    if d.size == 0:
        return None, "no valid depth inside the bbox"
    # np.percentile's 'linear' rule needs two order statistics per percentile: a selection of just
    # those ranks (in the input dtype, whose order and values a float64 copy would keep; np.partition
    # took ~5x as long here) gives them, interpolated as np.percentile does, bit for bit.
    d_min, d_max, _ = _core_and_median(d, float(lo_pct), float(hi_pct))

    u0, v0, u1, v1 = coco_bbox_to_cv_xyxy(bbox_xywh_coco)
    u0, u1 = np.clip([u0, u1], -0.5, w - 0.5)
    v0, v1 = np.clip([v0, v1], -0.5, h - 0.5)
    uv1 = np.array([[u0, v0, 1.0], [u1, v0, 1.0], [u1, v1, 1.0], [u0, v1, 1.0]])
    rays = np.linalg.solve(K, uv1.T).T  # (4, 3), each with z = 1 for a standard K
    rays /= rays[:, 2:3]  # planar depth: scale so that z = 1, then z = d
    corners_cam = np.concatenate([rays * d_min, rays * d_max])  # (8, 3)
    corners_world = transform(corners_cam, R, t).astype(np.float64)
    box = _box_dicts(corners_world.min(axis=0), corners_world.max(axis=0), yaw_box_xy(corners_world[:, :2]))
    box.update(
        depth_min_m=d_min,
        depth_max_m=d_max,
        n_valid=int(d.size),
        corners_world=corners_world.tolist(),
    )
    return box, None
