"""Gravity and the z-up world frame.

`g_cam` is the unit vector of gravity (pointing down) in the OpenCV camera frame. The world frame
is z up (= −g), x = the camera's x axis projected onto the horizontal plane, y = z × x (the
camera's horizontal forward direction); P_world = R · P_cam + t. The origin sits on the
supporting plane below the camera when one is found, else at a low percentile of the heights.

Sources state gravity differently; each has one converter here:
- GeoCalib: roll, pitch in radians; `Gravity.from_rp(r, p) = [−sin r·cos p, −cos r·cos p, sin p]`
  is the UP direction in an OpenCV frame (its up-field is `vec[:2] − vec[2]·uv`, which points to
  −v, up in the image, at roll = pitch = 0), so g_cam = −from_rp(r, p). Pitch > 0: looking up.
- PerspectiveFields (ParamNet `pred_roll`, `pred_pitch`): the same angles in DEGREES
  (perspective2d/utils/panocam.py: `get_up_general` puts the vertical vanishing point at the
  projection of g = (sin r·cos p, cos r·cos p, −sin p)). Roll > 0: the camera is rolled clockwise
  about its forward axis, so the scene appears rotated counter-clockwise in the image.
- A roll/pitch reported anywhere by lift3d (eval, camera.json) uses this shared convention.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from operators.geometry import kernels
from operators.geometry.errors import GeometryError

_CAM_X = np.array([1.0, 0.0, 0.0])
_CAM_Z = np.array([0.0, 0.0, 1.0])


def _unit(v: np.ndarray, what: str) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64).reshape(3)
    n = np.linalg.norm(v)
    if not np.isfinite(n) or n < 1e-9:
        raise GeometryError(f"{what} must be a finite non-zero 3-vector, got {v.tolist()}")
    return v / n


def R_world_from_gravity(g_cam: np.ndarray) -> np.ndarray:
    """Rotation R (3, 3) taking OpenCV camera coordinates to the z-up world (P_world = R·P_cam).

    g_cam: (3,) gravity (down) in the camera frame, any length. Rows of R are the world axes in
    camera coordinates: z = −g, x = camera x projected on the horizontal plane, y = z × x. When
    the camera x axis is nearly vertical (the camera is rolled by ~90°) the camera's forward axis
    defines y instead, so R stays well conditioned.
    """
    ez = -_unit(g_cam, "g_cam")
    x = _CAM_X - np.dot(_CAM_X, ez) * ez
    if np.linalg.norm(x) > 0.1:
        ex = x / np.linalg.norm(x)
        ey = np.cross(ez, ex)
    else:
        y = _CAM_Z - np.dot(_CAM_Z, ez) * ez
        ey = y / np.linalg.norm(y)
        ex = np.cross(ey, ez)
    return np.stack([ex, ey, ez])


def g_cam_from_geocalib(roll_rad: float, pitch_rad: float) -> np.ndarray:
    """g_cam from GeoCalib's roll and pitch (radians): the negation of its `Gravity.from_rp`."""
    sr, cr, sp, cp = np.sin(roll_rad), np.cos(roll_rad), np.sin(pitch_rad), np.cos(pitch_rad)
    return np.array([sr * cp, cr * cp, -sp])


def g_cam_from_perspective_fields(roll_deg: float, pitch_deg: float) -> np.ndarray:
    """g_cam from PerspectiveFields' `pred_roll`, `pred_pitch` (degrees; GeoCalib's convention)."""
    return g_cam_from_geocalib(np.radians(roll_deg), np.radians(pitch_deg))


def roll_pitch_from_g_cam(g_cam: np.ndarray) -> tuple[float, float]:
    """(roll, pitch) in radians, GeoCalib's convention, from g_cam. Inverse of g_cam_from_geocalib."""
    up = -_unit(g_cam, "g_cam")
    pitch = float(np.arcsin(np.clip(up[2], -1.0, 1.0)))
    roll = float(np.arctan2(-up[0], -up[1]))
    return roll, pitch


def angle_between_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle between two 3-vectors in degrees."""
    a, b = _unit(a, "a"), _unit(b, "b")
    return float(np.degrees(np.arccos(np.clip(np.dot(a, b), -1.0, 1.0))))


@dataclass(frozen=True)
class Plane:
    """A plane n·p + d = 0 in camera coordinates; n is unit and points to the camera's side (up)."""

    normal: np.ndarray
    d: float
    n_inliers: int
    inlier_rms_m: float

    @property
    def camera_height_m(self) -> float:
        """Distance from the camera centre (the origin) to the plane."""
        return float(self.d)


def _fit_plane_svd(p: np.ndarray) -> tuple[np.ndarray, float]:
    c = p.mean(0)
    _, _, vt = np.linalg.svd(p - c, full_matrices=False)
    n = vt[2]
    return n, float(-np.dot(n, c))


