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

    g = max(gap_frac · spread, gap_k · spread / n, min_gap_m),   spread = q_hi − q_lo

(q the lo/hi percentiles, default 2nd/98th; n the object's point count), clamped to
[q_lo − cap · spread, q_hi + cap · spread]. A point outside the run on any axis is dropped.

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
   (tens of points, whose natural gaps are about spread/n) from being cut apart.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from operators.geometry.annotations import coco_bbox_to_cv_xyxy, coco_bbox_to_pixel_slice
from operators.geometry.errors import GeometryError
from operators.geometry.projection import transform


def _wrap_half_turn(angle: float) -> float:
    """Angle in radians → [−π/2, π/2)."""
    return float((angle + np.pi / 2) % np.pi - np.pi / 2)


def yaw_box_xy(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Minimum-area rectangle of (N, 2) horizontal points (metres, world x/y).

    Returns (center (2,) float64, size (2,) float64 = (length, width) with length ≥ width,
    yaw: direction of the length side from +x, counter-clockwise, in [−π/2, π/2)).
    Uses cv2.minAreaRect on float32 coordinates relative to the mean (keeps float32 precision
    for scenes far from the origin); the yaw comes from the rectangle's corner points, not from
    minAreaRect's angle, whose convention has changed between OpenCV versions.
    """
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    if xy.shape[0] == 0:
        raise GeometryError("yaw_box_xy needs at least one point")
    mean = xy.mean(axis=0)
    rect = cv2.minAreaRect((xy - mean).astype(np.float32))
    corners = cv2.boxPoints(rect).astype(np.float64)  # (4, 2), consecutive corners
    e0 = corners[1] - corners[0]
    e1 = corners[2] - corners[1]
    l0, l1 = float(np.hypot(*e0)), float(np.hypot(*e1))
    long_edge = e0 if l0 >= l1 else e1
    yaw = _wrap_half_turn(float(np.arctan2(long_edge[1], long_edge[0])))
    center = corners.mean(axis=0) + mean
    return center, np.array([max(l0, l1), min(l0, l1)]), yaw


def _box_dicts(p: np.ndarray) -> dict:
    """aabb, yaw_box and height_m of (N, 3) float64 world points (N ≥ 1)."""
    lo, hi = p.min(axis=0), p.max(axis=0)
    c_xy, s_xy, yaw = yaw_box_xy(p[:, :2])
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
    objects); min_gap_m: gaps up to this many metres are never cut; cap: farthest the box may
    reach beyond the core, as a fraction of the spread.
    """

    lo_pct: float = 2.0
    hi_pct: float = 98.0
    gap_frac: float = 0.05
    gap_k: float = 16.0
    min_gap_m: float = 0.02
    cap: float = 0.5

    def __post_init__(self) -> None:
        if not (0 <= self.lo_pct < self.hi_pct <= 100):
            raise GeometryError(f"Trim needs 0 ≤ lo_pct < hi_pct ≤ 100, got {self.lo_pct}, {self.hi_pct}")
        if min(self.gap_frac, self.gap_k, self.min_gap_m, self.cap) < 0:
            raise GeometryError(f"Trim parameters must be ≥ 0, got {self}")


def inlier_mask(points: np.ndarray, trim: Trim = Trim()) -> np.ndarray:
    """Robust inliers of one object's points: (N, 3) finite metres → (N,) bool (rule: module doc)."""
    p = np.asarray(points, dtype=np.float64)
    n = p.shape[0]
    if n < 3:
        return np.ones(n, dtype=bool)
    s = np.sort(p, axis=0)  # (N, 3), each axis sorted on its own
    q = np.percentile(s, [trim.lo_pct, trim.hi_pct], axis=0)  # (2, 3)
    spread = q[1] - q[0]
    g = np.maximum(np.maximum(trim.gap_frac, trim.gap_k / n) * spread, trim.min_gap_m)  # (3,)
    big = np.diff(s, axis=0) > g  # (N-1, 3): big[j] is the gap between s[j] and s[j+1]
    m = n // 2
    ar = np.arange(n - 1)[:, None]
    # Lower end: just above the last big gap below the median; upper: the first big gap above it.
    last_below = np.where(big[:m], ar[:m], -1).max(axis=0)  # (3,), −1 = none
    first_above = np.where(big[m:], ar[m:], n - 1).min(axis=0)  # (3,), n−1 = none
    axes = np.arange(3)
    lo = np.maximum(s[last_below + 1, axes], q[0] - trim.cap * spread)
    hi = np.minimum(s[first_above, axes], q[1] + trim.cap * spread)
    return np.all((p >= lo) & (p <= hi), axis=1)


def object_boxes(
    points_world: np.ndarray,
    instance: np.ndarray,
    min_points: int = 20,
    trim: Trim = Trim(),
) -> list[dict]:
    """3D boxes of every instance's points.

    points_world: (N, 3) float32 points in the z-up world frame, metres. instance: (N,) int
    instance id per point (−1 = none, ignored). min_points: instances with fewer points get
    no box. trim: the robust trimming rule (module doc).

    Returns one dict per instance id present, sorted by id: `instance`, `n_points` (all its
    points), `n_inliers`, `aabb` {center (3,), size (3,)}, `yaw_box` {center (3,),
    size (length, width, height), yaw (rad, [−π/2, π/2))}, `height_m` (top − bottom of the
    inliers), `reason` (None, or why the boxes are None). Points are grouped once with a
    stable argsort; the per-instance work touches only that instance's points.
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

    sel = np.flatnonzero(inst >= 0)
    order = sel[np.argsort(inst[sel], kind="stable")]
    keys = inst[order]
    starts = np.flatnonzero(np.diff(keys, prepend=keys[:1] - 1)) if keys.size else keys
    counts = np.diff(np.append(starts, keys.size))
    ids = keys[starts]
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
        # float64 for the statistics: percentiles and extents of a few thousand float32 points
        # are cheap, and it keeps sub-millimetre sizes exact far from the origin.
        p = pts[order[s : s + n]].astype(np.float64)
        finite = np.all(np.isfinite(p), axis=1)
        p = p[finite]
        if p.shape[0] < min_points:
            entry["reason"] = f"only {p.shape[0]} finite points (< min_points={min_points})"
            out.append(entry)
            continue
        keep = inlier_mask(p, trim)
        if keep.sum() < 3:
            # The per-axis runs around the median can fail to overlap on a split object (two
            # clusters an occluder cut apart); fall back to the plain percentile core.
            lo, hi = np.percentile(p, [trim.lo_pct, trim.hi_pct], axis=0)
            keep = np.all((p >= lo) & (p <= hi), axis=1)
            entry["reason"] = "trimming runs did not overlap; used the percentile core"
        p = p[keep]
        entry["n_inliers"] = int(p.shape[0])
        entry.update(_box_dicts(p))
        out.append(entry)
    return out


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
    d = depth[rs, cs]
    d = d[valid[rs, cs] & np.isfinite(d) & (d > 0)]
    if d.size == 0:
        return None, "no valid depth inside the bbox"
    d_min, d_max = (float(v) for v in np.percentile(d.astype(np.float64), [lo_pct, hi_pct]))

    u0, v0, u1, v1 = coco_bbox_to_cv_xyxy(bbox_xywh_coco)
    u0, u1 = np.clip([u0, u1], -0.5, w - 0.5)
    v0, v1 = np.clip([v0, v1], -0.5, h - 0.5)
    uv1 = np.array([[u0, v0, 1.0], [u1, v0, 1.0], [u1, v1, 1.0], [u0, v1, 1.0]])
    rays = np.linalg.solve(K, uv1.T).T  # (4, 3), each with z = 1 for a standard K
    rays /= rays[:, 2:3]  # planar depth: scale so that z = 1, then z = d
    corners_cam = np.concatenate([rays * d_min, rays * d_max])  # (8, 3)
    corners_world = transform(corners_cam, R, t).astype(np.float64)
    box = _box_dicts(corners_world)
    box.update(
        depth_min_m=d_min,
        depth_max_m=d_max,
        n_valid=int(d.size),
        corners_world=corners_world.tolist(),
    )
    return box, None
