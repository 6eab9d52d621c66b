"""operators/stages/png.py: the PNGs it decodes come out as Pillow decodes them, bit for bit (real
sensor and camera files, and synthetic ones with every filter on every row); the ones it cannot be
sure of (damaged, interlaced, palette, text or EXIF chunks, ...) are left to Pillow, whose results and
errors stay what they were."""

import io
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

from operators.stages import decode as decode_mod
from operators.stages import png
from operators.stages.base import RowError

pytestmark = pytest.mark.skipif(png.inflate_backend() is None, reason="isal is not installed: Pillow decodes PNGs")
DATA = Path(__file__).resolve().parents[3] / "shared" / "data"


def _chunk(kind: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))


def _paeth_reference(a: int, b: int, c: int) -> int:
    """The predictor as the PNG specification writes it."""
    p = a + b - c
    pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
    if pa <= pb and pa <= pc:
        return a
    if pb <= pc:
        return b
    return c


def _filtered(rows: np.ndarray, bpp: int, kinds: list[int]) -> bytes:
    """Scanlines of rows ((H, stride) uint8) with filter kinds[y % len(kinds)] on row y, each computed
    from the specification's definitions in plain Python."""
    out = bytearray()
    prev = [0] * rows.shape[1]
    for y, row in enumerate(rows.tolist()):
        kind = kinds[y % len(kinds)]
        line = []
        for i, x in enumerate(row):
            a = row[i - bpp] if i >= bpp else 0
            b = prev[i]
            c = prev[i - bpp] if i >= bpp else 0
            pred = [0, a, b, (a + b) // 2, _paeth_reference(a, b, c)][kind]
            line.append((x - pred) % 256)
        out += bytes([kind, *line])
        prev = row
    return bytes(out)


def _png(
    pixels: np.ndarray,
    colour: int,
    kinds=(0, 1, 2, 3, 4),
    *,
    extra: tuple = (),
    after: tuple = (),
    idat_parts: int = 1,
    interlace: int = 0,
    stream: bytes | None = None,
) -> bytes:
    """A PNG of pixels ((H, W) or (H, W, C), uint8 or uint16) with the given filters, extra chunks before
    the pixel data and `after` it, and its zlib stream split over idat_parts IDAT chunks."""
    h, w = pixels.shape[:2]
    depth = 16 if pixels.dtype == np.uint16 else 8
    raw = pixels.astype(">u2").view(np.uint8) if depth == 16 else pixels
    rows = np.ascontiguousarray(raw).reshape(h, -1)
    bpp = rows.shape[1] // w
    data = zlib.compress(_filtered(rows, bpp, list(kinds)), 6) if stream is None else stream
    cut = np.linspace(0, len(data), idat_parts + 1).astype(int)
    return (
        png.PNG_SIGNATURE
        + _chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, depth, colour, 0, 0, interlace))
        + b"".join(_chunk(k, b) for k, b in extra)
        + b"".join(_chunk(b"IDAT", data[a:b]) for a, b in zip(cut[:-1], cut[1:], strict=True))
        + b"".join(_chunk(k, b) for k, b in after)
        + _chunk(b"IEND", b"")
    )


def _pillow(data: bytes) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(data)))


def _pillow_path(monkeypatch, data: bytes):
    """decode_image with the PNG decoder here turned off: Pillow's answer."""
    with monkeypatch.context() as m:
        m.setattr(decode_mod, "decode_png", lambda *a, **k: None)
        return decode_mod.decode_image(data)


CASES = {  # colour type, channels, dtype
    "grey8": (0, 1, np.uint8),
    "rgb8": (2, 3, np.uint8),
    "rgba8": (6, 4, np.uint8),
    "grey16": (0, 1, np.uint16),
}


@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize(
    "kinds", [(0,), (1,), (2,), (3,), (4,), (4, 1, 3, 2, 0, 4)], ids=lambda k: "f" + "".join(map(str, k))
)
@pytest.mark.parametrize("size", [(1, 1), (1, 9), (7, 1), (5, 13)], ids=lambda s: f"{s[0]}x{s[1]}")
def test_every_filter_on_every_pixel_format_decodes_as_pillow_does(case, kinds, size):
    colour, channels, dtype = CASES[case]
    rng = np.random.default_rng(hash((case, kinds, size)) % 2**32)
    shape = size if channels == 1 else (*size, channels)
    top = 65536 if dtype == np.uint16 else 256
    pixels = rng.integers(0, top, shape).astype(dtype)
    pixels.flat[:2] = [0, top - 1]  # both range ends
    data = _png(pixels, colour, kinds)
    got = png.decode_png(data)
    assert got is not None and got.dtype == dtype and got.shape == pixels.shape
    assert np.array_equal(got, pixels)
    assert np.array_equal(got, _pillow(data))


