"""EXIF intrinsics and orientation: real camera JPEGs (ianare/exif-samples, in shared data),
JPEGs written here with chosen tags for exact values, and orientation checked against Pillow."""

from __future__ import annotations

import io
import json
import math
import os
from pathlib import Path

import numpy as np
import pytest
from PIL import Image, ImageOps
from PIL.TiffImagePlugin import IFDRational

from operators.backends.exif import ExifReadError, exif_intrinsics, read_exif_tags
from operators.geometry.camera import FULL_FRAME_DIAGONAL_MM, make_K
from operators.geometry.errors import GeometryError
from operators.geometry.exif import (
    NO_ROUTE,
    ROUTE_35MM,
    ROUTE_FOCAL_PLANE,
    intrinsics_from_exif,
    orient_image,
    orient_K,
    orientation_transform,
)

SHARED = Path(os.environ.get("LIFT3D_SHARED_DATA", Path(__file__).resolve().parents[2].parent / "shared" / "data"))
SAMPLES = SHARED / "exif_samples_ianare"


@pytest.fixture(scope="module")
def samples() -> dict:
    if not (SAMPLES / "exif_focal_summary.json").is_file():
        pytest.skip(f"shared EXIF samples not found at {SAMPLES}")
    return json.loads((SAMPLES / "exif_focal_summary.json").read_text())


def result(name: str):
    return exif_intrinsics((SAMPLES / name).read_bytes())


def implied_35mm(fx: float, wh: tuple[int, int]) -> float:
    """35 mm-equivalent focal (equal diagonal angle of view) of a focal length in pixels."""
    return fx * FULL_FRAME_DIAGONAL_MM / math.hypot(*wh)


def jpeg_with_exif(wh: tuple[int, int], ifd0: dict | None = None, exif_ifd: dict | None = None) -> bytes:
    exif = Image.Exif()
    for k, v in (ifd0 or {}).items():
        exif[k] = v
    sub = exif.get_ifd(0x8769)
    for k, v in (exif_ifd or {}).items():
        sub[k] = v
    buf = io.BytesIO()
    Image.new("RGB", wh, (90, 120, 30)).save(buf, "JPEG", exif=exif)
    return buf.getvalue()


# Tag ids (Exif 2.3): FocalLength, FocalLengthIn35mmFilm, FocalPlaneX/YResolution, unit,
# PixelX/YDimension (Pillow: ExifImageWidth/Height), DigitalZoomRatio, Orientation.
FL, FL35, FPXR, FPYR, FPRU, PXD, PYD, DZR, ORI = (
    0x920A,
    0xA405,
    0xA20E,
    0xA20F,
    0xA210,
    0xA002,
    0xA003,
    0xA404,
    0x0112,
)


# --- real camera files -------------------------------------------------------------------------


def test_tags_read_match_the_summary(samples):
    # The summary was made with another EXIF reader; where it recorded a value, ours agrees.
    # (It saw no EXIF in xmp/no_exif.jpg, where Pillow finds IFD0/Exif-IFD size tags but no focal.)
    keys = {
        "FocalLength_mm": "FocalLength",
        "FocalLengthIn35mmFilm": "FocalLengthIn35mmFilm",
        "ExifImageWidth": "ExifImageWidth",
        "ExifImageLength": "ExifImageHeight",
        "FocalPlaneXResolution": "FocalPlaneXResolution",
    }
    compared = 0
    for name, s in samples.items():
        data = (SAMPLES / name).read_bytes()
        tags = read_exif_tags(data)
        assert Image.open(io.BytesIO(data)).size == tuple(s["size_wh"]), name
        for summary_key, tag in keys.items():
            if s[summary_key] is not None:
                assert tags.get(tag) == pytest.approx(s[summary_key], rel=1e-12), (name, tag)
                compared += 1
            elif summary_key in ("FocalLength_mm", "FocalLengthIn35mmFilm", "FocalPlaneXResolution"):
                assert tag not in tags, (name, tag)
        if s["FocalPlaneResolutionUnit"]:
            assert tags["FocalPlaneResolutionUnit"] == int(s["FocalPlaneResolutionUnit"]), name
    assert compared >= 40


