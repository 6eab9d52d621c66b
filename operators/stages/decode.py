"""Decode encoded image bytes into RGB arrays, refusing decompression bombs before decoding."""

from __future__ import annotations

import io
import json
import threading
import warnings
from contextlib import contextmanager
from fractions import Fraction

import cv2
import numpy as np
from PIL import Image, ImageOps, UnidentifiedImageError

from operators.stages.base import PLACEHOLDER, RowError, map_rows, meta_of, require
from operators.stages.png import decode_png

DEFAULT_MAX_PIXELS = 100_000_000


def decode_image(data: bytes, max_pixels: int = DEFAULT_MAX_PIXELS) -> tuple[np.ndarray, int, dict]:
    """Decode one image to (H, W, 3) uint8 RGB, upright (EXIF orientation applied).

    Returns (rgb, exif_orientation, exif tags as a JSON-able dict). Raises RowError with a specific
    reason for empty, unreadable, truncated or oversized (by header, before decoding) input.
    """
    if not data:
        raise RowError("empty file (0 bytes)")
    if (stored := decode_png(data, max_pixels)) is not None:
        # A PNG decode_png takes has no EXIF (no eXIf or text chunk): upright, no tags, as from Pillow.
        rgb, orientation, tags = _stored_to_rgb8(stored), 1, {}
    else:
        rgb, orientation, tags = _decode_by_pillow(data, max_pixels)
    if rgb.ndim != 3 or rgb.shape[0] < 2 or rgb.shape[1] < 2:
        raise RowError(f"image too small to lift: {rgb.shape[1]}x{rgb.shape[0]}")
    return (
        np.ascontiguousarray(rgb),
        orientation,
        {k: _jsonable(v) for k, v in tags.items() if _jsonable(v) is not None},
    )


def _decode_by_pillow(data: bytes, max_pixels: int) -> tuple[np.ndarray, int, dict]:
    """decode_image's (rgb, orientation, tags) by Pillow; RowError for what it cannot decode."""
    try:
        from operators.backends.exif import exif_tags
        from operators.geometry.exif import exif_orientation

        with _own_pixel_limit():  # Pillow checks the size when it opens a file, TIFF again when it loads
            im = Image.open(io.BytesIO(data))
            w, h = im.size  # from the header: nothing is decoded yet
            if w * h > max_pixels:
                raise RowError(f"image is {w}x{h} = {w * h} pixels, over the limit of {max_pixels} (decode.max_pixels)")
            im.load()
            # After load: a PNG's tags may follow its pixels, and Pillow decoded the whole image a
            # second time to find them when asked first (two fifths of a 640x480 PNG's decode time).
            tags = exif_tags(im)
        # 1 unless 1..8, as the intrinsics read it, and as exif_transpose (which turns only for
        # 2..8) applies it: a rational 0/0 (NaN) or 13/2 failed the image or was taken for 6.
        orientation = exif_orientation(tags)
        return _to_rgb8(ImageOps.exif_transpose(im)), orientation, tags
    except RowError:
        raise
    except Image.DecompressionBombError as e:  # a check of Pillow's outside the guard above: this row's error
        raise RowError(f"image is over Pillow's pixel limit ({e})") from None
    except UnidentifiedImageError:
        # Pillow's message names only the in-memory buffer ("cannot identify image file <_io.BytesIO
        # object at 0x…>"); the row's id and uri say which file it was.
        raise RowError("not a decodable image (no image format Pillow reads: UnidentifiedImageError)") from None
    except (OSError, SyntaxError, ValueError) as e:
        raise RowError(f"corrupt or truncated image ({type(e).__name__}: {e})") from None