def test_smooth_images_exercise_the_predictors_branches():
    """Random pixels make the Paeth predictor pick its three neighbours about equally; gradients and
    flat areas (as photos have) make ties, where the order of the rule's comparisons decides."""
    y, x = np.mgrid[0:40, 0:50]
    grads = [
        np.stack([x * 5, y * 6, (x + y) * 2], axis=-1) % 256,
        np.stack([np.full_like(x, 7), x // 10 * 40, 255 - y * 3], axis=-1),
    ]
    for pixels in grads:
        pixels = pixels.astype(np.uint8)
        for kinds in [(4,), (3,), (1, 2)]:
            data = _png(pixels, 2, kinds)
            assert np.array_equal(png.decode_png(data), pixels)
            assert np.array_equal(png.decode_png(data), _pillow(data))


def test_real_pngs_decode_as_pillow_and_opencv_decode_them():
    """Every PNG in ../shared/data (COCO photos, KITTI and TUM colour, NYU, SUN RGB-D, KITTI, TUM depth
    maps in 16 bits): the same array as Pillow's, and for the depth maps as OpenCV's (what the input
    backend read them with)."""
    files = sorted(DATA.rglob("*.png"))
    if not files:
        pytest.skip("../shared/data is not here")
    decoded = 0
    for path in files:
        data = path.read_bytes()
        got = png.decode_png(data)
        if got is None:
            continue
        decoded += 1
        assert np.array_equal(got, _pillow(data)), path
        if got.ndim == 2:
            assert np.array_equal(got, cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)), path
    assert decoded >= 25  # all but none of them are plain 8-bit RGB or 16-bit grey files


def test_decode_image_gives_what_pillow_s_path_gives(monkeypatch):
    """decode_image with the PNG decoder and without it: the same RGB array, orientation and tags, for
    RGB, RGBA (alpha dropped, not blended), 8-bit grey (repeated) and 16-bit grey (scaled by 1/257)."""
    rng = np.random.default_rng(3)
    images = [
        _png(rng.integers(0, 256, (6, 9, 3)).astype(np.uint8), 2),
        _png(rng.integers(0, 256, (6, 9, 4)).astype(np.uint8), 6),
        _png(rng.integers(0, 256, (6, 9)).astype(np.uint8), 0),
        _png(rng.integers(0, 65536, (6, 9)).astype(np.uint16), 0),
        _png(rng.integers(0, 256, (6, 9, 3)).astype(np.uint8), 2, extra=[(b"gAMA", struct.pack(">I", 45455))]),
    ]
    files = sorted(DATA.rglob("*.png"))[:6]
    for data in [*images, *(p.read_bytes() for p in files)]:
        assert png.decode_png(data) is not None
        rgb, orientation, tags = decode_mod.decode_image(data)
        ref_rgb, ref_orientation, ref_tags = _pillow_path(monkeypatch, data)
        assert rgb.dtype == np.uint8 and rgb.flags.c_contiguous
        assert np.array_equal(rgb, ref_rgb) and (orientation, tags) == (ref_orientation, ref_tags)


def _with_crc_fixed(data: bytes, offset: int, new: bytes) -> bytes:
    """data with bytes at offset replaced inside the chunk holding them, that chunk's CRC recomputed."""
    out = bytearray(data)
    out[offset : offset + len(new)] = new
    pos = 8
    while pos < len(out):
        (length,) = struct.unpack_from(">I", out, pos)
        if pos + 8 <= offset < pos + 8 + length:
            out[pos + 8 + length : pos + 12 + length] = struct.pack(">I", zlib.crc32(out[pos + 4 : pos + 8 + length]))
        pos += 12 + length
    return bytes(out)


def _exif_orientation_6() -> bytes:
    ifd = struct.pack("<HHHIHH", 1, 0x0112, 3, 1, 6, 0) + struct.pack("<I", 0)  # one entry: Orientation = 6
    return b"II*\x00" + struct.pack("<I", 8) + ifd


def test_what_it_cannot_be_sure_of_is_left_to_pillow(monkeypatch):
    rng = np.random.default_rng(5)
    pixels = rng.integers(0, 256, (6, 8, 3)).astype(np.uint8)
    good = _png(pixels, 2)
    assert png.decode_png(good) is not None
    ihdr_end = 8 + 8 + 13
    raw_rows = _filtered(pixels.reshape(6, -1), 3, [0])
    left = {
        "not a PNG": b"GIF89a" + good[6:],
        "interlaced": _with_crc_fixed(good, ihdr_end - 1, b"\x01"),
        "a palette PNG": _png(pixels[..., 0], 3),
        "16-bit RGB": _png(pixels.astype(np.uint16) * 257, 2),
        "a text chunk (may hold EXIF or XMP)": _png(pixels, 2, extra=[(b"tEXt", b"Software\x00lift3d")]),
        "an eXIf chunk": _png(pixels, 2, extra=[(b"eXIf", _exif_orientation_6())]),
        "transparency": _png(pixels, 2, extra=[(b"tRNS", b"\x00\x01\x00\x02\x00\x03")]),
        "an APNG": _png(pixels, 2, extra=[(b"acTL", struct.pack(">II", 1, 0))]),
        "a bad CRC": good[:-20] + bytes([good[-20] ^ 1]) + good[-19:],
        "a cut file": good[: len(good) // 2],
        "no IEND": good[:-12],
        "a filter byte of 5": _png(pixels, 2, stream=zlib.compress(b"\x05" + raw_rows[1:])),
        "a stream longer than its rows": _png(pixels, 2, stream=zlib.compress(raw_rows + b"\x00" * 25)),
        "a stream shorter than its rows": _png(pixels, 2, stream=zlib.compress(raw_rows[:-5])),
        "a cut stream": _png(pixels, 2, stream=zlib.compress(raw_rows)[:-9]),
        "bytes after the stream": _png(pixels, 2, stream=zlib.compress(raw_rows) + b"junk"),
    }
    # IDAT chunks apart: a passive chunk between two IDATs (the specification wants them consecutive)
    split = _png(pixels, 2, idat_parts=2)
    second = split.rindex(b"IDAT") - 4
    left["IDAT chunks apart"] = split[:second] + _chunk(b"tIME", bytes(7)) + split[second:]
    for why, data in left.items():
        assert png.decode_png(data) is None, why
    assert png.decode_png(good, max_pixels=47) is None and png.decode_png(good, max_pixels=48) is not None
    # A header of 40 000 × 40 000 (over OpenCV's 2**30 pixels, the default here): not inflated (a few
    # megabytes of zlib stream inflate to gigabytes); the depth reader's own limit refuses it first.
    huge = (
        png.PNG_SIGNATURE
        + _chunk(b"IHDR", struct.pack(">IIBBBBB", 40000, 40000, 8, 0, 0, 0, 0))
        + _chunk(b"IDAT", zlib.compress(bytes(40001 * 64)))
        + _chunk(b"IEND", b"")
    )
    assert png.decode_png(huge) is None
    from operators.backends.input import decode_depth

    with pytest.raises(RowError, match="40000x40000 by its header, over 100000000 pixels; not decoded"):
        decode_depth(huge, 1000.0)

    # ...and decode_image answers for them as it did: Pillow's pixels, EXIF and errors.
    rgb, orientation, _ = decode_mod.decode_image(left["an eXIf chunk"])
    assert orientation == 6 and rgb.shape == (8, 6, 3)  # turned upright by Pillow
    assert np.array_equal(decode_mod.decode_image(left["a text chunk (may hold EXIF or XMP)"])[0], pixels)
    with pytest.raises(RowError, match="corrupt or truncated"):
        decode_mod.decode_image(left["a cut file"])
    with pytest.raises(RowError, match="over the limit of 47"):
        decode_mod.decode_image(good, max_pixels=47)
    monkeypatch.setattr(png, "_inflate", None)  # no isal: nothing decoded here
    assert png.decode_png(good) is None and png.inflate_backend() is None
    assert np.array_equal(decode_mod.decode_image(good)[0], pixels)


def test_passive_chunks_and_many_idats_are_read_through():
    rng = np.random.default_rng(9)
    pixels = rng.integers(0, 65536, (11, 7)).astype(np.uint16)
    data = _png(
        pixels,
        0,
        extra=[(b"gAMA", struct.pack(">I", 45455)), (b"pHYs", struct.pack(">IIB", 2835, 2835, 1))],
        after=[(b"tIME", bytes(7))],
        idat_parts=9,
    )
    assert np.array_equal(png.decode_png(data), pixels)
    assert np.array_equal(png.decode_png(data), _pillow(data))