def test_routes_give_the_summary_focal_lengths(samples):
    for name, s in samples.items():
        r = result(name)
        if "fpx_from_FL_and_FPXR" in s:
            assert r.method == ROUTE_FOCAL_PLANE, name
            assert r.focal_px == pytest.approx(s["fpx_from_FL_and_FPXR"], rel=1e-9), name
        elif "fpx_from_FL35_diag43.27mm" in s:
            assert r.method == ROUTE_35MM, name
            # The summary rounds the diagonal to 43.27 mm; we use hypot(36, 24) = 43.2666.
            assert r.focal_px == pytest.approx(s["fpx_from_FL35_diag43.27mm"], rel=1e-4), name
            # ... and it is the diagonal convention, not the 36 mm-width one (4 % apart at 4:3).
            assert abs(r.focal_px / s["fpx_from_FL35_width36mm"] - 1) > 0.03, name
        else:
            assert not r.ok and r.method == NO_ROUTE and r.reason, name
            continue
        w, h = s["size_wh"]
        assert np.allclose(r.K[:2, 2], [(w - 1) / 2, (h - 1) / 2]), name
        assert r.K[0, 0] == r.focal_px, name


# Manufacturers' 35 mm-equivalent for the focal lengths recorded in these files (the files hold
# no FocalLengthIn35mmFilm). Canon PowerShot S40: 7.1–21.3 mm = 35–105 mm; Canon Digital IXUS:
# 5.4–10.8 mm = 35–70 mm; Canon PowerShot SX60 HS: 3.8–247 mm = 21–1365 mm (5.526×).
SPEC_35MM = {
    "Canon_PowerShot_S40.jpg": 105.0,
    "exif-org/canon-ixus.jpg": 70.0,
    "hdr/canon_hdr_NO.jpg": 57.019002375296914 * 21.0 / 3.8,
}


@pytest.mark.parametrize("name", sorted(SPEC_35MM))
def test_focal_plane_route_agrees_with_the_35mm_equivalent(samples, name):
    r = result(name)
    assert r.method == ROUTE_FOCAL_PLANE
    assert implied_35mm(r.focal_px, r.image_wh) == pytest.approx(SPEC_35MM[name], rel=0.03)


def test_35mm_route_is_consistent_across_zoom_positions(samples):
    # Pixels per mm of focal length is a property of the sensor: the same at every zoom position
    # of one camera, up to the integer rounding of FocalLengthIn35mmFilm (±0.5 mm).
    p6000 = [n for n, s in samples.items() if s["model"] == "COOLPIX P6000"]
    assert len(p6000) == 5
    density, tol = [], []
    for name in p6000:
        r, s = result(name), samples[name]
        assert r.method == ROUTE_35MM
        density.append(r.focal_px / s["FocalLength_mm"])
        tol.append(0.5 / s["FocalLengthIn35mmFilm"])
    density = np.array(density)
    assert np.all(np.abs(density / np.median(density) - 1) <= 2 * max(tol))
    # Zoomed 4x (6 → 24 mm), the focal in pixels grows 4x.
    f = {samples[n]["FocalLength_mm"]: result(n).focal_px for n in p6000}
    assert f[24.0] / f[6.0] == pytest.approx(4.0, rel=0.02)


def test_downscaled_files_scale_the_focal_plane_focal(samples):
    s = samples["Canon_PowerShot_S40.jpg"]
    r = result("Canon_PowerShot_S40.jpg")
    # FPXR counts pixels of the 2272-wide capture; the file is 480 wide.
    at_capture = s["FocalLength_mm"] * s["FocalPlaneXResolution"] / 25.4
    assert r.focal_px == pytest.approx(at_capture * 480 / 2272, rel=1e-12)
    assert any("resized after capture" in n for n in r.notes)
    fuji = result("exif-org/fujifilm-finepix40i.jpg")  # unit cm, 2400 → 600
    assert fuji.focal_px == pytest.approx(8.7 * 2381.0 / 10.0 * 600 / 2400, rel=1e-12)
    # Same tags, full-size stored image: the capture focal.
    tags = read_exif_tags((SAMPLES / "Canon_PowerShot_S40.jpg").read_bytes())
    full = intrinsics_from_exif(tags, (2272, 1704))
    assert full.focal_px == pytest.approx(at_capture, rel=1e-12) and not full.notes


