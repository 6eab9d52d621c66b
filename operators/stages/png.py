"""Decoding of the common PNGs, two to three times faster than Pillow: ISA-L's inflate and a compiled
unfilter.

A 640×480 RGB PNG took Pillow 8-11 ms here, over half of it in zlib's inflate (zlib-ng in Pillow's
wheels); ISA-L inflates the same stream in a third of the time, and the scanlines' filters are undone
by the kernel below (docs/benchmarks.md, twenty-fourth session; `make bench` prints both). RGB-D
datasets (TUM, NYU, SUN RGB-D, KITTI) and lift3d's own demo data are PNGs; COCO is JPEG.

Only what the result is certain for is decoded here, and the rest is left to Pillow (None): a
non-interlaced 8-bit grey, RGB or RGBA image or a 16-bit grey one, whose chunks all have their CRC
right and are pixel data or ancillary ones that neither Pillow's RGB conversion nor its EXIF reading
looks at (no text chunks, which may hold EXIF or XMP with an orientation; no eXIf, palette,
transparency or animation), whose zlib stream is whole and inflates to exactly its scanlines, each
with a known filter. Anything else, damaged files included, goes to Pillow, whose result and error
messages then stay what they were. Without `isal` installed nothing is decoded here.
"""

from __future__ import annotations

import struct

import numpy as np
from numba import njit

try:
    from isal import isal_zlib as _inflate
except ImportError:  # no wheel for this platform: Pillow decodes every PNG
    _inflate = None

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PASSIVE_CHUNKS = frozenset({b"gAMA", b"cHRM", b"sRGB", b"iCCP", b"pHYs", b"sBIT", b"bKGD", b"tIME"})
"""Ancillary chunks that change nothing decode_image returns (Pillow keeps them in `info`)."""
_CHANNELS = {(0, 8): 1, (2, 8): 3, (6, 8): 4, (0, 16): 1}
"""(colour type, bit depth) → channels, for the images decoded here."""
_JIT = {"cache": True, "nogil": True, "error_model": "numpy", "boundscheck": False}


MAX_PIXELS = 2**30
"""decode_png's default limit: OpenCV's own (CV_IO_MAX_IMAGE_PIXELS), which then refuses the file."""


def inflate_backend() -> str | None:
    """The inflate PNGs are decoded with here ("isal"), or None when Pillow and OpenCV decode them all."""
    return None if _inflate is None else "isal"


def decode_png(data: bytes, max_pixels: int = MAX_PIXELS) -> np.ndarray | None:
    """The pixels of a PNG as stored: (H, W) grey, (H, W, 3) RGB or (H, W, 4) RGBA, uint8, or (H, W)
    uint16 for 16-bit grey; None when it is not one decoded here (see the module's note), or when its
    header says more than max_pixels pixels (the caller's own check then refuses it, before a zlib
    stream of a few megabytes is inflated to gigabytes)."""
    if _inflate is None or not data.startswith(PNG_SIGNATURE):
        return None
    view = memoryview(data)
    pos, header, idat, idat_end = 8, None, [], None
    while True:
        if pos + 12 > len(data):
            return None  # no IEND: truncated
        length, kind = struct.unpack_from(">I4s", data, pos)
        end = pos + 12 + length
        if end > len(data) or struct.unpack_from(">I", data, end - 4)[0] != _inflate.crc32(view[pos + 4 : end - 4]):
            return None
        if header is None:
            if kind != b"IHDR" or length != 13:
                return None
            header = struct.unpack_from(">IIBBBBB", data, pos + 8)
        elif kind == b"IDAT":
            if idat and idat_end != pos:
                return None  # IDAT chunks must follow one another
            idat.append(view[pos + 8 : end - 4])
            idat_end = end
        elif kind == b"IEND":
            break
        elif kind not in _PASSIVE_CHUNKS:
            return None
        pos = end
    w, h, depth, colour, compression, filtering, interlace = header
    channels = _CHANNELS.get((colour, depth))
    if channels is None or compression or filtering or interlace or not idat or w == 0 or h == 0:
        return None
    if w * h > max_pixels:
        return None
    bpp = channels * depth // 8
    stride = w * bpp
    expected = h * (stride + 1)
    stream = _inflate.decompressobj()
    try:
        raw = stream.decompress(b"".join(idat), expected)
    except _inflate.error:
        return None
    if len(raw) != expected or not stream.eof or stream.unused_data:
        return None  # short, longer than its scanlines, or not ended where the image does
    rows = np.empty((h, stride), np.uint8)
    if not unfilter(np.frombuffer(raw, np.uint8), bpp, rows):
        return None
    if depth == 16:
        return rows.view(">u2").reshape(h, w).astype(np.uint16)
    return rows.reshape(h, w) if channels == 1 else rows.reshape(h, w, channels)


