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
_FIT_FACING_DEG = 45.0
_COS_0P1_DEG, _COS_1_DEG, _COS_3_DEG = (float(np.cos(np.radians(a))) for a in (0.1, 1.0, 3.0))
_COS_0P01_DEG, _COS_2_DEG = (float(np.cos(np.radians(a))) for a in (0.01, 2.0))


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


def _fit_plane_lsq(p: np.ndarray, near: np.ndarray, origin: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares plane (n, d) through the points p[near] (p: (N, 3) float64, `origin` subtracted),
    oriented so that d ≥ 0 (the camera, at −origin, on the n side). The moments come from two matrix
    products over all N points: cheaper than gathering the selected ones (a third of the time)."""
    w = near.astype(np.float64)
    k = w.sum()
    c = (w @ p) / k
    cov = (p * w[:, None]).T @ p / k - np.outer(c, c)
    _, vecs = np.linalg.eigh(cov)  # the normal: the direction of least scatter
    n = vecs[:, 0]
    d = float(-np.dot(n, c + origin))
    return (n, d) if d >= 0 else (-n, -d)


class _FloorRules:
    """The rules a supporting plane must pass, and its score (see `fit_floor_plane`), on N points.

    pts: (N, 3) float64; normals: (N, 3) with NaN rows (no normal) or None; cand: (N,) bool, the
    points that may be floor. Distances are float32 (metres to 1 µm), least-squares moments float64.
    """

    def __init__(
        self,
        pts,
        normals,
        cand,
        prior,
        *,
        max_tilt_deg,
        normal_agree_deg,
        inlier_m,
        max_below_frac,
        min_inliers,
        min_agreeing,
        min_camera_height_m=0.0,
    ):
        self.min_camera_height_m = min_camera_height_m
        self.pts = np.ascontiguousarray(pts, dtype=np.float32)
        self.origin = pts.mean(0)
        self.centred = pts - self.origin
        self.normals = None if normals is None else np.nan_to_num(normals).astype(np.float32)  # none: 0, no vote
        self.cand = cand
        self.prior = prior
        self.cos_tilt = float(np.cos(np.radians(max_tilt_deg)))
        self.cos_agree = float(np.cos(np.radians(normal_agree_deg)))
        self.cos_fit = float(np.cos(np.radians(_FIT_FACING_DEG)))
        self.inlier_m = inlier_m
        self.max_below_frac = max_below_frac
        self.min_inliers = min_inliers
        self.min_agreeing = min_agreeing

    def fit_mask(self, n: np.ndarray, dist: np.ndarray) -> np.ndarray:
        """The points a refit of the plane uses: within inlier_m and, with normals, facing its way
        (within _FIT_FACING_DEG): the bottom strips of walls and box sides, which touch the floor,
        would tilt it."""
        near = np.abs(dist) < self.inlier_m
        if self.normals is not None:
            near &= self.normals @ n.astype(np.float32) > self.cos_fit
        return near

    def distances(self, n: np.ndarray, d: float) -> np.ndarray:
        return self.pts @ n.astype(np.float32) + np.float32(d)

    def score(self, n: np.ndarray, dist: np.ndarray, d: float | None = None) -> tuple[int, np.ndarray] | None:
        """(score, inlier mask) of the plane with unit normal n, offset d (the camera's height above
        it; None: not checked) and signed distances `dist`, or None when it breaks a rule."""
        if d is not None and d < self.min_camera_height_m:
            return None  # a camera on the floor: noise near the lens, not the ground
        below = np.count_nonzero(dist < -2 * self.inlier_m)
        if n @ self.prior <= self.cos_tilt or below >= self.max_below_frac * len(dist):
            return None
        inl = np.abs(dist) < self.inlier_m
        if np.count_nonzero(inl) < self.min_inliers:
            return None
        if self.normals is None:
            return int(np.count_nonzero(inl & self.cand)), inl
        agree = int(np.count_nonzero(inl & self.cand & (self.normals @ n.astype(np.float32) > self.cos_agree)))
        if agree < self.min_agreeing:
            return None  # a cut across other surfaces gathers points, not points facing its way
        return agree, inl

    def refine(self, n: np.ndarray, d: float, max_steps: int = 8) -> tuple[np.ndarray, float, int, np.ndarray] | None:
        """Least-squares refits on the points within inlier_m until the plane settles (0.1°, 2 mm);
        the last of the plane and its refits that passes every rule, with its score and inliers, or
        None when none does."""
        dist = self.distances(n, d)
        res = self.score(n, dist, d)
        best = None if res is None else (n, d, *res)
        for _ in range(max_steps):
            near = self.fit_mask(n, dist)
            if np.count_nonzero(near) < 3:
                break
            n_new, d_new = _fit_plane_lsq(self.centred, near, self.origin)
            settled = n_new @ n > _COS_0P1_DEG and abs(d_new - d) < 0.002
            n, d = n_new, d_new
            dist = self.distances(n, d)
            res = self.score(n, dist, d)
            if res is None:
                break  # a refit that breaks a rule ends the walk: keep the last plane that passed
            best = (n, d, *res)
            if settled:
                break
        return best

    def settle(self, n: np.ndarray, d: float, steps: int = 2) -> np.ndarray:
        """The normal after `steps` least-squares refits on the points within inlier_m, whatever the rules."""
        for _ in range(steps):
            near = self.fit_mask(n, self.distances(n, d))
            if np.count_nonzero(near) < 3:
                break
            n, d = _fit_plane_lsq(self.centred, near, self.origin)
        return n


def _hypotheses(
    cand: np.ndarray,
    cand_n: np.ndarray | None,
    probe: np.ndarray,
    rules: _FloorRules,
    confidence: float,
    max_hypotheses: int,
    rng: np.random.Generator,
    score_sample: int = 1024,
    batch: int = 256,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """3-point plane hypotheses from the (M, 3) candidates, in batches until `confidence` is reached.

    Each hypothesis is scored on a fixed random `score_sample` of the candidates (its inliers that
    agree in normal) and tested for points below it on `probe` (float32 points). The number drawn
    is the standard adaptive bound N = log(1 − confidence) / log(1 − w³), w the share of the scored
    candidates within inlier_m of the best hypothesis that passes the below test (at least one batch,
    at most `max_hypotheses`). Returns normals (P, 3), offsets (P,), scores (P,), below-test pass (P,).
    """
    sub = slice(None) if len(cand) <= score_sample else rng.choice(len(cand), size=score_sample, replace=False)
    S_T = np.ascontiguousarray(cand[sub].T, dtype=np.float32)  # (3, score_sample): (P, M) products below
    S_nT = None if cand_n is None else np.ascontiguousarray(cand_n[sub].T, dtype=np.float32)
    probe_T = np.ascontiguousarray(probe.T)
    below_max = rules.max_below_frac * probe_T.shape[1]
    out_n, out_d, out_s, out_v = [], [], [], []
    drawn, need, best_pos = 0, max_hypotheses, 0
    while drawn < need:
        idx = rng.integers(0, len(cand), size=(batch, 3))
        drawn += batch
        a, b, c = cand[idx[:, 0]], cand[idx[:, 1]], cand[idx[:, 2]]
        n = np.cross(b - a, c - a)
        norm = np.linalg.norm(n, axis=1)
        good = norm > 1e-9
        n, a = n[good] / norm[good, None], a[good]
        d = -np.einsum("ij,ij->i", n, a)
        flip = d < 0  # orient every normal to the camera's side: signed distance of the origin = d > 0
        n[flip], d[flip] = -n[flip], -d[flip]
        ok = (n @ rules.prior) > rules.cos_tilt
        n, d = n[ok], d[ok]
        if len(n) == 0:
            continue
        n32, d32 = n.astype(np.float32), d.astype(np.float32)[:, None]
        valid = np.count_nonzero(n32 @ probe_T + d32 < -2 * rules.inlier_m, axis=1) < below_max
        if drawn > batch:
            # The first batch is scored whole: its best-supported planes, floor or not, give the
            # sweep its directions. After it only planes that may be the floor are worth scoring.
            n, d, n32, d32, valid = n[valid], d[valid], n32[valid], d32[valid], valid[valid]
            if len(n) == 0:
                continue
        close = np.abs(n32 @ S_T + d32) < rules.inlier_m  # (P, score_sample)
        pos = np.count_nonzero(close, axis=1)
        if S_nT is not None:
            # An inlier must also face the plane's way: a plane cutting through the front of a bench
            # and a strip of floor gathers points near it, but not points whose normals agree with it.
            close &= (n32 @ S_nT) > rules.cos_agree
        score = np.count_nonzero(close, axis=1)
        out_n.append(n), out_d.append(d), out_s.append(score), out_v.append(valid)
        if valid.any():
            best_pos = max(best_pos, int(pos[valid][np.argmax(score[valid])]))
        w = best_pos / S_T.shape[1]
        if w >= 1.0:
            break
        if w > 0.01:
            need = min(max_hypotheses, int(np.ceil(np.log1p(-confidence) / np.log1p(-(w**3)))))
    if not out_n:
        return np.empty((0, 3)), np.empty(0), np.empty(0, np.int64), np.empty(0, bool)
    return np.concatenate(out_n), np.concatenate(out_d), np.concatenate(out_s), np.concatenate(out_v)


def fit_floor_plane(
    points_cam: np.ndarray,
    normals_cam: np.ndarray | None = None,
    up_prior: np.ndarray = (0.0, -1.0, 0.0),
    max_tilt_deg: float = 45.0,
    inlier_m: float = 0.03,
    max_below_frac: float = 0.03,
    min_inliers: int = 200,
    normal_agree_deg: float = 15.0,
    min_agreeing: int = 100,
    confidence: float = 0.999,
    max_hypotheses: int = 2048,
    min_camera_height_m: float = 0.1,
    seed: int = 0,
) -> Plane | None:
    """Find the supporting plane (floor/ground) with RANSAC; None when no plane qualifies.

    points_cam: (N, 3) camera-frame points (metres; pass a subsample of ~10⁴–10⁵ points).
    normals_cam: (N, 3) unit normals (NaN rows = none) or None; when given, only points whose
    normal is within `max_tilt_deg` of `up_prior` (default: image up, camera −y) can be floor
    (the candidates). seed: the random draws; the plane found does not depend on it beyond noise.

    The rule: the floor is the lowest large horizontal surface. A plane qualifies when it faces the
    camera (camera above it), is tilted less than `max_tilt_deg` from the prior, has fewer than
    `max_below_frac` of ALL points below it by more than 2·inlier_m (which rejects table tops and
    other raised surfaces), holds at least `min_inliers` points within inlier_m and, with normals,
    at least `min_agreeing` candidate inliers whose normal is within `normal_agree_deg` of its own
    (a plane cutting through a bench front and a strip of floor gathers points near it, not points
    facing its way), and lies at least `min_camera_height_m` below the camera (with 10 % per-pixel
    noise on KITTI 000008's sparse LiDAR, a plane 3 mm from the lens through the noise near it
    qualified otherwise). The qualifying plane with the most such agreeing inliers wins (without
    normals: the most candidate inliers).

    The search: (1) 3-point RANSAC, drawn until N = log(1 − confidence) / log(1 − w³) hypotheses
    for w, the share of the candidates within inlier_m of the best plane so far that passes the
    below test (at most `max_hypotheses`: p = 0.999 down to w = 0.15, 0.99 to w = 0.13). (2) A
    sweep along the normals of the two best-supported planes, floor or not (the bed top above a
    strip of floor): the lowest 10 cm band holding `min_inliers` candidates (`floor_height`), the
    floor parallel to the other horizontal surfaces, however few draws hit it. (3) The best two
    distinct qualifying hypotheses and the sweep's bands are refined by least-squares refits on the
    points within inlier_m that face the plane's way (normal within 45°: the bottom strips of walls
    and box sides touch the floor and would tilt it) until they settle; the last refit that still
    qualifies counts.

    Why: grid normals of real depth are noisy (on the SUN RGB-D floors of ../shared/data a median
    25° off the floor's, so only ~40 % of a floor's points agree within 15°; TUM's Kinect v1 floor
    normals lean towards the camera), so the count that must reach `min_inliers` is by position
    and normals only rank and vet. On SUN RGB-D 000002 (a strip of floor: 12 % of the candidates)
    200 fixed draws, no refit and "≥ 200 agreeing inliers" found the floor for 6 seeds in 50.
    Limitation: with no floor in view, a plane across several furniture tops at similar heights
    can qualify, as a table top can.
    """
    pts = np.asarray(points_cam, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < min_inliers:
        return None
    prior = _unit(np.asarray(up_prior, dtype=np.float64), "up_prior")
    nrm = None
    cand = np.ones(len(pts), bool)
    if normals_cam is not None:
        nrm = np.asarray(normals_cam, dtype=np.float64)
        cand = np.nan_to_num(nrm) @ prior > np.cos(np.radians(max_tilt_deg))
    if np.count_nonzero(cand) < min_inliers:
        return None
    rules = _FloorRules(
        pts,
        nrm,
        cand,
        prior,
        max_tilt_deg=max_tilt_deg,
        normal_agree_deg=normal_agree_deg,
        inlier_m=inlier_m,
        max_below_frac=max_below_frac,
        min_inliers=min_inliers,
        min_agreeing=min_agreeing,
        min_camera_height_m=min_camera_height_m,
    )
    rng = np.random.default_rng(seed)
    cand_p = pts[cand]
    cand_n = None if rules.normals is None else rules.normals[cand]
    probe = rules.pts[rng.choice(len(pts), size=min(len(pts), 1024), replace=False)]
    hn, hd, hs, hv = _hypotheses(cand_p, cand_n, probe, rules, confidence, max_hypotheses, rng)

    best = None
    tried: list[tuple[np.ndarray, float]] = []  # planes refined so far
    settled: list[tuple[np.ndarray, float]] = []  # and the planes they settled to

    def refine(n: np.ndarray, d: float) -> None:
        nonlocal best
        if any(n @ m > _COS_1_DEG and abs(d - e) < inlier_m for m, e in tried + settled):
            return  # the same plane as one refined already
        tried.append((n, d))
        res = rules.refine(n, d)
        if res is not None:
            settled.append(res[:2])
            if best is None or res[2] > best[2]:
                best = res

    for k in _distinct(hn, hd, np.flatnonzero(hv)[np.argsort(-hs[hv], kind="stable")], 2, inlier_m):
        refine(hn[k], float(hd[k]))
    for k in _distinct(hn, hd, np.argsort(-hs, kind="stable"), 2, inlier_m):  # the sweep
        same = [m for m, e in settled if hn[k] @ m > _COS_3_DEG and abs(hd[k] - e) < inlier_m]
        up = same[0] if same else rules.settle(hn[k], float(hd[k]))
        h = floor_height(cand_p @ up, None, bin_m=0.02, window_bins=5, min_points=min_inliers)  # along up
        if h is not None and h < 0:
            refine(up, -h)
    if best is None:
        return None
    n, d, _, inl = best
    dist = pts[inl] @ n + d
    return Plane(n, float(d), int(np.count_nonzero(inl)), float(np.sqrt(np.mean(dist**2))))


def polish_floor(
    points_cam: np.ndarray,
    normals_cam: np.ndarray | None,
    has_normal: np.ndarray | None,
    normal: np.ndarray,
    d: float,
    inlier_m: float = 0.03,
    min_inliers: int = 200,
    max_steps: int = 6,
) -> tuple[np.ndarray, float]:
    """The floor plane (n, d) (n·P_cam + d = 0, d > 0: the camera above it) that fit_floor_plane found on a
    sample, refit by least squares on ALL the points within inlier_m of it that face its way (a normal,
    has_normal, within _FIT_FACING_DEG, as the search's refits take them: a point without one sits on a
    depth edge, the foot of a wall or a box side that would tilt the fit; every point without normals_cam),
    until it settles (0.01°, 0.1 mm).

    Why: the search runs on a random sample of ~2·10⁴ points, and its plane is the sample's: under 12
    seeds (the lifting stage seeded it by the image id; now by the depth map) floors were up to 0.53° and
    20 mm apart on TUM's Kinect frame (configs/rgbd.yaml's filters; QA: 23 copies of one frame, 3 cm).
    Refit on all the points they are 0.03° and 0.9 mm apart (NYU raw 0.26° / 14 mm → 0.03° / 1.5 mm; the
    SUN RGB-D frames 0.1° / 6 mm → 0.002° / 0.1 mm), and the SUN RGB-D gravity errors stay as they were
    (1.60, 2.67, 2.20, 2.91° against Rtilt, from 1.60, 2.62, 2.19, 2.90°; tests/unit/test_floor_plane_real.py).
    Where the search finds different planes under different seeds (sparse LiDAR frames of
    metric3d_kitti_nyu_demo: 8-22 cm apart) the refit keeps each (the stage's seed from the depth map
    makes one frame's choice the same each time). A refit that moves more than 2° or inlier_m from the
    plane found, or keeps fewer than min_inliers points, is not taken (the plane found is returned): the
    polish refines the floor the rules chose, it does not choose another."""
    p = np.ascontiguousarray(points_cam, dtype=np.float32)
    if normals_cam is None:  # positions only: every point may be floor (a normal (0, 0, 0)·n > −2)
        nrm, has, cos_fit = np.zeros((len(p), 3), np.float32), np.ones(len(p), bool), -2.0
    else:
        nrm = np.ascontiguousarray(normals_cam, dtype=np.float32)
        has = np.ones(len(p), bool) if has_normal is None else np.ascontiguousarray(has_normal, dtype=bool)
        cos_fit = float(np.cos(np.radians(_FIT_FACING_DEG)))
    n0, d0 = np.asarray(normal, dtype=np.float64), float(d)
    n, d = n0, d0
    origin = -d0 * n0  # the plane's point nearest the camera: the moments stay small and exact
    for _ in range(max_steps):
        k, s, S = kernels.plane_moments(p, nrm, has, n, d, float(inlier_m), cos_fit, origin)
        if k < max(min_inliers, 3):
            return n0, d0
        c = s / k
        _, vecs = np.linalg.eigh(S / k - np.outer(c, c))
        n_new = vecs[:, 0] if vecs[:, 0] @ n >= 0 else -vecs[:, 0]
        d_new = -float(n_new @ (c + origin))
        settled = n_new @ n > _COS_0P01_DEG and abs(d_new - d) < 1e-4
        n, d = n_new, d_new
        if settled:
            break
    if n @ n0 < _COS_2_DEG or abs(d - d0) > inlier_m or d <= 0:
        return n0, d0
    return n, d


def _distinct(n: np.ndarray, d: np.ndarray, order: np.ndarray, k: int, inlier_m: float) -> list[int]:
    """Up to k indices from `order` (best first) of planes that differ from each earlier pick by
    more than 3° or inlier_m: the best of each cluster of near-identical hypotheses."""
    picked: list[int] = []
    rest = np.asarray(order)
    while rest.size and len(picked) < k:
        i = int(rest[0])
        picked.append(i)
        rest = rest[(n[rest] @ n[i] < _COS_3_DEG) | (np.abs(d[rest] - d[i]) >= inlier_m)]
    return picked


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
    near = kernels.floor_height(zz, up, float(bin_m), window_bins, float(min_frac), min_points, median_sample)
    return kernels.median(near) if near.size else None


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
            raise GeometryError(
                "no gravity given and no floor/ground plane found in the scene by the floor-plane search (a gravity "
                "model in stages.gravity needs none)"
            )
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


def floor_plane_frame(
    points_cam: np.ndarray,
    normals_cam: np.ndarray | None,
    has_normal: np.ndarray | None,
    sample: int = 20000,
    seed: int = 0,
) -> WorldFrame:
    """The world frame of an image without a gravity: the floor plane searched on `sample` of the points
    (world_frame's RANSAC path; seed draws them), then refit on all of them (polish_floor).

    points_cam, normals_cam: (N, 3) float32 camera-frame points and unit normals, or None for no normals
    (sparse depth); has_normal: (N,) bool, the rows whose normal was computed (None: all). Raises
    GeometryError when no floor is found."""
    n_pts = len(points_cam)
    sub = slice(None)
    if n_pts > sample:
        sub = np.sort(np.random.default_rng(seed).choice(n_pts, size=sample, replace=False))
    nrm_s = None
    if normals_cam is not None:
        nrm_s = np.array(normals_cam[sub], dtype=np.float64)
        if has_normal is not None:
            nrm_s[~np.asarray(has_normal, bool)[sub]] = np.nan
    frame = world_frame(points_cam[sub], nrm_s, None, ransac_sample=sample, seed=seed)  # sampled already
    n, d = polish_floor(points_cam, normals_cam, has_normal, -frame.g_cam, float(frame.t[2]))
    g = -n
    return WorldFrame(R_world_from_gravity(g), np.array([0.0, 0.0, d]), g, "floor_plane", "floor_plane", d)


def frame_from_heights(
    z: np.ndarray,
    up_facing: np.ndarray | None,
    g_cam: np.ndarray,
    R: np.ndarray,
    gravity_method: str = "given",
    origin_percentile: float = 1.0,
    floor_z: np.ndarray | None = None,
) -> WorldFrame:
    """The world frame for a known gravity, from the points' heights z = R[2]·P_cam (N,) and which
    of them face up: origin on the lowest horizontal surface (`floor`), else at the
    `origin_percentile` of the heights (`percentile`). floor_z: the heights of the up-facing points
    already gathered (z[up_facing], in order; the lift's kernel collects them), then up_facing is
    not used."""
    if floor_z is not None and up_facing is not None:
        raise GeometryError("give up_facing or floor_z (the up-facing heights already gathered), not both")
    g = _unit(g_cam, "g_cam")
    h = floor_height(z, up_facing) if floor_z is None else floor_height(floor_z)
    if h is not None:
        return WorldFrame(R, np.array([0.0, 0.0, -h]), g, gravity_method, "floor", -h)
    if len(z) == 0:
        raise GeometryError("no points to place the world origin")
    h = float(np.percentile(z, origin_percentile))
    return WorldFrame(R, np.array([0.0, 0.0, -h]), g, gravity_method, "percentile", None)
