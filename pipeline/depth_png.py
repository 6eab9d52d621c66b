"""depth.png: a scene's uint16 millimetre depth as a lossless 16-bit greyscale PNG, encoded here.

The PNG is the plainest one (ISO/IEC 15948): signature, IHDR (bit depth 16, colour type 0, no
interlace), the zlib stream of the scanlines in IDAT chunks, IEND. Every scanline uses PNG's "sub"
filter (each byte minus the byte two to its left, one sample of big-endian uint16), which on depth
maps compresses about as well as libpng's adaptive choice (3 % more bytes on a lifted scene's smooth
map, up to 17 % on sensor maps with holes; docs/benchmarks.md) at half its cost.

Why not cv2.imencode: its time is the deflate of zlib 1.2 (3.4 of its 4.0 ms for a 640×480 map here,
about 40 % of writing the whole scene). ISA-L's deflate (the `isal` package, where a wheel exists)
makes the same zlib format at level 1 in a quarter of the time, the same size within 2 %; without it
the stdlib's zlib at level 1 (cv2's deflate) is used, at about cv2's speed. Both release the GIL, so
the writer thread's encode runs beside the next lift. Any PNG reader (OpenCV, Pillow, libpng) reads
either stream back as the same uint16 array.
"""

from __future__ import annotations

import struct
import zlib

import numpy as np

try:  # ISA-L's deflate (python-isal), ~4x the stdlib zlib's level 1 on depth maps
    from isal import isal_zlib as _deflate
except ImportError:  # pragma: no cover — platforms without an isal wheel
    _deflate = zlib

SIGNATURE = b"\x89PNG\r\n\x1a\n"
FILTER_SUB = 1
IDAT_MAX_BYTES = 1 << 24  # chunk lengths must stay below 2^31; readers handle any split
LEVEL = 1


def deflate_backend() -> str:
    """Which deflate encodes depth.png here: "isal" or "zlib" (lift3d doctor prints it)."""
    return "zlib" if _deflate is zlib else "isal"


def _chunk(kind: bytes, data: bytes | memoryview) -> list:
    """One PNG chunk's pieces, joined once with the others: length, type, data, CRC-32 of type + data."""
    return [struct.pack(">I", len(data)), kind, data, struct.pack(">I", zlib.crc32(data, zlib.crc32(kind)))]


def sub_filtered(depth: np.ndarray) -> np.ndarray:
    """The scanlines of depth (H, W) uint16 as PNG stores them with the sub filter: (H, 1 + 2W) uint8,
    each row its filter byte (1) then the big-endian bytes, each minus the byte 2 to its left (mod 256)."""
    h, w = depth.shape
    raw = depth.astype(">u2").view(np.uint8).reshape(h, 2 * w)
    out = np.empty((h, 1 + 2 * w), np.uint8)
    out[:, 0] = FILTER_SUB
    out[:, 1:3] = raw[:, :2]
    np.subtract(raw[:, 2:], raw[:, :-2], out=out[:, 3:])
    return out


def encode_depth_png(depth: np.ndarray) -> bytes:
    """depth (H, W) uint16, H and W ≥ 1 → the bytes of its 16-bit greyscale PNG."""
    depth = np.asarray(depth)
    if depth.ndim != 2 or depth.dtype != np.uint16 or depth.size == 0:
        raise ValueError(f"a depth PNG holds a non-empty (H, W) uint16 array, got {depth.dtype} {depth.shape}")
    h, w = depth.shape
    if h >= 1 << 31 or 1 + 2 * w >= 1 << 31:
        raise ValueError(f"{w}x{h} is beyond a PNG's size limits")
    stream = memoryview(_deflate.compress(sub_filtered(depth).data, LEVEL))
    parts = [SIGNATURE, *_chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 16, 0, 0, 0, 0))]
    for start in range(0, len(stream), IDAT_MAX_BYTES):
        parts += _chunk(b"IDAT", stream[start : start + IDAT_MAX_BYTES])
    parts += _chunk(b"IEND", b"")
    return b"".join(parts)