def fit_floor_plane(
    points_cam: np.ndarray,
    normals_cam: np.ndarray | None = None,
    up_prior: np.ndarray = (0.0, -1.0, 0.0),
    max_tilt_deg: float = 45.0,
    inlier_m: float = 0.03,
    max_below_frac: float = 0.03,
    iterations: int = 200,
    min_inliers: int = 200,
    normal_agree_deg: float = 15.0,
    seed: int = 0,
) -> Plane | None:
    """Find the supporting plane (floor/ground) with RANSAC; None when no plane qualifies.

    points_cam: (N, 3) camera-frame points (metres; pass a subsample of ~10⁴–10⁵ points).
    normals_cam: (N, 3) unit normals or None; when given, only points whose normal is within
    `max_tilt_deg` of `up_prior` (default: image up, camera −y) can be floor.
    A candidate plane must face the camera (camera above it), be tilted less than `max_tilt_deg`
    from the prior, and have fewer than `max_below_frac` of ALL points below it by more than
    2·inlier_m — which rejects table tops and other raised horizontal surfaces, since the floor is
    the lowest large horizontal surface. With normals, an inlier must also have its normal within
    `normal_agree_deg` of the plane's. The winner (most inliers) is refined by an SVD fit.
    """
    pts = np.asarray(points_cam, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < min_inliers:
        return None
    prior = _unit(np.asarray(up_prior, dtype=np.float64), "up_prior")
    cos_tilt = np.cos(np.radians(max_tilt_deg))
    cand, cand_n = pts, None
    if normals_cam is not None:
        nrm = np.nan_to_num(np.asarray(normals_cam, dtype=np.float64))
        sel = nrm @ prior > cos_tilt
        cand, cand_n = pts[sel], nrm[sel]
    if len(cand) < min_inliers:
        return None
    rng = np.random.default_rng(seed)
    samples = rng.integers(0, len(cand), size=(iterations, 3))
    a, b, c = cand[samples[:, 0]], cand[samples[:, 1]], cand[samples[:, 2]]
    n = np.cross(b - a, c - a)
    norm = np.linalg.norm(n, axis=1)
    good = norm > 1e-9
    n, a = n[good] / norm[good, None], a[good]
    d = -np.einsum("ij,ij->i", n, a)
    flip = d < 0  # orient every normal to the camera's side: signed distance of the origin = d > 0
    n[flip], d[flip] = -n[flip], -d[flip]
    ok = (n @ prior) > cos_tilt
    n, d = n[ok], d[ok]
    if len(n) == 0:
        return None
    dist_c = cand @ n.T + d  # (M, P) signed distances of candidates to every hypothesis
    close = np.abs(dist_c) < inlier_m
    if cand_n is not None:
        # An inlier must also face the plane's way: a plane cutting through the front of a bench
        # and a strip of floor gathers points near it, but not points whose normals agree with it.
        close &= (cand_n @ n.T) > np.cos(np.radians(normal_agree_deg))
    inliers = close.sum(0)
    probe = pts[rng.integers(0, len(pts), size=min(len(pts), 4000))]
    below = ((probe @ n.T + d) < -2 * inlier_m).mean(0)
    score = np.where(below < max_below_frac, inliers, -1)
    best = int(np.argmax(score))
    if score[best] < min_inliers:
        return None
    n_best, d_best = n[best], d[best]
    for _ in range(2):  # refine on the inliers of all points, then re-select
        sel = np.abs(pts @ n_best + d_best) < inlier_m
        if sel.sum() < 3:
            return None
        n_new, d_new = _fit_plane_svd(pts[sel])
        if d_new < 0:
            n_new, d_new = -n_new, -d_new
        n_best, d_best = n_new, d_new
    dist = pts @ n_best + d_best
    sel = np.abs(dist) < inlier_m
    return Plane(n_best, float(d_best), int(sel.sum()), float(np.sqrt(np.mean(dist[sel] ** 2))))


def floor_height(
    z: np.ndarray,
    up_facing: np.ndarray | None = None,
    bin_m: float = 0.02,
    window_bins: int = 5,
    min_frac: float = 0.02,
    min_points: int = 200,
    median_sample: int = 16384,
) -> float | None:
    """Height (world z, metres) of the lowest well-populated horizontal surface, or None.

    z: (N,) heights of points in a gravity-aligned frame; up_facing: (N,) bool of points whose
    normal is near +z (default: all). Support is counted in a sliding window of `window_bins`
    2 cm bins (a real floor spreads over several centimetres: sensor noise, a slight tilt); the
    lowest window holding ≥ max(min_points, min_frac of the up-facing points) wins, and the
    height is the median of the points within 1.5 bins of that window's fullest bin (of an even
    stride of at most `median_sample` of them: a floor holds 10⁵ points; the median of 16 k of
    them is within a fraction of a millimetre of the full one — 0.3 mm for a floor with 1 cm
    noise in tests/unit/test_kernels.py — for a tenth of the sort).
    """
    zz = np.asarray(z)
    zz = zz if zz.dtype == np.float32 else zz.astype(np.float64)  # float32 views (coord[:, 2]) as they are
    up = np.ones(zz.shape, bool) if up_facing is None else np.ascontiguousarray(up_facing, dtype=bool)
    if zz.ndim != 1 or up.shape != zz.shape:
        raise GeometryError(f"z and up_facing must be (N,) arrays of equal length, got {zz.shape}, {up.shape}")
    h = kernels.floor_height(zz, up, float(bin_m), window_bins, float(min_frac), min_points, median_sample)
    return None if np.isnan(h) else float(h)


@dataclass(frozen=True)
class WorldFrame:
    """R, t with P_world = R · P_cam + t, and how they were found."""

    R: np.ndarray
    t: np.ndarray
    g_cam: np.ndarray
    gravity_method: str
    origin_method: str
    camera_height_m: float | None

    def record(self) -> dict:
        roll, pitch = roll_pitch_from_g_cam(self.g_cam)
        return {
            "R": self.R.tolist(),
            "t": self.t.tolist(),
            "g_cam": self.g_cam.tolist(),
            "roll_deg": float(np.degrees(roll)),
            "pitch_deg": float(np.degrees(pitch)),
            "roll_pitch_convention": "geocalib",
            "gravity_method": self.gravity_method,
            "origin_method": self.origin_method,
            "camera_height_m": self.camera_height_m,
        }


def world_frame(
    points_cam: np.ndarray,
    normals_cam: np.ndarray | None,
    g_cam: np.ndarray | None,
    gravity_method: str = "given",
    origin_percentile: float = 1.0,
    up_normal_deg: float = 15.0,
    ransac_sample: int = 20000,
    seed: int = 0,
) -> WorldFrame:
    """Build the world frame for one image.

    points_cam, normals_cam: (N, 3) camera-frame points and unit normals (NaN = no normal). All
    points: the gravity-given path is two O(N) passes; the RANSAC path draws `ransac_sample`.
    g_cam: (3,) gravity from a model or the source, or None to find the floor plane instead.
    With gravity given the origin goes on the lowest well-populated up-facing surface
    (`origin_method="floor"`); without, the RANSAC floor gives both gravity and origin
    (`"floor_plane"`). If no floor is found, z = 0 at the `origin_percentile` of heights
    (`"percentile"`). Raises GeometryError when no gravity is given and no floor is found.
    """
    pts = np.asarray(points_cam, dtype=np.float64)
    if g_cam is None:
        sub = slice(None)
        if len(pts) > ransac_sample:
            sub = np.sort(np.random.default_rng(seed).choice(len(pts), size=ransac_sample, replace=False))
        plane = fit_floor_plane(pts[sub], None if normals_cam is None else np.asarray(normals_cam)[sub], seed=seed)
        if plane is None:
            raise GeometryError("no gravity given and no floor/ground plane found (configure a gravity model)")
        g = -plane.normal
        R = R_world_from_gravity(g)
        return WorldFrame(R, np.array([0.0, 0.0, plane.d]), g, "floor_plane", "floor_plane", plane.d)
    g = _unit(g_cam, "g_cam")
    R = R_world_from_gravity(g)
    z = pts @ R[2]
    up_facing = None
    if normals_cam is not None:
        up_facing = np.nan_to_num(np.asarray(normals_cam, dtype=np.float64) @ R[2]) > np.cos(np.radians(up_normal_deg))
    return frame_from_heights(z, up_facing, g, R, gravity_method, origin_percentile)


def frame_from_heights(
    z: np.ndarray,
    up_facing: np.ndarray | None,
    g_cam: np.ndarray,
    R: np.ndarray,
    gravity_method: str = "given",
    origin_percentile: float = 1.0,
) -> WorldFrame:
    """The world frame for a known gravity, from the points' heights z = R[2]·P_cam (N,) and which
    of them face up: origin on the lowest horizontal surface (`floor`), else at the
    `origin_percentile` of the heights (`percentile`)."""
    g = _unit(g_cam, "g_cam")
    h = floor_height(z, up_facing)
    if h is not None:
        return WorldFrame(R, np.array([0.0, 0.0, -h]), g, gravity_method, "floor", -h)
    if len(z) == 0:
        raise GeometryError("no points to place the world origin")
    h = float(np.percentile(z, origin_percentile))
    return WorldFrame(R, np.array([0.0, 0.0, -h]), g, gravity_method, "percentile", None)
