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
from operators.geometry.gravity import R_world_from_gravity, frame_from_heights, world_frame
from operators.geometry.projection import ray_grid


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

    # Everything per pixel runs on (H, W) planes and 1-D arrays: strided (N, 3) gathers and
    # interleaved cross products cost several times more (measured by `make bench`).
    d = np.where(keep, depth_m, 0).astype(np.float32)
    xr, yr = ray_grid(K, H, W)
    X, Y, Z = d * xr[None, :], d * yr[:, None], d
    nx, ny, nz, nok = filters.normal_planes(X, Y, Z, keep)
    n_kept = int(np.count_nonzero(keep))
    if n_kept == 0:
        raise GeometryError("no valid points left after filtering")
    rows, cols = np.nonzero(keep)
    px, py, pz = X[keep], Y[keep], Z[keep]
    qx, qy, qz, qok = nx[keep], ny[keep], nz[keep], nok[keep]

    # Only grid normals that were really computed may vote for the floor; on sparse depth (LiDAR)
    # almost none are, and the floor search then runs on positions alone.
    use_normals = qok.mean() >= 0.2
    if g_cam is None:
        sub = np.arange(n_kept)
        if n_kept > cfg.gravity_sample:
            sub = np.sort(np.random.default_rng(seed).choice(n_kept, size=cfg.gravity_sample, replace=False))
        nrm_s = None
        if use_normals:
            nrm_s = np.stack([qx[sub], qy[sub], qz[sub]], 1)
            nrm_s[~qok[sub]] = np.nan
        frame = world_frame(np.stack([px[sub], py[sub], pz[sub]], 1), nrm_s, None, seed=seed)
        R = frame.R
    else:
        R = R_world_from_gravity(g_cam)
    R32 = R.astype(np.float32)
    wx = R32[0, 0] * px + R32[0, 1] * py + R32[0, 2] * pz
    wy = R32[1, 0] * px + R32[1, 1] * py + R32[1, 2] * pz
    wz = R32[2, 0] * px + R32[2, 1] * py + R32[2, 2] * pz
    mx = R32[0, 0] * qx + R32[0, 1] * qy + R32[0, 2] * qz
    my = R32[1, 0] * qx + R32[1, 1] * qy + R32[1, 2] * qz
    mz = R32[2, 0] * qx + R32[2, 1] * qy + R32[2, 2] * qz
    if g_cam is not None:
        up = (mz > np.float32(np.cos(np.radians(15.0)))) & qok if use_normals else None
        frame = frame_from_heights(wz, up, g_cam, R, gravity_method)
    wz += np.float32(frame.t[2])
    coord = np.stack([wx, wy, wz], 1)
    normal = np.stack([mx, my, mz], 1)
    color = np.ascontiguousarray(rgb[keep])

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