def test_iphone_digital_zoom_is_already_in_the_35mm_tag(samples):
    s = samples["hdr/iphone_hdr_NO.jpg"]
    r = result("hdr/iphone_hdr_NO.jpg")
    tags = read_exif_tags((SAMPLES / "hdr/iphone_hdr_NO.jpg").read_bytes())
    zoom = tags["DigitalZoomRatio"]
    assert zoom == pytest.approx(1.971, abs=1e-3)
    assert r.method == ROUTE_35MM
    assert r.focal_px == pytest.approx(57 * math.hypot(3264, 2448) / FULL_FRAME_DIAGONAL_MM, rel=1e-12)
    assert any("DigitalZoomRatio" in n for n in r.notes)
    # Without the zoom it is the iPhone 6's native 29 mm-equivalent lens: zoom is in the tag.
    assert implied_35mm(r.focal_px / zoom, r.image_wh) == pytest.approx(29.0, abs=0.6)
    assert s["FocalLength_mm"] == 4.15


def test_digital_zoom_ratio_zero_means_none(samples):
    tags = read_exif_tags((SAMPLES / "gps/DSCN0012.jpg").read_bytes())
    assert tags["DigitalZoomRatio"] == 0.0
    r = result("gps/DSCN0012.jpg")
    assert r.focal_px == pytest.approx(28 * 800 / FULL_FRAME_DIAGONAL_MM) and not r.notes


def test_orientation_files(samples):
    r = result("hdr/canon_hdr_NO.jpg")
    assert r.orientation == 6 and r.image_wh == (2048, 1536) and r.oriented_wh == (1536, 2048)
    K2, wh2 = orient_K(r.K, r.image_wh, 6)
    assert np.array_equal(r.K_oriented, K2) and wh2 == r.oriented_wh
    # Rotating 90° clockwise: the oriented x axis is the stored −y axis.
    assert np.allclose(r.K_oriented, [[r.K[1, 1], 0, 1535 - r.K[1, 2]], [0, r.K[0, 0], r.K[0, 2]], [0, 0, 1]])

    data = (SAMPLES / "orientation/landscape_6.jpg").read_bytes()
    lr = exif_intrinsics(data)
    assert not lr.ok and lr.orientation == 6 and lr.oriented_wh == (600, 450)
    assert "FocalLength absent" in lr.reason
    with Image.open(io.BytesIO(data)) as im:
        stored = np.asarray(im.convert("RGB"))
        upright = np.asarray(ImageOps.exif_transpose(im).convert("RGB"))
    assert np.array_equal(orient_image(stored, 6), upright)
    assert upright.shape[1::-1] == lr.oriented_wh
    # Passing the oriented size where the stored one is expected is caught.
    with pytest.raises(GeometryError, match="oriented size"):
        exif_intrinsics((SAMPLES / "hdr/canon_hdr_NO.jpg").read_bytes(), image_wh=(1536, 2048))


@pytest.mark.parametrize(
    "name, fragment",
    [
        ("xmp/no_exif.jpg", "FocalLength absent"),
        ("exif-org/nikon-e950.jpg", "no FocalPlaneXResolution"),
        ("mobile/jolla.jpg", "no FocalPlaneXResolution"),
    ],
)
def test_files_without_usable_intrinsics_say_why(samples, name, fragment):
    r = result(name)
    assert not r.ok and r.K is None and r.K_oriented is None and r.focal_px is None
    assert r.reason.startswith("no usable EXIF intrinsics") and fragment in r.reason
    assert "FocalLengthIn35mmFilm absent" in r.reason


# --- JPEGs written with chosen tags ------------------------------------------------------------

# A 6.4 × 4.8 mm sensor captured at 4000 × 3000 (625 px/mm), 5 mm lens, stored at 800 × 600.
SENSOR = {
    FL: IFDRational(5, 1),
    FPXR: IFDRational(6250, 1),
    FPYR: IFDRational(6250, 1),
    FPRU: 3,
    PXD: 4000,
    PYD: 3000,
}


