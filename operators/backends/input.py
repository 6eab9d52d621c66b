"""The `input` backend: values the source row already carries (sensor depth, known K, gravity,
predictions made elsewhere). Files named in the row arrive as bytes, fetched by the pipeline."""

from __future__ import annotations

import io
import re
import struct
import warnings

import cv2
import numpy as np

from operators.stages.base import RowError
from operators.stages.png import decode_png

NPY_MAGIC = b"\x93NUMPY"


DEFAULT_MAX_PIXELS = 100_000_000  # decode.max_pixels' default: the limit of a map with no image to match

DEPTH_ENCODINGS = ("linear", "sun_bitshift", "nyu_disparity")
"""How an integer map's values are depth (a row's `<column>_encoding`, `depth_encoding` for its `depth`):
linear: raw / scale metres (mm PNGs 1000, TUM 5000, KITTI 256); sun_bitshift: SUN RGB-D's PNGs, the
millimetres rotated left by 3 bits within 16 (sun_depth_mm), then / scale; nyu_disparity: NYU v2's raw
Kinect disparity (nyu_disparity_m; a .pgm's payload is little-endian, though the format says big), no
scale."""

NYU_MAX_DEPTH_M = 10.0
"""The NYU toolbox's maxDepth (depth_rel2depth_abs clamps to it); raw values just under 1092.5 map
to hundreds of metres, far beyond the Kinect's range."""


def sun_depth_mm(raw: np.ndarray) -> np.ndarray:
    """SUN RGB-D depth PNG values -> (H, W) uint16 millimetres: the stored value is the depth rotated
    left by 3 bits within 16 bits; the toolbox undoes it with bitor(bitshift(d, -3), bitshift(d, 13))
    (read3dPoints.m; Open3D's SUN reader does the same). The toolbox then caps depth at 8 m; that cap is
    the caller's (filters.far_m), not part of the encoding."""
    v = np.asarray(raw, dtype=np.uint16)
    return (v >> np.uint16(3)) | (v << np.uint16(13))


def nyu_disparity_m(raw: np.ndarray) -> np.ndarray:
    """NYU v2 raw disparity -> (H, W) float32 metres = 351.3 / (1092.5 − raw); 2047 = invalid (0).
    Depths beyond NYU_MAX_DEPTH_M are invalid (0) too: the toolbox clamps them to 10 m, which would
    put a false wall there."""
    r = np.asarray(raw, dtype=np.float64)
    ok = (r < 2047) & (r < 1092.5)
    with np.errstate(divide="ignore"):
        d = np.where(ok, 351.3 / (1092.5 - r), 0.0)
    return np.where(d <= NYU_MAX_DEPTH_M, d, 0.0).astype(np.float32)