def _to_rgb8(im: Image.Image) -> np.ndarray:
    """(H, W, 3) uint8 RGB of a decoded image. Pillow's convert("RGB") clips the wide grey modes
    to 0..255 instead of scaling them (a 16-bit greyscale PNG or TIFF came out white, a float TIFF
    black), so those are scaled here: 16-bit (I;16*, and I holding values up to 65535) by 1/257,
    float (F) from [0, 1] when nearly all its values lie there (99.9 %: a few overshooting pixels
    are clipped, not taken for a 0..255 image), else as 0..255; NaN as 0."""
    if im.mode.startswith("I;16") or im.mode in ("I", "F"):
        a = np.asarray(im)
        if a.dtype.kind == "f":
            a = np.nan_to_num(a.astype(np.float64), nan=0.0, posinf=255.0, neginf=0.0)
            unit = float(np.percentile(a, 99.9)) <= 1.0
            g = np.clip(a * 255.0 if unit else a, 0, 255)
        else:
            a = a.astype(np.int64)
            g = np.clip(a, 0, 65535) / 257.0 if im.mode.startswith("I;16") or a.max(initial=0) > 255 else a
        return _grey_to_rgb8(g)
    return np.asarray(im.convert("RGB"))


def _grey_to_rgb8(g: np.ndarray) -> np.ndarray:
    grey = np.rint(np.clip(g, 0, 255)).astype(np.uint8)
    return np.repeat(grey[..., None], 3, axis=2)


def _stored_to_rgb8(stored: np.ndarray) -> np.ndarray:
    """decode_png's pixels as Pillow's decode gives them: 16-bit grey scaled by 1/257 (_to_rgb8), 8-bit
    grey repeated, RGBA's alpha dropped (Pillow's convert("RGB") neither blends nor keeps it)."""
    if stored.dtype == np.uint16:
        return _grey_to_rgb8(stored / 257.0)
    if stored.ndim == 2:
        return np.repeat(stored[..., None], 3, axis=2)
    return stored[..., :3]  # made contiguous by decode_image


_PIL_LIMIT_LOCK = threading.Lock()


@contextmanager
def _own_pixel_limit():
    """Pillow's decompression-bomb guard (a module global, ~89 MP by default) off while decoding:
    `max_pixels` (decode.max_pixels) checks the header's size instead, so a user's limit above
    Pillow's is honoured. The lock keeps threads of one process from restoring it under another."""
    with _PIL_LIMIT_LOCK, warnings.catch_warnings():
        warnings.simplefilter("ignore", Image.DecompressionBombWarning)
        saved = Image.MAX_IMAGE_PIXELS
        Image.MAX_IMAGE_PIXELS = None
        try:
            yield
        finally:
            Image.MAX_IMAGE_PIXELS = saved


def _jsonable(v: object) -> int | float | str | None:
    """A tag's value as the row's JSON `exif` holds it: a number or text; a rational that is no number
    (5/0, 0/0) as the text "nan", so the intrinsics say the tag is there but not a number (it was dropped,
    and read as absent: QA); None for anything else."""
    if isinstance(v, float) and not np.isfinite(v):
        return "nan"
    return v if isinstance(v, (int, float, str)) else None


def downscale(rgb: np.ndarray, max_pixels: int) -> tuple[np.ndarray, tuple[int, int]]:
    """Area-downscale an image to at most `max_pixels`, keeping its aspect; returns (image, (W, H)
    of the image as decoded). Later stages map K and depth inputs from that size to this one."""
    h, w = rgb.shape[:2]
    if h * w <= max_pixels:
        return rgb, (w, h)
    s = (max_pixels / (h * w)) ** 0.5
    nw, nh = max(2, int(w * s)), max(2, int(h * s))
    return cv2.resize(rgb, (nw, nh), interpolation=cv2.INTER_AREA), (w, h)


