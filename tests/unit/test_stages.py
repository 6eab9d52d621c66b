"""Stages called directly on hand-built batches (no Ray)."""

import io
import json
import zlib

import cv2
import numpy as np
import pytest
from PIL import Image

from operators.stages.base import RowError, is_unexpected, object_column
from operators.stages.decode import DecodeStage
from operators.stages.lift import LiftStage
from operators.stages.models import build_stage


def _png(arr) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(arr).save(buf, format="PNG")
    return buf.getvalue()


def _jpeg(img: Image.Image, **kw) -> bytes:
    buf = io.BytesIO()
    img.save(buf, format="JPEG", **kw)
    return buf.getvalue()


def _batch(**cols):
    n = len(next(iter(cols.values())))
    out = {"image_id": np.array([f"t/{i}" for i in range(n)], dtype=object), "error": np.array([""] * n, dtype=object)}
    for k, v in cols.items():
        out[k] = object_column(list(v))
    return out


def test_decode_handles_odd_images_and_rejects_bad_ones_per_row():
    rgb = (np.arange(20 * 30 * 3) % 251).astype(np.uint8).reshape(20, 30, 3)
    rgba = Image.fromarray(np.dstack([rgb, np.full((20, 30), 128, np.uint8)]))
    gray16 = Image.fromarray((np.arange(600).reshape(20, 30) * 50).astype(np.uint16))
    palette = Image.fromarray(rgb).convert("P")
    cmyk = Image.fromarray(rgb).convert("CMYK")
    good = [_png(rgb), _png(np.asarray(rgba)), _png(np.asarray(gray16)), _png(np.asarray(palette)), _jpeg(cmyk)]
    bomb = bytearray(_png(np.zeros((2, 2, 3), np.uint8)))
    bomb[16:24] = (100_000).to_bytes(4, "big") * 2  # IHDR width and height claim 100000 x 100000
    bomb[29:33] = zlib.crc32(bytes(bomb[12:29])).to_bytes(4, "big")  # with a valid chunk CRC
    bad = [
        b"",
        b"this is text, not a jpeg",
        _jpeg(Image.fromarray(rgb))[:200],
        bytes(bomb),
        _png(np.zeros((1, 1, 3), np.uint8)),
    ]
    out = DecodeStage(max_pixels=50_000_000)(_batch(image_bytes=good + bad))
    for i in range(len(good)):
        assert out["error"][i] == "", out["error"][i]
        assert out["image"][i].shape == (20, 30, 3) and out["image"][i].dtype == np.uint8
    reasons = list(out["error"][len(good) :])
    assert "empty file" in reasons[0]
    assert "not a decodable image" in reasons[1]
    assert "truncated" in reasons[2] or "corrupt" in reasons[2]
    assert "over the limit" in reasons[3] and "10000000000 pixels" in reasons[3]
    assert "too small" in reasons[4]
    assert "image_bytes" not in out


def test_decode_scales_wide_grey_modes_to_8_bit():
    """16-bit greyscale PNG/TIFF (Pillow's I;16 and I) and float TIFF (F) keep their picture:
    Pillow's convert("RGB") clipped them, white for 16-bit and black for float."""
    from operators.stages.decode import decode_image

    ramp8 = (np.arange(48 * 64).reshape(48, 64) % 256).astype(np.uint8)

    def encoded(arr, fmt):
        buf = io.BytesIO()
        Image.fromarray(arr).save(buf, fmt)
        return buf.getvalue()

    for arr, fmt in (
        (ramp8.astype(np.uint16) * 257, "PNG"),
        (ramp8.astype(np.uint16) * 257, "TIFF"),
        (ramp8.astype(np.int32) * 257, "TIFF"),
        (ramp8.astype(np.float32) / 255, "TIFF"),
        (ramp8.astype(np.float32), "TIFF"),
        (ramp8, "PNG"),
    ):
        rgb, _, _ = decode_image(encoded(arr, fmt))
        assert rgb.shape == (48, 64, 3) and rgb.dtype == np.uint8, (arr.dtype, fmt)
        np.testing.assert_array_equal(rgb[..., 0], ramp8, err_msg=f"{arr.dtype} {fmt}")
        assert (rgb == rgb[..., :1]).all()
    nan = ramp8.astype(np.float32) / 255
    nan[0, :5] = np.nan
    rgb, _, _ = decode_image(encoded(nan, "TIFF"))
    assert (rgb[0, :5] == 0).all() and (rgb[1:, :, 0] == ramp8[1:]).all()
    hot = ramp8.astype(np.float32) / 255
    hot[0, 0] = 1.5  # one overshooting pixel of a [0, 1] image: clipped, not a 0..255 image (black)
    rgb, _, _ = decode_image(encoded(hot, "TIFF"))
    assert rgb[0, 0, 0] == 255 and (rgb[1:, :, 0] == ramp8[1:]).all()


def test_decode_applies_exif_orientation():
    rgb = np.zeros((20, 40, 3), np.uint8)
    rgb[:, :5] = 255  # a white band on the left of the stored image
    img = Image.fromarray(rgb)
    exif = img.getexif()
    exif[0x0112] = 6  # rotate 90° clockwise to display
    data = _jpeg(img, exif=exif.tobytes(), quality=95)
    out = DecodeStage()(_batch(image_bytes=[data]))
    up = out["image"][0]
    assert up.shape == (40, 20, 3)
    assert up[:5].mean() > 200 and up[-5:].mean() < 50  # the band is now on top
    assert json.loads(out["exif"][0])["Orientation"] == 6


@pytest.mark.parametrize("rational", [(0, 0), (13, 2)])
def test_an_exif_orientation_that_is_no_integer_1_to_8_is_taken_for_1(rational):
    """An Orientation stored as the rational 0/0 failed an image that decodes fine as 'corrupt or
    truncated image (ValueError: cannot convert float NaN to integer)' (QA), and 13/2 was read as 6
    while Pillow turned nothing, so annotations of the swapped size would have been turned. Both
    are 1, as the EXIF intrinsics read them: the image decodes as stored."""
    import struct

    from operators.stages.decode import decode_image

    # TIFF header, IFD0 with one RATIONAL (type 5) Orientation entry, its value after the IFD
    tiff = b"II*\0" + struct.pack("<IHHHII", 8, 1, 0x0112, 5, 1, 26) + struct.pack("<III", 0, *rational)
    data = _jpeg(Image.fromarray(np.zeros((48, 64, 3), np.uint8)), exif=b"Exif\0\0" + tiff)
    rgb, orientation, _ = decode_image(data)
    assert rgb.shape == (48, 64, 3) and orientation == 1
    out = DecodeStage()(_batch(image_bytes=[data]))
    assert out["error"][0] == "" and out["image"][0].shape == (48, 64, 3)


def test_a_focal_length_that_is_no_number_is_said_to_be_there():
    """FocalLength 5/0 was dropped from the row's EXIF (NaN has no JSON), and the exif intrinsics said
    "FocalLength absent" (QA); it reaches them as "nan": "FocalLength is not a finite number"."""
    from PIL.TiffImagePlugin import IFDRational

    exif = Image.Exif()
    exif.get_ifd(0x8769)[0x920A] = IFDRational(5, 0)  # FocalLength, in the Exif IFD
    data = _jpeg(Image.fromarray(np.zeros((48, 64, 3), np.uint8)), exif=exif.tobytes())
    out = DecodeStage()(_batch(image_bytes=[data]))
    assert out["error"][0] == "" and json.loads(out["exif"][0]) == {"FocalLength": "nan"}
    k = build_stage("intrinsics", {"backend": "exif", "options": {"fallback_fov_deg": 60}})(out)
    assert "FocalLength is not a finite number ('nan')" in k["K_method"][0], k["K_method"]