def decode_depth(
    data: bytes,
    scale: float | None,
    what: str = "depth",
    image_wh: tuple[int, int] | None = None,
    scale_floats: bool = True,
    encoding: object = None,
) -> np.ndarray:
    """Decode a depth-like map from .npy (float, metres unless `scale`) or an integer PNG/TIFF/PGM.

    scale: raw value / scale = metres (1000 for millimetre PNGs, 5000 for TUM, 256 for KITTI).
    Integer images need a scale; 0 means invalid and stays 0. Returns (H, W) float32.
    encoding: one of DEPTH_ENCODINGS for an integer map (None or "" = linear); the others are sensor
    formats read as their toolboxes do (QA: a raw SUN RGB-D PNG read linearly gave a 21 m median).
    scale_floats: False when `scale` is another file's (a row's `depth_scale` read for its
    `depth_metric` column): it then applies to integer maps only, and a float map is metres.
    image_wh: the (W, H) of the row's image as decoded. A map whose header (PNG, TIFF, .npy) gives
    more pixels than that (than DEFAULT_MAX_PIXELS without it) is refused before it is decoded — a
    decompression bomb: a 0.8 MB PNG of 20000×20000 took 2.3 GB to decode, only to be refused for its
    size — and so is a .npy shorter than its header says (numpy would allocate the whole array first).
    """
    if not data:
        raise RowError(f"{what}: empty file")
    given, scale = scale, _scale(scale, what)
    encoding = _encoding(encoding, what)
    _check_header(data, what, image_wh)
    if data[:6] == NPY_MAGIC:
        try:
            arr = np.load(io.BytesIO(data), allow_pickle=False)
        except ValueError as e:
            raise RowError(f"{what}: unreadable .npy ({e})") from None
        if arr.dtype.kind not in "iuf":  # booleans too: a mask would read as 1 m everywhere
            raise RowError(f"{what}: the .npy holds {arr.dtype}, not numbers")
        floats = arr.dtype.kind == "f"
        if encoding != "linear":
            arr = _sensor_depth(arr, encoding, scale, what, given, scale_floats)
        else:
            if not floats and not scale:  # as an integer PNG: millimetres read as metres passed unseen (QA)
                raise _needs_scale(what, given)
            arr = np.asarray(arr, dtype=np.float32)
            if scale and (scale_floats or not floats):
                arr = arr / np.float32(scale)
    else:
        raw = decode_png(data)  # ISA-L and a compiled unfilter; None: a PNG it leaves to OpenCV, or no PNG
        if raw is None:
            raw = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise RowError(f"{what}: not a decodable image or .npy file")
        if raw.ndim == 3:
            raise RowError(f"{what}: expected a single-channel map, got {_channels(data, raw.shape[2])}")
        if encoding == "nyu_disparity" and data[:2] == b"P5" and raw.dtype == np.uint16:
            raw = raw.byteswap()  # OpenCV reads a 16-bit PGM big-endian, as the format says; NYU wrote it little
        if encoding != "linear":
            arr = _sensor_depth(raw, encoding, scale, what, given, scale_floats)
        elif np.issubdtype(raw.dtype, np.integer):
            if not scale:
                raise _needs_scale(what, given)
            arr = raw.astype(np.float32) / np.float32(scale)
        else:
            arr = raw.astype(np.float32) / np.float32(scale if scale and scale_floats else 1.0)
    if arr.ndim != 2:
        raise RowError(f"{what}: expected an (H, W) map, got shape {arr.shape}")
    return arr


_PNG_COLOUR_TYPES = {2: "an RGB PNG", 3: "a palette PNG", 4: "a grey + alpha PNG", 6: "an RGBA PNG"}


def _channels(data: bytes, decoded: int) -> str:
    """What a many-channel depth file is: a PNG by its colour type (OpenCV decodes grey + alpha
    and palette PNGs to 4 and 3 channels, so its count misnames them), else the decoded count."""
    if data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 25 and data[25] in _PNG_COLOUR_TYPES:
        return _PNG_COLOUR_TYPES[data[25]]
    return f"{decoded} channels"


def _check_header(data: bytes, what: str, image_wh: tuple[int, int] | None) -> None:
    """Refuse, from its header alone, a map larger than its image or a .npy with less data than its shape."""
    if data[:6] == NPY_MAGIC:
        f = io.BytesIO(data)
        try:
            version = np.lib.format.read_magic(f)
            read = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}
            if version not in read:
                return  # numpy's own reader judges other versions
            shape, _, dtype = read[version](f)
        except ValueError as e:
            raise RowError(f"{what}: unreadable .npy ({e})") from None
        if dtype.hasobject:  # pickled objects: decode_depth refuses them as not numbers
            return
        if int(np.prod(shape, dtype=object)) * dtype.itemsize > len(data) - f.tell():
            raise RowError(f"{what}: truncated .npy (its header says {shape} {dtype}, the file is {len(data)} bytes)")
        if len(shape) != 2:
            return  # not a map: decode_depth says so, with its shape
        size = (int(shape[1]), int(shape[0]))
    else:
        size = _image_header_size(data)
        if size is None:
            return  # not a format Pillow reads: OpenCV's own limits apply (or it is not an image)
    n = size[0] * size[1] if size[1] else size[0]
    dims = f"{size[0]}x{size[1]}" if size[1] else f"{n} pixels"
    if image_wh is not None and n > image_wh[0] * image_wh[1]:
        raise RowError(f"{what} is {dims} by its header but the image is {image_wh[0]}x{image_wh[1]}; not decoded")
    if image_wh is None and n > DEFAULT_MAX_PIXELS:
        raise RowError(f"{what} is {dims} by its header, over {DEFAULT_MAX_PIXELS} pixels; not decoded")


_PILLOW_BOMB = re.compile(r"\((\d+) pixels\)")