class DecodeStage:
    """image_bytes → image (H, W, 3) uint8, `decoded_wh` (size before any downscale), exif (JSON);
    drops the encoded bytes. A downscaled row's `annotations` are moved to the new size (boxes,
    polygons and masks: annotations.rescale_annotations), so that every later stage (box masks,
    lifting, objects.json) sees them in the pixels of the image it gets, as K and depth inputs."""

    def __init__(self, max_pixels: int = DEFAULT_MAX_PIXELS, resize_above_pixels: int | None = None):
        self.max_pixels = max_pixels
        self.resize_above_pixels = resize_above_pixels

    def __call__(self, batch: dict) -> dict:
        require(batch, ["image_bytes"], "decode")

        has_anns = "annotations" in batch
        if has_anns:
            batch["annotations"] = np.asarray(batch["annotations"], dtype=object)

        def one(i: int) -> dict:
            rgb, orientation, tags = decode_image(batch["image_bytes"][i], self.max_pixels)
            wh = (rgb.shape[1], rgb.shape[0])
            if has_anns and batch["annotations"][i]:
                batch["annotations"][i] = _to_image_frame(batch["annotations"][i], meta_of(batch, i), wh, orientation)
            if self.resize_above_pixels:
                rgb, wh = downscale(rgb, self.resize_above_pixels)
                new_wh = (rgb.shape[1], rgb.shape[0])
                if has_anns and batch["annotations"][i] and new_wh != wh:  # in the row's own error handling
                    batch["annotations"][i] = _rescaled(batch["annotations"][i], wh, new_wh)
            return {"image": rgb, "exif": json.dumps(tags), "decoded_wh": np.array(wh, np.int64)}

        outputs = {"image": PLACEHOLDER["image"], "exif": lambda: "{}", "decoded_wh": lambda: np.zeros(2, np.int64)}
        batch = map_rows(batch, outputs, one, "decode")
        batch["exif"] = batch["exif"].astype(object)
        del batch["image_bytes"]
        return batch


COCO_SIZE = "coco_wh"
"""The row meta key holding a COCO `images` entry's [width, height] (pipeline.sources.COCO_SIZE;
operators never import pipeline)."""

ASPECT_TOLERANCE = 0.01
"""Relative aspect-ratio difference up to which a COCO `images` entry's size and the decoded
file's are taken for one image at two resolutions (a resized copy of a dataset)."""


def _to_image_frame(text: str, meta: dict, wh: tuple[int, int], orientation: int) -> str:
    """A row's annotations moved into the pixels of its decoded, upright image (size wh), when its
    source states the size they were made on (a COCO `images` entry's width and height):

    - that size is the upright image's: as they are;
    - it is the stored size of an image that EXIF turns a quarter (orientations 5-8: width and
      height swap): made on the raw pixels, so turned with the image (orient_annotations).
      Orientations 2-4 keep the size, so nothing tells their frames apart: the upright one is
      assumed, as by viewers and detectron2's loader;
    - the same aspect ratio (within ASPECT_TOLERANCE): a resized copy, so scaled;
    - anything else: RowError, since the annotations would land in the wrong place.
    Rows without that size (manifests: their own `width`/`height` columns may mean anything, and
    index shards built before it was kept) are taken to annotate the upright image."""
    size = meta.get(COCO_SIZE)
    w0, h0 = size if isinstance(size, list) and len(size) == 2 else (None, None)
    if not all(
        isinstance(v, int) and not isinstance(v, bool) and v > 0 or isinstance(v, float) and v > 0 and v.is_integer()
        for v in (w0, h0)
    ):
        return text  # no size stated (or not a size: NaN and infinity included): nothing to check against
    w0, h0 = int(w0), int(h0)
    if (w0, h0) == tuple(wh):
        return text
    from operators.geometry.annotations import orient_annotations

    try:
        anns = json.loads(text)
    except (TypeError, ValueError):
        return text  # the lift stage reports it
    if not isinstance(anns, list):
        return text
    if orientation in (5, 6, 7, 8) and (h0, w0) == wh:
        return json.dumps(orient_annotations(anns, (w0, h0), orientation))
    # In exact fractions: a size of many digits (JSON allows any) overflows a float's division.
    if abs(Fraction(w0 * wh[1], h0 * wh[0]) - 1) <= ASPECT_TOLERANCE:
        return _rescaled(text, (w0, h0), wh)
    raise RowError(
        f"the source gives this image as {w0}x{h0}, but the file decodes to {wh[0]}x{wh[1]}"
        + (f" (EXIF orientation {orientation})" if orientation != 1 else "")
        + ": its annotations would land in the wrong place"
    )


def _rescaled(text: str, src_wh: tuple[int, int], dst_wh: tuple[int, int]) -> str:
    """An annotations JSON list moved from src_wh to dst_wh; text that is not a JSON list is kept
    for the lift stage to report."""
    from operators.geometry.annotations import rescale_annotations

    try:
        anns = json.loads(text)
    except (TypeError, ValueError):
        return text
    return json.dumps(rescale_annotations(anns, src_wh, dst_wh)) if isinstance(anns, list) else text