def test_written_jpeg_focal_plane_route_exact():
    r = exif_intrinsics(jpeg_with_exif((800, 600), exif_ifd=SENSOR))
    assert r.method == ROUTE_FOCAL_PLANE
    # 5 mm × 625 px/mm = 3125 px at 4000 wide → 625 px at 800 wide.
    assert np.allclose(r.K, make_K(625.0, 625.0, 399.5, 299.5), rtol=0, atol=1e-9)
    assert np.array_equal(r.K_oriented, r.K) and r.orientation == 1


@pytest.mark.parametrize("unit, per_unit", [(2, 625 * 25.4), (3, 6250), (4, 625), (5, 0.625)])
def test_written_jpeg_units(unit, per_unit):
    tags = {
        **SENSOR,
        FPRU: unit,
        FPXR: IFDRational(round(per_unit * 1000), 1000),
        FPYR: IFDRational(round(per_unit * 1000), 1000),
    }
    r = exif_intrinsics(jpeg_with_exif((800, 600), exif_ifd=tags))
    assert r.focal_px == pytest.approx(625.0, rel=1e-9)


def test_written_jpeg_both_routes_agree_and_35mm_wins():
    # The same camera's 35 mm equivalent: 5 mm × 43.27 / 8.0 mm diagonal = 27.04 → written as 27.
    tags = {**SENSOR, FL35: 27}
    r = exif_intrinsics(jpeg_with_exif((800, 600), exif_ifd=tags))
    assert r.method == ROUTE_35MM
    assert r.focal_px == pytest.approx(27 * 1000 / FULL_FRAME_DIAGONAL_MM, rel=1e-12)
    assert r.alternatives[ROUTE_FOCAL_PLANE] == pytest.approx(625.0, rel=1e-9)
    assert r.alternatives[ROUTE_35MM] / r.alternatives[ROUTE_FOCAL_PLANE] == pytest.approx(1.0, abs=0.005)


@pytest.mark.parametrize("zoom, factor", [(IFDRational(2, 1), 2.0), (IFDRational(1, 1), 1.0), (IFDRational(0, 1), 1.0)])
def test_written_jpeg_digital_zoom_on_focal_plane_route(zoom, factor):
    r = exif_intrinsics(jpeg_with_exif((800, 600), exif_ifd={**SENSOR, DZR: zoom}))
    assert r.focal_px == pytest.approx(625.0 * factor, rel=1e-9)


def test_written_jpeg_orientation_8():
    r = exif_intrinsics(jpeg_with_exif((800, 600), ifd0={ORI: 8}, exif_ifd={**SENSOR, FPYR: IFDRational(6000, 1)}))
    assert r.orientation == 8 and r.oriented_wh == (600, 800)
    assert r.K[1, 1] == pytest.approx(600.0)  # FPYR sets fy
    # Rotating 90° counter-clockwise: u' = v, v' = W−1−u → fx' = fy, cx' = cy, cy' = 799 − cx.
    assert np.allclose(r.K_oriented, [[600.0, 0, 299.5], [0, 625.0, 399.5], [0, 0, 1]])


def test_no_exif_at_all_and_unreadable_bytes():
    buf = io.BytesIO()
    Image.new("RGB", (64, 48)).save(buf, "JPEG")
    assert read_exif_tags(buf.getvalue()) == {}
    r = exif_intrinsics(buf.getvalue())
    assert not r.ok and r.reason == "no EXIF tags" and r.image_wh == (64, 48)
    with pytest.raises(ExifReadError, match="not a readable image"):
        read_exif_tags(b"definitely not an image")


# --- pure geometry: implausible and inconsistent tags ----------------------------------------


@pytest.mark.parametrize(
    "tags, fragment",
    [
        ({"FocalLengthIn35mmFilm": 1}, "outside [1, 170] deg"),
        ({"FocalLengthIn35mmFilm": 0}, "0 means unknown"),
        (
            {"FocalLength": 5.0, "FocalPlaneXResolution": 6250.0, "FocalPlaneResolutionUnit": 1},
            "not an absolute unit",
        ),
        ({"FocalLength": 0.0, "FocalPlaneXResolution": 6250.0}, "FocalLength is 0"),
        ({"FocalLength": float("nan"), "FocalPlaneXResolution": 6250.0}, "not a finite number"),
        ({"FocalLength": "five", "FocalPlaneXResolution": 6250.0}, "not a finite number"),
        # 5000 mm at 625 px/mm on 800 px: diagonal FoV 0.05 deg.
        (
            {"FocalLength": 5000.0, "FocalPlaneXResolution": 6250.0, "FocalPlaneResolutionUnit": 3},
            "implausible",
        ),
    ],
)
def test_implausible_tags_are_rejected_with_reason(tags, fragment):
    r = intrinsics_from_exif(tags, (800, 600))
    assert not r.ok and fragment in r.reason, r.reason


