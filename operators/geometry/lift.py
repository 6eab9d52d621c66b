"""The CPU lifting operator: calibrated depth + K + gravity + annotations → one 3D scene.

Fusion, back-projection, filtering, normals, the world frame and annotation lifting for one
image, as one function over numpy arrays. The pipeline's fuse/project stage calls it per row.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from operators.geometry import filters
from operators.geometry.errors import GeometryError
from operators.geometry.fusion import Calibration, calibrate
from operators.geometry.gravity import world_frame
from operators.geometry.projection import backproject_map


@dataclass(frozen=True)
class FilterConfig:
    """Which invalid points to drop. Every filter's count is recorded per scene."""

    near_m: float = 0.05
    far_m: float = 80.0
    edge_rtol: float | None = 0.04
    edge_method: str = "planar"
    flying_rtol: float | None = 0.1
    voxel_m: float | None = None
    outlier_std_ratio: float | None = None  # statistical outliers, only on voxel-downsampled clouds
    gravity_sample: int = 20000


@dataclass
class LiftResult:
    """One lifted scene; arrays aligned point by point."""

    coord: np.ndarray  # (N, 3) float32, world metres
    color: np.ndarray  # (N, 3) uint8
    normal: np.ndarray  # (N, 3) float32, world frame
    rows: np.ndarray  # (N,) int32 pixel row of each point
    cols: np.ndarray  # (N,) int32 pixel column
    depth_m: np.ndarray  # (H, W) float32 calibrated depth, 0 = invalid
    world: object  # gravity.WorldFrame
    calibration: Calibration | None
    counts: dict = field(default_factory=dict)


def fuse_depth(
    depth_rel: np.ndarray | None,
    depth_rel_kind: str | None,
    depth_metric: np.ndarray | None,
    valid: np.ndarray | None,
    method: str | None = None,
    trim: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, Calibration | None]:
    """Scale-calibrated depth for one image: (depth_m (H, W) float32, valid (H, W) bool, calibration).

    With both maps the relative one is calibrated against the metric one; with only a metric map
    it is used as is (calibration None). A relative map alone has no scale: an error.
    """
    if depth_rel is not None and depth_metric is not None:
        cal = calibrate(depth_rel, depth_rel_kind or "", depth_metric, valid, method=method, trim=trim)
        return cal.depth_m, cal.valid, cal
    if depth_metric is not None:
        d = np.asarray(depth_metric, dtype=np.float32)
        v = filters.finite_positive(d)
        if valid is not None:
            v &= np.asarray(valid, dtype=bool)
        return np.where(v, d, 0).astype(np.float32), v, None
    if depth_rel is not None:
        raise GeometryError("relative depth without metric depth has no scale: configure a metric_depth stage")
    raise GeometryError("no depth for this image: configure a depth stage")


def lift_depth(
    rgb: np.ndarray,
    depth_m: np.ndarray,
    valid: np.ndarray,
    K: np.ndarray,
    g_cam: np.ndarray | None,
    cfg: FilterConfig = FilterConfig(),
    edge_depth: np.ndarray | None = None,
    gravity_method: str = "given",
    calibration: Calibration | None = None,
    seed: int = 0,
) -> LiftResult:
    """Back-project, filter and align one calibrated depth map.

    rgb: (H, W, 3) uint8; depth_m: (H, W) metres; valid: (H, W) bool; K: (3, 3) in pixels of this
    image; g_cam: (3,) gravity (down) in the camera frame, or None for the floor-plane fallback.
    edge_depth: the map depth edges are detected on (default depth_m; the relative depth keeps
    sharper edges when the metric map is blurry).
    """
    H, W = depth_m.shape
    if rgb.shape[:2] != (H, W):
        raise GeometryError(f"image {rgb.shape[:2]} and depth {(H, W)} sizes differ")
    counts = {"pixels": H * W}
    keep = np.asarray(valid, dtype=bool) & filters.finite_positive(depth_m)
    counts["invalid"] = int(H * W - keep.sum())

    def drop(name: str, bad: np.ndarray) -> None:
        nonlocal keep
        bad = bad & keep
        counts[name] = int(bad.sum())
        keep &= ~bad

    drop("range", ~filters.range_mask(depth_m, cfg.near_m, cfg.far_m))
    if cfg.edge_rtol is not None:
        edges = filters.depth_edges(depth_m if edge_depth is None else edge_depth, keep, cfg.edge_rtol, cfg.edge_method)
        drop("edges", edges)
    if cfg.flying_rtol is not None:
        drop("flying", filters.flying_pixels(depth_m, keep, cfg.flying_rtol))

    pmap = backproject_map(np.where(keep, depth_m, 0), K)
    nmap, nok = filters.normals_from_points(pmap, keep)
    flat = np.flatnonzero(keep)
    if flat.size == 0:
        raise GeometryError("no valid points left after filtering")
    rows, cols = np.divmod(flat, W)
    pts = pmap.reshape(-1, 3)[flat]
    nrm = nmap.reshape(-1, 3)[flat]

    sample = flat.size if flat.size <= cfg.gravity_sample else cfg.gravity_sample
    sub = (
        np.random.default_rng(seed).choice(flat.size, size=sample, replace=False) if sample < flat.size else slice(None)
    )
    # Only grid normals that were really computed may vote for the floor; on sparse depth (LiDAR)
    # almost none are, and the floor search then runs on positions alone.
    nok_s = nok.reshape(-1)[flat][sub]
    nrm_s = np.where(nok_s[:, None], nrm[sub], np.nan) if nok_s.mean() >= 0.2 else None
    frame = world_frame(pts[sub], nrm_s, g_cam, gravity_method=gravity_method, seed=seed)

    R = frame.R.astype(np.float32)
    coord = pts @ R.T
    coord += frame.t.astype(np.float32)
    normal = nrm @ R.T
    color = np.ascontiguousarray(rgb.reshape(-1, 3)[flat])

    sel = None
    if cfg.voxel_m:
        sel = filters.voxel_downsample_indices(coord, cfg.voxel_m)
        counts["voxel"] = int(len(coord) - len(sel))
    if cfg.outlier_std_ratio is not None:
        idx = np.arange(len(coord)) if sel is None else sel
        bad = filters.statistical_outliers(coord[idx], std_ratio=cfg.outlier_std_ratio)
        counts["outliers"] = int(bad.sum())
        sel = idx[~bad]
    if sel is not None:
        coord, normal, color, rows, cols = coord[sel], normal[sel], color[sel], rows[sel], cols[sel]
    counts["kept"] = int(len(coord))
    depth_out = np.where(keep, depth_m, 0).astype(np.float32)
    return LiftResult(
        coord=coord,
        color=color,
        normal=normal.astype(np.float32),
        rows=rows.astype(np.int32),
        cols=cols.astype(np.int32),
        depth_m=depth_out,
        world=frame,
        calibration=calibration,
        counts=counts,
    )
