"""COCO annotation decoding, overlap resolution and per-point labels.

Synthetic masks/polygons/RLEs with exact pixel counts, then the real COCO files in
../shared/data (skipped when that folder is absent).
"""

from __future__ import annotations

import json
import os
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from pycocotools import mask as mask_utils

from operators.geometry.annotations import (
    DecodedInstances,
    Instance,
    category_index_table,
    clip_mask_to_box,
    coco_bbox_to_cv_xyxy,
    coco_bbox_to_pixel_slice,
    decode_instances,
    label_points,
    rasterize,
    rle_string_counts,
)
from operators.geometry.errors import GeometryError

H, W = 30, 40


def _rect(x0, y0, x1, y1):
    return [x0, y0, x1, y0, x1, y1, x0, y1]


def _encode(mask):
    rle = mask_utils.encode(np.asfortranarray(mask.astype(np.uint8)))
    return {"size": rle["size"], "counts": rle["counts"].decode("ascii")}


def _runs(mask):
    """Column-major run lengths starting with zeros: the uncompressed RLE, built by hand."""
    flat = mask.ravel(order="F").astype(np.int8)
    edges = np.flatnonzero(np.diff(flat)) + 1
    runs = np.diff(np.concatenate([[0], edges, [flat.size]]))
    return ([0] if flat[0] else []) + runs.tolist()


def _ann(seg, bbox=None, cat=1, crowd=0, ann_id=None):
    a = {"segmentation": seg, "category_id": cat, "iscrowd": crowd}
    if bbox is not None:
        a["bbox"] = bbox
    if ann_id is not None:
        a["id"] = ann_id
    return a


# ---------------------------------------------------------------------------------------------
# Pixel convention


def test_bbox_pixel_slice_follows_the_centre_rule():
    assert coco_bbox_to_pixel_slice([10, 10, 5, 5], H, W) == (slice(10, 15), slice(10, 15))
    # Column j is inside when x ≤ j + 0.5 < x + w.
    assert coco_bbox_to_pixel_slice([9.5, 0, 1.0, 1], H, W)[1] == slice(9, 10)
    assert coco_bbox_to_pixel_slice([9.6, 0, 1.0, 1], H, W)[1] == slice(10, 11)
    assert coco_bbox_to_pixel_slice([9.6, 0, 0.8, 1], H, W)[1] == slice(10, 10)  # no centre inside
    assert coco_bbox_to_pixel_slice([-5, -5, 10, 100], H, W) == (slice(0, H), slice(0, 5))
    assert coco_bbox_to_pixel_slice([50, 0, 5, 5], H, W)[1] == slice(W, W)
    with pytest.raises(GeometryError, match="finite"):
        coco_bbox_to_pixel_slice([np.nan, 0, 1, 1], H, W)
    np.testing.assert_allclose(coco_bbox_to_cv_xyxy([10, 20, 5, 7]), [9.5, 19.5, 14.5, 26.5])


def test_bbox_pixel_slice_equals_pycocotools_box_rasterisation():
    # pycocotools rasterises a box through its polygon; both must pick the same pixels.
    rng = np.random.default_rng(0)
    for _ in range(300):
        x, y = rng.uniform(-5, 45, 2)
        w, h = rng.uniform(0.1, 20, 2)
        ref = mask_utils.decode(mask_utils.frPyObjects(np.array([[x, y, w, h]]), H, W))[..., 0].astype(bool)
        ours = np.zeros((H, W), bool)
        ours[coco_bbox_to_pixel_slice([x, y, w, h], H, W)] = True
        assert np.array_equal(ours, ref), (x, y, w, h)


# ---------------------------------------------------------------------------------------------
# Decoding


