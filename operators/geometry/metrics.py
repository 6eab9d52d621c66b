"""Error metrics of lifted geometry against ground truth: depth, scale, intrinsics, gravity,
camera height, point clouds and 3D boxes.

Conventions (docs/conventions.md): depth is planar (z) metres; K is 3×3 in pixels of the image;
g_cam is unit gravity (down) in the OpenCV camera frame; roll/pitch follow GeoCalib's convention
(gravity.roll_pitch_from_g_cam). Every error is "prediction − ground truth" where it has a sign.
Functions return plain floats/dicts so results serialise to JSON directly; an undefined metric
(no valid pixel, an empty cloud) is NaN rather than an exception, because an evaluation
aggregates over frames where some metrics do not apply.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np

from operators.geometry.camera import K_as_3x3, fov_deg_of_K
from operators.geometry.errors import GeometryError
from operators.geometry.gravity import angle_between_deg, roll_pitch_from_g_cam

NAN = float("nan")


def _same_shape(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray | None) -> np.ndarray:
    """(H, W) bool of pixels where both maps hold a finite positive depth (and `valid`)."""
    if pred.shape != gt.shape or pred.ndim != 2:
        raise GeometryError(f"predicted {pred.shape} and true {gt.shape} depth must be the same (H, W)")
    ok = np.isfinite(gt) & (gt > 0) & np.isfinite(pred) & (pred > 0)
    if valid is not None:
        v = np.asarray(valid, dtype=bool)
        if v.shape != gt.shape:
            raise GeometryError(f"valid mask {v.shape} must match the depth maps {gt.shape}")
        ok &= v
    return ok


def depth_metrics(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray | None = None) -> dict:
    """Standard monocular-depth errors of `pred` against `gt` over the valid ground-truth pixels.

    pred, gt: (H, W) planar depth in metres (0 / non-finite = no value); valid: optional (H, W)
    bool restricting the pixels (e.g. a range cap). A pixel counts when gt and pred are both
    finite and > 0 there.
    Returns {abs_rel: mean |p − g| / g, rmse: sqrt(mean (p − g)²) in metres, delta1: fraction
    with max(p/g, g/p) < 1.25, n: pixels used, coverage: n / ground-truth-valid pixels (how much
    of the GT the prediction covers — a filtered scene drops edges and far points)}.
    All NaN (n = 0) when no pixel qualifies. Computed in float64: sums over ~10⁶ pixels.
    """
    p = np.asarray(pred, dtype=np.float64)
    g = np.asarray(gt, dtype=np.float64)
    ok = _same_shape(p, g, valid)
    gt_ok = np.isfinite(g) & (g > 0)
    if valid is not None:
        gt_ok &= np.asarray(valid, dtype=bool)
    n, n_gt = int(ok.sum()), int(gt_ok.sum())
    if n == 0:
        return {"abs_rel": NAN, "rmse": NAN, "delta1": NAN, "n": 0, "coverage": 0.0 if n_gt else NAN}
    pv, gv = p[ok], g[ok]
    ratio = np.maximum(pv / gv, gv / pv)
    return {
        "abs_rel": float(np.mean(np.abs(pv - gv) / gv)),
        "rmse": float(np.sqrt(np.mean((pv - gv) ** 2))),
        "delta1": float(np.mean(ratio < 1.25)),
        "n": n,
        "coverage": n / n_gt,
    }


def scale_factor_error(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray | None = None) -> float:
    """How much `pred` is globally scaled against `gt`: median(pred / gt) − 1 (signed, relative).

    pred, gt: (H, W) planar metres; valid as in depth_metrics. A map 20 % too deep everywhere
    gives +0.2; noise without bias gives ~0 (the median ignores it). NaN with no valid pixel.
    """
    p = np.asarray(pred, dtype=np.float64)
    g = np.asarray(gt, dtype=np.float64)
    ok = _same_shape(p, g, valid)
    if not ok.any():
        return NAN
    return float(np.median(p[ok] / g[ok]) - 1.0)


def relative_error(estimate: float, truth: float) -> float:
    """estimate / truth − 1 (signed relative error of a positive quantity: a scale, a focal)."""
    if not (math.isfinite(truth) and truth > 0):
        raise GeometryError(f"the true value must be positive and finite, got {truth}")
    return float(estimate) / float(truth) - 1.0


def intrinsics_errors(K_pred: object, K_gt: object, width: int, height: int) -> dict:
    """Errors of predicted intrinsics against the true ones, on a width × height image.

    K_pred, K_gt: 3×3 (or [fx, fy, cx, cy]) in pixels of the same image.
    Returns {fx_rel, fy_rel: fx/fx_gt − 1, fy/fy_gt − 1; focal_rel: their mean (a K 10 % too
    long gives +0.1); pp_px: distance between the principal points in pixels; hfov_deg,
    vfov_deg: FoV(pred) − FoV(gt) in degrees across W and H (negative when the focal is too
    long)}.
    """
    Kp, Kg = K_as_3x3(K_pred), K_as_3x3(K_gt)
    fx_rel = relative_error(Kp[0, 0], Kg[0, 0])
    fy_rel = relative_error(Kp[1, 1], Kg[1, 1])
    hp, vp, _ = fov_deg_of_K(Kp, width, height)
    hg, vg, _ = fov_deg_of_K(Kg, width, height)
    return {
        "fx_rel": fx_rel,
        "fy_rel": fy_rel,
        "focal_rel": 0.5 * (fx_rel + fy_rel),
        "pp_px": float(np.hypot(Kp[0, 2] - Kg[0, 2], Kp[1, 2] - Kg[1, 2])),
        "hfov_deg": hp - hg,
        "vfov_deg": vp - vg,
    }


def _wrap_deg(a: float) -> float:
    """Angle in degrees → (−180, 180]."""
    w = (a + 180.0) % 360.0 - 180.0
    return 180.0 if w == -180.0 else w


def gravity_errors(g_pred: np.ndarray, g_gt: np.ndarray) -> dict:
    """Errors of a predicted gravity direction against the true one (both (3,) in the camera frame,
    any length). Returns {angle_deg: the angle between them (≥ 0); roll_deg, pitch_deg: roll(pred)
    − roll(gt) and pitch(pred) − pitch(gt) in degrees, wrapped to (−180, 180], GeoCalib's
    convention}. The angle is the rotation-free figure; roll/pitch tell which way it is off."""
    rp, pp = roll_pitch_from_g_cam(np.asarray(g_pred, dtype=np.float64))
    rg, pg = roll_pitch_from_g_cam(np.asarray(g_gt, dtype=np.float64))
    return {
        "angle_deg": angle_between_deg(g_pred, g_gt),
        "roll_deg": _wrap_deg(math.degrees(rp - rg)),
        "pitch_deg": _wrap_deg(math.degrees(pp - pg)),
    }


def voxel_centroids(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """(M, 3) float64 centroids of the occupied cells of a voxel grid anchored at the origin.

    points: (N, 3) metres, any frame; voxel_m: cell edge in metres. A fixed anchor (not the
    cloud's minimum) puts two clouds in the same cells, so identical clouds downsample to
    identical centroids and their Chamfer distance stays exactly 0.
    """
    if not voxel_m > 0:
        raise GeometryError(f"voxel size must be positive, got {voxel_m}")
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    p = p[np.all(np.isfinite(p), axis=1)]
    if len(p) == 0:
        return np.zeros((0, 3))
    q = np.floor(p / voxel_m).astype(np.int64)
    q -= q.min(axis=0)  # a per-cloud offset only renumbers the cells; the grouping stays anchored
    dims = q.max(axis=0) + 1
    keys = (q[:, 0] * dims[1] + q[:, 1]) * dims[2] + q[:, 2]  # 1-D keys: np.unique(axis=0) is ~20x slower
    _, inv, counts = np.unique(keys, return_inverse=True, return_counts=True)
    sums = np.stack([np.bincount(inv, weights=p[:, k], minlength=len(counts)) for k in range(3)], axis=1)
    return sums / counts[:, None]


def chamfer_distance(pred: np.ndarray, gt: np.ndarray, voxel_m: float | None = 0.05) -> dict:
    """Symmetric Chamfer distance between two point clouds in the same frame (metres).

    pred: (N, 3), gt: (M, 3) metres. Both are first reduced to voxel centroids (voxel_m; None
    = use the points as given) — a depth map's cloud has ~10⁵–10⁶ points, and distances below
    the voxel size are not what this figure is for.
    Returns {accuracy: mean distance of pred points to their nearest gt point; completeness:
    mean distance of gt points to their nearest pred point; chamfer: (accuracy + completeness)/2;
    n_pred, n_gt: the points compared}. NaN when either cloud is empty.
    """
    from scipy.spatial import cKDTree

    a = np.asarray(pred, dtype=np.float64).reshape(-1, 3)
    b = np.asarray(gt, dtype=np.float64).reshape(-1, 3)
    if voxel_m is not None:
        a, b = voxel_centroids(a, voxel_m), voxel_centroids(b, voxel_m)
    else:
        a, b = a[np.all(np.isfinite(a), axis=1)], b[np.all(np.isfinite(b), axis=1)]
    if len(a) == 0 or len(b) == 0:
        return {"accuracy": NAN, "completeness": NAN, "chamfer": NAN, "n_pred": len(a), "n_gt": len(b)}
    acc = float(cKDTree(b).query(a, k=1)[0].mean())
    comp = float(cKDTree(a).query(b, k=1)[0].mean())
    return {
        "accuracy": acc,
        "completeness": comp,
        "chamfer": 0.5 * (acc + comp),
        "n_pred": len(a),
        "n_gt": len(b),
    }


def aabb_of_points(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(center (3,), size (3,)) of the axis-aligned box of (N ≥ 1, 3) points, in their frame."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(p) == 0 or not np.all(np.isfinite(p)):
        raise GeometryError("aabb_of_points needs at least one finite point")
    lo, hi = p.min(axis=0), p.max(axis=0)
    return (lo + hi) / 2.0, hi - lo


def box_center_error(center_pred: np.ndarray, center_gt: np.ndarray) -> float:
    """Euclidean distance between two (3,) box centres in the same frame, metres."""
    a = np.asarray(center_pred, dtype=np.float64).reshape(3)
    b = np.asarray(center_gt, dtype=np.float64).reshape(3)
    return float(np.linalg.norm(a - b))


def aabb_iou(center_a: np.ndarray, size_a: np.ndarray, center_b: np.ndarray, size_b: np.ndarray) -> float:
    """Intersection over union of two axis-aligned 3D boxes in the same frame.

    center_*, size_*: (3,) metres (size = full edge lengths, ≥ 0). 0 for disjoint boxes; NaN when
    both boxes have zero volume (the ratio is undefined).
    """
    ca, sa = np.asarray(center_a, dtype=np.float64), np.asarray(size_a, dtype=np.float64)
    cb, sb = np.asarray(center_b, dtype=np.float64), np.asarray(size_b, dtype=np.float64)
    if np.any(sa < 0) or np.any(sb < 0):
        raise GeometryError(f"box sizes must be ≥ 0, got {sa.tolist()} and {sb.tolist()}")
    lo = np.maximum(ca - sa / 2, cb - sb / 2)
    hi = np.minimum(ca + sa / 2, cb + sb / 2)
    inter = float(np.prod(np.clip(hi - lo, 0.0, None)))
    union = float(np.prod(sa) + np.prod(sb) - inter)
    return inter / union if union > 0 else NAN


def summarize(values: Iterable[float | None]) -> dict:
    """{mean, median, n} of the finite values (None and NaN are skipped: metric not defined)."""
    v = np.array([x for x in values if x is not None and math.isfinite(float(x))], dtype=np.float64)
    if v.size == 0:
        return {"mean": NAN, "median": NAN, "n": 0}
    return {"mean": float(v.mean()), "median": float(np.median(v)), "n": int(v.size)}