@pytest.mark.parametrize("orientation", range(1, 9))
def test_annotations_of_the_stored_pixels_turn_with_an_exif_rotated_image(orientation):
    """A COCO `images` entry gives the stored size (64x48); EXIF turns the photo upright. For the
    quarter turns (5-8, width and height swap) the annotations were made on the stored pixels and
    now turn with it: box, polygon and RLE land on the bright patch in the upright image (they
    were applied unturned, or the RLE refused). Orientations 1-4 keep the size and the frame."""
    from pycocotools import mask as mask_utils

    from operators.geometry.annotations import decode_instances

    raw = np.full((48, 64, 3), 20, np.uint8)
    raw[6:18, 40:58] = 235  # rows 6-17, cols 40-57 of the stored image
    img = Image.fromarray(raw)
    exif = img.getexif()
    exif[0x0112] = orientation
    data = _jpeg(img, exif=exif.tobytes(), quality=98)
    patch = np.zeros((48, 64), bool)
    patch[6:18, 40:58] = True
    poly = [40, 6, 58, 6, 58, 18, 40, 18]  # COCO continuous coordinates of the patch
    rle = mask_utils.encode(np.asfortranarray(patch.astype(np.uint8)))
    anns = [
        {"id": 1, "category_id": 1, "bbox": [40, 6, 18, 12], "segmentation": [poly]},
        {"id": 2, "category_id": 1, "bbox": [40, 6, 18, 12],
         "segmentation": {"size": [48, 64], "counts": rle["counts"].decode()}},
        {"id": 3, "category_id": 1, "bbox": [40, 6, 18, 12]},
    ]  # fmt: skip
    meta = json.dumps({"width": 64, "height": 48, "file_name": "a.jpg", "coco_wh": [64, 48]})
    out = DecodeStage()(_batch(image_bytes=[data], annotations=[json.dumps(anns)], meta=[meta]))
    assert out["error"][0] == ""
    if orientation in (2, 3, 4):  # the same size either way: taken as made on the upright image
        assert json.loads(out["annotations"][0]) == anns
        return
    up = out["image"][0]
    bright = up[..., 0] > 128
    assert bright.sum() == 12 * 18
    H, W = bright.shape
    dec = decode_instances(json.loads(out["annotations"][0]), H, W)
    assert dec.skipped == []
    for inst in dec.instances[:2]:
        np.testing.assert_array_equal(inst.mask, bright)
    rows, cols = np.nonzero(bright)
    x0, y0 = cols.min(), rows.min()
    for inst in dec.instances:
        np.testing.assert_allclose(inst.bbox_xywh, [x0, y0, cols.max() + 1 - x0, rows.max() + 1 - y0])


def test_annotations_for_another_image_size_are_scaled_or_refused():
    """A COCO entry's size against the decoded file's: the same aspect ratio is a resized copy of
    the dataset (scaled); another one fails the image, naming both sizes (they were applied as they
    were, landing in the wrong place)."""
    from operators.geometry.annotations import decode_instances

    data = _jpeg(Image.fromarray(np.zeros((48, 64, 3), np.uint8)), quality=90)
    anns = json.dumps(
        [{"id": 1, "category_id": 1, "bbox": [0, 0, 64, 48], "segmentation": [[0, 0, 128, 0, 128, 96, 0, 96]]}]
    )
    metas = [
        {"coco_wh": [128, 96]},
        {"coco_wh": [100, 96]},
        {"coco_wh": [64.0, 48.0]},
        {},
        {"width": 100, "height": 96},
    ]
    b = _batch(image_bytes=[data] * 5, annotations=[anns] * 5, meta=[json.dumps(m) for m in metas])
    out = DecodeStage()(b)
    assert out["error"][0] == "" and out["error"][2] == "" and out["error"][3] == ""
    # a manifest's own width/height columns are not the COCO entry's size: not checked
    assert out["error"][4] == "" and out["annotations"][4] == anns
    (inst,) = decode_instances(json.loads(out["annotations"][0]), 48, 64).instances
    np.testing.assert_allclose(inst.bbox_xywh, [0, 0, 32, 24])
    assert inst.mask.all()
    assert out["error"][1] == (
        "decode: the source gives this image as 100x96, but the file decodes to 64x48: its annotations would land in "
        "the wrong place"
    )


BIG = 10**400  # JSON has integers of any length; float() of this one overflows


def _hostile_annotations(h: int, w: int) -> list:
    """One good annotation, then one each of the values that made decode's moves raise (QA)."""
    return [
        {"id": 1, "category_id": 1, "bbox": [0, 0, w / 2, h / 2], "segmentation": [[0, 0, w / 2, 0, w / 2, h / 2]]},
        {"id": 2, "category_id": 1, "bbox": [0, 0, w / 2, h / 2], "area": BIG},  # kept: the lift never reads it
        {"id": 3, "category_id": 1, "bbox": [0, 0, 10, 10], "segmentation": {"size": 5, "counts": [0, h * w]}},
        {"id": 4, "category_id": 1, "bbox": [BIG, 0, 10, 10]},
        {"id": 5, "category_id": 1, "bbox": [0, 0, 10, 10], "segmentation": [[BIG, 0, 10, 0, 10, 10]]},
        {"id": 6, "category_id": 1, "bbox": [0, 0, 10, 10], "segmentation": {"size": [h, w], "counts": [BIG, 0]}},
        {"id": 7, "category_id": 1, "bbox": [1e308, 1e308, 1e308, 1e308]},
    ]


def _assert_hostile_skipped(skipped: list[dict]) -> None:
    reasons = {s["annotation"]: s["reason"] for s in skipped}
    assert sorted(reasons) == [2, 3, 4, 5, 6], reasons
    assert "no valid size" in reasons[2] and "counts must be integers" in reasons[5], reasons
    assert not any(r.startswith("could not decode") for r in reasons.values()), reasons


def test_bad_annotations_of_a_downscaled_image_are_skipped_and_the_image_lifts():
    """QA: an `area` of 10**400, or an RLE `size` of 5, on an image that decode downscales raised
    OverflowError / TypeError after the per-row error handling: the Ray task died, on every rerun.
    The rescale runs in the row's guard now, and each bad annotation is skipped with its reason in
    the scene's skipped_annotations; the image and the batch's other image lift."""
    from operators.geometry import camera

    anns = _hostile_annotations(400, 600)
    b = _batch(image_bytes=[_png(np.zeros((400, 600, 3), np.uint8))] * 2, annotations=[json.dumps(anns)] * 2)
    out = DecodeStage(resize_above_pixels=60_000)(b)
    assert list(out["error"]) == ["", ""]
    h, w = out["image"][0].shape[:2]
    assert (w, h) == (300, 200)
    out.update(
        K=object_column([camera.K_from_fov(60, w, h)] * 2),
        depth_metric=object_column([np.full((h, w), 2.0, np.float32)] * 2),
        valid_metric=object_column([np.ones((h, w), bool)] * 2),
        g_cam=object_column([np.array([0.0, 1.0, 0.0])] * 2),
        gravity_method=object_column(["input"] * 2),
    )
    for _, scene, err in LiftStage().scenes(out):
        assert err == ""
        assert [o["annotation_id"] for o in scene["objects"]] == [1, 2]
        np.testing.assert_allclose(scene["objects"][0]["bbox_xywh"], [0, 0, 150, 100])
        _assert_hostile_skipped(scene["camera"]["skipped_annotations"])


