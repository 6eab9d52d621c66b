"""The CPU lifting operator: calibrated depth + K + gravity + annotations → one 3D scene.

Fusion, back-projection, filtering, normals, the world frame and annotation lifting for one
image, as one function over numpy arrays. The pipeline's fuse/project stage calls it per row.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from operators.geometry import filters, kernels
from operators.geometry.camera import check_K_fits
from operators.geometry.errors import GeometryError
from operators.geometry.fusion import Calibration, calibrate
from operators.geometry.gravity import R_world_from_gravity, floor_plane_frame, frame_from_heights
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
    min_points: int = 1  # an image whose scene keeps fewer points fails
    gravity_sample: int = 20000
    normal_smooth_px: int = 0  # normals on the depth averaged over this radius (filters.normal_depth)


@dataclass
class LiftResult:
    """One lifted scene; arrays aligned point by point, in row-major pixel order."""

    coord: np.ndarray  # (N, 3) float32, world metres
    color: np.ndarray  # (N, 3) uint8
    normal: np.ndarray  # (N, 3) float32, world frame
    pixel: np.ndarray  # (N,) int32 flat pixel index row · W + col of each point
    width: int  # W, to split `pixel`
    depth_m: np.ndarray  # (H, W) float32 calibrated depth of the kept pixels, 0 = dropped
    world: object  # gravity.WorldFrame
    calibration: Calibration | None
    counts: dict = field(default_factory=dict)

    @property
    def rows(self) -> np.ndarray:
        """(N,) int32 pixel row of each point."""
        return (self.pixel // self.width).astype(np.int32)

    @property
    def cols(self) -> np.ndarray:
        """(N,) int32 pixel column of each point."""
        return (self.pixel % self.width).astype(np.int32)


def fuse_depth(
    depth_rel: np.ndarray | None,
    depth_rel_kind: str | None,
    depth_metric: np.ndarray | None,
    valid: np.ndarray | None,
    method: str | None = None,
    trim: float = 0.0,
    valid_rel: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, Calibration | None]:
    """Scale-calibrated depth for one image: (depth_m (H, W) float32, valid (H, W) bool, calibration).

    With both maps the relative one is calibrated against the metric one over `valid`, and the
    result covers the pixels `valid_rel` (the relative model's own mask) allows (fusion.calibrate);
    with only a metric map it is used as is (calibration None). A relative map alone has no scale:
    an error.
    """
    if depth_rel is not None and depth_metric is not None:
        cal = calibrate(
            depth_rel, depth_rel_kind or "", depth_metric, valid, method=method, trim=trim, rel_valid=valid_rel
        )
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
    depth_m = np.ascontiguousarray(depth_m, dtype=np.float32)
    H, W = depth_m.shape
    rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
    if rgb.shape != (H, W, 3):
        raise GeometryError(f"image {rgb.shape} must be (H, W, 3) of the depth's size {(H, W)}")
    valid = np.ascontiguousarray(valid, dtype=bool)
    if valid.shape != (H, W):
        raise GeometryError(f"valid {valid.shape} and depth {(H, W)} sizes differ")
    check_K_fits(K, W, H)
    keep = np.empty((H, W), bool)
    n_invalid, n_range = kernels.keep_mask(depth_m, valid, float(cfg.near_m), float(cfg.far_m), keep)
    counts = {"pixels": H * W, "invalid": int(n_invalid), "range": int(n_range)}
    if cfg.edge_rtol is not None:
        edges = filters.depth_edges(depth_m if edge_depth is None else edge_depth, keep, cfg.edge_rtol, cfg.edge_method)
        counts["edges"] = int(np.count_nonzero(edges))
        keep &= ~edges
    if cfg.flying_rtol is not None:
        flying = filters.flying_pixels(depth_m, keep, cfg.flying_rtol)
        counts["flying"] = int(np.count_nonzero(flying))
        keep &= ~flying
    n_kept = int(np.count_nonzero(keep))
    if n_kept < max(cfg.min_points, 1):  # the voxel and outlier filters below only drop more
        raise GeometryError(_too_few_points(n_kept, cfg.min_points, counts))

    # One fused pass back-projects, takes grid normals, rotates and gathers colours (kernels.py);
    # without gravity it works in the camera frame (R = I) and the floor plane's R follows.
    R = None if g_cam is None else R_world_from_gravity(g_cam)
    xr, yr = ray_grid(K, H, W)
    coord = np.empty((n_kept, 3), np.float32)
    normal = np.empty((n_kept, 3), np.float32)
    color = np.empty((n_kept, 3), np.uint8)
    pixel = np.empty(n_kept, np.int32)
    normal_class = np.empty(n_kept, np.uint8)  # 0 no normal, 1 a normal, 2 one within 15° of up
    R32 = np.eye(3, dtype=np.float32) if R is None else R.astype(np.float32)
    cos_up = np.float32(np.cos(np.radians(15.0)))
    up_z = np.empty(n_kept + 1, np.float32)  # the heights of the points facing up (class 2)
    ndepth = filters.normal_depth(depth_m, keep, cfg.normal_smooth_px)
    _, n_up = kernels.lift_points(
        depth_m, keep, xr, yr, R32, rgb, cos_up, coord, normal, color, pixel, normal_class, ndepth, up_z
    )

    # Only grid normals that were really computed may vote for the floor; on sparse depth (LiDAR)
    # almost none are, and the floor search then runs on positions alone.
    use_normals = np.count_nonzero(normal_class) >= 0.2 * n_kept
    if R is None:
        # The floor searched on a sample, then refit on every point (gravity.floor_plane_frame).
        nrm = normal if use_normals else None
        frame = floor_plane_frame(coord, nrm, normal_class > 0, cfg.gravity_sample, seed)
        R32 = frame.R.astype(np.float32)
        coord = coord @ R32.T
        normal = normal @ R32.T
    else:
        floor_z = up_z[:n_up] if use_normals else None
        frame = frame_from_heights(coord[:, 2], None, g_cam, R, gravity_method, floor_z=floor_z)
    coord[:, 2] += np.float32(frame.t[2])

    sel = None
    if cfg.voxel_m:
        sel = filters.voxel_downsample_indices(coord, cfg.voxel_m)
        counts["voxel"] = int(len(coord) - len(sel))
    if cfg.outlier_std_ratio is not None:
        idx = np.arange(len(coord)) if sel is None else sel
        bad_pts = filters.statistical_outliers(coord[idx], std_ratio=cfg.outlier_std_ratio)
        counts["outliers"] = int(bad_pts.sum())
        sel = idx[~bad_pts]
    if sel is not None:
        coord, normal, color, pixel = coord[sel], normal[sel], color[sel], pixel[sel]
    counts["kept"] = int(len(coord))
    if counts["kept"] < cfg.min_points:
        raise GeometryError(_too_few_points(counts["kept"], cfg.min_points, counts))
    depth_out = np.empty((H, W), np.float32)
    kernels.kept_depth(depth_m, keep, depth_out)
    return LiftResult(
        coord=coord,
        color=color,
        normal=normal,
        pixel=pixel,
        width=W,
        depth_m=depth_out,
        world=frame,
        calibration=calibration,
        counts=counts,
    )


_DROPPED = (  # counts' keys, in the filters' order, and how the message names them
    ("invalid", "without a valid depth"),
    ("range", "outside filters.near_m-far_m"),
    ("edges", "on depth edges"),
    ("flying", "flying pixels"),
    ("voxel", "merged by the voxel grid"),
    ("outliers", "statistical outliers"),
)


def _too_few_points(n: int, min_points: int, counts: dict) -> str:
    """Why a scene failed for its point count, with what each filter dropped (QA: an all-zero depth map
    read only "no valid points left after filtering")."""
    why = (
        "no valid points left after filtering"
        if n == 0
        else f"only {n} point(s) left after filtering, fewer than filters.min_points ({min_points})"
    )
    dropped = [f"{counts[k]} {label}" for k, label in _DROPPED if counts.get(k)]
    return f"{why} (of {counts['pixels']} pixels: {', '.join(dropped)})" if dropped else why
