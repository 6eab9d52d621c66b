"""Intrinsics from EXIF tags, and the EXIF Orientation tag applied consistently to K and pixels.

Pure: the input is a plain dict of EXIF tag name (Pillow's `ExifTags.TAGS` names) → number, plus
the size of the image AS STORED in the file (what Pillow reports before `exif_transpose`). No
file I/O; `operators.backends.exif` reads the tags.

Which image K refers to
    `ExifIntrinsics.K` is in pixels of the STORED image, because that is the grid the EXIF
    size and focal-plane tags describe (ExifImageWidth and FocalPlaneXResolution run along the
    stored x axis). `K_oriented` is in pixels of the image after applying the Orientation tag
    (`orient_image`, same as Pillow's `ImageOps.exif_transpose`); a pipeline that feeds models
    upright images uses `K_oriented`. The principal point is assumed at the geometric centre.

Routes, in order of preference (every route that works is also reported in `alternatives`)
    1. FocalLengthIn35mmFilm (tag 0xA405). CIPA's Exif standard defines it only as "the
       equivalent focal length assuming a 35mm film camera"; the equivalence used by camera
       makers, by CIPA's catalogue guideline DCG-001 and by ExifTool's ScaleFactor35efl is EQUAL
       DIAGONAL ANGLE OF VIEW against the 36 × 24 mm frame (diagonal 43.27 mm). The real files
       agree: the Nikon COOLPIX P6000 samples all give FL35/FL = 4.67 ± 0.03 over a 4× zoom, the
       diagonal crop factor of its 1/1.7" (7.44 × 5.58 mm, 9.30 mm diagonal) sensor (4.65), not
       the width ratio 36/7.44 = 4.84. So focal_px = FL35 · hypot(W, H) / 43.27, which needs no
       aspect-ratio correction: matching diagonals holds for any aspect (matching a 4:3 image on its
       width instead would give a focal 4 % shorter). The tag already includes digital zoom
       (the iPhone 6 sample: FocalLength 4.15 mm, DigitalZoomRatio 1.971, FL35 57 mm = 1.97 ×
       its native 29 mm), so DigitalZoomRatio is not applied again. It is an integer, so values
       near 28 mm carry up to ±2 % rounding.
    2. FocalLength + FocalPlaneXResolution/FocalPlaneYResolution + FocalPlaneResolutionUnit
       (2 = inch, 3 = cm; 4 = mm and 5 = µm, which some writers use outside the standard). The
       resolutions count image pixels per unit on the focal plane AT THE CAPTURED SIZE
       (ExifImageWidth/Height, i.e. PixelX/YDimension). If the stored image was resized after
       capture (the ianare samples were shrunk in GIMP, which kept the tags), the focal is scaled
       by stored/captured size. DigitalZoomRatio > 1 multiplies the focal (0 or 1: none).
    FocalLength alone (no sensor size) is not enough; sensor databases are out of scope.

Every result is checked for plausibility: a diagonal field of view outside
[min_fov_deg, max_fov_deg] (default 1°–170°; 1° because super-zoom compacts reach ~1.5°) means
wrong tags, and the route is rejected with that reason.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from operators.geometry.camera import FULL_FRAME_DIAGONAL_MM, K_as_3x3, fov_from_focal, make_K
from operators.geometry.errors import GeometryError

ROUTE_35MM = "exif_35mm_equivalent"
ROUTE_FOCAL_PLANE = "exif_focal_plane"
NO_ROUTE = "none"

# FocalPlaneResolutionUnit → millimetres. 1 ("no absolute unit") is deliberately absent.
_UNIT_MM = {2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}

# Alternative spellings of the tags we read (Exif 2.2+ names, exifread/ExifTool names).
_ALIASES = {
    "ExifImageWidth": ("ExifImageWidth", "PixelXDimension"),
    "ExifImageHeight": ("ExifImageHeight", "PixelYDimension", "ExifImageLength"),
    "FocalLengthIn35mmFilm": ("FocalLengthIn35mmFilm", "FocalLengthIn35mmFormat"),
}


# --- orientation -----------------------------------------------------------------------------

# Orientation → (M, which of W−1 / H−1 goes into the translation): u' = M·(u, v) + t.
# 1 normal, 2 mirror left-right, 3 rotate 180, 4 mirror top-bottom, 5 transpose,
# 6 rotate 90° clockwise, 7 transverse, 8 rotate 90° counter-clockwise (the display transform).
_ORIENT = {
    1: (((1, 0), (0, 1)), (None, None)),
    2: (((-1, 0), (0, 1)), ("w", None)),
    3: (((-1, 0), (0, -1)), ("w", "h")),
    4: (((1, 0), (0, -1)), (None, "h")),
    5: (((0, 1), (1, 0)), (None, None)),
    6: (((0, -1), (1, 0)), ("h", None)),
    7: (((0, -1), (-1, 0)), ("h", "w")),
    8: (((0, 1), (-1, 0)), (None, "w")),
}


def _check_orientation(orientation: int) -> int:
    if orientation not in _ORIENT or int(orientation) != orientation:
        raise GeometryError(f"EXIF orientation must be an integer 1..8, got {orientation!r}")
    return int(orientation)


def orientation_transform(orientation: int, wh: Sequence[int]) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """What applying EXIF `orientation` does to a stored W×H image.

    Returns (A, R, oriented_wh):
    A (3, 3) maps stored pixel coordinates to oriented ones, uv1' = A·uv1 (OpenCV pixel centres);
    R (3, 3) maps the stored camera frame to the oriented one, P' = R·P (so g_cam' = R·g_cam);
    det R = +1 for the rotations 1, 3, 6, 8 and −1 for the mirrorings 2, 4, 5, 7 (a mirrored
    image is not what any real camera sees, so its 3D frame is mirrored too);
    oriented_wh is (W, H), or (H, W) for 5–8.
    """
    o = _check_orientation(orientation)
    w, h = int(wh[0]), int(wh[1])
    if w <= 0 or h <= 0:
        raise GeometryError(f"image size must be positive, got {wh!r}")
    M, (tu, tv) = _ORIENT[o]
    ext = {"w": w - 1.0, "h": h - 1.0, None: 0.0}
    A = np.array([[M[0][0], M[0][1], ext[tu]], [M[1][0], M[1][1], ext[tv]], [0.0, 0.0, 1.0]])
    R = np.eye(3)
    R[:2, :2] = M
    return A, R, ((h, w) if o >= 5 else (w, h))


def orient_K(K: object, wh: Sequence[int], orientation: int) -> tuple[np.ndarray, tuple[int, int]]:
    """K of the stored W×H image → (K', (W', H')) of the image after applying `orientation`.

    K' = A·K·Rᵀ (see orientation_transform): projecting R·P with K' lands, in the oriented image,
    on the pixel content that projecting P with K hits in the stored image. fx and fy swap for
    orientations 5–8. A skewed K cannot be transposed into an upper-triangular one (GeometryError).
    """
    A, R, wh2 = orientation_transform(orientation, wh)
    K2 = A @ K_as_3x3(K) @ R.T
    K2 = K2 + 0.0  # turn −0.0 from the sign flips into 0.0
    if K2[1, 0] != 0:
        raise GeometryError("a K with skew cannot be re-oriented by a transposing EXIF orientation (5-8)")
    return K_as_3x3(K2), wh2


def orient_image(image: np.ndarray, orientation: int) -> np.ndarray:
    """Apply EXIF `orientation` to an (H, W[, C]) stored image: the upright image a viewer shows
    (pixel-identical to Pillow's ImageOps.exif_transpose). Returns a view where numpy allows."""
    img = np.asarray(image)
    if img.ndim < 2:
        raise GeometryError(f"image must be (H, W[, C]), got shape {img.shape}")
    o = _check_orientation(orientation)
    if o == 1:
        return img
    if o == 2:
        return img[:, ::-1]
    if o == 3:
        return img[::-1, ::-1]
    if o == 4:
        return img[::-1]
    if o == 5:
        return img.swapaxes(0, 1)
    if o == 6:
        return np.rot90(img, k=-1)
    if o == 7:
        return img[::-1, ::-1].swapaxes(0, 1)
    return np.rot90(img, k=1)


# --- result ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class ExifIntrinsics:
    """Intrinsics recovered from EXIF, or the reason there are none.

    image_wh: stored image size (W, H); oriented_wh: size after the Orientation tag.
    K: (3, 3) float64 in stored-image pixels, or None. K_oriented: the same camera for the
    oriented image, or None. focal_px: K[0, 0] (stored x axis), or None.
    method: ROUTE_35MM, ROUTE_FOCAL_PLANE or NO_ROUTE. reason: why no route worked ("" if one
    did). alternatives: fx (stored pixels) of every route that worked, for cross-checks.
    R_oriented_from_stored: (3, 3), P_oriented = R · P_stored. notes: assumptions made.
    """

    image_wh: tuple[int, int]
    orientation: int
    oriented_wh: tuple[int, int]
    method: str
    K: np.ndarray | None = None
    K_oriented: np.ndarray | None = None
    focal_px: float | None = None
    reason: str = ""
    alternatives: dict[str, float] = field(default_factory=dict)
    notes: tuple[str, ...] = ()
    R_oriented_from_stored: np.ndarray = field(default_factory=lambda: np.eye(3))

    @property
    def ok(self) -> bool:
        return self.K is not None


class _Unusable(Exception):
    """A route cannot give a focal length; the message says why."""


def _tag(tags: Mapping[str, object], name: str) -> float | None:
    """Tag value as float; None when absent; NaN when present but not a finite number."""
    for key in _ALIASES.get(name, (name,)):
        if key in tags and tags[key] is not None:
            value = tags[key]
            if isinstance(value, (tuple, list)) and len(value) == 1:
                value = value[0]
            try:
                out = float(value)  # IFDRational and numpy scalars convert too
            except (TypeError, ValueError):
                return math.nan
            return out if math.isfinite(out) else math.nan
    return None


def _required_positive(tags: Mapping[str, object], name: str, unit: str = "") -> float:
    v = _tag(tags, name)
    if v is None:
        raise _Unusable(f"{name} absent")
    if math.isnan(v):
        raise _Unusable(f"{name} is not a finite number ({tags.get(name)!r})")
    if v <= 0:
        raise _Unusable(f"{name} is {v:g}{unit} (0 means unknown)")
    return v


def _capture_scale(tags: Mapping[str, object], image_wh: tuple[int, int], notes: list[str]) -> tuple[float, float]:
    """Stored size / captured size per axis, from ExifImageWidth/Height (1 when absent)."""
    ew, eh = _tag(tags, "ExifImageWidth"), _tag(tags, "ExifImageHeight")
    w, h = image_wh
    if ew is None or eh is None or math.isnan(ew) or math.isnan(eh) or ew <= 0 or eh <= 0:
        notes.append("no ExifImageWidth/Height: assumed the stored size is the captured size")
        return 1.0, 1.0
    sx, sy = w / ew, h / eh
    # Integer rounding of a downscaled size moves the two factors apart by up to ~1 pixel.
    tol = max(0.01, 2.0 / min(w, h))
    if abs(sx / sy - 1.0) > tol:
        raise _Unusable(
            f"stored size {w}x{h} is not a uniform rescale of the EXIF size {ew:g}x{eh:g} "
            "(cropped or rotated after capture), so the focal-plane tags do not map onto it"
        )
    if abs(sx - 1.0) > 1e-9:
        notes.append(f"image resized after capture from {ew:g}x{eh:g}: focal scaled by {sx:.6g}")
    return sx, sy


def _route_35mm(tags: Mapping[str, object], image_wh: tuple[int, int], notes: list[str]) -> tuple[float, float]:
    f35 = _required_positive(tags, "FocalLengthIn35mmFilm", " mm")
    w, h = image_wh
    ew, eh = _tag(tags, "ExifImageWidth"), _tag(tags, "ExifImageHeight")
    if ew and eh and ew > 0 and eh > 0 and not math.isnan(ew + eh):
        # The equivalence is for the captured frame; a crop changes the diagonal it refers to.
        # A 90° turn of the pixels keeps the diagonal, so swapped sizes are fine.
        aspect, exif_aspect = w / h, ew / eh
        if min(abs(aspect / exif_aspect - 1.0), abs(aspect * exif_aspect - 1.0)) > max(0.01, 2.0 / min(w, h)):
            raise _Unusable(
                f"stored size {w}x{h} has another aspect ratio than the EXIF size {ew:g}x{eh:g} "
                "(cropped after capture), so the 35 mm equivalent does not describe it"
            )
    f = f35 * math.hypot(w, h) / FULL_FRAME_DIAGONAL_MM
    zoom = _tag(tags, "DigitalZoomRatio")
    if zoom is not None and not math.isnan(zoom) and zoom > 1.0:
        notes.append(f"DigitalZoomRatio {zoom:.4g} taken as included in FocalLengthIn35mmFilm")
    return f, f


def _route_focal_plane(tags: Mapping[str, object], image_wh: tuple[int, int], notes: list[str]) -> tuple[float, float]:
    f_mm = _required_positive(tags, "FocalLength", " mm")
    xres = _tag(tags, "FocalPlaneXResolution")
    if xres is None:
        raise _Unusable(f"FocalLength {f_mm:g} mm but no FocalPlaneXResolution (sensor size unknown)")
    xres = _required_positive(tags, "FocalPlaneXResolution")
    yres = _tag(tags, "FocalPlaneYResolution")
    yres = xres if yres is None or math.isnan(yres) or yres <= 0 else yres
    unit = _tag(tags, "FocalPlaneResolutionUnit")
    unit = 2.0 if unit is None else unit  # the Exif default is inches
    if unit not in _UNIT_MM:
        raise _Unusable(f"FocalPlaneResolutionUnit {unit:g} is not an absolute unit (2 inch, 3 cm, 4 mm, 5 um)")
    unit_mm = _UNIT_MM[int(unit)]
    sx, sy = _capture_scale(tags, image_wh, notes)
    zoom = _tag(tags, "DigitalZoomRatio")
    zoom = zoom if zoom is not None and not math.isnan(zoom) and zoom > 1.0 else 1.0
    if zoom > 1.0:
        notes.append(f"DigitalZoomRatio {zoom:.4g} applied to the focal-plane focal length")
    return f_mm * xres / unit_mm * sx * zoom, f_mm * yres / unit_mm * sy * zoom


_ROUTES = ((ROUTE_35MM, _route_35mm), (ROUTE_FOCAL_PLANE, _route_focal_plane))


def exif_orientation(tags: Mapping[str, object]) -> int:
    """The EXIF Orientation (1..8) of `tags`; 1 when it is missing or not one of 1..8."""
    o_val = _tag(tags, "Orientation")
    return int(o_val) if o_val is not None and not math.isnan(o_val) and o_val in _ORIENT else 1


def stored_wh(tags: Mapping[str, object], upright_wh: Sequence[int]) -> tuple[int, int]:
    """(W, H) of the image as stored in its file, from its size after applying `tags`' Orientation
    (the decoded, upright image): swapped for the orientations that transpose (5..8)."""
    return orientation_transform(exif_orientation(tags), upright_wh)[2]  # a transpose undoes itself


def intrinsics_from_exif(
    tags: Mapping[str, object],
    image_wh: Sequence[int],
    min_fov_deg: float = 1.0,
    max_fov_deg: float = 170.0,
) -> ExifIntrinsics:
    """Pinhole intrinsics from EXIF tags (see the module docstring for routes and conventions).

    tags: EXIF tag name (Pillow ExifTags names; IFD0 and Exif IFD merged) → number.
    image_wh: (W, H) of the image as stored in the file, before applying Orientation.
    Returns ExifIntrinsics; `.ok` is False with a `.reason` naming what each route lacked when
    no route works. Never raises for bad tag values (they are reasons); raises GeometryError for
    a bad image_wh.
    """
    if len(image_wh) != 2 or int(image_wh[0]) != image_wh[0] or int(image_wh[1]) != image_wh[1]:
        raise GeometryError(f"image_wh must be two integers (width, height), got {image_wh!r}")
    wh = (int(image_wh[0]), int(image_wh[1]))
    if wh[0] <= 0 or wh[1] <= 0:
        raise GeometryError(f"image_wh must be positive, got {image_wh!r}")

    notes: list[str] = []
    o_val = _tag(tags, "Orientation")
    orientation = exif_orientation(tags)
    if o_val is not None and orientation != o_val:  # present, but not one of 1..8
        notes.append(f"Orientation {tags.get('Orientation')!r} is not 1..8: ignored")
    A, R, oriented_wh = orientation_transform(orientation, wh)
    base = dict(image_wh=wh, orientation=orientation, oriented_wh=oriented_wh, R_oriented_from_stored=R)

    if not tags:
        return ExifIntrinsics(method=NO_ROUTE, reason="no EXIF tags", notes=tuple(notes), **base)

    found: dict[str, tuple[float, float, list[str]]] = {}
    failures: list[str] = []
    for name, route in _ROUTES:
        route_notes: list[str] = []
        try:
            fx, fy = route(tags, wh, route_notes)
            fov = fov_from_focal(0.5 * (fx + fy), math.hypot(*wh))
            if not (min_fov_deg <= fov <= max_fov_deg):
                raise _Unusable(
                    f"gives a diagonal field of view of {fov:.3g} deg, outside "
                    f"[{min_fov_deg:g}, {max_fov_deg:g}] deg: implausible tags"
                )
        except _Unusable as why:
            failures.append(f"{name}: {why}")
            continue
        found[name] = (fx, fy, route_notes)

    if not found:
        return ExifIntrinsics(
            method=NO_ROUTE,
            reason="no usable EXIF intrinsics (" + "; ".join(failures) + ")",
            notes=tuple(notes),
            **base,
        )
    method = next(name for name, _ in _ROUTES if name in found)
    fx, fy, route_notes = found[method]
    K = make_K(fx, fy, (wh[0] - 1) / 2.0, (wh[1] - 1) / 2.0)
    K_oriented, _ = orient_K(K, wh, orientation)
    return ExifIntrinsics(
        method=method,
        K=K,
        K_oriented=K_oriented,
        focal_px=float(fx),
        alternatives={name: float(v[0]) for name, v in found.items()},
        notes=tuple(notes + route_notes),
        **base,
    )