def test_bad_annotations_moved_to_the_image_frame_are_skipped_and_impossible_sizes_ignored():
    """The same values moved because a COCO entry gives another size (640x480 for a 64x48 file:
    scaled) or the stored size of an EXIF-turned photo failed the image as 'decode: unexpected
    OverflowError' / 'TypeError' (QA); each is now one skipped annotation. An entry of infinite
    width or height is no size (as NaN or -1 already were): ignored, as before a size was kept.
    One of 400 digits is a size, of another aspect: the expected refusal, not an unexpected error."""
    from operators.geometry.annotations import decode_instances

    small = _jpeg(Image.fromarray(np.zeros((48, 64, 3), np.uint8)), quality=90)
    turned = Image.fromarray(np.zeros((48, 64, 3), np.uint8))
    exif = turned.getexif()
    exif[0x0112] = 6
    turned = _jpeg(turned, exif=exif.tobytes(), quality=90)  # stored 64x48, upright 48x64
    inf = float("inf")
    rows = [
        (small, [640, 480], _hostile_annotations(480, 640)),
        (turned, [64, 48], _hostile_annotations(48, 64)),
        (small, [64, inf], _hostile_annotations(48, 64)),
        (small, [inf, inf], _hostile_annotations(48, 64)),
        (small, [BIG, 48], _hostile_annotations(48, 64)),
    ]
    b = _batch(
        image_bytes=[r[0] for r in rows],
        annotations=[json.dumps(r[2]) for r in rows],
        meta=[json.dumps({"coco_wh": r[1]}) for r in rows],
    )
    out = DecodeStage()(b)
    assert list(out["error"][:4]) == [""] * 4
    assert out["error"][4].startswith(f"decode: the source gives this image as {BIG}x48, but the file decodes")
    assert not is_unexpected(out["error"][4])
    assert out["annotations"][2] == b["annotations"][2] and out["annotations"][3] == b["annotations"][3]
    for i in range(4):
        h, w = out["image"][i].shape[:2]
        dec = decode_instances(json.loads(out["annotations"][i]), h, w)
        assert [inst.ann_id for inst in dec.instances] == [1, 2], dec.skipped
        _assert_hostile_skipped([{"annotation": k, "reason": r} for k, r in dec.skipped])


@pytest.mark.parametrize("extra", [{}, {"FocalLengthIn35mmFilm": 35}])
@pytest.mark.parametrize("resize", [None, 400_000])
def test_exif_intrinsics_of_a_rotated_photo_are_those_of_the_upright_image(shared_data, extra, resize):
    # A Canon JPEG stored 2048×1536 with Orientation 6: the stage sees it upright (1536×2048) and
    # maybe downscaled, while its EXIF describes the stored file.
    from operators.backends.exif import exif_intrinsics
    from operators.geometry import camera
    from operators.geometry.exif import intrinsics_from_exif

    data = (shared_data / "exif_samples_ianare" / "hdr" / "canon_hdr_NO.jpg").read_bytes()
    ref = exif_intrinsics(data)
    assert (ref.image_wh, ref.orientation, ref.oriented_wh) == ((2048, 1536), 6, (1536, 2048))
    out = DecodeStage(resize_above_pixels=resize)(_batch(image_bytes=[data]))
    tags = {**json.loads(out["exif"][0]), **extra}
    out["exif"][0] = json.dumps(tags)
    h, w = out["image"][0].shape[:2]
    assert (w, h) == (1536, 2048) if resize is None else (w < h < 2048)
    got = build_stage("intrinsics", {"backend": "exif"})(out)
    assert got["error"][0] == ""
    want = intrinsics_from_exif(tags, ref.image_wh).K_oriented  # K of the upright full-size image
    np.testing.assert_allclose(got["K"][0], camera.K_resize(want, ref.oriented_wh, (w, h)), rtol=1e-12)
    # The principal point is the upright image's centre (no EXIF route sets another).
    assert got["K"][0][0, 2] == pytest.approx((w - 1) / 2) and got["K"][0][1, 2] == pytest.approx((h - 1) / 2)


def test_intrinsics_backends():
    img = np.zeros((48, 64, 3), np.uint8)
    b = _batch(image=[img, img], meta=[json.dumps({"K": [100, 100, 31.5, 23.5]}), json.dumps({})])
    out = build_stage("intrinsics", {"backend": "input", "column": "K"})(dict(b))
    assert out["K"][0][0, 0] == 100 and "no 'K' value" in out["error"][1]
    out = build_stage("intrinsics", {"backend": "default_fov", "options": {"fov_deg": 90}})(_batch(image=[img]))
    assert out["K"][0][0, 0] == pytest.approx(32.0) and out["K"][0][0, 2] == pytest.approx(31.5)
    assert out["K_method"][0] == "default_fov:90deg:x"
    portrait = np.zeros((64, 48, 3), np.uint8)  # axis long: one focal for both orientations
    out = build_stage("intrinsics", {"backend": "default_fov", "options": {"fov_deg": 90, "axis": "long"}})(
        _batch(image=[img, portrait])
    )
    assert out["K"][0][0, 0] == out["K"][1][0, 0] == pytest.approx(32.0) and out["K_method"][1].endswith(":long")
    st = build_stage("intrinsics", {"backend": "exif"})
    out = st(_batch(image=[img], exif=["{}"]))
    # the reason once (QA: "no usable EXIF intrinsics: no usable EXIF intrinsics (...)") and the fix
    fix = "; set stages.intrinsics.options.fallback_fov_deg to use a field of view instead"
    assert out["error"][0] == f"intrinsics: no EXIF tags{fix}"
    told = st(_batch(image=[img], exif=[json.dumps({"Make": "x", "Orientation": 1})]))["error"][0]
    assert told.startswith("intrinsics: no usable EXIF intrinsics (") and told.count("usable") == 1
    assert told.endswith(fix)
    st = build_stage("intrinsics", {"backend": "exif", "options": {"fallback_fov_deg": 60}})
    out = st(_batch(image=[img], exif=["{}"]))
    assert out["error"][0] == "" and out["K_method"][0] == "default_fov:60deg (no EXIF tags)"
    tagged = st(_batch(image=[img], exif=[json.dumps({"Make": "x", "Orientation": 1})]))["K_method"][0]
    assert tagged.startswith("default_fov:60deg (no usable EXIF intrinsics (")  # QA: it said "no EXIF: no usable"
    exif = {"FocalLengthIn35mmFilm": 28, "Orientation": 1}
    out = st(_batch(image=[img], exif=[json.dumps(exif)]))
    assert out["K_method"][0].startswith("exif:")
    assert out["K"][0][0, 0] == pytest.approx(28 * np.hypot(64, 48) / np.hypot(36, 24), rel=1e-6)


def test_input_values_in_text_cells_of_any_column_are_json(tmp_path):
    """A CSV manifest's own K / g_cam columns (e.g. a degraded K for an ablation) arrive as text."""
    from pipeline.config import ManifestSource
    from pipeline.sources import manifest_rows

    (tmp_path / "m.csv").write_text('image,K_x1.1,g_up\na.png,"[110, 110, 31.5, 23.5]","[0, 1, 0]"\nb.png,"[110,,1]"\n')
    rows = manifest_rows(ManifestSource(path=str(tmp_path / "m.csv"))).table
    img = np.zeros((48, 64, 3), np.uint8)
    b = _batch(image=[img, img], meta=rows["meta"].to_pylist())
    out = build_stage("intrinsics", {"backend": "input", "column": "K_x1.1"})(dict(b))
    assert out["error"][0] == "" and out["K"][0][0, 0] == 110 and out["K"][0][1, 2] == 23.5
    assert "column 'K_x1.1' is not valid JSON" in out["error"][1] and "'[110,,1]'" in out["error"][1]
    out = build_stage("gravity", {"backend": "input", "column": "g_up"})(
        _batch(image=[img], meta=rows["meta"].to_pylist()[:1])
    )
    assert out["error"][0] == "" and list(out["g_cam"][0]) == [0, 1, 0]


