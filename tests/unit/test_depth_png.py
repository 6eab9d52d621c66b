"""depth.png's encoder (pipeline/depth_png.py) against the PNG readers users load it with."""

from __future__ import annotations

import io
import struct
import zlib

import cv2
import numpy as np
import pytest
from PIL import Image

from pipeline import depth_png
from tests import rgbd_frames as rf


def _chunks(png: bytes) -> list[tuple[bytes, bytes]]:
    """(type, data) of each chunk, every CRC checked (libpng checks them too; this names the bad one)."""
    assert png[:8] == depth_png.SIGNATURE
    out, at = [], 8
    while at < len(png):
        (n,) = struct.unpack(">I", png[at : at + 4])
        kind, data = png[at + 4 : at + 8], png[at + 8 : at + 8 + n]
        (crc,) = struct.unpack(">I", png[at + 8 + n : at + 12 + n])
        assert crc == zlib.crc32(kind + data), kind
        out.append((kind, data))
        at += 12 + n
    assert at == len(png)
    return out


def _read_back(png: bytes) -> tuple[np.ndarray, np.ndarray]:
    cv = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
    pil = Image.open(io.BytesIO(png))
    assert pil.mode.startswith("I;16") and pil.size == (cv.shape[1], cv.shape[0])
    return cv, np.asarray(pil).astype(np.uint16)


@pytest.mark.parametrize("shape", [(1, 1), (1, 7), (9, 1), (2, 3), (37, 53), (480, 640)])
def test_any_uint16_map_reads_back_exactly_in_opencv_and_pillow(shape):
    rng = np.random.default_rng(shape[0] * 101 + shape[1])
    d = rng.integers(0, 65536, shape).astype(np.uint16)
    d.flat[0], d.flat[-1] = 65535, 0  # both ends of the range
    png = depth_png.encode_depth_png(d)
    cv, pil = _read_back(png)
    assert cv.dtype == np.uint16 and np.array_equal(cv, d) and np.array_equal(pil, d)
    kinds = [k for k, _ in _chunks(png)]
    assert kinds[0] == b"IHDR" and kinds[-1] == b"IEND" and set(kinds[1:-1]) == {b"IDAT"}
    ihdr = struct.unpack(">IIBBBBB", _chunks(png)[0][1])
    assert ihdr == (shape[1], shape[0], 16, 0, 0, 0, 0)  # W, H, 16-bit greyscale, no interlace


def test_scanlines_use_the_sub_filter_of_big_endian_samples():
    """The zlib stream holds each row as filter byte 1, then each byte minus the one two before."""
    d = np.array([[0x0102, 0x0304, 0xFF00], [0, 1, 65535]], np.uint16)
    stream = b"".join(data for kind, data in _chunks(depth_png.encode_depth_png(d)) if kind == b"IDAT")
    rows = np.frombuffer(zlib.decompress(stream), np.uint8).reshape(2, 7)
    assert rows[:, 0].tolist() == [1, 1]
    assert rows[0, 1:].tolist() == [0x01, 0x02, 0x03 - 0x01, 0x04 - 0x02, (0xFF - 0x03) % 256, (0x00 - 0x04) % 256]
    assert rows[1, 1:].tolist() == [0, 0, 0, 1, 0xFF, (0xFF - 1) % 256]


def test_a_stream_split_over_many_idat_chunks_reads_back(monkeypatch):
    monkeypatch.setattr(depth_png, "IDAT_MAX_BYTES", 100)
    d = np.random.default_rng(1).integers(0, 65536, (40, 30)).astype(np.uint16)
    png = depth_png.encode_depth_png(d)
    assert sum(k == b"IDAT" for k, _ in _chunks(png)) > 10
    cv, pil = _read_back(png)
    assert np.array_equal(cv, d) and np.array_equal(pil, d)


def test_the_stdlib_zlib_writes_the_same_image(monkeypatch):
    """Where no isal wheel exists the stdlib's deflate is used: another stream, the same pixels."""
    d = np.random.default_rng(2).integers(0, 4000, (48, 64)).astype(np.uint16)
    monkeypatch.setattr(depth_png, "_deflate", zlib)
    assert depth_png.deflate_backend() == "zlib"
    cv, pil = _read_back(depth_png.encode_depth_png(d))
    assert np.array_equal(cv, d) and np.array_equal(pil, d)


def test_real_sensor_depth_reads_back_and_is_no_larger_than_opencvs(shared_data):
    """A Kinect map with holes (NYU) and KITTI's sparse LiDAR, in millimetres: exact, and within a few
    percent of cv2.imencode's bytes with the same filter and level (what the writer used before)."""
    for dataset, frame in [("metric3d_kitti_nyu_demo", "rgb_00000.jpg"), ("mmdet3d_kitti_demo", "000008")]:
        f = rf.load_frame(shared_data, dataset, frame)
        d = np.where(f.valid, np.rint(f.depth_m * 1000), 0).clip(0, 65535).astype(np.uint16)
        png = depth_png.encode_depth_png(d)
        cv, pil = _read_back(png)
        assert np.array_equal(cv, d) and np.array_equal(pil, d)
        params = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_SUB]
        assert len(png) < 1.05 * len(cv2.imencode(".png", d, params)[1])


@pytest.mark.parametrize(
    "bad", [np.zeros((0, 4), np.uint16), np.zeros((3, 4), np.float32), np.zeros((2, 2, 2), np.uint16)]
)
def test_what_is_no_depth_map_is_refused(bad):
    with pytest.raises(ValueError, match="non-empty \\(H, W\\) uint16"):
        depth_png.encode_depth_png(bad)
