"""Synthetic RGB-D scenes with exact geometry, for tests, the demo and the `fake` backend.

A pinhole camera stands `camera_height_m` above a floor (z = 0) inside an optional room (four
vertical walls and a ceiling) with a few boxes and vertical cylinders on the floor. Every pixel's
ray is intersected analytically with every primitive at once (numpy, no per-pixel loops) and the
nearest hit wins, so depth, normals, instance ids and the camera pose are exact.

Frames and conventions (docs/conventions.md):
- Pixels: OpenCV, the centre of pixel (row i, col j) is (u, v) = (j, i).
- Camera: OpenCV (x right, y down, z forward), metres; `depth_m` is the planar z depth.
- World: z up, x = the camera x axis projected onto the horizontal plane, y = z × x, origin on
  the floor below the camera, so t_world_from_cam = (0, 0, camera_height_m); P_world = R·P_cam + t.
- Roll and pitch (degrees) of `make_scene`:
  pitch > 0: the camera looks DOWN (the horizon moves up in the image, the floor fills more of it);
  roll > 0: the camera turns clockwise about its optical axis as seen from behind it, so the scene
  appears turned counter-clockwise in the image: the horizon's right end is higher (smaller row)
  than its left end, and gravity points down-right in the image.
  g_cam = (sin r·cos p, cos r·cos p, sin p). Roll has GeoCalib's sign, pitch the OPPOSITE sign:
  `gravity.roll_pitch_from_g_cam(scene.g_cam)` returns (roll, −pitch) in radians.

Nothing here reads or writes files; everything is deterministic given `seed`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np
from pycocotools import mask as mask_utils

from operators.geometry.errors import GeometryError

# Labels of `SyntheticScene.surface_map`.
SURFACE_NONE = 0  # nothing hit (sky) or beyond nothing at all
SURFACE_FLOOR = 1
SURFACE_WALL = 2
SURFACE_CEILING = 3
SURFACE_OBJECT = 4

DEPTH_REL_KINDS = ("scale_invariant_depth", "affine_invariant_depth", "affine_invariant_disparity")

_EPS_HIT = 1e-6  # metres along the ray: hits closer than this are the ray's own origin


@dataclass(frozen=True)
class _CategorySpec:
    id: int
    name: str
    supercategory: str
    kind: str  # "box" | "cylinder"
    size: tuple[float, ...]  # (dx, dy, dz) or (radius, height), metres
    color: tuple[int, int, int]


# COCO-2017 ids and names, so synthetic annotations look like (and map like) COCO's.
_CATALOG: tuple[_CategorySpec, ...] = (
    _CategorySpec(1, "person", "person", "cylinder", (0.22, 1.70), (200, 90, 70)),
    _CategorySpec(33, "suitcase", "accessory", "box", (0.45, 0.25, 0.65), (60, 70, 140)),
    _CategorySpec(62, "chair", "furniture", "box", (0.50, 0.50, 0.90), (150, 90, 40)),
    _CategorySpec(63, "couch", "furniture", "box", (1.90, 0.90, 0.85), (90, 120, 90)),
    _CategorySpec(64, "potted plant", "furniture", "cylinder", (0.20, 0.60), (40, 150, 60)),
    _CategorySpec(67, "dining table", "furniture", "box", (1.40, 0.80, 0.75), (170, 130, 80)),
    _CategorySpec(82, "refrigerator", "appliance", "box", (0.70, 0.70, 1.80), (215, 215, 220)),
)
_CATEGORY_BY_NAME = {c.name: c for c in _CATALOG}

#: COCO-style category table shared by every synthetic scene (ids are COCO-2017's).
CATEGORIES: tuple[dict, ...] = tuple({"id": c.id, "name": c.name, "supercategory": c.supercategory} for c in _CATALOG)

# A light from above, slightly behind-left of the camera (world frame), for Lambertian shading.
_LIGHT_WORLD = np.array([-0.3, -0.5, 1.0]) / np.linalg.norm([-0.3, -0.5, 1.0])


@dataclass(frozen=True)
class SceneObject:
    """A box or vertical cylinder standing on the floor (z from 0 to its height), world frame.

    category: a name of `CATEGORIES` (the COCO name).
    kind: "box" or "cylinder".
    center_xy: (x, y) of the footprint centre, metres.
    yaw: rotation about +z, radians (a box's local x axis is at angle `yaw` from world x).
    size: (dx, dy, dz) for a box (extent along its local x, y and its height), (radius, height)
        for a cylinder, metres.
    color: base RGB, 0..255.
    """

    category: str
    kind: str
    center_xy: tuple[float, float]
    yaw: float
    size: tuple[float, ...]
    color: tuple[int, int, int]

    def __post_init__(self) -> None:
        if self.category not in _CATEGORY_BY_NAME:
            raise GeometryError(f"unknown category {self.category!r}; known: {sorted(_CATEGORY_BY_NAME)}")
        if self.kind not in ("box", "cylinder"):
            raise GeometryError(f"kind must be 'box' or 'cylinder', got {self.kind!r}")
        n = 3 if self.kind == "box" else 2
        if len(self.size) != n or not all(np.isfinite(s) and s > 0 for s in self.size):
            raise GeometryError(f"a {self.kind} needs {n} positive finite sizes, got {self.size}")

    @property
    def height_m(self) -> float:
        """Height of the top above the floor, metres."""
        return float(self.size[-1])

    @property
    def category_id(self) -> int:
        return _CATEGORY_BY_NAME[self.category].id

    @property
    def footprint_radius_m(self) -> float:
        """Radius of the smallest circle about `center_xy` that contains the footprint, metres."""
        if self.kind == "box":
            return 0.5 * float(np.hypot(self.size[0], self.size[1]))
        return float(self.size[0])

    def corners_world(self) -> np.ndarray:
        """(8, 3) float64 corners of the yaw-aligned 3D box that bounds the object, world frame, m.

        Order: bottom face (z = 0) then top face, each counter-clockwise seen from above starting at
        local (−dx/2, −dy/2). For a cylinder the box is the square (2r × 2r) about its axis.
        """
        if self.kind == "box":
            hx, hy, hz = 0.5 * self.size[0], 0.5 * self.size[1], self.size[2]
        else:
            hx = hy = self.size[0]
            hz = self.size[1]
        local = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]], dtype=np.float64)
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        xy = local @ np.array([[c, s], [-s, c]]) + np.asarray(self.center_xy, dtype=np.float64)
        bottom = np.column_stack([xy, np.zeros(4)])
        top = np.column_stack([xy, np.full(4, hz)])
        return np.vstack([bottom, top])


@dataclass(frozen=True, eq=False)
class SyntheticScene:
    """One rendered scene; arrays are (H, W, ...) on the pixel grid of the image.

    rgb: (H, W, 3) uint8.
    depth_m: (H, W) float32 planar z depth in the OpenCV camera frame, metres; 0.0 where not valid.
    valid: (H, W) bool, False where the ray hits nothing (sky) or the hit is beyond max_depth_m.
    K: (3, 3) float64 intrinsics, pixels.
    g_cam: (3,) float64 unit gravity (down) in the camera frame; == R_world_from_cam.T @ (0, 0, −1).
    R_world_from_cam, t_world_from_cam: (3, 3), (3,) float64; P_world = R·P_cam + t, world z up,
        origin on the floor below the camera (t = (0, 0, camera_height_m)).
    instance_map: (H, W) int32 index into `objects`, −1 for floor, walls, ceiling and sky.
    surface_map: (H, W) int8, one of SURFACE_NONE/FLOOR/WALL/CEILING/OBJECT.
    normal_cam: (H, W, 3) float32 unit surface normals in the camera frame facing the camera,
        0 where nothing was hit.
    objects: the placed objects, world frame.
    categories: COCO-style [{id, name, supercategory}], the same table for every scene.
    """

    rgb: np.ndarray
    depth_m: np.ndarray
    valid: np.ndarray
    K: np.ndarray
    g_cam: np.ndarray
    R_world_from_cam: np.ndarray
    t_world_from_cam: np.ndarray
    camera_height_m: float
    roll_deg: float
    pitch_deg: float
    instance_map: np.ndarray
    surface_map: np.ndarray
    normal_cam: np.ndarray
    objects: tuple[SceneObject, ...]
    categories: list[dict] = field(default_factory=lambda: [dict(c) for c in CATEGORIES])

    @property
    def floor_mask(self) -> np.ndarray:
        """(H, W) bool: pixels whose ray hits the floor (valid or beyond max_depth_m)."""
        return self.surface_map == SURFACE_FLOOR

    def coco_annotations(self, image_id: int | str = 0, boxes_only: bool = False) -> list[dict]:
        """COCO annotation dicts, one per object with at least one pixel, in `objects` order.

        `id` is the object's index in `objects` + 1, so `ann["id"] - 1` is its value in
        `instance_map`. bbox = [x, y, w, h] is the tight box of the mask in COCO's convention:
        x = min col, y = min row, w = max col − min col + 1, h = max row − min row + 1 (floats).
        segmentation: compressed RLE (pycocotools) with `counts` as str, area = mask pixel count;
        with boxes_only=True segmentation is [] and area = w·h, like a box-only dataset.
        """
        height, width = self.instance_map.shape
        anns = []
        for idx, obj in enumerate(self.objects):
            mask = self.instance_map == idx
            if not mask.any():
                continue
            rows = np.flatnonzero(mask.any(axis=1))
            cols = np.flatnonzero(mask.any(axis=0))
            x, y = float(cols[0]), float(rows[0])
            w, h = float(cols[-1] - cols[0] + 1), float(rows[-1] - rows[0] + 1)
            if boxes_only:
                seg: dict | list = []
                area = w * h
            else:
                rle = mask_utils.encode(np.asfortranarray(mask.astype(np.uint8)))
                seg = {"size": [int(height), int(width)], "counts": rle["counts"].decode("ascii")}
                area = float(mask.sum())
            anns.append(
                {
                    "id": idx + 1,
                    "image_id": image_id,
                    "category_id": obj.category_id,
                    "bbox": [x, y, w, h],
                    "area": area,
                    "iscrowd": 0,
                    "segmentation": seg,
                }
            )
        return anns


def _g_cam_from_roll_pitch(roll_deg: float, pitch_deg: float) -> np.ndarray:
    """(3,) unit gravity in the camera frame for this module's roll/pitch convention (see top)."""
    r, p = np.radians(roll_deg), np.radians(pitch_deg)
    return np.array([np.sin(r) * np.cos(p), np.cos(r) * np.cos(p), np.sin(p)])


def _R_world_from_cam(g_cam: np.ndarray) -> np.ndarray:
    """(3, 3) rotation whose rows are the world axes in camera coordinates (z = −g, x = proj. cam x).

    Written independently of `gravity.py` on purpose: this is the ground truth that tests of that
    module compare against. Needs |roll| < 90° so the camera x axis is not vertical.
    """
    ez = -g_cam / np.linalg.norm(g_cam)
    ex = np.array([1.0, 0.0, 0.0]) - ez[0] * ez
    ex /= np.linalg.norm(ex)
    ey = np.cross(ez, ex)
    return np.stack([ex, ey, ez])


def _rot_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# ---- ray / primitive intersections: origin o (3,), direction components Dx, Dy, Dz (M,), world ----
# Components are separate 1-D arrays because per-axis ufuncs on them are several times faster than
# reductions over the short last axis of an (M, 3) array.


def _hit_plane(o: np.ndarray, Dx, Dy, Dz, n: np.ndarray, c: float) -> np.ndarray:
    """(M,) ray parameter of the hit with the plane n·P = c seen from its front (n·D < 0), else inf."""
    denom = n[0] * Dx + n[1] * Dy + n[2] * Dz
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (c - float(n @ o)) / denom
    return np.where((denom < 0) & (s > _EPS_HIT), s, np.inf)


def _hit_box(o: np.ndarray, Dx, Dy, Dz, obj: SceneObject) -> np.ndarray:
    """(M,) ray parameter of the entry into an oriented box (slab method in the box frame), else inf."""
    c, s = np.cos(obj.yaw), np.sin(obj.yaw)
    ox, oy = o[0] - obj.center_xy[0], o[1] - obj.center_xy[1]
    # World -> box frame: rotate by −yaw about z.
    o_l = (c * ox + s * oy, -s * ox + c * oy, o[2])
    D_l = (c * Dx + s * Dy, -s * Dx + c * Dy, Dz)
    dx, dy, dz = obj.size
    lo = (-0.5 * dx, -0.5 * dy, 0.0)
    hi = (0.5 * dx, 0.5 * dy, dz)
    t_near = np.full(Dx.shape, -np.inf)
    t_far = np.full(Dx.shape, np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        for a in range(3):
            inv = 1.0 / D_l[a]
            t1 = (lo[a] - o_l[a]) * inv
            t2 = (hi[a] - o_l[a]) * inv
            # fmin/fmax skip the NaN of 0·inf (a ray parallel to a slab plane through the origin).
            t_near = np.fmax(t_near, np.fmin(t1, t2))
            t_far = np.fmin(t_far, np.fmax(t1, t2))
    ok = np.isfinite(t_near) & (t_near <= t_far) & (t_near > _EPS_HIT)
    return np.where(ok, t_near, np.inf)


def _hit_cylinder(o: np.ndarray, Dx, Dy, Dz, obj: SceneObject) -> np.ndarray:
    """(M,) ray parameter of the first hit with a vertical cylinder's side or top cap, else inf."""
    r, height = obj.size
    ox, oy, oz = o[0] - obj.center_xy[0], o[1] - obj.center_xy[1], o[2]
    a = Dx * Dx + Dy * Dy
    b = 2.0 * (ox * Dx + oy * Dy)
    c = ox * ox + oy * oy - r * r
    disc = b * b - 4.0 * a * c
    with np.errstate(divide="ignore", invalid="ignore"):
        s_side = (-b - np.sqrt(np.maximum(disc, 0.0))) / (2.0 * a)
        z_side = oz + s_side * Dz
        side_ok = (disc >= 0) & (a > 0) & (s_side > _EPS_HIT) & (z_side >= 0) & (z_side <= height)
        s_cap = (height - oz) / Dz
        px = ox + s_cap * Dx
        py = oy + s_cap * Dy
        cap_ok = (s_cap > _EPS_HIT) & (px * px + py * py <= r * r)
    return np.fmin(np.where(side_ok, s_side, np.inf), np.where(cap_ok, s_cap, np.inf))


def _screen_rect(obj: SceneObject, K, R, t, width: int, height: int) -> tuple[int, int, int, int] | None:
    """(row0, row1, col0, col1), end-exclusive, of pixels that can see obj; None = maybe any pixel.

    The object lies inside its bounding box, whose image lies inside the hull of its projected
    corners when all are in front of the camera; a 1-pixel margin absorbs rounding.
    """
    uvz = _project_world(obj.corners_world(), K, R, t)
    if (uvz[:, 2] <= 1e-3).any():
        return None
    c0 = int(np.clip(np.floor(uvz[:, 0].min()) - 1, 0, width))
    c1 = int(np.clip(np.ceil(uvz[:, 0].max()) + 2, 0, width))
    r0 = int(np.clip(np.floor(uvz[:, 1].min()) - 1, 0, height))
    r1 = int(np.clip(np.ceil(uvz[:, 1].max()) + 2, 0, height))
    return r0, r1, c0, c1


def _box_normals(P: np.ndarray, obj: SceneObject) -> np.ndarray:
    """(M, 3) outward world normals of box surface points P (M, 3): the face the point is nearest."""
    Rz = _rot_z(obj.yaw)
    half = np.array([0.5 * obj.size[0], 0.5 * obj.size[1], 0.5 * obj.size[2]])
    q = (P - np.array([obj.center_xy[0], obj.center_xy[1], half[2]])) @ Rz
    ratio = np.abs(q) / half
    axis = np.argmax(ratio, axis=1)
    n_l = np.zeros_like(q)
    n_l[np.arange(len(q)), axis] = np.sign(q[np.arange(len(q)), axis])
    return n_l @ Rz.T


def _cylinder_normals(P: np.ndarray, obj: SceneObject) -> np.ndarray:
    """(M, 3) outward world normals of cylinder surface points: +z on the cap, radial on the side."""
    r, height = obj.size
    radial = np.column_stack([P[:, 0] - obj.center_xy[0], P[:, 1] - obj.center_xy[1], np.zeros(len(P))])
    radial /= np.maximum(np.linalg.norm(radial, axis=1, keepdims=True), 1e-12)
    on_cap = np.abs(P[:, 2] - height) < 1e-6 * max(1.0, height)
    return np.where(on_cap[:, None], np.array([0.0, 0.0, 1.0]), radial)


# ---- layout -------------------------------------------------------------------------------------


def _room_walls(room_size_m: tuple[float, float], room_yaw: float) -> list[tuple[np.ndarray, float]]:
    """Four walls as inward-facing planes (n, c) with n·P = c, world frame.

    The room is room_size_m = (width, length) metres, rotated by room_yaw about z; the camera
    (at the world origin, horizontally) stands 1.5 m from the back wall, centred in width.
    """
    width, length = room_size_m
    Rz = _rot_z(room_yaw)[:2, :2]
    planes = []
    # (inward normal in the room frame, signed offset along it)
    for n2, off in (
        ((1.0, 0.0), -0.5 * width),
        ((-1.0, 0.0), -0.5 * width),
        ((0.0, 1.0), -1.5),
        ((0.0, -1.0), -(length - 1.5)),
    ):
        n_w = Rz @ np.array(n2)
        planes.append((np.array([n_w[0], n_w[1], 0.0]), float(off)))
    return planes


def _project_world(P_world: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(M, 3) world points -> (M, 3) (u, v, z_cam)."""
    P_cam = (P_world - t) @ R  # R.T @ (P − t), row-wise
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (P_cam @ K.T)[:, :2] / P_cam[:, 2:3]
    return np.column_stack([uv, P_cam[:, 2]])


def _sample_objects(
    rng: np.random.Generator,
    n_objects: int,
    K: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    width: int,
    height: int,
    walls: list[tuple[np.ndarray, float]] | None,
    max_tries: int = 400,
) -> list[SceneObject]:
    """Place n_objects non-intersecting objects in front of the camera, inside the room if any.

    An object is accepted when the centre of its bottom, middle or top projects inside the
    central 90% of the image, in front of the camera, and its footprint circle clears the walls
    by 5 cm, the other objects by 10 cm and the camera by 60 cm. (`make_scene` then checks that
    occlusion and the image border left enough of each object.)
    """
    hfov = 2.0 * np.arctan(0.5 * width / K[0, 0])
    placed: list[SceneObject] = []
    for _ in range(n_objects):
        for _try in range(max_tries):
            spec = _CATALOG[rng.integers(len(_CATALOG))]
            size = tuple(float(s) * float(rng.uniform(0.9, 1.1)) for s in spec.size)
            bearing = rng.uniform(-0.45, 0.45) * hfov
            dist = rng.uniform(1.8, 6.0)
            cxy = (float(dist * -np.sin(bearing)), float(dist * np.cos(bearing)))
            color = tuple(int(np.clip(c + rng.integers(-20, 21), 0, 255)) for c in spec.color)
            obj = SceneObject(spec.name, spec.kind, cxy, float(rng.uniform(-np.pi, np.pi)), size, color)
            rad = obj.footprint_radius_m
            if np.hypot(*cxy) < rad + 0.6:
                continue
            if any(
                np.hypot(cxy[0] - p.center_xy[0], cxy[1] - p.center_xy[1]) < rad + p.footprint_radius_m + 0.1
                for p in placed
            ):
                continue
            if walls is not None and any(n[0] * cxy[0] + n[1] * cxy[1] - c < rad + 0.05 for n, c in walls):
                continue
            pts = np.array([[cxy[0], cxy[1], z] for z in (0.0, 0.5 * obj.height_m, obj.height_m)])
            uvz = _project_world(pts, K, R, t)
            inside = (
                (uvz[:, 2] > 0.1)
                & (uvz[:, 0] > 0.05 * width)
                & (uvz[:, 0] < 0.95 * width)
                & (uvz[:, 1] > 0.05 * height)
                & (uvz[:, 1] < 0.95 * height)
            )
            if inside.any():
                placed.append(obj)
                break
        else:
            raise GeometryError(
                f"could not place object {len(placed) + 1} of {n_objects} visibly without overlap "
                f"in {max_tries} tries; use fewer objects, a wider fov_deg or a smaller |pitch_deg|"
            )
    return placed


# ---- rendering ----------------------------------------------------------------------------------


@dataclass
class _Cast:
    """Nearest hits of all pixel rays (flattened, N = H·W), world frame."""

    D: np.ndarray  # (N, 3) ray directions with camera-frame z = 1
    s: np.ndarray  # (N,) ray parameter of the nearest hit (= planar depth), inf where none
    prim: np.ndarray  # (N,) int16 index into `prims`
    prims: list[tuple[int, int]]  # (surface label, index into walls or objects)

    def instance_map(self) -> np.ndarray:
        """(N,) int32 object index per pixel, −1 elsewhere."""
        lut = np.array([ref if label == SURFACE_OBJECT else -1 for label, ref in self.prims], np.int32)
        return np.where(np.isfinite(self.s), lut[self.prim], -1)


def _cast(
    K: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    width: int,
    height: int,
    objects: Sequence[SceneObject],
    walls: list[tuple[np.ndarray, float]] | None,
    ceiling_height_m: float | None,
) -> _Cast:
    """Intersect every pixel's ray with every primitive and keep the nearest positive hit."""
    n_pix = width * height
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    d_cam = np.column_stack(
        [(u.ravel() - K[0, 2]) / K[0, 0], (v.ravel() - K[1, 2]) / K[1, 1], np.ones(n_pix)]
    )  # z = 1, so the ray parameter of a hit IS its planar depth
    D = d_cam @ R.T
    Dx, Dy, Dz = (np.ascontiguousarray(D[:, a]) for a in range(3))
    o = np.asarray(t, dtype=np.float64)

    prims: list[tuple[int, int]] = [(SURFACE_FLOOR, -1)]
    s_best = _hit_plane(o, Dx, Dy, Dz, np.array([0.0, 0.0, 1.0]), 0.0)
    best = np.zeros(n_pix, np.int16)

    def keep_nearer(s: np.ndarray, sel: np.ndarray | None, label: int, ref: int) -> None:
        idx = np.arange(n_pix) if sel is None else sel
        nearer = s < s_best[idx]
        s_best[idx[nearer]] = s[nearer]
        best[idx[nearer]] = len(prims)
        prims.append((label, ref))

    if walls is not None:
        for j, (n, c) in enumerate(walls):
            keep_nearer(_hit_plane(o, Dx, Dy, Dz, n, c), None, SURFACE_WALL, j)
        if ceiling_height_m is not None:
            s_ceil = _hit_plane(o, Dx, Dy, Dz, np.array([0.0, 0.0, -1.0]), -ceiling_height_m)
            keep_nearer(s_ceil, None, SURFACE_CEILING, -1)
    pix = np.arange(n_pix).reshape(height, width)
    for i, obj in enumerate(objects):
        # Cast objects only over the pixels of their screen rectangle: most of the time is saved here.
        rect = _screen_rect(obj, K, R, t, width, height)
        if rect is None:
            sel, dx, dy, dz = None, Dx, Dy, Dz
        else:
            sel = pix[rect[0] : rect[1], rect[2] : rect[3]].ravel()
            dx, dy, dz = Dx[sel], Dy[sel], Dz[sel]
        s = _hit_box(o, dx, dy, dz, obj) if obj.kind == "box" else _hit_cylinder(o, dx, dy, dz, obj)
        keep_nearer(s, sel, SURFACE_OBJECT, i)
    return _Cast(D=D, s=s_best, prim=best, prims=prims)


def _shade(
    cast: _Cast,
    R: np.ndarray,
    t: np.ndarray,
    width: int,
    height: int,
    objects: Sequence[SceneObject],
    walls: list[tuple[np.ndarray, float]] | None,
    max_depth_m: float,
    rgb_noise: float,
    rng: np.random.Generator,
    wall_colors: np.ndarray,
) -> dict:
    """Per-pixel maps of the nearest hits: a dict of SyntheticScene field arrays."""
    n_pix = width * height
    hit = np.isfinite(cast.s)
    hit_idx = np.flatnonzero(hit)
    P = np.asarray(t, dtype=np.float64) + cast.s[hit_idx, None] * cast.D[hit_idx]  # (M, 3) world
    prim = cast.prim[hit_idx]
    order = np.argsort(prim, kind="stable")  # group the hits by primitive in one pass
    bounds = np.searchsorted(prim[order], np.arange(len(cast.prims) + 1))

    surface = np.zeros(n_pix, np.int8)
    instance = np.full(n_pix, -1, np.int32)
    normal_h = np.zeros((len(hit_idx), 3), np.float32)  # world normals of the hits
    albedo_h = np.zeros((len(hit_idx), 3), np.float32)
    for k, (label, ref) in enumerate(cast.prims):
        loc = order[bounds[k] : bounds[k + 1]]
        if loc.size == 0:
            continue
        surface[hit_idx[loc]] = label
        Pk = P[loc]
        if label == SURFACE_FLOOR:
            normal_h[loc] = (0.0, 0.0, 1.0)
            checker = (np.floor(Pk[:, 0] / 0.5) + np.floor(Pk[:, 1] / 0.5)) % 2
            albedo_h[loc] = np.where(checker[:, None] > 0, (175.0, 155.0, 125.0), (115.0, 95.0, 75.0))
        elif label == SURFACE_WALL:
            n_vec = walls[ref][0]
            normal_h[loc] = n_vec
            along = Pk[:, 0] * -n_vec[1] + Pk[:, 1] * n_vec[0]  # horizontal coordinate on the wall
            stripes = 1.0 + 0.07 * np.sign(np.sin(2 * np.pi * along / 0.3))
            albedo_h[loc] = wall_colors[ref] * stripes[:, None]
        elif label == SURFACE_CEILING:
            normal_h[loc] = (0.0, 0.0, -1.0)
            albedo_h[loc] = (235.0, 235.0, 228.0)
        else:
            instance[hit_idx[loc]] = ref
            obj = objects[ref]
            normal_h[loc] = _box_normals(Pk, obj) if obj.kind == "box" else _cylinder_normals(Pk, obj)
            bands = 1.0 + 0.06 * np.sign(np.sin(2 * np.pi * Pk[:, 2] / 0.12))
            albedo_h[loc] = np.asarray(obj.color, dtype=np.float64) * bands[:, None]

    # Sky gradient by elevation where nothing was hit, Lambertian shading elsewhere.
    Dz = cast.D[:, 2]
    elev = np.clip(Dz / np.linalg.norm(cast.D, axis=1), 0.0, 1.0).astype(np.float32)[:, None]
    color = (1.0 - elev) * np.float32([200.0, 220.0, 240.0]) + elev * np.float32([70.0, 120.0, 200.0])
    shade = 0.45 + 0.55 * np.clip(normal_h @ _LIGHT_WORLD.astype(np.float32), 0.0, 1.0)
    color[hit_idx] = albedo_h * shade[:, None]
    if rgb_noise > 0:
        color += np.float32(rgb_noise) * rng.standard_normal(color.shape, dtype=np.float32)
    rgb = np.clip(color + 0.5, 0, 255).astype(np.uint8)  # +0.5 then truncation = rounding

    normal_cam = np.zeros((n_pix, 3), np.float32)
    normal_cam[hit_idx] = normal_h @ R.astype(np.float32)  # R.T @ n_world, row-wise
    valid = hit & (cast.s <= max_depth_m)
    depth = np.where(valid, cast.s, 0.0).astype(np.float32)
    return {
        "rgb": rgb.reshape(height, width, 3),
        "depth_m": depth.reshape(height, width),
        "valid": valid.reshape(height, width),
        "instance_map": instance.reshape(height, width),
        "surface_map": surface.reshape(height, width),
        "normal_cam": normal_cam.reshape(height, width, 3),
    }


def make_scene(
    seed: int = 0,
    width: int = 320,
    height: int = 240,
    fov_deg: float = 60.0,
    camera_height_m: float = 1.5,
    roll_deg: float | None = None,
    pitch_deg: float | None = None,
    n_objects: int = 4,
    room: bool = True,
    room_size_m: tuple[float, float] = (6.0, 8.0),
    room_yaw_deg: float | None = None,
    ceiling_height_m: float | None = 3.0,
    objects: Sequence[SceneObject] | None = None,
    principal_point: tuple[float, float] | None = None,
    max_depth_m: float = 80.0,
    rgb_noise: float = 2.0,
    min_visible_px: int | None = None,
) -> SyntheticScene:
    """Render a synthetic RGB-D scene with exact depth, pose, instances and normals.

    seed: drives everything drawn at random (angles left None, layout, colours, RGB noise).
    width, height: image size, pixels. fov_deg: HORIZONTAL field of view; fx = fy = 0.5·W/tan(fov/2).
    principal_point: (cx, cy) in pixels; default the image centre ((W − 1)/2, (H − 1)/2).
    camera_height_m: camera centre above the floor, metres.
    roll_deg, pitch_deg: see the module docstring (pitch > 0 looks down, roll > 0 turns the camera
        clockwise seen from behind); None draws roll ∈ [−5°, 5°], pitch ∈ [0°, 20°] from the seed.
    n_objects: objects placed at random (ignored when `objects` is given).
    room: four walls (room_size_m = (width, length), the camera 1.5 m from the back wall, rotated
        by room_yaw_deg about z; None draws it in [−20°, 20°]) and a ceiling at ceiling_height_m
        (None: no ceiling). room=False: floor only, the rest is sky (not valid).
    objects: place exactly these objects (world frame) instead of random ones; no visibility check.
    max_depth_m: hits farther than this are not valid (like a sensor's range); the RGB still shows them.
    rgb_noise: std of Gaussian noise added to the RGB, intensity levels.
    min_visible_px: with random objects, each must cover at least this many pixels (else the layout
        is redrawn, up to 20 times); default max(30, 0.2% of the image).
    Raises GeometryError for impossible parameters or when no valid layout is found.
    """
    if width < 8 or height < 8:
        raise GeometryError(f"image must be at least 8×8 pixels, got {width}×{height}")
    if not 10.0 <= fov_deg <= 150.0:
        raise GeometryError(f"fov_deg must be in [10, 150], got {fov_deg}")
    if not (np.isfinite(camera_height_m) and camera_height_m > 0):
        raise GeometryError(f"camera_height_m must be positive, got {camera_height_m}")
    if n_objects < 0:
        raise GeometryError(f"n_objects must be >= 0, got {n_objects}")
    if not max_depth_m > 0:
        raise GeometryError(f"max_depth_m must be positive, got {max_depth_m}")
    if room and ceiling_height_m is not None and ceiling_height_m <= camera_height_m:
        raise GeometryError(f"ceiling_height_m ({ceiling_height_m}) must be above camera_height_m ({camera_height_m})")
    rng = np.random.default_rng(seed)
    # Draw every random angle even when given, so the layout of a seed does not depend on them.
    roll_draw, pitch_draw, yaw_draw = rng.uniform(-5, 5), rng.uniform(0, 20), rng.uniform(-20, 20)
    roll_deg = float(roll_draw if roll_deg is None else roll_deg)
    pitch_deg = float(pitch_draw if pitch_deg is None else pitch_deg)
    room_yaw_deg = float(yaw_draw if room_yaw_deg is None else room_yaw_deg)
    if not (abs(roll_deg) < 89.0 and abs(pitch_deg) < 89.0):
        raise GeometryError(f"|roll_deg| and |pitch_deg| must be < 89, got {roll_deg}, {pitch_deg}")

    f = 0.5 * width / np.tan(0.5 * np.radians(fov_deg))
    cx, cy = principal_point if principal_point is not None else ((width - 1) / 2.0, (height - 1) / 2.0)
    K = np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])
    g_cam = _g_cam_from_roll_pitch(roll_deg, pitch_deg)
    R = _R_world_from_cam(g_cam)
    t = np.array([0.0, 0.0, camera_height_m])
    walls = _room_walls(room_size_m, np.radians(room_yaw_deg)) if room else None
    wall_colors = rng.uniform([150, 150, 140], [230, 225, 215], size=(4, 3))
    if room:
        # The camera must stand inside the room.
        for n, c in walls:
            if float(n @ t) - c <= 0.05:
                raise GeometryError(f"room_size_m={room_size_m} too small: the camera is outside the room")

    geo = dict(K=K, R=R, t=t, width=width, height=height, walls=walls, ceiling_height_m=ceiling_height_m)
    if objects is not None:
        placed = list(objects)
        cast = _cast(objects=placed, **geo)
    else:
        need = max(30, int(0.002 * width * height)) if min_visible_px is None else int(min_visible_px)
        for _attempt in range(20):
            placed = _sample_objects(rng, n_objects, K, R, t, width, height, walls)
            cast = _cast(objects=placed, **geo)
            counts = np.bincount(cast.instance_map() + 1, minlength=len(placed) + 1)[1:]
            if (counts >= need).all():  # no object hidden behind the others or cut to a sliver
                break
        else:
            raise GeometryError(f"no layout of {n_objects} objects with every object covering >= {need} px in 20 draws")
    maps = _shade(cast, R, t, width, height, placed, walls, max_depth_m, rgb_noise, rng, wall_colors)
    return SyntheticScene(
        g_cam=g_cam,
        K=K,
        R_world_from_cam=R,
        t_world_from_cam=t,
        camera_height_m=float(camera_height_m),
        roll_deg=roll_deg,
        pitch_deg=pitch_deg,
        objects=tuple(placed),
        **maps,
    )


# ---- degradations for fusion tests --------------------------------------------------------------


def relative_from_metric(
    depth_m: np.ndarray,
    valid: np.ndarray,
    kind: str,
    scale: float = 1.0,
    shift: float = 0.0,
) -> tuple[np.ndarray, dict]:
    """A relative map with the ambiguity of `kind`, made from exact metric depth.

    depth_m: (H, W) planar depth, metres; valid: (H, W) bool (depth must be > 0 there).
    kind / forward model (d = depth_m, a = scale, b = shift):
      scale_invariant_depth:       rel = d / a            (b must be 0)
      affine_invariant_depth:      rel = a·d + b
      affine_invariant_disparity:  rel = a / d + b
    Returns (rel (H, W) float32, 0 where not valid; params). params holds kind, scale, shift and
    the coefficients fusion must recover, target = metric_scale·rel + metric_shift, where target
    is depth_m for the two depth kinds and 1/depth_m for disparity.
    """
    if kind not in DEPTH_REL_KINDS:
        raise GeometryError(f"kind must be one of {DEPTH_REL_KINDS}, got {kind!r}")
    if not (np.isfinite(scale) and scale > 0):
        raise GeometryError(f"scale must be positive and finite, got {scale}")
    if kind == "scale_invariant_depth" and shift != 0:
        raise GeometryError("scale_invariant_depth has no shift; pass shift=0")
    depth = np.asarray(depth_m, dtype=np.float64)
    valid = np.asarray(valid, dtype=bool)
    if depth.shape != valid.shape or depth.ndim != 2:
        raise GeometryError(f"depth_m {depth.shape} and valid {valid.shape} must be the same (H, W)")
    if not (np.isfinite(depth[valid]).all() and (depth[valid] > 0).all()):
        raise GeometryError("depth_m must be finite and > 0 wherever valid is True")
    d = np.where(valid, depth, 1.0)
    if kind == "scale_invariant_depth":
        rel, m_scale, m_shift = d / scale, scale, 0.0
    elif kind == "affine_invariant_depth":
        rel, m_scale, m_shift = scale * d + shift, 1.0 / scale, -shift / scale
    else:
        rel, m_scale, m_shift = scale / d + shift, 1.0 / scale, -shift / scale
    params = {
        "kind": kind,
        "scale": float(scale),
        "shift": float(shift),
        "metric_scale": float(m_scale),
        "metric_shift": float(m_shift),
    }
    return np.where(valid, rel, 0.0).astype(np.float32), params


def noisy_metric(
    depth_m: np.ndarray,
    valid: np.ndarray,
    rel_noise: float = 0.05,
    blur_px: float = 0.0,
    bias: float = 1.0,
    rng: np.random.Generator | int = 0,
) -> np.ndarray:
    """A degraded metric depth map, like a monocular metric model's output.

    depth_m: (H, W) metres; valid: (H, W) bool. Returns (H, W) float32, 0 where not valid:
    bias · blur(depth_m) · (1 + rel_noise·n), n ~ N(0, 1) clipped to ±3 (so the factor stays > 0
    and its mean is exactly 1). blur_px: Gaussian sigma in pixels, a normalised convolution over
    valid pixels only, so invalid zeros never bleed in (depth edges do smear, like real models).
    bias: a global scale error. rng: a Generator or a seed.
    """
    depth = np.asarray(depth_m, dtype=np.float32)
    valid = np.asarray(valid, dtype=bool)
    if depth.shape != valid.shape or depth.ndim != 2:
        raise GeometryError(f"depth_m {depth.shape} and valid {valid.shape} must be the same (H, W)")
    if not 0.0 <= rel_noise < 1.0 / 3.0:
        raise GeometryError(f"rel_noise must be in [0, 1/3) so depth stays positive, got {rel_noise}")
    if not (np.isfinite(bias) and bias > 0):
        raise GeometryError(f"bias must be positive, got {bias}")
    if blur_px < 0:
        raise GeometryError(f"blur_px must be >= 0, got {blur_px}")
    rng = np.random.default_rng(rng) if not isinstance(rng, np.random.Generator) else rng
    out = np.where(valid, depth, 0.0).astype(np.float32)
    if blur_px > 0:
        w = valid.astype(np.float32)
        num = cv2.GaussianBlur(out, (0, 0), sigmaX=blur_px, borderType=cv2.BORDER_REPLICATE)
        den = cv2.GaussianBlur(w, (0, 0), sigmaX=blur_px, borderType=cv2.BORDER_REPLICATE)
        out = np.where(valid & (den > 1e-6), num / np.maximum(den, 1e-6), 0.0).astype(np.float32)
    n = np.clip(rng.standard_normal(depth.shape), -3.0, 3.0)
    out = out * np.float32(bias) * (1.0 + rel_noise * n).astype(np.float32)
    return np.where(valid, out, 0.0).astype(np.float32)