def test_depth_input_backend_reads_npy_and_scaled_png_and_checks_size():
    img = np.zeros((4, 5, 3), np.uint8)
    d = np.arange(20, dtype=np.float32).reshape(4, 5) / 10
    buf = io.BytesIO()
    np.save(buf, d)
    png = cv2.imencode(".png", (d * 5000).astype(np.uint16))[1].tobytes()
    small = cv2.imencode(".png", np.ones((2, 2), np.uint16))[1].tobytes()
    meta = [json.dumps({}), json.dumps({"depth_scale": 5000}), json.dumps({"depth_scale": 1000}), json.dumps({})]
    b = _batch(image=[img] * 4, meta=meta, depth_bytes=[buf.getvalue(), png, small, png])
    out = build_stage("metric_depth", {"backend": "input", "column": "depth"})(b)
    np.testing.assert_allclose(out["depth_metric"][0], d)
    np.testing.assert_allclose(out["depth_metric"][1], d, atol=1e-4)
    assert not out["valid_metric"][1][0, 0] and out["valid_metric"][1][0, 1]  # 0 = invalid
    assert "2x2 but the image is 5x4" in out["error"][2]
    assert "needs depth_scale" in out["error"][3]
    # a map of the file as stored, whose EXIF orientation turned the image a quarter: the message says so (QA)
    stored = cv2.imencode(".png", np.ones((5, 4), np.uint16))[1].tobytes()
    exif = [json.dumps({"Orientation": o}) for o in (6, 3)]
    b = _batch(image=[img] * 2, meta=[json.dumps({"depth_scale": 1000})] * 2, depth_bytes=[stored] * 2, exif=exif)
    out = build_stage("metric_depth", {"backend": "input", "column": "depth"})(b)
    assert out["error"][0] == (
        "metric_depth: depth is 4x5 but the image is 5x4 (the image is turned upright by its EXIF orientation 6: "
        "give depth, K and g_cam for the upright image, or strip the tag)"
    )
    assert out["error"][1] == "metric_depth: depth is 4x5 but the image is 5x4"  # a half turn keeps the size
    # the image downscaled after its decode (decode.resize_above_pixels): judged by the decoded size
    small = np.zeros((2, 3, 3), np.uint8)
    b = _batch(image=[small], meta=[json.dumps({"depth_scale": 1000})], depth_bytes=[stored], exif=exif[:1])
    b["decoded_wh"] = object_column([np.array([5, 4])])
    out = build_stage("metric_depth", {"backend": "input", "column": "depth"})(b)
    assert out["error"][0].startswith("metric_depth: depth is 4x5 but the image is 3x2 (the image is turned upright")


def test_the_relative_and_metric_stages_decode_a_row_s_depth_file_once(monkeypatch):
    """Both stages read the same depth PNG (an RGB-D source, the demo's fake backends): the second
    takes the first's decoded map (models._DecodedDepths), with the same outputs as decoding again,
    and a new batch decodes afresh."""
    from operators.stages import models

    rng = np.random.default_rng(0)
    img = np.zeros((6, 8, 3), np.uint8)
    pngs = [_png((rng.uniform(0.5, 4.0, (6, 8)) * 1000).astype(np.uint16)) for _ in range(3)]
    meta = [json.dumps({"depth_scale": 1000})] * 3
    stages = [
        build_stage("relative_depth", {"backend": "fake", "column": "depth", "options": {"scale": 3.0}}),
        build_stage("metric_depth", {"backend": "input", "column": "depth"}),
    ]
    calls = []
    real = models.decode_depth
    monkeypatch.setattr(models, "decode_depth", lambda *a, **k: calls.append(1) or real(*a, **k))

    def run():
        b = _batch(image=[img] * 3, meta=meta, depth_bytes=list(pngs), image_id=["a", "b", "c"])
        for stage in stages:
            b = stage(b)
        assert list(b["error"]) == ["", "", ""]
        return b

    shared = run()
    assert len(calls) == 3  # once a row, not once a row and stage
    run()
    assert len(calls) == 6  # a new batch: decoded again
    monkeypatch.setattr(models._DecodedDepths, "MAX_BYTES", 0)  # nothing kept: every stage decodes
    alone = run()
    assert len(calls) == 12
    for col in ("depth_rel", "valid_rel", "depth_metric", "valid_metric"):
        for a, b in zip(shared[col], alone[col], strict=True):
            np.testing.assert_array_equal(a, b)
            assert a.flags.writeable  # the stages' outputs are their own copies, never the memo's maps


def test_depth_input_reasons_name_what_the_row_holds():
    """QA: a depth column holding a list read "'depth' is missing"; depth_scale 0 (which reads as none)
    gave "integer map needs depth_scale" as if none were given; a grey + alpha PNG was "4 channels"."""
    img = np.zeros((4, 5, 3), np.uint8)
    png16 = cv2.imencode(".png", np.ones((4, 5), np.uint16))[1].tobytes()
    la = io.BytesIO()
    Image.new("LA", (5, 4)).save(la, "PNG")
    meta = [{"depth": [1.0, 2.0]}, {"depth_scale": 0}, {"depth_scale": 1000}]
    b = _batch(image=[img] * 3, meta=[json.dumps(m) for m in meta], depth_bytes=[b"", png16, la.getvalue()])
    out = build_stage("metric_depth", {"backend": "input", "column": "depth"})(b)
    assert out["error"][0] == "metric_depth: 'depth' is list [1.0, 2.0], not the path or URL of a file"
    assert out["error"][1].endswith(
        "integer map needs depth_scale (raw / scale = metres) (its depth_scale is 0, which reads as none)"
    )
    assert out["error"][2] == "metric_depth: depth: expected a single-channel map, got a grey + alpha PNG"


def test_depth_input_refuses_bad_scales_and_non_numeric_npy_per_image():
    """A CSV cell "1,000" as depth_scale, or a .npy of strings or records, fails its own image with
    a reason (it raised out of the stage and stopped the run); "1000" as text is a number."""
    img = np.zeros((4, 5, 3), np.uint8)
    png = cv2.imencode(".png", np.full((4, 5), 3000, np.uint16))[1].tobytes()

    def npy(a):
        buf = io.BytesIO()
        np.save(buf, a)
        return buf.getvalue()

    cells = [{"depth_scale": "1000"}, {"depth_scale": "1,000"}, {"depth_scale": -5}, {"depth_scale": True}, {}, {}]
    data = [png, png, png, png, npy(np.full((4, 5), "x")), npy(np.zeros((4, 5), [("a", "f4"), ("b", "f4")]))]
    b = _batch(image=[img] * 6, meta=[json.dumps(c) for c in cells], depth_bytes=data)
    out = build_stage("metric_depth", {"backend": "input", "column": "depth"})(b)
    assert out["error"][0] == "" and np.allclose(out["depth_metric"][0], 3.0)
    for i, bad in ((1, "'1,000'"), (2, "-5"), (3, "True")):
        assert (
            out["error"][i]
            == f"metric_depth: depth: depth_scale must be a positive number (raw / scale = metres), got {bad}"
        )
    assert out["error"][4] == "metric_depth: depth: the .npy holds <U1, not numbers"
    assert "the .npy holds [('a', '<f4'), ('b', '<f4')], not numbers" in out["error"][5]