@njit(**_JIT, inline="always")
def _paeth(a, b, c):
    """The PNG Paeth predictor of one byte from its left (a), upper (b) and upper-left (c) neighbours
    (int32), written without short-circuits so that it compiles to selects, not branches."""
    pa = abs(b - c)
    pb = abs(a - c)
    pc = abs(a + b - 2 * c)
    return a if (pa <= pb) & (pa <= pc) else (b if pb <= pc else c)


@njit(**_JIT)
def _paeth_rgb(raw, o, prev, row):
    """A Paeth row of 3-byte pixels with the left pixel in registers: three independent chains where
    the generic loop reloaded each byte it had just stored (3.6 → 3.0 ms on a Paeth-filtered photo)."""
    a0 = a1 = a2 = c0 = c1 = c2 = np.int32(0)
    for i in range(0, row.size, 3):
        b0, b1, b2 = np.int32(prev[i]), np.int32(prev[i + 1]), np.int32(prev[i + 2])
        a0 = (np.int32(raw[o + i]) + _paeth(a0, b0, c0)) & 255
        a1 = (np.int32(raw[o + i + 1]) + _paeth(a1, b1, c1)) & 255
        a2 = (np.int32(raw[o + i + 2]) + _paeth(a2, b2, c2)) & 255
        row[i], row[i + 1], row[i + 2] = a0, a1, a2
        c0, c1, c2 = b0, b1, b2


@njit(**_JIT)
def unfilter(raw, bpp, out):
    """Undo the PNG filters of `raw` (H scanlines, each a filter byte and out's row width of bytes)
    into `out` (H, stride) uint8; bpp: bytes per pixel (the filters' left neighbour). False when a
    filter byte is none of the five (0 none, 1 sub, 2 up, 3 average, 4 Paeth)."""
    h, stride = out.shape
    zero = np.zeros(stride, np.uint8)
    for y in range(h):
        o = y * (stride + 1) + 1
        kind = raw[o - 1]
        row = out[y]
        prev = out[y - 1] if y > 0 else zero
        if kind == 0:
            for i in range(stride):
                row[i] = raw[o + i]
        elif kind == 1:
            for i in range(bpp):
                row[i] = raw[o + i]
            for i in range(bpp, stride):
                row[i] = raw[o + i] + row[i - bpp]
        elif kind == 2:
            for i in range(stride):
                row[i] = raw[o + i] + prev[i]
        elif kind == 3:
            for i in range(bpp):
                row[i] = raw[o + i] + (prev[i] >> 1)
            for i in range(bpp, stride):
                row[i] = raw[o + i] + np.uint8((np.int32(row[i - bpp]) + np.int32(prev[i])) >> 1)
        elif kind == 4:
            if bpp == 3:
                _paeth_rgb(raw, o, prev, row)
                continue
            for i in range(bpp):
                row[i] = raw[o + i] + prev[i]  # no left neighbour: a = c = 0, the predictor is b
            for i in range(bpp, stride):
                left, up, corner = np.int32(row[i - bpp]), np.int32(prev[i]), np.int32(prev[i - bpp])
                row[i] = raw[o + i] + np.uint8(_paeth(left, up, corner))
        else:
            return False
    return True