def test_cropped_after_capture_is_rejected_by_both_routes():
    tags = {
        "FocalLength": 5.0,
        "FocalLengthIn35mmFilm": 27,
        "FocalPlaneXResolution": 6250.0,
        "FocalPlaneResolutionUnit": 3,
        "ExifImageWidth": 4000,
        "ExifImageHeight": 3000,
    }
    r = intrinsics_from_exif(tags, (600, 600))
    assert not r.ok and r.reason.count("cropped") == 2
    # A 90° pixel rotation keeps the diagonal: the 35 mm route still applies.
    assert intrinsics_from_exif(tags, (600, 800)).method == ROUTE_35MM


def test_fov_limits_are_parameters():
    tags = {"FocalLengthIn35mmFilm": 1200}  # a super-zoom at the long end: ~2 deg diagonal
    assert intrinsics_from_exif(tags, (800, 600)).ok
    r = intrinsics_from_exif(tags, (800, 600), min_fov_deg=3.0)
    assert not r.ok and "implausible" in r.reason


def test_bad_orientation_value_is_ignored_with_a_note():
    r = intrinsics_from_exif({"Orientation": 0, "FocalLengthIn35mmFilm": 28}, (800, 600))
    assert r.ok and r.orientation == 1 and any("Orientation" in n for n in r.notes)
    with pytest.raises(GeometryError, match="image_wh"):
        intrinsics_from_exif({}, (0, 600))


# --- orientation: K, frame and pixels stay consistent ------------------------------------------