def test_depth_input_reads_sensor_encodings_of_the_real_raw_files(shared_data):
    """QA: a raw SUN RGB-D PNG (bit-shifted) or NYU v2 disparity PGM in a manifest was read as raw / scale
    metres (medians of 21 and 55 m, with no word). `<column>_encoding` (`depth_encoding` for `depth`)
    decodes them as their toolboxes do: equal to the shared data's decoded copies, to the rounding of mm."""
    d = shared_data / "open3d_other_formats"
    cases = {  # raw file, its encoding, the row's scale, the decoded mm copy
        "SUN": (d / "SUN_depth.png", "sun_bitshift", 1000),
        "NYU": (d / "NYU_depth.pgm", "nyu_disparity", None),
        "TUM": (d / "TUM_depth.png", "linear", 5000),
    }
    for name, (raw, encoding, scale) in cases.items():
        truth = cv2.imread(str(d / "derived" / f"{name}_depth_mm.png"), cv2.IMREAD_UNCHANGED) / 1000.0
        img = np.zeros((*truth.shape, 3), np.uint8)
        meta = {"depth_encoding": encoding, **({"depth_scale": scale} if scale else {})}
        b = _batch(image=[img], meta=[json.dumps(meta)], depth_bytes=[raw.read_bytes()])
        out = build_stage("metric_depth", {"backend": "input", "column": "depth"})(b)
        assert out["error"][0] == "", (name, out["error"][0])
        got = out["depth_metric"][0]
        np.testing.assert_array_equal(got > 0, truth > 0, err_msg=name)
        assert np.abs(got - truth).max() <= 0.0005 + 1e-6, name
        assert 0.5 < np.median(got[got > 0]) < 6, name  # indoor metres, not 21 or 55
    # Another column's file: its own `<column>_encoding` (the row's depth_encoding is the depth file's).
    sun = cases["SUN"][0].read_bytes()
    truth = cv2.imread(str(d / "derived" / "SUN_depth_mm.png"), cv2.IMREAD_UNCHANGED) / 1000.0
    img = np.zeros((*truth.shape, 3), np.uint8)
    metas = [
        {"raw_encoding": "sun_bitshift", "raw_scale": 1000},
        {"depth_encoding": "sun_bitshift", "raw_scale": 1000},
    ]
    b = _batch(image=[img] * 2, meta=[json.dumps(m) for m in metas], raw_bytes=[sun, sun])
    out = build_stage("metric_depth", {"backend": "input", "column": "raw"})(b)
    assert out["error"][0] == "" and np.abs(out["depth_metric"][0] - truth).max() <= 0.0005 + 1e-6
    assert np.median(out["depth_metric"][1][truth > 0]) > 15  # read linearly: depth_encoding is not its


def test_depth_encodings_refuse_what_they_cannot_read_per_image():
    img = np.zeros((4, 5, 3), np.uint8)
    png16 = cv2.imencode(".png", np.full((4, 5), 3000, np.uint16))[1].tobytes()
    png8 = cv2.imencode(".png", np.full((4, 5), 30, np.uint8))[1].tobytes()
    buf = io.BytesIO()
    np.save(buf, np.ones((4, 5), np.float32))
    cells = [
        {"depth_encoding": "kinect"},
        {"depth_encoding": "sun_bitshift", "depth_scale": 1000},
        {"depth_encoding": "sun_bitshift"},
        {"depth_encoding": "nyu_disparity"},
        {"depth_encoding": "linear", "depth_scale": 1000},
    ]
    cube = io.BytesIO()
    np.save(cube, np.ones((4, 5, 2), np.uint16))
    cells.append({"depth_encoding": "sun_bitshift", "depth_scale": 1000})
    data = [png16, png8, png16, buf.getvalue(), png16, cube.getvalue()]
    b = _batch(image=[img] * 6, meta=[json.dumps(c) for c in cells], depth_bytes=data)
    out = build_stage("metric_depth", {"backend": "input", "column": "depth"})(b)
    assert out["error"][0] == (
        "metric_depth: depth: unknown depth encoding 'kinect'; one of linear, sun_bitshift, nyu_disparity"
    )
    assert (
        out["error"][1] == "metric_depth: depth: depth encoding sun_bitshift is for 16-bit maps, the file holds uint8"
    )
    assert out["error"][2] == (
        "metric_depth: depth: integer map needs depth_scale (raw / scale = metres; SUN RGB-D's are millimetres: 1000)"
    )
    assert (
        out["error"][3]
        == "metric_depth: depth: depth encoding nyu_disparity is for integer maps, the file holds float32"
    )
    assert out["error"][4] == "" and np.allclose(out["depth_metric"][4], 3.0)
    assert out["error"][5] == "metric_depth: depth: expected an (H, W) map, got shape (4, 5, 2)"


def test_integer_npy_needs_a_scale_as_an_integer_png_does():
    """QA: an int32 millimetre .npy without depth_scale was read as metres (3000 m: the frame failed
    far from the reason, and centimetres within far_m would have been lifted 100x too deep) where the
    same values as a PNG were refused. A SUN RGB-D map without a scale is told its unit; an NYU
    disparity with a scale of its own is refused (the toolbox's constants give metres; it was ignored)."""
    img = np.zeros((4, 5, 3), np.uint8)

    def npy(a):
        buf = io.BytesIO()
        np.save(buf, a)
        return buf.getvalue()

    png16 = cv2.imencode(".png", np.full((4, 5), 3000, np.uint16))[1].tobytes()
    cells = [{}, {"depth_scale": 1000}, {}, {"depth_encoding": "sun_bitshift"}, {"depth_encoding": "nyu_disparity"}]
    cells.append({"depth_encoding": "nyu_disparity", "depth_scale": 1000})
    i32 = npy(np.full((4, 5), 3000, np.int32))
    nyu = npy(np.full((4, 5), 1000, np.uint16))
    data = [i32, i32, npy(np.full((4, 5), 3.0, np.float32)), png16, nyu, nyu]
    b = _batch(image=[img] * 6, meta=[json.dumps(c) for c in cells], depth_bytes=data)
    out = build_stage("metric_depth", {"backend": "input", "column": "depth"})(b)
    assert out["error"][0] == "metric_depth: depth: integer map needs depth_scale (raw / scale = metres)"
    assert out["error"][1] == "" and np.allclose(out["depth_metric"][1], 3.0)
    assert out["error"][2] == "" and np.allclose(out["depth_metric"][2], 3.0)  # a float map is metres
    assert out["error"][3] == (
        "metric_depth: depth: integer map needs depth_scale (raw / scale = metres; SUN RGB-D's are millimetres: 1000)"
    )
    assert out["error"][4] == "" and np.allclose(out["depth_metric"][4], 351.3 / 92.5)
    assert out["error"][5] == (
        "metric_depth: depth: depth encoding nyu_disparity takes no depth_scale (its disparity gives metres), got 1000"
    )
    # Another column's file with the row's depth_scale (the `depth` file's) is not refused for it.
    meta = {"depth_scale": 1000, "raw_encoding": "nyu_disparity", "raw": "r.npy"}
    b = _batch(image=[img], meta=[json.dumps(meta)], depth_bytes=[png16], raw_bytes=[nyu])
    out = build_stage("metric_depth", {"backend": "input", "column": "raw"})(b)
    assert out["error"][0] == "" and np.allclose(out["depth_metric"][0], 351.3 / 92.5)


def _png_claiming(width: int, height: int) -> bytes:
    """A small 16-bit PNG whose header (IHDR, its CRC redone) says width x height."""
    import struct

    png = bytearray(cv2.imencode(".png", np.ones((4, 5), np.uint16))[1].tobytes())
    assert png[12:16] == b"IHDR"
    png[16:24] = struct.pack(">II", width, height)
    png[29:33] = struct.pack(">I", zlib.crc32(bytes(png[12:29])))
    return bytes(png)


def test_depth_maps_larger_than_their_image_are_refused_from_the_header():
    """A depth PNG whose header says 20000×20000 (a decompression bomb: 0.8 MB that took 2.3 GB to
    decode, then failed for its size) is refused before decoding, as a .npy larger than its image or
    shorter than its header says (numpy allocates the whole array before reading)."""
    from operators.backends.input import decode_depth

    img = np.zeros((4, 5, 3), np.uint8)

    def npy(a):
        buf = io.BytesIO()
        np.save(buf, a)
        return buf.getvalue()

    huge_npy = npy(np.zeros((1, 1), np.float32)).replace(b"(1, 1)", b"(99999, 99999)")
    data = [_png_claiming(20000, 20000), npy(np.zeros((40, 50), np.float32)), huge_npy, _png_claiming(5, 4)]
    b = _batch(image=[img] * 4, meta=[json.dumps({"depth_scale": 1000})] * 4, depth_bytes=data)
    out = build_stage("metric_depth", {"backend": "input", "column": "depth"})(b)
    assert out["error"][0] == "metric_depth: depth is 20000x20000 by its header but the image is 5x4; not decoded"
    assert out["error"][1] == "metric_depth: depth is 50x40 by its header but the image is 5x4; not decoded"
    assert out["error"][2].startswith("metric_depth: depth: truncated .npy (its header says (99999, 99999) float32")
    assert out["error"][3] == "" and np.allclose(out["depth_metric"][3], 0.001)  # a true header passes
    b = _batch(image=[img], meta=[json.dumps({})], depth_bytes=[npy(np.zeros((4, 5, 3), np.float32))])
    out = build_stage("metric_depth", {"backend": "input", "column": "depth"})(b)
    assert out["error"][0] == "metric_depth: depth: expected an (H, W) map, got shape (4, 5, 3)"  # not "is 5x4..."
    with pytest.raises(RowError, match=r"depth is 20000x20000 by its header, over 100000000 pixels"):
        decode_depth(_png_claiming(20000, 20000), 1000.0)  # no image to match: decode.max_pixels' default