def test_a_segmenter_mask_is_clipped_to_its_box_grown_by_the_margin():
    """Pixels whose centres lie beyond the prompt box grown by 2 px + 5 % of its side are dropped
    (QA: a random-weight SAM returned 43 k pixels for an 80×60 box, all lifted as the object)."""
    mask = np.ones((20, 30), bool)
    # box edges u 4.5…14.5 (margin 2.5), v 3.5…9.5 (margin 2.3): columns 2…17, rows 2…11
    out, outside = clip_mask_to_box(mask, (4.5, 3.5, 14.5, 9.5))
    want = np.zeros_like(mask)
    want[2:12, 2:18] = True
    assert np.array_equal(out, want) and outside == 600 - 160
    inner = np.zeros_like(mask)
    inner[5:9, 6:12] = True
    same, none_out = clip_mask_to_box(inner, (4.5, 3.5, 14.5, 9.5))
    assert same is inner and none_out == 0  # nothing beyond the box: the mask as it is
    far = np.zeros_like(mask)
    far[15:, 25:] = True
    empty, n = clip_mask_to_box(far, (4.5, 3.5, 14.5, 9.5))
    assert not empty.any() and n == 25
    # a box at the image's edge: the margin reaches past it, nothing breaks
    edge, n = clip_mask_to_box(mask, (-0.5, -0.5, 3.5, 2.5))
    assert edge[:5, :6].all() and n == 600 - 5 * 6


def test_polygons_have_exact_pixel_counts():
    l_shape = [10, 5, 20, 5, 20, 10, 14, 10, 14, 25, 10, 25]  # 10×5 + 4×15 = 110 px
    anns = [
        _ann([_rect(10, 10, 15, 15)]),
        _ann([l_shape]),
        _ann([_rect(0, 0, 3, 2), _rect(30, 20, 36, 28)]),  # two parts: 6 + 48
        _ann([_rect(5, 5, 9, 9), [1, 1, 2, 2]]),  # a degenerate 2-point part is dropped
        _ann(_rect(2, 2, 4, 6)),  # a flat polygon (some exporters): 8 px
    ]
    dec = decode_instances(anns, H, W)
    assert dec.skipped == []
    assert [i.area_px for i in dec.instances] == [25, 110, 54, 16, 8]
    sq = dec.instances[0]
    assert np.array_equal(np.argwhere(sq.mask).min(0), [10, 10]) and np.array_equal(
        np.argwhere(sq.mask).max(0), [14, 14]
    )
    np.testing.assert_allclose(sq.bbox_xywh, [10, 10, 5, 5])  # derived from the mask (no bbox given)
    assert all(i.mask.dtype == bool and i.mask.shape == (H, W) for i in dec.instances)


def test_rle_compressed_and_uncompressed_round_trip():
    rng = np.random.default_rng(1)
    mask = rng.random((H, W)) < 0.3
    mask[0, 0] = True  # runs start with a zero-length background run
    dec = decode_instances(
        [_ann(_encode(mask)), _ann({"size": [H, W], "counts": _runs(mask)}), _ann(_encode(~mask))], H, W
    )
    assert dec.skipped == []
    a, b, c = dec.instances
    assert np.array_equal(a.mask, mask) and np.array_equal(b.mask, mask) and np.array_equal(c.mask, ~mask)
    assert a.area_px == b.area_px == int(mask.sum())
    np.testing.assert_allclose(
        a.bbox_xywh, mask_utils.toBbox(mask_utils.encode(np.asfortranarray(mask.astype(np.uint8))))
    )


def test_rle_string_counts_matches_hand_built_runs():
    rng = np.random.default_rng(2)
    for trial in range(100):
        h, w = rng.integers(1, 50, 2)
        mask = rng.random((h, w)) < rng.random()
        if trial % 5 == 0:
            mask[:] = trial % 10 == 0
        counts = rle_string_counts(_encode(mask)["counts"])
        assert counts.tolist() == _runs(mask)
    with pytest.raises(ValueError, match="ends inside"):
        rle_string_counts("0P")  # 'P' = 80 − 48 = 32: continuation bit on the last char
    with pytest.raises(ValueError, match="alphabet"):
        rle_string_counts("0 ")


