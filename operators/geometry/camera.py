"""Pinhole intrinsics: construction, validation, conversions from model conventions, and how K
follows an image through resizing, cropping and padding.

Conventions (docs/conventions.md): OpenCV pixels — the centre of pixel (row i, col j) is
(u, v) = (j, i), the image spans u ∈ [−0.5, W − 0.5], v ∈ [−0.5, H − 0.5], and the geometric centre
is ((W − 1)/2, (H − 1)/2). K is 3×3 float64 (a handful of numbers; precision beats speed here):

    K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]]    (pixels; s, the skew, is 0 in practice)

Every image operation is an affine map of pixel coordinates, uv1' = A · uv1, so K' = A · K. That one
rule gives resize, crop, pad and their compositions without special cases.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from operators.geometry.errors import GeometryError

# Diagonal of the 36 × 24 mm frame, the reference of 35 mm-equivalent focal lengths.
FULL_FRAME_DIAGONAL_MM = math.hypot(36.0, 24.0)  # 43.2666 mm


def _positive_size(width: float, height: float, what: str = "image size") -> tuple[float, float]:
    w, h = float(width), float(height)
    if not (math.isfinite(w) and math.isfinite(h) and w > 0 and h > 0):
        raise GeometryError(f"{what} must be positive and finite, got {width}x{height}")
    return w, h


def _int_size(wh: Sequence[int], what: str) -> tuple[int, int]:
    if len(wh) != 2:
        raise GeometryError(f"{what} must be (width, height), got {wh!r}")
    w, h = wh
    if int(w) != w or int(h) != h or w <= 0 or h <= 0:
        raise GeometryError(f"{what} must be two positive integers (width, height), got {wh!r}")
    return int(w), int(h)


def make_K(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """K (3, 3) float64 from focal lengths and principal point, all in pixels; validated."""
    return K_as_3x3([fx, fy, cx, cy])


def K_as_3x3(value: object) -> np.ndarray:
    """Validate intrinsics given as [fx, fy, cx, cy] or as a 3×3 matrix (list or array).

    Returns a new (3, 3) float64 array. Raises GeometryError naming the problem: wrong shape,
    non-finite entries, non-positive focal length, or a bottom row / lower triangle that is not
    [0, 0, 1] / zero (that would not be a pinhole K). A skew K[0, 1] is kept as given.
    """
    if any(isinstance(x, (bool, np.bool_)) for x in np.asarray(value, dtype=object).ravel()):
        raise GeometryError(f"intrinsics must be numbers, not booleans, got {value!r}")  # True would read as 1
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise GeometryError(f"intrinsics must be numeric [fx, fy, cx, cy] or 3x3, got {value!r}") from exc
    if arr.shape == (4,):
        fx, fy, cx, cy = arr
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    elif arr.shape == (3, 3):
        K = arr
    else:
        raise GeometryError(f"intrinsics must be [fx, fy, cx, cy] or 3x3, got shape {arr.shape}")
    if not np.all(np.isfinite(K)):
        raise GeometryError(f"intrinsics contain non-finite values: {K.tolist()}")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise GeometryError(f"focal lengths must be positive, got fx={K[0, 0]}, fy={K[1, 1]}")
    if K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
        raise GeometryError(f"K must be upper triangular with K[2] = [0, 0, 1] (a pinhole K), got {K.tolist()}")
    return K


MAX_FOV_DEG = 170.0
"""The widest field of view a K may give along an axis: rays up to 85° off the optical axis. No
rectilinear lens comes near it; fx = 1 px on a 640-wide image is 179.6°."""
MIN_FOV_DEG = 0.1  # the narrowest: a 2000 mm lens on a full-frame sensor still sees ~1°
MAX_PIXEL_ASPECT = 4.0  # fy / fx: square pixels are 1, a 2× anamorphic lens 2


def check_K_fits(K: np.ndarray, width: int, height: int) -> None:
    """Refuse a valid-looking K that cannot be this image's camera: one whose rays through the image's
    edge pixels lie more than MAX_FOV_DEG / 2 off the optical axis, or span less than MIN_FOV_DEG,
    along either axis, or whose focal lengths differ more than MAX_PIXEL_ASPECT-fold. That catches a
    principal point of 1e30 and a focal of 1 px (scenes of 1e28 m that far_m, a depth limit, never
    caught) while a crop's K, whose principal point lies far outside the small image, still passes."""
    limit = np.tan(np.radians(MAX_FOV_DEG / 2))
    for axis, name, f, c, size in (
        ("horizontal", "cx", K[0, 0], K[0, 2], width),
        ("vertical", "cy", K[1, 1], K[1, 2], height),
    ):
        far = max(abs(-0.5 - c), abs(size - 0.5 - c))  # the image's edges, pixel centres at integers
        if far > limit * f:
            angle = float(np.degrees(np.arctan2(far, f)))
            raise GeometryError(
                f"K does not fit the {width}x{height} image: its {axis} rays reach {angle:.1f}° off the optical "
                f"axis (focal {f:g} px, principal point {name}={c:g} px), over {MAX_FOV_DEG / 2:g}°"
            )
        span = float(np.degrees(np.arctan2(size - 0.5 - c, f) - np.arctan2(-0.5 - c, f)))
        if span < MIN_FOV_DEG:  # every point on nearly one ray: fx = 1e30 committed a scene 4.7 cm wide
            raise GeometryError(
                f"K does not fit the {width}x{height} image: its {axis} field of view is {span:.2g}° (focal "
                f"{f:g} px), under {MIN_FOV_DEG:g}°"
            )
    ratio = max(K[0, 0], K[1, 1]) / min(K[0, 0], K[1, 1])
    if ratio > MAX_PIXEL_ASPECT:
        raise GeometryError(
            f"K does not fit a camera: fx = {K[0, 0]:g} and fy = {K[1, 1]:g} px differ {ratio:.3g}-fold "
            f"(pixels are at most {MAX_PIXEL_ASPECT:g}× taller than wide, anamorphic lenses included)"
        )