def test_huge_gravity_vectors_and_boolean_depth_maps():
    """g_cam [1e200, 1e200, 1e200] overflowed its norm and came out a zero vector (refused later as
    "got [0.0, 0.0, 0.0]"); a boolean .npy depth read as 1 m everywhere."""
    from operators.backends.input import decode_depth, vector3

    np.testing.assert_allclose(vector3([1e200, 1e200, 1e200], "g_cam"), np.full(3, 3**-0.5))
    buf = io.BytesIO()
    np.save(buf, np.ones((4, 5), bool))
    with pytest.raises(RowError, match="the .npy holds bool, not numbers"):
        decode_depth(buf.getvalue(), None)


def test_fake_gravity_noise_rotates_by_exactly_the_angle():
    g = [0.0, 0.9, 0.3]
    b = _batch(image=[np.zeros((2, 2, 3), np.uint8)], meta=[json.dumps({"g_cam": g})])
    out = build_stage("gravity", {"backend": "fake", "column": "g_cam", "options": {"noise_deg": 2.5}})(b)
    gv = out["g_cam"][0]
    ang = np.degrees(np.arccos(np.dot(gv, g / np.linalg.norm(g))))
    assert ang == pytest.approx(2.5, abs=1e-9) and np.linalg.norm(gv) == pytest.approx(1)


def test_a_given_gravity_pointing_up_the_image_is_refused_per_image():
    """QA: g_cam given as an up vector (some datasets store up; GeoCalib's vector is −g_cam) lifted the
    scene upside down without a word (no floor below the camera: origin at a percentile). A gravity whose
    image-y is below −0.5 (a camera rolled past 120°) fails its image, naming the sign; a camera rolled
    90° (y 0) or tilted steeply is still taken."""
    rows = [[0.0, -0.95, 0.3], [0.0, 0.95, 0.3], [1.0, 0.0, 0.0], [0.0, 0.2, -0.98], [0.0, -0.4, 0.9]]
    b = _batch(image=[np.zeros((2, 2, 3), np.uint8)] * 5, meta=[json.dumps({"g_cam": g}) for g in rows])
    out = build_stage("gravity", {"backend": "input", "column": "g_cam"})(b)
    assert out["error"][0] == (
        "gravity: g_cam [0.0, -0.954, 0.301] points up the image (its y is -0.95): lift3d's g_cam is gravity, "
        "pointing down (OpenCV camera: y down); an up vector? give its negative"
    )
    assert list(out["error"][1:]) == [""] * 4
    const = build_stage("gravity", {"backend": "input", "options": {"value": [0, -1, 0]}})(b)
    assert all("points up the image" in e for e in const["error"])


def test_provided_backend_requires_an_earlier_stage():
    st = build_stage("metric_depth", {"backend": "provided"})
    with pytest.raises(KeyError, match="no earlier stage filled"):
        st(_batch(image=[np.zeros((2, 2, 3), np.uint8)]))


def _chair_scene():
    """A 160×120 synthetic scene with one chair-sized box, for the box_masks tests."""
    from operators.geometry.synthetic import SceneObject, make_scene

    return make_scene(
        seed=1,
        width=160,
        height=120,
        objects=(SceneObject("chair", "box", (0.0, 3.0), 0.2, (0.6, 0.6, 0.9), (150, 90, 40)),),
        pitch_deg=15,
        roll_deg=0,
    )


def _lift_input(s, annotations: str) -> dict:
    """The lift stage's row of scene s with its exact depth, K and gravity and these annotations (JSON)."""
    return _batch(
        image=[s.rgb],
        K=[s.K],
        depth_metric=[s.depth_m],
        valid_metric=[s.valid],
        g_cam=[s.g_cam],
        gravity_method=["input"],
        annotations=[annotations],
    )


def test_box_masks_stage_fills_boxes_only_annotations_then_lift_uses_them(tmp_path):
    from tests.tiny_models import build_sam

    path = build_sam(tmp_path / "sam")
    s = _chair_scene()
    anns = s.coco_annotations(boxes_only=True)
    anns.append({"id": 9, "bbox": [1, 1, 5, 5], "category_id": 62, "iscrowd": 1, "segmentation": []})
    b = _batch(image=[s.rgb], annotations=[json.dumps(anns)])
    out = build_stage("box_masks", {"backend": "hf", "model": str(path)})(b)
    got = json.loads(out["annotations"][0])
    assert got[0].get("mask_source", "").startswith("hf:") or got[0]["segmentation"] == []
    assert got[1]["segmentation"] == [] and "mask_source" not in got[1]  # crowd boxes stay as they are
    if got[0]["segmentation"]:  # a random-weight SAM may return an empty mask; then the box rule applies
        [(_, scene, err)] = list(LiftStage(categories=s.categories).scenes(_lift_input(s, out["annotations"][0])))
        assert err == "" and scene["objects"][0]["box_method"] == "mask_points"


@pytest.mark.parametrize("threshold, method", [(1e9, "frustum"), (-1e9, "mask_points")])
def test_an_empty_segmenter_mask_is_named_on_its_frustum_box(threshold, method, tmp_path):
    """A threshold above every logit: the mask is empty and the frustum rule boxes the object; its entry
    said nothing of the segmenter (reason None, QA). Now the reason says so; a mask it made is named by
    `mask_source` in objects.json."""
    from tests.tiny_models import build_sam

    path = build_sam(tmp_path / "sam")
    s = _chair_scene()
    st = build_stage("box_masks", {"backend": "hf", "model": str(path), "options": {"mask_threshold": threshold}})
    out = st(_batch(image=[s.rgb], annotations=[json.dumps(s.coco_annotations(boxes_only=True))]))
    [(_, scene, err)] = list(LiftStage(categories=s.categories).scenes(_lift_input(s, out["annotations"][0])))
    [obj] = scene["objects"]
    assert err == "" and obj["box_method"] == method
    if method == "frustum":
        assert obj["reason"].startswith(f"the box_masks stage (hf:{path}) returned an empty mask")
        assert "mask_source" not in obj and obj["aabb"] is not None
    else:  # the whole image, clipped to the box: its pixels beyond the box are counted
        ann = json.loads(out["annotations"][0])[0]
        assert obj["mask_source"] == f"hf:{path}" and obj["mask_outside_px"] == ann["mask_outside_px"] > 0
        assert obj["mask_pixels"] + obj["mask_outside_px"] == s.rgb.shape[0] * s.rgb.shape[1]