def test_bad_annotations_are_skipped_with_reasons_and_others_survive():
    good = _ann([_rect(1, 1, 4, 4)], bbox=[1, 1, 3, 3], ann_id=11)
    short = {"size": [H, W], "counts": [5, 10]}  # pycocotools would fill the rest with garbage
    full = np.zeros((H, W), bool)
    full[3:6, 3:6] = True
    anns = [
        good,
        _ann([[1, 1, 5, 5]]),  # 2 points (pycocotools would read 4 numbers as a bbox)
        _ann([[1, 1, 5, 5, 7]]),  # odd coordinate count
        _ann({"size": [H + 1, W], "counts": _encode(np.zeros((H + 1, W), bool))["counts"]}),
        _ann(short),
        _ann({"size": [H, W], "counts": _encode(np.zeros((H, W - 1), bool))["counts"]}),  # wrong total
        _ann([], bbox=[np.nan, 1, 2, 2]),
        _ann([], bbox=[1, 1, -2, 2]),
        _ann([_rect(1, 1, 4, 4)], cat=99),  # unknown category
        _ann([_rect(100, 100, 110, 110)]),  # polygon entirely outside → empty mask
        _ann({"size": [H, W], "counts": _runs(np.zeros((H, W), bool))}),  # empty RLE
        _ann([], bbox=[200, 200, 5, 5]),  # boxes-only, outside the image
        _ann([]),  # nothing at all
        "not a dict",
        {"segmentation": [_rect(1, 1, 4, 4)]},  # no category
        _ann({"size": [H, W], "counts": "#$%"}),
        _ann([[0, 0, 1e9, 0, 1e9, 1e9]]),
        _ann(_encode(full), bbox=[3, 3, 3, 3], cat=2, ann_id=12),
        _ann([], bbox=[10.5, 10, 4, 6], ann_id=13),  # boxes-only, valid
    ]
    dec = decode_instances(anns, H, W, category_ids=[1, 2])
    reasons = dict(dec.skipped)
    assert [i.ann_index for i in dec.instances] == [0, 17, 18]
    assert sorted(reasons) == list(range(1, 17))
    expected = {
        1: "fewer than 3 points",
        2: "odd number",
        3: "does not match the image size",
        4: "cover 15 pixels",
        5: "cover 1170 pixels, the image has 1200",
        6: "non-finite",
        7: "negative width",
        8: "unknown category_id 99",
        9: "mask is empty",
        10: "mask is empty",
        11: "outside",
        12: "neither a segmentation nor a bbox",
        13: "not a dict",
        14: "no category_id",
        15: "malformed",
        16: "far outside",
    }
    for i, text in expected.items():
        assert text in reasons[i], (i, reasons[i])
    g, r, b = dec.instances
    assert g.ann_id == 11 and g.area_px == 9 and r.area_px == 9 and r.category_id == 2
    assert b.mask is None and b.area_px == 0 and b.ann_id == 13
    np.testing.assert_allclose(b.bbox_xywh, [10.5, 10, 4, 6])
    with pytest.raises(GeometryError, match="image size"):
        decode_instances([], 0, W)
    with pytest.raises(GeometryError, match="list"):
        decode_instances({"segmentation": []}, H, W)