def _image_header_size(data: bytes) -> tuple[int, int] | None:
    """(W, H) of a PNG/TIFF/... from its header (nothing decoded); (pixels, 0) when over Pillow's own
    guard (its message gives the count only); None when Pillow cannot tell."""
    from PIL import Image, UnidentifiedImageError

    if data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR" and len(data) >= 24:
        return struct.unpack(">II", data[16:24])  # most depth maps: the size without Pillow's own guard
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", Image.DecompressionBombWarning)
        try:
            with Image.open(io.BytesIO(data)) as im:
                return im.size
        except Image.DecompressionBombError as e:  # "Image size (400000000 pixels) exceeds limit of ..."
            m = _PILLOW_BOMB.search(str(e))
            return (int(m.group(1)) if m else 1 << 62, 0)
        except (UnidentifiedImageError, OSError, SyntaxError, ValueError):
            return None


def _encoding(value: object, what: str) -> str:
    """A row's `<column>_encoding` as one of DEPTH_ENCODINGS (absent or empty: linear)."""
    if value is None or value == "":
        return "linear"
    if value not in DEPTH_ENCODINGS:
        raise RowError(f"{what}: unknown depth encoding {value!r}; one of {', '.join(DEPTH_ENCODINGS)}")
    return str(value)


def _needs_scale(what: str, given: object, hint: str = "") -> RowError:
    """The error of an integer map read without a scale (given: the row's value, 0 reads as none)."""
    zero = " (its depth_scale is 0, which reads as none)" if given not in (None, "") else ""
    return RowError(f"{what}: integer map needs depth_scale (raw / scale = metres{hint}){zero}")


def _sensor_depth(
    raw: np.ndarray, encoding: str, scale: float | None, what: str, given: object, own_scale: bool = True
) -> np.ndarray:
    """Metres of an integer map in a sensor's encoding (DEPTH_ENCODINGS other than linear). own_scale:
    the scale is this file's (not the row's `depth` file's, which another column shares)."""
    if raw.dtype.kind not in "iu":
        raise RowError(f"{what}: depth encoding {encoding} is for integer maps, the file holds {raw.dtype}")
    if encoding == "nyu_disparity":
        if scale and own_scale:  # the toolbox's constants give metres: a scale here was ignored (QA)
            raise RowError(
                f"{what}: depth encoding nyu_disparity takes no depth_scale (its disparity gives metres), got {given!r}"
            )
        return nyu_disparity_m(raw)
    if raw.dtype.itemsize != 2 or raw.min(initial=0) < 0:
        raise RowError(f"{what}: depth encoding {encoding} is for 16-bit maps, the file holds {raw.dtype}")
    if not scale:
        raise _needs_scale(what, given, "; SUN RGB-D's are millimetres: 1000")
    return sun_depth_mm(raw.astype(np.uint16)).astype(np.float32) / np.float32(scale)


def _scale(value: object, what: str) -> float | None:
    """A row's `<column>_scale` / `depth_scale` (raw / scale = metres) as a positive number; None
    for none (absent, empty, 0 or "0"). A manifest's CSV cells are text: "1000" is read, "1,000" is not."""
    if value is None or value == "":
        return None
    try:
        s = float(value) if not isinstance(value, bool) else float("nan")
    except (TypeError, ValueError):
        s = float("nan")
    if s == 0:
        return None  # 0 and "0" alike
    if not np.isfinite(s) or s <= 0:
        raise RowError(f"{what}: depth_scale must be a positive number (raw / scale = metres), got {value!r}")
    return s


def check_size(arr: np.ndarray, image: np.ndarray, what: str) -> None:
    if arr.shape[:2] != image.shape[:2]:
        raise RowError(f"{what} is {arr.shape[1]}x{arr.shape[0]} but the image is {image.shape[1]}x{image.shape[0]}")


def vector3(value: object, what: str) -> np.ndarray:
    try:
        v = np.asarray(value, dtype=np.float64).reshape(3)
    except (TypeError, ValueError):
        raise RowError(f"{what} must be a 3-vector, got {value!r}") from None
    if not np.all(np.isfinite(v)) or np.max(np.abs(v)) < 1e-9:
        raise RowError(f"{what} must be a finite non-zero 3-vector, got {v.tolist()}")
    v = v / np.max(np.abs(v))  # first: the norm of entries like 1e200 overflowed (a zero vector came out)
    return v / np.linalg.norm(v)