def test_a_segmenter_mask_wholly_outside_its_box_is_named_so(tmp_path):
    """A mask whose every pixel lay beyond its box (grown by the margin) is dropped whole, and the frustum
    box said the segmenter "returned an empty mask" (QA): it now says where the mask was."""
    from tests.tiny_models import build_sam

    s = _chair_scene()
    st = build_stage("box_masks", {"backend": "hf", "model": str(build_sam(tmp_path / "sam"))})
    x0 = int(s.coco_annotations(boxes_only=True)[0]["bbox"][0])
    assert x0 > 12  # columns 0…4 lie outside the box and its margin

    def left_strip(images, boxes):
        out = []
        for im, b in zip(images, boxes, strict=True):
            m = np.zeros((len(b), *im.shape[:2]), bool)
            m[:, :, :5] = True
            out.append(m)
        return out

    st.model.infer_boxes = left_strip
    out = st(_batch(image=[s.rgb], annotations=[json.dumps(s.coco_annotations(boxes_only=True))]))
    [(_, scene, err)] = list(LiftStage(categories=s.categories).scenes(_lift_input(s, out["annotations"][0])))
    [obj] = scene["objects"]
    h = s.rgb.shape[0]
    assert err == "" and obj["box_method"] == "frustum" and obj["mask_outside_px"] == 5 * h
    assert obj["reason"].startswith(f"the box_masks stage (hf:{tmp_path / 'sam'}) returned a mask whose {5 * h} pixels")
    assert "all lay outside the box (grown by its margin)" in obj["reason"]


def test_box_masks_prompts_only_boxes_the_lift_reads(tmp_path):
    """A box the lift would skip (three numbers, NaN, negative or zero size, off the image, text)
    is not prompted: it crashed the job ([x, y, w] unpacked outside any guard), failed the whole
    image (NaN, negative), or came back with a mask made up at the image border (off-image, zero
    width). Such boxes stay boxes-only, and the good box of the same image gets its mask."""
    from pycocotools import mask as mask_utils

    from tests.tiny_models import build_sam

    path = build_sam(tmp_path / "sam")
    rng = np.random.default_rng(3)
    image = rng.integers(0, 256, (96, 128, 3), dtype=np.uint8)
    bad = [[10, 10, 40], [float("nan"), 5, 20, 20], [30, 30, -10, 20], [1000, 1000, 50, 50], [20, 20, 0, 30],
           ["10", "10", "40", "30"]]  # fmt: skip
    anns = [{"id": k, "bbox": b, "category_id": 1} for k, b in enumerate(bad)]
    anns.append({"id": 99, "bbox": [20, 16, 60, 50], "category_id": 1})
    st = build_stage("box_masks", {"backend": "hf", "model": str(path), "options": {"mask_threshold": -1e9}})
    seen = []
    hook = st.model.model.prompt_encoder.register_forward_pre_hook(
        lambda m, args, kwargs: seen.append(kwargs["input_boxes"].detach().numpy().copy()), with_kwargs=True
    )
    try:
        out = st(_batch(image=[image], annotations=[json.dumps(anns)]))
    finally:
        hook.remove()
    assert out["error"][0] == ""
    # one prompt, the good box's edges (x − 0.5 … x + w − 0.5) in the 256-px input of a 128-px-wide image
    assert len(seen) == 1 and seen[0].shape[:2] == (1, 1)
    np.testing.assert_allclose(seen[0][0, 0], (np.array([19.5, 15.5, 79.5, 65.5]) + 0.5) * 2 - 0.5, atol=1e-4)
    got = json.loads(out["annotations"][0])
    assert json.dumps([a["bbox"] for a in got[:-1]]) == json.dumps(bad)  # untouched (NaN != NaN)
    assert all("mask_source" not in a and not a.get("segmentation") for a in got[:-1])
    # a threshold below every logit: the random-weight model's mask is the whole image, clipped to the
    # box's edges 19.5…79.5 × 15.5…65.5 grown by 2 px + 5 % (5 and 4.5 px): columns 15…84, rows 11…70
    assert got[-1]["mask_source"].startswith("hf:")
    want = np.zeros((96, 128), np.uint8)
    want[11:71, 15:85] = 1
    assert np.array_equal(mask_utils.decode(got[-1]["segmentation"]), want)
    assert got[-1]["mask_outside_px"] == 96 * 128 - 60 * 70


def test_unexpected_errors_stay_with_their_row():
    """An exception no stage foresaw (here numpy's, from a manifest cell) fails its image with the
    exception's type and message; the batch's other rows go on."""
    from operators.stages.base import map_rows

    def one(i):
        return {"v": float(["1", "1,000", "2"][i])}

    out = map_rows(_batch(image=[np.zeros((2, 2, 3), np.uint8)] * 3), {"v": lambda: np.nan}, one, "metric_depth")
    bad = "metric_depth: unexpected ValueError: could not convert string to float: '1,000'"
    assert list(out["error"]) == ["", bad, ""]
    assert out["v"][0] == 1.0 and out["v"][2] == 2.0
    assert [is_unexpected(e) for e in out["error"]] == [False, True, False]  # what ray.max_error_streak counts


def test_lift_failures_stay_with_their_row():
    # Broken annotation text, or any unexpected error while lifting one row, fails that row with a
    # reason; the other rows of the batch are lifted.
    from operators.geometry.synthetic import make_scene

    s = make_scene(seed=1, width=64, height=48, n_objects=1)
    good = json.dumps(s.coco_annotations())
    b = _batch(
        image=[s.rgb] * 4,
        K=[s.K, s.K, s.K, np.full((3, 3), np.nan)],
        depth_metric=[s.depth_m] * 4,
        valid_metric=[s.valid] * 4,
        g_cam=[s.g_cam] * 4,
        gravity_method=["input"] * 4,
        annotations=[good, '[{"bbox": [1, 2', good, good],
    )
    b["K"][2] = "not a matrix"  # an error lift_row does not anticipate
    out = {i: (scene, err) for i, scene, err in LiftStage(categories=s.categories).scenes(b)}
    assert out[0][1] == "" and out[0][0]["objects"]
    assert out[1][0] is None and out[1][1].startswith("lift: annotations are not valid JSON")
    assert out[2][0] is None and out[2][1].startswith("lift: unexpected ValueError")
    assert out[3][0] is None and out[3][1].startswith("lift: ")
    # The image's own faults are expected; the error no rule foresaw is not (ray.max_error_streak).
    assert [is_unexpected(out[i][1]) for i in (1, 2, 3)] == [False, True, False], out[3][1]


def test_large_images_are_downscaled_with_K_and_depth_following():
    from operators.geometry.projection import project

    rgb = np.zeros((400, 600, 3), np.uint8)
    rgb[100, 450] = 255  # a marked pixel
    K = np.array([[500.0, 0, 299.5], [0, 500.0, 199.5], [0, 0, 1]])
    depth = np.full((400, 600), 2.0, np.float32)
    buf = io.BytesIO()
    np.save(buf, depth)
    b = _batch(image_bytes=[_png(rgb)], meta=[json.dumps({"K": K.tolist()})], depth_bytes=[buf.getvalue()])
    out = DecodeStage(resize_above_pixels=60_000)(b)
    img = out["image"][0]
    assert img.shape[0] * img.shape[1] <= 60_000 and tuple(out["decoded_wh"][0]) == (600, 400)
    out = build_stage("intrinsics", {"backend": "input", "column": "K"})(out)
    out = build_stage("metric_depth", {"backend": "input", "column": "depth"})(out)
    assert out["error"][0] == "" and out["depth_metric"][0].shape == img.shape[:2]
    # the 3D point seen at the marked pixel projects, with the new K, onto the marked pixel's new place
    P = 2.0 * np.linalg.inv(K) @ np.array([450, 100, 1.0])
    uv, _ = project(P[None], out["K"][0])
    u, v = uv[:, 0], uv[:, 1]
    s = img.shape[1] / 600
    assert (u[0], v[0]) == pytest.approx(((450 + 0.5) * s - 0.5, (100 + 0.5) * s - 0.5), abs=1e-6)
    assert img[int(round(v[0])), int(round(u[0]))].max() > 0