def test_numbers_are_json_numbers_so_rescaling_and_decoding_agree():
    """Numeric text, as some exporters write, is refused with a reason: the downscale (which scales
    numbers only) passed it on unscaled, and decoding then read it with np.asarray, so the object
    landed at the unscaled place. A polygon list with a broken part keeps its good parts, scaled."""
    from operators.geometry.annotations import rescale_annotations

    anns = [
        _ann([[str(v) for v in _rect(2, 2, 8, 8)]]),
        _ann([], bbox=["2", "2", "6", "6"]),
        _ann([_rect(2, 2, 8, 8), None]),
        _ann([], bbox=[2, 2, True, 6]),
    ]
    small = rescale_annotations(anns, (W, H), (W // 2, H // 2))
    dec = decode_instances(small, H // 2, W // 2)
    reasons = dict(dec.skipped)
    assert "non-numeric" in reasons[0] and "four numbers" in reasons[1] and "four numbers" in reasons[3]
    (poly,) = dec.instances
    assert poly.ann_index == 2 and poly.area_px == 9  # the 6×6 square at half size
    np.testing.assert_allclose(poly.bbox_xywh, [1, 1, 3, 3])


BIG = 10**400  # JSON has integers of any length; float() of this one overflows


def _moves():
    """(name, anns → anns, (height, width) after): what decode does to a row's annotations."""
    from operators.geometry.annotations import orient_annotations, rescale_annotations

    return [
        ("as is", lambda a: a, (H, W)),
        ("downscaled", lambda a: rescale_annotations(a, (W, H), (W // 2, H // 2)), (H // 2, W // 2)),
        ("upscaled", lambda a: rescale_annotations(a, (W, H), (W * 2, H * 2)), (H * 2, W * 2)),
        ("EXIF 3", lambda a: orient_annotations(a, (W, H), 3), (H, W)),
        ("EXIF 6", lambda a: orient_annotations(a, (W, H), 6), (W, H)),
    ]


def test_numbers_past_floats_range_and_odd_rle_sizes_are_skipped_with_a_reason():
    """A 400-digit integer in a box, a polygon or an RLE's counts, a box whose edges overflow to
    infinity, an RLE `size` that is no list of two numbers: moving them (a downscale, a COCO entry
    of another size, an EXIF turn) raised OverflowError or TypeError outside any per-annotation
    guard, which crashed the Ray task on every rerun or failed the whole image as unexpected, and
    box_prompt raised too. Each is one skipped annotation with a reason of its own; the others lift.
    An `area` past float's range stays as it is: the lift never reads it."""
    from operators.geometry.annotations import box_prompt

    anns = [
        _ann([_rect(2, 2, 8, 8)]),
        dict(_ann([_rect(10, 10, 20, 20)]), area=BIG),
        _ann([], bbox=[BIG, 0, 5, 5]),
        _ann([[BIG, 0, 10, 0, 10, 10]]),
        _ann({"size": [H, W], "counts": [BIG, 0]}),
        _ann([], bbox=[1e308, 1e308, 1e308, 1e308]),
        _ann({"size": 5, "counts": [0, H * W]}),
        _ann({"size": True, "counts": [0, H * W]}),
        _ann({"size": [str(H), str(W)], "counts": [0, H * W]}),
        _ann([_rect(2, 2, 8, 8)], cat=BIG),
    ]
    anns = json.loads(json.dumps(anns))
    for name, move, (h, w) in _moves():
        got = move(anns)
        json.dumps(got)
        dec = decode_instances(got, h, w)
        reasons = dict(dec.skipped)
        assert [i.ann_index for i in dec.instances] == [0, 1], (name, reasons)
        assert not any(r.startswith("could not decode") for r in reasons.values()), (name, reasons)
        assert got[1]["area"] == BIG
        for a in got:
            box_prompt(a.get("bbox"), h, w)
    reasons = dict(decode_instances(anns, H, W).skipped)
    assert "non-finite" in reasons[2] and "non-finite" in reasons[3] and "counts must be integers" in reasons[4]
    assert "outside the 40x30 image" in reasons[5] and "category_id must be an integer" in reasons[9]
    assert all("no valid size" in reasons[k] for k in (6, 7, 8))


def test_no_malformed_value_makes_a_transform_raise():
    """Every value JSON can hold (and a few nested ones) in each field of one annotation, moved as
    decode moves it: the move returns, and decode_instances then keeps or skips it with a reason."""
    from operators.geometry.annotations import box_prompt

    pool = [BIG, -BIG, 2**64, float("nan"), float("inf"), 1e308, -1e308, 0, -1, 1.5, "7", "", [], {}, None,
            True, [1, 2], {"a": 1}, [[1, [2]]], [BIG], [float("nan")]]  # fmt: skip
    base = _ann([_rect(2, 2, 8, 8)], bbox=[2, 2, 6, 6])
    base["area"] = 36
    anns = list(pool)
    for v in pool:
        anns += [dict(base, **{k: v}) for k in ("bbox", "segmentation", "area", "category_id", "iscrowd")]
        anns += [
            dict(base, bbox=[v, 2, 6, 6]),
            dict(base, bbox=[2, 2, 6, v]),
            dict(base, segmentation=[[v, 2, 8, 2, 8, 8]]),
        ]
        rles = [{"size": v, "counts": [0, H * W]}, {"size": [H, v]}, {"size": [H, W], "counts": v}]
        anns += [dict(base, segmentation=r) for r in [*rles, {"size": [H, W], "counts": [v, 0]}]]
    anns = json.loads(json.dumps(anns))
    for name, move, (h, w) in _moves():
        got = move(anns)
        json.dumps(got)
        dec = decode_instances(got, h, w)
        assert len(dec.instances) + len(dec.skipped) == len(anns), name
        for a in got:
            if isinstance(a, dict):
                box_prompt(a.get("bbox"), h, w)


def test_crowd_flags_and_ids_as_pycocotools_reads_them():
    """iscrowd true/false/null are read by truth (pycocotools' way), and an `id` that is not an
    integer (a UUID) is kept as text: it is provenance only, so its type never drops the object."""
    anns = [
        _ann([_rect(1, 1, 4, 4)], crowd=False, ann_id="6f1c2a9e-uuid"),
        _ann([_rect(5, 5, 8, 8)], crowd=None, ann_id=7.0),
        _ann([_rect(10, 10, 14, 14)], crowd=True),
        _ann([_rect(1, 10, 4, 14)], crowd=2),
        _ann([_rect(5, 10, 8, 14)], ann_id=2**53 + 1),  # an integer past float's exact range
    ]
    dec = decode_instances(anns, H, W)
    assert [(i.ann_index, i.ann_id, i.iscrowd) for i in dec.instances] == [
        (0, "6f1c2a9e-uuid", False),
        (1, 7, False),
        (2, None, True),
        (4, 2**53 + 1, False),
    ]
    assert dec.skipped == [(3, "iscrowd must be 0 or 1, got 2")]


# ---------------------------------------------------------------------------------------------
# Overlaps, crowds, point labels


def _inst(idx, mask, crowd=False, bbox=None):
    bb = np.array(bbox if bbox is not None else [0, 0, 1, 1], float)
    return Instance(idx, idx, 1, crowd, bb, mask, 0 if mask is None else int(mask.sum()))


def _box_mask(r0, r1, c0, c1):
    m = np.zeros((H, W), bool)
    m[r0:r1, c0:c1] = True
    return m


def test_overlap_smaller_area_wins_then_lower_index():
    big = _box_mask(0, 20, 0, 20)  # 400 px
    small = _box_mask(5, 10, 5, 10)  # 25 px, inside big
    for order in ([0, 1], [1, 0]):
        masks = [big, small]
        insts = [_inst(i, masks[k]) for i, k in enumerate(order)]
        imap, ign = rasterize(insts, H, W)
        small_idx = order.index(1)
        assert np.all(imap[small] == small_idx)
        assert np.all(imap[big & ~small] == 1 - small_idx)
        assert np.all(imap[~big] == -1) and not ign.any()
    # Equal areas: the lower ann_index wins the overlap, whatever the list order.
    a, b = _box_mask(0, 5, 0, 10), _box_mask(0, 5, 5, 15)
    imap, _ = rasterize([_inst(3, b), _inst(2, a)], H, W)
    assert np.all(imap[0:5, 5:10] == 2) and np.all(imap[0:5, 10:15] == 3) and np.all(imap[0:5, 0:5] == 2)


def test_crowd_goes_to_ignore_and_never_becomes_an_instance():
    crowd = _box_mask(0, 10, 0, 30)
    person = _box_mask(5, 15, 5, 10)  # overlaps the crowd region
    boxes_only_crowd = _inst(2, None, crowd=True, bbox=[35, 20, 3, 5])
    boxes_only = _inst(3, None, bbox=[0, 20, 10, 5])  # non-crowd without mask: paints nothing
    imap, ign = rasterize([_inst(0, crowd, crowd=True), _inst(1, person), boxes_only_crowd, boxes_only], H, W)
    assert not np.any(imap == 0) and not np.any(imap == 2) and not np.any(imap == 3)
    assert np.all(imap[person] == 1) and not ign[person].any()  # the singled-out object keeps its pixels
    assert np.array_equal(ign[:20, :], (crowd & ~person)[:20, :])
    assert ign[20:25, 35:38].all() and ign[20:, :].sum() == 15
    rows, cols = np.nonzero(np.ones((H, W), bool))
    table = np.array([5, 6, 7, 8], np.int32)
    inst, seg = label_points(imap, ign, rows, cols, table)
    on_ign = ign[rows, cols]
    assert np.all(inst[on_ign] == -1) and np.all(seg[on_ign] == -1)
    assert np.all(seg[inst == 1] == 6) and np.all(seg[inst == -1] == -1)
    with pytest.raises(GeometryError, match="expected"):
        rasterize([_inst(0, np.zeros((H, W + 1), bool))], H, W)


def test_label_points_matches_a_plain_loop():
    rng = np.random.default_rng(3)
    imap = rng.integers(-1, 6, (H, W)).astype(np.int32)
    ign = rng.random((H, W)) < 0.1
    table = np.array([3, -1, 0, 2, 2, 9], np.int32)  # ann 1 has no category index
    n = 5000
    rows, cols = rng.integers(0, H, n), rng.integers(0, W, n)
    inst, seg = label_points(imap, ign, rows, cols, table)
    exp_i, exp_s = np.empty(n, np.int32), np.empty(n, np.int32)
    for k in range(n):
        i = -1 if ign[rows[k], cols[k]] else int(imap[rows[k], cols[k]])
        exp_i[k] = i
        exp_s[k] = table[i] if i >= 0 else -1
    assert inst.dtype == np.int32 and seg.dtype == np.int32
    assert np.array_equal(inst, exp_i) and np.array_equal(seg, exp_s)
    empty_i, empty_s = label_points(imap, ign, rows[:0], cols[:0], table)
    assert empty_i.shape == (0,) and empty_s.shape == (0,)
    with pytest.raises(GeometryError, match="outside"):
        label_points(imap, ign, np.array([H]), np.array([0]), table)
    with pytest.raises(GeometryError, match="integer"):
        label_points(imap, ign, rows.astype(float), cols, table)
    with pytest.raises(GeometryError, match="category table"):
        label_points(imap, ign, rows, cols, table[:3])


def test_category_index_table():
    dec = decode_instances(
        [_ann([_rect(1, 1, 4, 4)], cat=7), _ann([[1, 1, 2, 2]], cat=7), _ann([_rect(1, 1, 4, 4)], cat=9)],
        H,
        W,
    )
    assert isinstance(dec, DecodedInstances) and dec.n_annotations == 3
    assert category_index_table(dec, {7: 0}).tolist() == [0, -1, -1]


# ---------------------------------------------------------------------------------------------
# Real COCO files


def _shared_data() -> Path:
    env = os.environ.get("LIFT3D_SHARED_DATA")
    root = Path(env) if env else Path(__file__).resolve().parents[2].parent / "shared" / "data"
    if not root.is_dir():
        pytest.skip(f"shared reference data not found at {root}")
    return root


def _load(rel):
    path = _shared_data() / rel
    if not path.is_file():
        pytest.skip(f"{path} is absent")
    return json.loads(path.read_text())


REAL = {
    "panoptic_rle": "coco_panopticapi_sample/sample_data/panoptic_coco_detection_format.json",
    "hf_polygons": "coco_hf_transformers_39769/instances_39769_wrapped.json",
    "mmdet_crowd": "coco_mmdet_dummy_crowd_rle_annotation_only/crowd_rle_255917.json",
    "mmpose_polygons": "mmpose_coco_tests/test_coco.json",
    "mmpose_detections": "mmpose_coco_tests/test_coco_det_AP_H_56.json",
    "roboflow_boxes": "roboflow_boxes_only_annotations/_annotations.coco.json",
}
# (decoded with a mask, boxes-only, crowd) over the whole file.
EXPECTED_KINDS = {
    "panoptic_rle": (50, 0, 3),
    "hf_polygons": (6, 0, 0),
    "mmdet_crowd": (1, 0, 1),
    "mmpose_polygons": (14, 0, 0),
    "mmpose_detections": (0, 118, 0),
    "roboflow_boxes": (1, 65, 0),
}


def _images(name):
    """[(image entry, its annotations)], category ids."""
    data = _load(REAL[name])
    if name == "mmpose_detections":  # results format: a bare list; sizes from the GT file
        gt = _load(REAL["mmpose_polygons"])
        data = {"images": gt["images"], "annotations": data, "categories": gt["categories"]}
    by_image = defaultdict(list)
    for a in data["annotations"]:
        by_image[a["image_id"]].append(a)
    return [(im, by_image[im["id"]]) for im in data["images"]], [c["id"] for c in data["categories"]]


def _reference_rle(seg, h, w):
    """pycocotools' own route (as COCO.annToRLE), independent of our parsing."""
    if isinstance(seg, list):
        return mask_utils.merge(mask_utils.frPyObjects(seg, h, w))
    if isinstance(seg["counts"], list):
        return mask_utils.frPyObjects(seg, h, w)
    return seg


def _brute_force_winners(instances, h, w):
    """Per pixel: the non-crowd mask with the smallest (area, ann_index); a second implementation."""
    solid = [i for i in instances if i.mask is not None and not i.iscrowd]
    best = np.full((h, w), -1, np.int64)
    if solid:
        stack = np.stack([i.mask for i in solid])
        key = np.array([i.area_px * 10**6 + i.ann_index for i in solid], np.int64)
        keyed = np.where(stack, key[:, None, None], np.iinfo(np.int64).max)
        pick = keyed.argmin(0)
        covered = stack.any(0)
        best[covered] = np.array([i.ann_index for i in solid])[pick[covered]]
    crowd = np.zeros((h, w), bool)
    for i in instances:
        if i.iscrowd and i.mask is not None:
            crowd |= i.mask
    return best, crowd & (best < 0)


@pytest.mark.parametrize("name", list(REAL))
def test_real_coco_files_decode_rasterize_and_label(name):
    images, cat_ids = _images(name)
    cat_to_index = {c: k for k, c in enumerate(sorted(cat_ids))}
    rng = np.random.default_rng(4)
    kinds = np.zeros(3, int)
    for im, anns in images:
        h, w = im["height"], im["width"]
        dec = decode_instances(anns, h, w, category_ids=cat_ids)
        assert dec.skipped == [], dec.skipped
        assert [i.ann_index for i in dec.instances] == list(range(len(anns)))
        for inst, ann in zip(dec.instances, anns, strict=True):
            kinds += [inst.mask is not None, inst.mask is None, inst.iscrowd]
            assert inst.category_id == ann["category_id"]
            np.testing.assert_allclose(inst.bbox_xywh, ann["bbox"])
            if inst.mask is None:
                assert not ann.get("segmentation")
                continue
            ref = _reference_rle(ann["segmentation"], h, w)
            assert np.array_equal(inst.mask, mask_utils.decode(ref).astype(bool))
            encoded = mask_utils.encode(np.asfortranarray(inst.mask.astype(np.uint8)))
            assert inst.area_px == int(inst.mask.sum()) == int(mask_utils.area(encoded))
            # The mask lies inside its COCO box under our pixel rule (crowd boxes are 1 px loose).
            rs, cs = coco_bbox_to_pixel_slice(inst.bbox_xywh, h, w)
            outside = inst.mask.copy()
            outside[max(rs.start - 1, 0) : rs.stop + 1, max(cs.start - 1, 0) : cs.stop + 1] = False
            assert not outside.any()
            if not inst.iscrowd:
                tight = inst.mask.copy()
                tight[rs, cs] = False
                assert not tight.any()

        imap, ign = rasterize(dec, h, w)
        exp_map, exp_ign = _brute_force_winners(dec.instances, h, w)
        assert np.array_equal(imap, exp_map) and np.array_equal(ign, exp_ign)

        keep = rng.random((h, w)) >= 0.1  # drop a random 10 % of the pixels
        rows, cols = np.nonzero(keep)
        table = category_index_table(dec, cat_to_index)
        inst_ids, seg = label_points(imap, ign, rows, cols, table)
        for inst in dec.instances:
            got = int(np.count_nonzero(inst_ids == inst.ann_index))
            if inst.iscrowd or inst.mask is None:
                assert got == 0
                continue
            won = imap == inst.ann_index
            assert got == int(won.sum()) - int((won & ~keep).sum())
            assert np.all(seg[inst_ids == inst.ann_index] == cat_to_index[inst.category_id])
        assert np.all(seg[inst_ids < 0] == -1)
        assert np.all(inst_ids[ign[rows, cols]] == -1)
    assert tuple(kinds) == EXPECTED_KINDS[name]


def test_real_crowd_rle_area_field_is_not_the_pixel_count():
    data = _load(REAL["mmdet_crowd"])
    im, ann = data["images"][0], data["annotations"][0]
    assert isinstance(ann["segmentation"]["counts"], list)
    (inst,) = decode_instances([ann], im["height"], im["width"]).instances
    assert inst.iscrowd and inst.area_px == 3386 and ann["area"] == 4015
    imap, ign = rasterize([inst], im["height"], im["width"])
    assert np.all(imap == -1) and int(ign.sum()) == 3386


def test_real_panoptic_rle_matches_its_json_area_and_bbox():
    images, _ = _images("panoptic_rle")
    for im, anns in images:
        dec = decode_instances(anns, im["height"], im["width"])
        for inst, ann in zip(dec.instances, anns, strict=True):
            assert inst.area_px == ann["area"]
            np.testing.assert_allclose(mask_utils.toBbox(ann["segmentation"]), inst.bbox_xywh)


def test_real_overlapping_polygons_resolve_to_the_smaller_instance():
    images, _ = _images("hf_polygons")
    ((im, anns),) = images
    dec = decode_instances(anns, im["height"], im["width"])
    imap, _ = rasterize(dec, im["height"], im["width"])
    masks = {i.ann_index: i for i in dec.instances}
    contested = 0
    for a in dec.instances:
        for b in dec.instances:
            if a.area_px < b.area_px:
                both = a.mask & b.mask
                contested += int(both.sum())
                assert not np.any(imap[both] == b.ann_index)  # the larger never wins a shared pixel
    assert contested > 1000  # the cats lie on the couch/bed: real overlaps exist
    assert len(masks) == 6


def test_polygon_coordinates_are_numbers_of_any_json_kind():
    """Polygons are read through a one-pass type check: floats and ints (an int past float's range
    as inf) are coordinates, NumPy numbers too; a bool or numeric text is not."""
    square = [2.0, 2.0, 8, 2, 8.0, 8, 2, 8]
    anns = [
        _ann([square]),
        _ann([[np.float32(v) for v in square]]),
        _ann([[*square[:-1], True]]),
        _ann([[*square[:-1], "8"]]),
        _ann([[*square[:-1], 10**400]]),
    ]
    dec = decode_instances(anns, H, W)
    assert [i.ann_index for i in dec.instances] == [0, 1] and dec.instances[0].area_px == dec.instances[1].area_px
    reasons = dict(dec.skipped)
    assert reasons[2] == reasons[3] == "polygon has non-numeric coordinates"
    assert reasons[4] == "polygon has non-finite coordinates"