# --- field of view ---------------------------------------------------------------------------


def focal_from_fov(fov_deg: float, size_px: float) -> float:
    """Focal length in pixels whose field of view across `size_px` pixels is `fov_deg` degrees.

    f = 0.5 · size / tan(fov / 2). `size_px` is W for the horizontal FoV, H for the vertical one,
    hypot(W, H) for the diagonal one (the image spans exactly that many pixels edge to edge).
    """
    fov = float(fov_deg)
    if not (math.isfinite(fov) and 0.0 < fov < 180.0):
        raise GeometryError(f"field of view must be in (0, 180) degrees, got {fov_deg}")
    if not (math.isfinite(size_px) and size_px > 0):
        raise GeometryError(f"size_px must be positive, got {size_px}")
    return 0.5 * float(size_px) / math.tan(math.radians(fov) / 2.0)


def fov_from_focal(focal_px: float, size_px: float) -> float:
    """Field of view in degrees across `size_px` pixels for a focal length in pixels (inverse of
    focal_from_fov)."""
    if not (math.isfinite(focal_px) and focal_px > 0):
        raise GeometryError(f"focal_px must be positive, got {focal_px}")
    if not (math.isfinite(size_px) and size_px > 0):
        raise GeometryError(f"size_px must be positive, got {size_px}")
    return math.degrees(2.0 * math.atan(0.5 * float(size_px) / float(focal_px)))


def _axis_size(width: float, height: float, axis: str) -> float:
    if axis == "x":
        return width
    if axis == "y":
        return height
    if axis == "diagonal":
        return math.hypot(width, height)
    if axis == "long":
        return max(width, height)
    raise GeometryError(f"axis must be 'x', 'y', 'diagonal' or 'long', got {axis!r}")


def K_from_fov(fov_deg: float, width: int, height: int, axis: str = "x") -> np.ndarray:
    """K (3, 3) for square pixels with the given FoV along `axis` ("x": across W, "y": across H,
    "diagonal": across hypot(W, H), "long": across max(W, H), so that one camera's portrait and
    landscape photos get one focal length); principal point at the geometric centre ((W−1)/2, (H−1)/2)."""
    w, h = _positive_size(width, height)
    f = focal_from_fov(fov_deg, _axis_size(w, h, axis))
    return make_K(f, f, (w - 1.0) / 2.0, (h - 1.0) / 2.0)