def test_downscaled_depth_input_samples_the_pixel_under_each_new_pixel_centre():
    # A depth ramp that encodes its source column: each new pixel must take the source pixel under
    # its centre, (j + 0.5)·s − 0.5 as K_resize has it, to within half a source pixel.
    w0, h0 = 1600, 1200
    depth = np.tile(1.0 + 0.001 * np.arange(w0, dtype=np.float32), (h0, 1))
    buf = io.BytesIO()
    np.save(buf, depth)
    b = _batch(image_bytes=[_png(np.zeros((h0, w0, 3), np.uint8))], depth_bytes=[buf.getvalue()])
    out = DecodeStage(resize_above_pixels=120_000)(b)  # 400×300: s = 4
    out = build_stage("metric_depth", {"backend": "input", "column": "depth"})(out)
    d = out["depth_metric"][0]
    s = w0 / d.shape[1]
    sampled = (d[0].astype(np.float64) - 1.0) / 0.001
    centre = (np.arange(d.shape[1]) + 0.5) * s - 0.5
    assert np.abs(sampled - centre).max() <= 0.5 + 1e-3


def test_downscaled_images_take_their_annotations_along():
    # A 600×400 photo downscaled to 300×200 at decode: the object's polygon, RLE and box must land
    # on the same object in the smaller image (before, they were rasterised on the small grid
    # unscaled: the polygon fell outside it and the RLE was refused for its size).
    from pycocotools import mask as mask_utils

    from operators.geometry.annotations import decode_instances

    big = np.zeros((400, 600), bool)
    big[250:350, 400:500] = True
    rle = mask_utils.encode(np.asfortranarray(big.astype(np.uint8)))
    anns = [
        {"id": 1, "category_id": 1, "bbox": [400, 250, 100, 100], "area": 10000,
         "segmentation": [[400, 250, 500, 250, 500, 350, 400, 350]]},
        {"id": 2, "category_id": 1, "bbox": [400, 250, 100, 100], "iscrowd": 0,
         "segmentation": {"size": [400, 600], "counts": rle["counts"].decode("ascii")}},
        {"id": 3, "category_id": 1, "bbox": [400, 250, 100, 100]},  # boxes-only
    ]  # fmt: skip

    def batch():
        return _batch(image_bytes=[_png(np.zeros((400, 600, 3), np.uint8))], annotations=[json.dumps(anns)])

    out = DecodeStage(resize_above_pixels=60_000)(batch())
    h, w = out["image"][0].shape[:2]
    assert (w, h) == (300, 200)
    got = json.loads(out["annotations"][0])
    assert [a["bbox"] for a in got] == [[200.0, 125.0, 50.0, 50.0]] * 3 and got[0]["area"] == 2500.0
    dec = decode_instances(got, h, w)
    assert not dec.skipped and len(dec.instances) == 3
    want = np.zeros((h, w), bool)
    want[125:175, 200:250] = True
    for inst in dec.instances[:2]:
        np.testing.assert_array_equal(inst.mask, want)
    small = DecodeStage(resize_above_pixels=None)(batch())  # no downscale: the text is untouched
    assert small["annotations"][0] == json.dumps(anns)


def test_model_calls_are_split_by_a_pixel_budget():
    from operators.stages.models import _chunks

    imgs = [np.zeros((100, 100, 3))] * 3 + [np.zeros((1000, 1000, 3))] + [np.zeros((100, 100, 3))] * 2
    assert _chunks(list(range(6)), 4, 50_000, imgs) == [[0, 1, 2], [3], [4, 5]]
    assert _chunks(list(range(6)), 2, None, imgs) == [[0, 1], [2, 3], [4, 5]]


# ---------------------------------------------------------------- declared options
def _option_reads(tree) -> tuple[set[str], list[str]]:
    """The option names a module reads with a literal key (`opts.get("k")`, `opts["k"]`,
    `"k" in opts`, the same on `self.options`), and every other use of an options mapping or of
    `spec.get("options")` (passed to a helper, read with a computed key): those cannot be checked."""
    import ast

    for node in ast.walk(tree):
        for child in ast.iter_child_nodes(node):
            child.parent = node

    def holder(n) -> bool:
        return (isinstance(n, ast.Name) and n.id in ("opts", "options")) or (
            isinstance(n, ast.Attribute) and n.attr == "options"
        )

    def acquires(n) -> bool:  # `x = dict(spec.get("options") or {})`, `self.options = opts`
        stmt = n
        while not isinstance(stmt, ast.stmt):
            stmt = stmt.parent
        return isinstance(stmt, ast.Assign) and all(holder(t) for t in stmt.targets)

    reads, unchecked = set(), []
    for n in ast.walk(tree):
        if isinstance(n, ast.Constant) and n.value == "options" and not acquires(n):
            unchecked.append(ast.unparse(n.parent))
        if not holder(n) or isinstance(getattr(n, "ctx", None), ast.Store) or acquires(n):
            continue
        p = n.parent
        key = None
        if isinstance(p, ast.Subscript) and p.value is n and isinstance(p.slice, ast.Constant):
            key = p.slice.value
        elif isinstance(p, ast.Attribute) and p.attr == "get" and isinstance(p.parent, ast.Call):
            args = p.parent.args
            key = args[0].value if args and isinstance(args[0], ast.Constant) else None
        elif (
            isinstance(p, ast.Compare) and isinstance(p.left, ast.Constant) and isinstance(p.ops[0], ast.In | ast.NotIn)
        ):
            key = p.left.value
        if isinstance(key, str):
            reads.add(key)
        else:
            unchecked.append(ast.unparse(p))
    return reads, unchecked


def test_every_model_backend_declares_exactly_the_options_it_reads():
    """Config load rejects option keys a backend does not declare, so a read of an undeclared
    option would be a setting no config can give, and a declared one never read would be ignored."""
    import ast
    import importlib
    import inspect

    from operators.backends.base import MODEL_BACKENDS, backend_class

    for stage, table in MODEL_BACKENDS.items():
        for name, target in table.items():
            module = importlib.import_module(target.split(":")[0])
            cls = backend_class(stage, name)
            reads, unchecked = _option_reads(ast.parse(inspect.getsource(module)))
            assert not unchecked, f"{module.__name__}: options used in a way this test cannot check: {unchecked}"
            assert reads == cls.OPTIONS, (module.__name__, sorted(reads ^ cls.OPTIONS))
            undocumented = [o for o in cls.OPTIONS if o not in module.__doc__]
            assert not undocumented, f"{module.__name__}: document options {undocumented} in its docstring"


def test_weightless_backends_read_options_only_through_the_declared_names(monkeypatch):
    import ast
    import inspect

    from operators.stages import models

    # In models.py only _option touches the options mapping (and __init__ / provenance hold it).
    tree = ast.parse(inspect.getsource(models))
    for fn in ast.walk(tree):
        # option_problems checks values at config load, by the checks each stage's backends declare
        if isinstance(fn, ast.FunctionDef) and fn.name not in ("__init__", "_option", "provenance", "option_problems"):
            reads, unchecked = _option_reads(fn)
            assert not reads and not unchecked, (fn.name, reads, unchecked)
    # Each weightless backend, run on a batch, reads exactly the options it declares.
    seen: list[str] = []
    real = models._Stage._option
    monkeypatch.setattr(
        models._Stage, "_option", lambda self, name, default=None: seen.append(name) or real(self, name, default)
    )
    img = np.zeros((4, 5, 3), np.uint8)
    buf = io.BytesIO()
    np.save(buf, np.ones((4, 5), np.float32))
    meta = json.dumps({"K": [5, 5, 2, 1.5], "g_cam": [0, 1, 0]})
    for stage, cls in models.STAGES.items():
        for backend, declared in cls.backends.items():
            seen.clear()
            spec = {"backend": backend, "kind": "scale_invariant_depth" if stage == "relative_depth" else None}
            build_stage(stage, spec)(_batch(image=[img], meta=[meta], depth_bytes=[buf.getvalue()], exif=["{}"]))
            assert set(seen) == set(declared), (stage, backend, sorted(set(seen) ^ set(declared)))
            assert all(callable(check) for check in declared.values()), (stage, backend)  # each value checked
    with pytest.raises(models.UndeclaredOptionError, match="'fov_deg' without declaring it"):
        real(build_stage("intrinsics", {"backend": "exif"}), "fov_deg")