@pytest.mark.parametrize("orientation", range(1, 9))
def test_orient_K_and_orient_image_are_consistent(orientation):
    rng = np.random.default_rng(orientation)
    wh = (37, 23)
    K = make_K(30.0, 33.0, 17.3, 12.1)
    # Points that project onto distinct integer pixels of the stored image, each marked.
    flat = rng.choice(wh[0] * wh[1], size=25, replace=False)
    uv = np.stack([flat % wh[0], flat // wh[0]], 1).astype(float)
    P = np.linalg.solve(K, np.c_[uv, np.ones(len(uv))].T).T * rng.uniform(1, 5, len(uv))[:, None]
    stored = np.zeros((wh[1], wh[0]), np.int32)
    stored[uv[:, 1].astype(int), uv[:, 0].astype(int)] = np.arange(1, len(uv) + 1)

    oriented = orient_image(stored, orientation)
    K2, wh2 = orient_K(K, wh, orientation)
    A, R, wh3 = orientation_transform(orientation, wh)
    assert oriented.shape[1::-1] == wh2 == wh3
    assert K2[0, 0] > 0 and K2[1, 1] > 0 and K2[1, 0] == 0
    assert np.allclose(R @ R.T, np.eye(3))
    assert round(np.linalg.det(R)) == (1 if orientation in (1, 3, 6, 8) else -1)

    q = (R @ P.T).T @ K2.T
    uv2 = q[:, :2] / q[:, 2:]
    assert np.allclose(uv2, np.round(uv2), atol=1e-9)
    uv2 = np.round(uv2).astype(int)
    assert list(oriented[uv2[:, 1], uv2[:, 0]]) == list(range(1, len(uv) + 1))
    # A maps stored pixel coordinates to oriented ones.
    assert np.allclose((np.c_[uv, np.ones(len(uv))] @ A.T)[:, :2], uv2)


@pytest.mark.parametrize("orientation", range(1, 9))
def test_orient_image_matches_pillow_exif_transpose(orientation):
    rng = np.random.default_rng(100 + orientation)
    pixels = rng.integers(0, 255, size=(7, 11, 3), dtype=np.uint8)
    exif = Image.Exif()
    exif[ORI] = orientation
    buf = io.BytesIO()
    Image.fromarray(pixels).save(buf, "PNG", exif=exif)  # lossless, so pixels compare exactly
    with Image.open(io.BytesIO(buf.getvalue())) as im:
        upright = np.asarray(ImageOps.exif_transpose(im))
    assert np.array_equal(orient_image(pixels, orientation), upright)


def test_orient_K_rejects_skew_under_transpose_and_bad_orientation():
    K = np.array([[30.0, 0.5, 17.0], [0.0, 33.0, 12.0], [0.0, 0.0, 1.0]])
    assert orient_K(K, (37, 23), 3)[0][0, 1] == 0.5
    with pytest.raises(GeometryError, match="skew"):
        orient_K(K, (37, 23), 6)
    with pytest.raises(GeometryError, match="1..8"):
        orient_K(K, (37, 23), 9)


def test_orientation_comes_from_ifd0_the_one_the_image_is_turned_by():
    """An Orientation in the Exif sub-IFD alone said 6 while Pillow's exif_transpose (which reads
    IFD0's) left the image as stored: K and annotations would have been turned for an unturned image."""
    from operators.stages.decode import decode_image

    def jpeg(ifd0: dict, sub: dict) -> bytes:
        ex = Image.Exif()
        ex.update(ifd0)
        ex.get_ifd(0x8769).update(sub)
        buf = io.BytesIO()
        Image.new("RGB", (40, 20)).save(buf, "JPEG", exif=ex.tobytes())
        return buf.getvalue()

    only_sub = jpeg({}, {0x0112: 6, 0x920A: IFDRational(50, 1)})
    assert "Orientation" not in read_exif_tags(only_sub) and read_exif_tags(only_sub)["FocalLength"] == 50.0
    rgb, orientation, _ = decode_image(only_sub)
    assert orientation == 1 and rgb.shape[:2] == (20, 40)
    both = jpeg({0x0112: 6}, {0x0112: 1})
    assert read_exif_tags(both)["Orientation"] == 6
    rgb, orientation, _ = decode_image(both)
    assert orientation == 6 and rgb.shape[:2] == (40, 20)  # turned, as the tag says


def _png_chunks(data: bytes) -> list[tuple[bytes, bytes]]:
    """(type, whole chunk bytes) of a PNG, in file order."""
    import struct

    out, pos = [], 8
    while pos < len(data):
        (length,) = struct.unpack(">I", data[pos : pos + 4])
        out.append((data[pos + 4 : pos + 8], data[pos : pos + 12 + length]))
        pos += 12 + length
    return out


@pytest.mark.parametrize("where", ["before the pixels", "after the pixels"])
def test_png_exif_is_read_once_the_pixels_are_decoded_before_or_after_its_chunk(where):
    """decode_image reads a PNG's tags after decoding it (asked first, Pillow decoded the whole image
    a second time to look for an eXIf chunk after IDAT); one there is still found, and applied."""
    from operators.stages.decode import decode_image

    pixels = np.random.default_rng(7).integers(0, 255, size=(20, 40, 3), dtype=np.uint8)
    ex = Image.Exif()
    ex[ORI] = 6
    ex.get_ifd(0x8769)[0x920A] = IFDRational(28, 1)  # FocalLength
    buf = io.BytesIO()
    Image.fromarray(pixels).save(buf, "PNG", exif=ex)
    chunks = _png_chunks(buf.getvalue())
    kinds = [k for k, _ in chunks]
    assert b"eXIf" in kinds and kinds[-1] == b"IEND"
    if where == "after the pixels":
        exif_chunk = next(c for k, c in chunks if k == b"eXIf")
        chunks = [(k, c) for k, c in chunks if k != b"eXIf"]
        chunks.insert(len(chunks) - 1, (b"eXIf", exif_chunk))
        assert [k for k, _ in chunks].index(b"eXIf") > [k for k, _ in chunks].index(b"IDAT")
    data = buf.getvalue()[:8] + b"".join(c for _, c in chunks)
    rgb, orientation, tags = decode_image(data)
    assert orientation == 6 and tags["FocalLength"] == 28.0 and tags == read_exif_tags(data)
    assert np.array_equal(rgb, np.rot90(pixels, -1))  # 6: turned 90° clockwise to be upright