def fov_deg_of_K(K: np.ndarray, width: int, height: int) -> tuple[float, float, float]:
    """(horizontal, vertical, diagonal) FoV in degrees of K on a W×H image, measured with fx, fy
    and the mean focal for the diagonal (exact for centred principal points)."""
    K = K_as_3x3(K)
    w, h = _positive_size(width, height)
    fd = 0.5 * (K[0, 0] + K[1, 1])
    return fov_from_focal(K[0, 0], w), fov_from_focal(K[1, 1], h), fov_from_focal(fd, math.hypot(w, h))


# --- model conventions -----------------------------------------------------------------------


def K_from_normalized(K_norm: object, width: int, height: int) -> np.ndarray:
    """Pixel K from MoGe-style normalised intrinsics.

    K_norm: [fx_n, fy_n, cx_n, cy_n] or 3×3, with focal lengths in units of the image width
    (fx_n) and height (fy_n) and the principal point in [0, 1] where the image EDGES are 0 and 1
    (so the centre of pixel j sits at (j + 0.5)/W). Hence fx = fx_n·W, cx = cx_n·W − 0.5.
    Returns (3, 3) float64 in pixels of the W×H image.
    """
    w, h = _positive_size(width, height)
    Kn = K_as_3x3(K_norm)
    A = np.array([[w, 0.0, -0.5], [0.0, h, -0.5], [0.0, 0.0, 1.0]])
    return A @ Kn


def K_to_normalized(K: object, width: int, height: int) -> np.ndarray:
    """Inverse of K_from_normalized: (3, 3) normalised intrinsics of a pixel K on a W×H image."""
    w, h = _positive_size(width, height)
    A_inv = np.array([[1.0 / w, 0.0, 0.5 / w], [0.0, 1.0 / h, 0.5 / h], [0.0, 0.0, 1.0]])
    return A_inv @ K_as_3x3(K)


def K_from_height_relative(rel_focal: float, rel_cx: float, rel_cy: float, width: int, height: int) -> np.ndarray:
    """Pixel K from PerspectiveFields' ParamNet outputs (`pred_rel_focal`, `pred_rel_cx`,
    `pred_rel_cy`).

    What those numbers mean was read from jinlinyi/PerspectiveFields, which trains ParamNet on
    targets built in `perspective2d/data/perspective_transforms.py` (commit 5ba7711, the dataset
    mapper): ``rel_focal = focal / img_h`` and ``rel_pp = (pp − [w/2, h/2]) / [w, h]``, and which
    turns predictions back into pixels in `perspective2d/utils/panocam.py`
    (`get_lat_general`/`get_up_general`): ``cx = (cx_rel + 0.5)·im_w``, ``cy = (cy_rel + 0.5)·im_h``,
    ``focal = focal_rel·im_h``. So the focal is relative to the image HEIGHT, while the principal
    point is an OFFSET FROM THE CENTRE, x relative to the WIDTH and y relative to the HEIGHT
    (`ParamNet.visualize` multiplies both by h, and `utils.general_vfov` also treats them as
    height-relative; those are upstream inconsistencies that touch only the drawing and the
    off-centre "general vFoV", not these targets). Upstream pixel coordinates put the image centre
    at w/2 (edges at 0 and w), as MoGe's do, so in our convention cx = (rel_cx + 0.5)·W − 0.5.
    A model without a principal-point head reports rel_cx = rel_cy = 0: the geometric centre.

    Returns (3, 3) float64, square pixels (fx = fy = rel_focal·H), in pixels of the W×H image the
    model saw (its relative outputs do not change under resizing, so any resolution of the same
    image works).
    """
    w, h = _positive_size(width, height)
    vals = np.array([rel_focal, rel_cx, rel_cy], dtype=np.float64)
    if not np.all(np.isfinite(vals)):
        raise GeometryError(f"PerspectiveFields outputs must be finite, got {vals.tolist()}")
    f = float(rel_focal) * h
    return make_K(f, f, (float(rel_cx) + 0.5) * w - 0.5, (float(rel_cy) + 0.5) * h - 0.5)


