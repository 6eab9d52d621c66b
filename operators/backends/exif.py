"""EXIF intrinsics backend: reads the tags of an encoded image with Pillow and hands them to
`operators.geometry.exif.intrinsics_from_exif`.

For a JPEG, WebP or TIFF only the header is parsed (Pillow opens lazily). A PNG may keep its eXIf
chunk after the pixels, and Pillow decodes the whole image to look for it: give `exif_tags` an image
already loaded where the pixels are wanted anyway (the decode stage does).
"""

from __future__ import annotations

import io
import math
import struct
from collections.abc import Sequence

from PIL import ExifTags, Image, UnidentifiedImageError

from operators.geometry.errors import GeometryError
from operators.geometry.exif import NO_ROUTE, ExifIntrinsics, intrinsics_from_exif, orientation_transform

EXIF_IFD = 0x8769  # pointer from IFD0 to the Exif sub-IFD (FocalLength, FocalPlane*, ...)
ORIENTATION_TAG = 0x0112  # IFD0's Orientation, the one Pillow's exif_transpose applies


class ExifReadError(ValueError):
    """The bytes are not an image Pillow can open, or its EXIF block cannot be parsed."""


def _scalar(value: object) -> float | int | None:
    """A numeric EXIF value as int/float; None for strings, bytes and multi-value tuples."""
    if isinstance(value, (tuple, list)):
        if len(value) != 1:
            return None
        value = value[0]
    if isinstance(value, bool) or isinstance(value, (str, bytes)):
        return None
    if isinstance(value, int):
        return value
    try:
        out = float(value)  # IFDRational → float; 0/0 gives nan, kept so the geometry can say so
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return out if math.isfinite(out) or math.isnan(out) else None


def _open(data: bytes) -> Image.Image:
    try:
        return Image.open(io.BytesIO(data))
    except (UnidentifiedImageError, OSError) as exc:
        raise ExifReadError(f"not a readable image: {exc}") from exc


def exif_tags(img: Image.Image) -> dict[str, float | int]:
    """`read_exif_tags` of an opened Pillow image (a PNG not yet loaded is decoded to find its eXIf
    chunk; after `img.load()` nothing is decoded again)."""
    try:
        exif = img.getexif()
        ifd0 = dict(exif.items())
        sub = dict(exif.get_ifd(EXIF_IFD).items())
    except (OSError, ValueError, SyntaxError, struct.error) as exc:
        raise ExifReadError(f"EXIF block cannot be parsed: {exc}") from exc
    out: dict[str, float | int] = {}
    # Exif-IFD values win over IFD0 ones of the same name (the Exif IFD is where they belong), but
    # Orientation is IFD0's: that is the one Pillow's exif_transpose turns the image by, so one in
    # the Exif IFD alone said 6 of an image decoded unturned (its K and annotations then turned).
    for table in (ifd0, sub):
        for tag_id, value in table.items():
            if tag_id == EXIF_IFD or (table is sub and tag_id == ORIENTATION_TAG):
                continue
            v = _scalar(value)
            if v is not None:
                out[ExifTags.TAGS.get(tag_id, f"0x{tag_id:04X}")] = v
    return out


def read_exif_tags(data: bytes) -> dict[str, float | int]:
    """Numeric EXIF tags of an encoded image (JPEG, PNG, WebP, TIFF...), IFD0 and Exif IFD merged.

    Keys are Pillow's `ExifTags.TAGS` names (unknown tags as "0xABCD"); rationals become floats,
    integers stay ints; text and multi-value tags are left out. Empty dict when there is no EXIF.
    Raises ExifReadError when the bytes are not an image or the EXIF block is corrupt.
    """
    with _open(data) as img:
        return exif_tags(img)


def exif_intrinsics(data: bytes, image_wh: Sequence[int] | None = None, **limits: float) -> ExifIntrinsics:
    """Intrinsics of an encoded image from its EXIF (see operators.geometry.exif).

    image_wh: (W, H) of the STORED image the K is for; default the size in the file's header.
    Pass it when the EXIF comes from a different encoding of the same picture (e.g. the tags of
    an original whose pixels were re-saved smaller). limits: min_fov_deg / max_fov_deg.
    An unparseable EXIF block gives a result with method "none" and the parse error as reason.
    Raises ExifReadError when the bytes are not an image, GeometryError when image_wh is the
    ORIENTED size of a rotated image (a transposed K would otherwise be returned silently).
    """
    with _open(data) as img:
        stored_wh = img.size
        try:
            tags = exif_tags(img)
        except ExifReadError as exc:
            wh = tuple(image_wh) if image_wh is not None else stored_wh
            _, R, oriented_wh = orientation_transform(1, wh)
            return ExifIntrinsics(
                image_wh=(int(wh[0]), int(wh[1])),
                orientation=1,
                oriented_wh=oriented_wh,
                method=NO_ROUTE,
                reason=str(exc),
                R_oriented_from_stored=R,
            )
    if image_wh is None:
        image_wh = stored_wh
    elif (
        tuple(image_wh) != tuple(stored_wh)
        and tuple(image_wh) == tuple(stored_wh[::-1])
        and tags.get("Orientation") in (5, 6, 7, 8)
    ):
        raise GeometryError(
            f"image_wh {tuple(image_wh)} is the oriented size of this {stored_wh[0]}x{stored_wh[1]} image "
            f"(Orientation {tags['Orientation']}); pass the stored size and use K_oriented"
        )
    return intrinsics_from_exif(tags, image_wh, **limits)