# --- image operations ------------------------------------------------------------------------


def resize_matrix(src_wh: Sequence[float], dst_wh: Sequence[float]) -> np.ndarray:
    """(3, 3) affine map of pixel coordinates for resizing a src_wh image to dst_wh.

    Pixel-area convention (cv2.resize, PIL, torch align_corners=False): u' = (u + 0.5)·sx − 0.5
    with sx = W'/W, likewise v. Image edges map to image edges.
    """
    sw, sh = _positive_size(*src_wh, what="src_wh")
    dw, dh = _positive_size(*dst_wh, what="dst_wh")
    sx, sy = dw / sw, dh / sh
    return np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])


def K_resize(K: object, src_wh: Sequence[float], dst_wh: Sequence[float]) -> np.ndarray:
    """K of an image resized from src_wh = (W, H) to dst_wh = (W', H') (pixel-area convention):
    fx' = fx·W'/W, cx' = (cx + 0.5)·W'/W − 0.5, likewise y. Returns (3, 3) float64."""
    return resize_matrix(src_wh, dst_wh) @ K_as_3x3(K)


def resize_depth(depth: np.ndarray, dst_wh: Sequence[int], inverse: bool = True, rtol: float = 0.05) -> np.ndarray:
    """A depth-like (H, W) map resampled to dst_wh = (W', H') at the new pixels' centres, the points
    K_resize maps them to: u = (u' + 0.5)·W/W' − 0.5 in the source (likewise v).

    Where the four source pixels around that point are valid (finite, > 0) and agree within `rtol`
    (their range over their largest value), the map is interpolated bilinearly there, in 1/value
    (`inverse`: depth, whose inverse is affine in (u, v) on any plane, so a plane stays exact) or in
    the value itself (disparity); elsewhere (depth edges, invalid pixels) the source pixel under the
    centre is taken (cv2.INTER_NEAREST_EXACT), so no depths of two surfaces are mixed. Nearest
    alone sat half a source pixel off the centre wherever the centre falls between source pixels
    (every pixel of a 2× downscale): a floor came out tilted, 0.6 % low. Returns float32."""
    d = np.asarray(depth, dtype=np.float32)
    if d.ndim != 2:
        raise GeometryError(f"depth must be (H, W), got shape {d.shape}")
    h, w = d.shape
    dw, dh = _int_size(dst_wh, "dst_wh")
    near = cv2.resize(d, (dw, dh), interpolation=cv2.INTER_NEAREST_EXACT)
    if h < 2 or w < 2:
        return near

    def axis(n_dst: int, n_src: int) -> tuple[np.ndarray, np.ndarray]:
        x = (np.arange(n_dst, dtype=np.float64) + 0.5) * (n_src / n_dst) - 0.5
        i0 = np.clip(np.floor(x).astype(np.int64), 0, n_src - 2)
        return i0, np.clip(x - i0, 0.0, 1.0)

    j0, fu = axis(dw, w)
    i0, fv = axis(dh, h)
    fu, fv = fu.astype(np.float32), fv.astype(np.float32)
    out = np.empty((dh, dw), np.float32)
    step = max(1, (1 << 20) // dw)  # ~1 M pixels at a time: a 16 MP map needs no GB of temporaries
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for r in range(0, dh, step):
            rows = i0[r : r + step]
            q = [d[np.ix_(rows + a, j0 + b)] for a in (0, 1) for b in (0, 1)]
            ok = np.logical_and.reduce([np.isfinite(x) & (x > 0) for x in q])
            if inverse:
                q = [np.float32(1) / x for x in q]
            hi, lo = np.maximum.reduce(q), np.minimum.reduce(q)
            ok &= hi - lo <= np.float32(rtol) * hi
            wu, wv = fu[None, :], fv[r : r + step, None]
            mid = (q[0] * (1 - wu) + q[1] * wu) * (1 - wv) + (q[2] * (1 - wu) + q[3] * wu) * wv
            if inverse:
                mid = np.float32(1) / mid
            out[r : r + step] = np.where(ok, mid, near[r : r + step])
    return out


def K_crop(K: object, x0: float, y0: float) -> np.ndarray:
    """K of the crop `image[y0:, x0:]` (the crop's top-left pixel is original pixel (x0, y0)):
    cx' = cx − x0, cy' = cy − y0. Returns (3, 3) float64."""
    K = K_as_3x3(K).copy()
    K[0, 2] -= float(x0)
    K[1, 2] -= float(y0)
    return K


def K_pad(K: object, left: float, top: float) -> np.ndarray:
    """K of an image padded by `left` columns and `top` rows: cx' = cx + left, cy' = cy + top."""
    return K_crop(K, -float(left), -float(top))


# --- resize-and-pad bookkeeping --------------------------------------------------------------


@dataclass(frozen=True)
class ResizePlan:
    """How an original image becomes a model input: resize original_wh → resized_wh, then pad
    to model_wh with `pad_left` columns on the left and `pad_top` rows on top (the rest on the
    right/bottom). All sizes are (width, height) in pixels.

    `scale` is the exact per-axis factor (resized_w / original_w, resized_h / original_h); with
    keep_ratio the two differ only by the rounding of resized_wh to integers, and using the exact
    factors keeps the K mapping consistent with what cv2.resize does to the pixels.
    """

    original_wh: tuple[int, int]
    resized_wh: tuple[int, int]
    model_wh: tuple[int, int]
    pad_left: int
    pad_top: int

    def __post_init__(self) -> None:
        ow, oh = _int_size(self.original_wh, "original_wh")
        rw, rh = _int_size(self.resized_wh, "resized_wh")
        mw, mh = _int_size(self.model_wh, "model_wh")
        if not (0 <= self.pad_left <= mw - rw and 0 <= self.pad_top <= mh - rh):
            raise GeometryError(
                f"resized image {rw}x{rh} at offset ({self.pad_left}, {self.pad_top}) "
                f"does not fit in model input {mw}x{mh}"
            )

    @property
    def scale(self) -> tuple[float, float]:
        return (self.resized_wh[0] / self.original_wh[0], self.resized_wh[1] / self.original_wh[1])

    @property
    def pad_right(self) -> int:
        return self.model_wh[0] - self.resized_wh[0] - self.pad_left

    @property
    def pad_bottom(self) -> int:
        return self.model_wh[1] - self.resized_wh[1] - self.pad_top

    def matrix_to_model(self) -> np.ndarray:
        """(3, 3) affine map of original pixel coordinates to model-input pixel coordinates."""
        A = resize_matrix(self.original_wh, self.resized_wh)
        A[0, 2] += self.pad_left
        A[1, 2] += self.pad_top
        return A

    def matrix_to_original(self) -> np.ndarray:
        """(3, 3) inverse of matrix_to_model, written out so that zeros of K stay exact zeros."""
        A = self.matrix_to_model()
        sx, sy = A[0, 0], A[1, 1]
        return np.array([[1.0 / sx, 0.0, -A[0, 2] / sx], [0.0, 1.0 / sy, -A[1, 2] / sy], [0.0, 0.0, 1.0]])

    def K_to_model(self, K_original: object) -> np.ndarray:
        """K in model-input pixels from K in original pixels. (3, 3) float64."""
        return self.matrix_to_model() @ K_as_3x3(K_original)

    def K_to_original(self, K_model: object) -> np.ndarray:
        """K in original pixels from K in model-input pixels (e.g. a model's prediction).
        (3, 3) float64."""
        return self.matrix_to_original() @ K_as_3x3(K_model)

    def uv_to_model(self, uv: np.ndarray) -> np.ndarray:
        """(N, 2) original pixel coordinates → (N, 2) model-input pixel coordinates (float64)."""
        A = self.matrix_to_model()
        uv = np.asarray(uv, dtype=np.float64)
        return uv * np.diag(A)[:2] + A[:2, 2]

    def uv_to_original(self, uv: np.ndarray) -> np.ndarray:
        """(N, 2) model-input pixel coordinates → (N, 2) original pixel coordinates (float64)."""
        A = self.matrix_to_model()
        uv = np.asarray(uv, dtype=np.float64)
        return (uv - A[:2, 2]) / np.diag(A)[:2]

    def apply_to_image(self, image: np.ndarray, interpolation: int | None = None, pad_value: float = 0) -> np.ndarray:
        """Resize and pad an (H, W[, C]) original image into the (model_h, model_w[, C]) input.

        interpolation: a cv2.INTER_* flag; default INTER_AREA when shrinking, INTER_LINEAR when
        enlarging (both follow the pixel-area convention the K mapping assumes).
        """
        img = np.asarray(image)
        if img.shape[1::-1] != tuple(self.original_wh):
            raise GeometryError(f"image is {img.shape[1]}x{img.shape[0]}, plan expects {self.original_wh}")
        if interpolation is None:
            shrink = self.resized_wh[0] < self.original_wh[0]
            interpolation = cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
        resized = cv2.resize(img, tuple(self.resized_wh), interpolation=interpolation)
        if resized.ndim < img.ndim:  # cv2 drops a trailing singleton channel
            resized = resized[..., None]
        pads = [(self.pad_top, self.pad_bottom), (self.pad_left, self.pad_right)]
        pads += [(0, 0)] * (img.ndim - 2)
        return np.pad(resized, pads, mode="constant", constant_values=pad_value)

    def unpad(self, model_map: np.ndarray) -> np.ndarray:
        """The (resized_h, resized_w, ...) part of a model-input-sized map that covers the image
        (drops the padding); resize it to original_wh to get a map on the original pixels."""
        arr = np.asarray(model_map)
        if arr.shape[1::-1] != tuple(self.model_wh):
            raise GeometryError(f"map is {arr.shape[1]}x{arr.shape[0]}, plan expects {self.model_wh}")
        rw, rh = self.resized_wh
        return arr[self.pad_top : self.pad_top + rh, self.pad_left : self.pad_left + rw]


def plan_resize_pad(
    original_wh: Sequence[int],
    target_wh: Sequence[int],
    keep_ratio: bool = True,
    multiple_of: int | None = None,
    center: bool = True,
) -> ResizePlan:
    """Plan how to bring an original image to a model input.

    keep_ratio=True: scale so the image fits inside target_wh (s = min(Wt/W, Ht/H)), rounding the
    resized size to integers; keep_ratio=False: stretch to target_wh exactly.
    multiple_of=None: the model input is target_wh. multiple_of=m: the model input is the resized
    size rounded UP to a multiple of m (minimal padding; for models with a patch size and a free
    input size), so it may exceed target_wh by up to m − 1 pixels per axis.
    center: split the padding evenly (extra pixel right/bottom); else pad right/bottom only.
    """
    ow, oh = _int_size(original_wh, "original_wh")
    tw, th = _int_size(target_wh, "target_wh")
    if keep_ratio:
        s = min(tw / ow, th / oh)
        rw, rh = max(1, min(tw, round(ow * s))), max(1, min(th, round(oh * s)))
    else:
        rw, rh = tw, th
    if multiple_of is None:
        mw, mh = tw, th
    else:
        m = int(multiple_of)
        if m != multiple_of or m <= 0:
            raise GeometryError(f"multiple_of must be a positive integer, got {multiple_of!r}")
        mw, mh = -(-rw // m) * m, -(-rh // m) * m
    left = (mw - rw) // 2 if center else 0
    top = (mh - rh) // 2 if center else 0
    return ResizePlan(original_wh=(ow, oh), resized_wh=(rw, rh), model_wh=(mw, mh), pad_left=left, pad_top=top)


def K_to_original(K_model: object, plan: ResizePlan) -> np.ndarray:
    """K in original-image pixels from K in the pixels of a model input built by `plan`
    (resize, then pad). Same as plan.K_to_original. (3, 3) float64."""
    return plan.K_to_original(K_model)
