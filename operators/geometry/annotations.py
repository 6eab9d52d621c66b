"""COCO annotations → per-instance masks → a per-pixel instance map → per-point labels.

Three steps, each a pure function:

1. `decode_instances(anns, height, width)` turns one image's COCO annotations (the dicts of an
   instances JSON) into `Instance`s carrying their mask as COCO run lengths (a boolean (H, W)
   mask on first access), using pycocotools for polygons, compressed RLE (`counts` a str) and
   uncompressed RLE (`counts` a list). Annotations without
   a segmentation (`[]`, missing, or `None`: detections, boxes-only exports) become boxes-only
   instances (`mask is None`). A bad annotation is skipped with a specific reason in
   `DecodedInstances.skipped`; it never raises and never stops the others.
2. `rasterize(instances, height, width)` resolves overlaps into one `instance_map` and an
   `ignore_mask` for crowd regions.
3. `label_points(instance_map, ignore_mask, rows, cols, table)` (or `label_pixels` with flat
   pixel indices) gathers per-point `instance` and `segment` ids for the points a scene keeps.

Pixel conventions
-----------------
COCO's continuous image coordinates put pixel (row i, col j) on the square [j, j+1] × [i, i+1],
so its centre is at (j + 0.5, i + 0.5). Ours (OpenCV, docs/conventions.md) put that centre at
(u, v) = (j, i). Hence u_ours = x_coco − 0.5, and a COCO `bbox` [x, y, w, h] spans the continuous
OpenCV box [x − 0.5, x + w − 0.5] × [y − 0.5, y + h − 0.5] (`coco_bbox_to_cv_xyxy`). The pixels
a box covers are those whose centre lies in the half-open box, x ≤ j + 0.5 < x + w, i.e.
j ∈ [ceil(x − 0.5), ceil(x + w − 0.5)) (`coco_bbox_to_pixel_slice`). This is the rule
pycocotools follows: an integer box [10, 10, 5, 5] and the polygon with corners (10, 10) and
(15, 15) both cover rows/cols 10..14, and `toBbox` of that mask gives back [10, 10, 5, 5].

Overlaps and crowds
-------------------
A pixel covered by several non-crowd masks goes to the one with the smallest mask area: in
photographs the object in front usually occludes part of a larger one behind it (a cup on a
table, a person on a couch), and COCO's overlapping polygons mostly come from such occlusions.
Ties go to the lower annotation index, so the result never depends on hash or sort stability.
Crowd annotations (iscrowd=1) never become instances: their pixels go to `ignore_mask`, except
pixels that an individually annotated (non-crowd) instance also covers — the annotator singled
that object out, so it keeps them. A boxes-only crowd marks its box as ignored. Boxes-only
non-crowd instances paint nothing (they get 3D boxes through `boxes.frustum_box`, or masks from
a box→mask stage upstream).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import InitVar, dataclass, field

import cv2
import numpy as np
from pycocotools import mask as mask_utils

from operators.geometry import kernels
from operators.geometry.errors import GeometryError

# A polygon vertex this far outside the image cannot be a real annotation, and pycocotools'
# rasteriser allocates memory proportional to the edge lengths, so such polygons are refused.
_POLY_LIMIT_FACTOR = 4


@dataclass(frozen=True)
class Instance:
    """One decoded COCO annotation.

    ann_index: position of the annotation in the image's annotation list (the `instance` id
    written per point). ann_id: the annotation's COCO `id` (None when absent, e.g. detections;
    its text when it is not an integer).
    bbox_xywh: (4,) float64 COCO box [x, y, w, h] in COCO pixel coordinates (see module doc);
    taken from the annotation, or from the mask when the annotation has none.
    mask: (H, W) bool, or None for boxes-only annotations. Built from an RLE (`runs`, `shape`),
    it is decoded on first access only: `rasterize` paints the runs straight into the instance
    map, so the lifting stage never materialises one full-size mask per annotation.
    area_px: pixels in the mask (0 when boxes-only); equals pycocotools' `area` of the RLE, not
    the JSON `area` field. runs: (M,) int64 run lengths of the mask, column-major, starting with
    zeros (COCO's RLE), or None.
    """

    ann_index: int
    ann_id: int | str | None
    category_id: int
    iscrowd: bool
    bbox_xywh: np.ndarray
    dense_mask: InitVar[np.ndarray | None]
    area_px: int
    runs: np.ndarray | None = None
    shape: tuple[int, int] | None = None
    _mask: np.ndarray | None = field(init=False, repr=False, compare=False, default=None)

    def __post_init__(self, dense_mask: np.ndarray | None) -> None:
        object.__setattr__(self, "_mask", dense_mask)

    @property
    def has_mask(self) -> bool:
        """True unless the annotation is boxes-only."""
        return self._mask is not None or self.runs is not None

    @property
    def mask_shape(self) -> tuple[int, int] | None:
        return self._mask.shape if self._mask is not None else self.shape

    @property
    def mask(self) -> np.ndarray | None:
        if self._mask is None and self.runs is not None:
            m = np.zeros(self.shape, dtype=bool)
            kernels.paint_runs(m, self.runs, True)
            object.__setattr__(self, "_mask", m)
        return self._mask

    def paint(self, target: np.ndarray, value) -> None:
        """target[mask] = value, from the runs when the dense mask was never needed."""
        if self._mask is None and self.runs is not None:
            kernels.paint_runs(target, self.runs, value)
        else:
            np.copyto(target, value, where=self._mask)


@dataclass
class DecodedInstances:
    """The decoded annotations of one image.

    instances: decoded annotations, in annotation order. skipped: (ann_index, reason) for every
    annotation that could not be used. n_annotations: length of the input list, so per-annotation
    tables (`category_index_table`) can be indexed by any ann_index.
    """

    height: int
    width: int
    n_annotations: int
    instances: list[Instance] = field(default_factory=list)
    skipped: list[tuple[int, str]] = field(default_factory=list)


class _Skip(Exception):
    """Internal: one annotation is unusable; the message is the reason recorded."""


def coco_bbox_to_cv_xyxy(bbox_xywh: Sequence[float]) -> np.ndarray:
    """COCO [x, y, w, h] → continuous box edges (u0, v0, u1, v1) in OpenCV pixel coordinates.

    Returns (4,) float64 with u0 = x − 0.5, v0 = y − 0.5, u1 = x + w − 0.5, v1 = y + h − 0.5
    (pixel centres at integers, so pixel j spans u ∈ [j − 0.5, j + 0.5]). Not clipped.
    """
    x, y, w, h = (_as_float(v) for v in bbox_xywh)
    return np.array([x - 0.5, y - 0.5, x + w - 0.5, y + h - 0.5], dtype=np.float64)


def box_prompt(bbox: object, height: int, width: int) -> np.ndarray | None:
    """A boxes-only annotation's bbox as a segmenter prompt: continuous (u0, v0, u1, v1) edges
    clipped to the (H, W) image, or None when decode_instances would skip the box (not four
    numbers, non-finite, negative or zero size, or covering no pixel of the image) — it is then
    not prompted, and the lift records why."""
    try:
        b = _parse_bbox(bbox)
    except _Skip:
        return None
    rs, cs = coco_bbox_to_pixel_slice(b, height, width)
    if b[2] == 0 or b[3] == 0 or rs.stop == rs.start or cs.stop == cs.start:
        return None
    e = coco_bbox_to_cv_xyxy(b)
    return np.clip(e, -0.5, [width - 0.5, height - 0.5, width - 0.5, height - 0.5])


BOX_MASK_MARGIN_PX = 2.0
BOX_MASK_MARGIN_FRAC = 0.05
"""A segmenter's mask for a box prompt keeps the pixels whose centres lie in the box grown by
BOX_MASK_MARGIN_PX + BOX_MASK_MARGIN_FRAC of its side on each side (clip_mask_to_box)."""


def clip_mask_to_box(mask: np.ndarray, box: Sequence[float]) -> tuple[np.ndarray, int]:
    """A box-prompted segmenter's mask (H, W) bool limited to its prompt box, and how many of its
    pixels lay outside.

    box: the prompt's continuous (u0, v0, u1, v1) edges (box_prompt). The 2D box is the annotation,
    the mask a model's guess: the object's pixels lie inside the box, up to the annotator's and the
    model's boundary noise, so pixels beyond the box grown by BOX_MASK_MARGIN_PX +
    BOX_MASK_MARGIN_FRAC of its side are not the object (a mask that bled onto the floor or a
    neighbour would lift them into its points and 3D box). The mask is returned as it is when none
    lay outside."""
    H, W = mask.shape
    u0, v0, u1, v1 = (float(x) for x in box)
    mu = BOX_MASK_MARGIN_PX + BOX_MASK_MARGIN_FRAC * (u1 - u0)
    mv = BOX_MASK_MARGIN_PX + BOX_MASK_MARGIN_FRAC * (v1 - v0)
    # pixel centres at integers: column j is kept when u0 − mu ≤ j ≤ u1 + mu
    c0, c1 = max(0, math.ceil(u0 - mu)), min(W, math.floor(u1 + mu) + 1)
    r0, r1 = max(0, math.ceil(v0 - mv)), min(H, math.floor(v1 + mv) + 1)
    total = int(np.count_nonzero(mask))
    inside = int(np.count_nonzero(mask[r0:r1, c0:c1])) if r1 > r0 and c1 > c0 else 0
    if inside == total:
        return mask, 0
    out = np.zeros_like(mask)
    if inside:
        out[r0:r1, c0:c1] = mask[r0:r1, c0:c1]
    return out, total - inside


def coco_bbox_to_pixel_slice(bbox_xywh: Sequence[float], height: int, width: int) -> tuple[slice, slice]:
    """Pixels covered by a COCO box, as (row_slice, col_slice) clipped to an (H, W) image.

    Column j is covered when its centre in COCO coordinates lies in the half-open box:
    x ≤ j + 0.5 < x + w, i.e. j ∈ [ceil(x − 0.5), ceil(x + w − 0.5)); rows likewise. A box
    outside the image (or of zero size) gives empty slices. Raises GeometryError for a
    non-finite box.
    """
    x, y, w, h = (_as_float(v) for v in bbox_xywh)
    if not all(math.isfinite(v) for v in (x, y, w, h)):
        raise GeometryError(f"bbox must be finite, got {[x, y, w, h]}")

    def _span(lo: float, size: float, n: int) -> slice:
        # Clamped before the ceil (the same for an integer n): lo + size may overflow to inf.
        a = math.ceil(min(max(lo - 0.5, 0), n))
        b = math.ceil(min(max(lo + size - 0.5, a), n))
        return slice(a, b)

    return _span(y, h, height), _span(x, w, width)


_RLE_ERRORS = {
    kernels.RLE_ALPHABET: "RLE string has characters outside the COCO alphabet",
    kernels.RLE_ENDS_IN_RUN: "RLE string ends inside a run length",
    kernels.RLE_LONG_RUN: "RLE string has an implausibly long run length",
}


def rle_string_counts(counts: str | bytes) -> np.ndarray:
    """Run lengths of a compressed COCO RLE string, (M,) int64, column-major runs from zeros.

    Reimplements pycocotools' `rleFrString` decoding (6-bit chars offset by 48, 5 data bits,
    0x20 = more chars follow, 0x10 on the last char = negative, runs after the third stored as
    differences to the run two before; `kernels.rle_runs`), because pycocotools does not check that
    the runs add up to h·w and fills the rest of a short mask with uninitialised memory.
    Raises ValueError for malformed strings.
    """
    raw = counts.encode("ascii") if isinstance(counts, str) else bytes(counts)
    runs, error = kernels.rle_runs(np.frombuffer(raw, dtype=np.uint8))
    if error:
        raise ValueError(_RLE_ERRORS[error])
    return runs


def _check_size(height: int, width: int) -> tuple[int, int]:
    if isinstance(height, bool) or isinstance(width, bool):
        raise GeometryError("height and width must be integers, got bool")
    h, w = int(height), int(width)
    if h != height or w != width or h <= 0 or w <= 0:
        raise GeometryError(f"image size must be positive integers, got height={height!r} width={width!r}")
    return h, w


def _annotation_id(value: object) -> int | str | None:
    """The annotation's `id`, only ever provenance: an integer as such, any other scalar (a UUID,
    say) as its text, so its type never decides whether the object is kept."""
    if value is None:
        return None
    if isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_)):
        return int(value)  # exact at any size (a float test fails above 2**53)
    if isinstance(value, (float, np.floating)) and math.isfinite(value) and value == int(value):
        return int(value)
    return str(value)


def _as_int(value: object, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise _Skip(f"{what} must be an integer, got {value!r}")
    if not math.isfinite(_as_float(value)) or float(value) != int(value):
        raise _Skip(f"{what} must be an integer, got {value!r}")
    return int(value)


def _is_number(v: object) -> bool:
    """A JSON number (int or float; not a bool, not numeric text): the one test that parsing and
    rescaling share, so an entry is either scaled and read, or refused with a reason."""
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))


def _as_float(v: object) -> float:
    """float(v), an integer past float's range (JSON allows any number of digits) as ±inf instead
    of an OverflowError, so that the checks for finite values judge it."""
    try:
        return float(v)
    except OverflowError:
        return math.inf if v > 0 else -math.inf


def _floats(values: Iterable) -> np.ndarray:
    """(N,) float64 of numbers (_is_number), an integer past float's range as ±inf."""
    return np.array([_as_float(v) for v in values], dtype=np.float64)


_PLAIN_NUMBERS = frozenset({float, int})


def _number_array(values: list | tuple) -> np.ndarray | None:
    """_floats(values) when every entry is a number (_is_number), else None. JSON's plain floats and
    ints are recognised by their exact types in one pass (a bool's type is bool, not int): a COCO
    polygon's few dozen coordinates were tested one by one, ~40 µs an annotation."""
    if set(map(type, values)) <= _PLAIN_NUMBERS:
        try:
            return np.array(values, dtype=np.float64)
        except OverflowError:  # an integer past float's range: ±inf, as _floats reads it
            return _floats(values)
    return _floats(values) if all(_is_number(v) for v in values) else None


def _numbers(values: object) -> bool:
    return isinstance(values, (list, tuple, np.ndarray)) and all(_is_number(v) for v in np.ravel(values))


def _parse_bbox(bbox: object) -> np.ndarray:
    if not isinstance(bbox, (list, tuple, np.ndarray)) or len(bbox) != 4:
        raise _Skip(f"bbox must be [x, y, w, h], got {bbox!r}")
    if not all(_is_number(v) for v in bbox):
        raise _Skip(f"bbox must be four numbers, got {bbox!r}")
    b = _floats(bbox)
    if not np.all(np.isfinite(b)):
        raise _Skip(f"bbox has non-finite values {b.tolist()}")
    if b[2] < 0 or b[3] < 0:
        raise _Skip(f"bbox has negative width or height {b.tolist()}")
    return b


def _polygons_to_rle(polys: list, height: int, width: int) -> dict:
    # Some exporters write one flat polygon instead of a list of polygons.
    if polys and all(_is_number(p) for p in polys):
        polys = [polys]
    limit = _POLY_LIMIT_FACTOR * max(height, width) + 16
    good: list[list[float]] = []
    problems: list[str] = []
    for p in polys:
        a = _number_array(p) if isinstance(p, (list, tuple)) else None
        if a is None:
            problems.append("polygon has non-numeric coordinates")
            continue
        if a.size % 2:
            problems.append(f"polygon has an odd number of coordinates ({a.size})")
        elif a.size < 6:
            # Also guards a pycocotools quirk: a 4-number list is read as a bbox, not a polygon.
            problems.append(f"polygon with fewer than 3 points ({a.size // 2})")
        elif not np.all(np.isfinite(a)):
            problems.append("polygon has non-finite coordinates")
        elif np.abs(a).max() > limit:
            problems.append("polygon coordinates lie far outside the image")
        else:
            good.append(a.tolist())
    if not good:
        raise _Skip(problems[0] if problems else "segmentation is an empty polygon list")
    # Degenerate parts of a multi-part polygon cover no area; the valid parts are kept.
    return mask_utils.merge(mask_utils.frPyObjects(good, height, width))


def _rle_dict_to_rle(seg: dict, height: int, width: int) -> dict:
    size = seg.get("size")
    if not isinstance(size, (list, tuple)) or len(size) != 2 or not all(_is_number(v) for v in size):
        raise _Skip(f"RLE has no valid size, got {size!r}")
    counts = seg.get("counts")
    if isinstance(counts, (list, tuple, np.ndarray)):
        try:
            runs = np.asarray(counts, dtype=np.float64)
        except (TypeError, ValueError, OverflowError):  # OverflowError: an integer past float's range
            raise _Skip("uncompressed RLE counts must be integers") from None
        if runs.ndim != 1 or not np.all(np.isfinite(runs)) or np.any(runs != np.round(runs)):
            raise _Skip("uncompressed RLE counts must be integers")
        compressed = None
    elif isinstance(counts, (str, bytes)):
        try:
            runs = rle_string_counts(counts)
        except ValueError as e:
            raise _Skip(f"compressed RLE is malformed: {e}") from None
        compressed = counts.encode("ascii") if isinstance(counts, str) else counts
    else:
        raise _Skip(f"RLE counts must be a list or a string, got {type(counts).__name__}")
    # After the counts are read: a moved annotation whose counts could not be read keeps the old
    # size, and its reason is then the counts, not the size.
    if list(size) != [height, width]:
        raise _Skip(f"RLE size {list(size)} does not match the image size [{height}, {width}]")
    if np.any(runs < 0):
        raise _Skip("RLE has negative run lengths")
    total = runs.sum()  # finite runs may still add up to inf
    if total != height * width:
        raise _Skip(
            f"RLE runs cover {int(total) if np.isfinite(total) else total} pixels, the image has {height * width}"
        )
    if compressed is None:
        uncompressed = {"size": [height, width], "counts": [int(c) for c in runs]}
        return mask_utils.frPyObjects(uncompressed, height, width)
    return {"size": [height, width], "counts": compressed}


def _decode_one(ann_index: int, ann: object, height: int, width: int, known: frozenset[int] | None) -> Instance:
    if not isinstance(ann, Mapping):
        raise _Skip(f"annotation is a {type(ann).__name__}, not a dict")
    if "category_id" not in ann:
        raise _Skip("annotation has no category_id")
    category_id = _as_int(ann["category_id"], "category_id")
    if known is not None and category_id not in known:
        raise _Skip(f"unknown category_id {category_id} (not in the category table)")
    crowd = ann.get("iscrowd")
    # JSON true/false and null are read as pycocotools reads them (truthiness); 0/1 otherwise.
    iscrowd = int(bool(crowd)) if crowd is None or isinstance(crowd, bool) else _as_int(crowd, "iscrowd")
    if iscrowd not in (0, 1):
        raise _Skip(f"iscrowd must be 0 or 1, got {iscrowd}")
    ann_id = _annotation_id(ann.get("id"))
    bbox = _parse_bbox(ann["bbox"]) if ann.get("bbox") is not None else None

    seg = ann.get("segmentation")
    if seg is None or (isinstance(seg, (list, tuple, dict)) and len(seg) == 0):
        if bbox is None:
            raise _Skip("annotation has neither a segmentation nor a bbox")
        if bbox[2] == 0 or bbox[3] == 0:
            raise _Skip(f"boxes-only annotation has an empty bbox {bbox.tolist()}")
        rs, cs = coco_bbox_to_pixel_slice(bbox, height, width)
        if rs.stop == rs.start or cs.stop == cs.start:
            raise _Skip(f"bbox {bbox.tolist()} lies outside the {width}x{height} image")
        return Instance(ann_index, ann_id, category_id, bool(iscrowd), bbox, None, 0)

    if isinstance(seg, (list, tuple)):
        rle = _polygons_to_rle(list(seg), height, width)
    elif isinstance(seg, Mapping):
        rle = _rle_dict_to_rle(dict(seg), height, width)
    else:
        raise _Skip(f"unsupported segmentation type {type(seg).__name__}")
    area = int(mask_utils.area(rle))
    if area == 0:
        raise _Skip("mask is empty (no pixels inside the image)")
    if bbox is None:
        bbox = np.asarray(mask_utils.toBbox(rle), dtype=np.float64).reshape(4)
    runs = rle_string_counts(rle["counts"])  # checked to cover height·width (pycocotools made or read it)
    return Instance(ann_index, ann_id, category_id, bool(iscrowd), bbox, None, area, runs, (height, width))


def rescale_annotations(anns: list, src_wh: Sequence[int], dst_wh: Sequence[int]) -> list:
    """One image's COCO annotations moved from an image of size src_wh (W, H) to the same image
    resized to dst_wh: bboxes, polygons and `area` scaled (COCO's continuous coordinates put the
    image's corner at 0, so a resize is a plain scale per axis), RLE masks resized (area rule: a
    new pixel is set when at least half of it was) and re-encoded as compressed RLE.

    Entries this cannot read (not dicts, non-numeric boxes or polygons, RLEs of another size or
    malformed, an area that is no finite number) are passed on unchanged for decode_instances to
    judge and report; an integer past float's range (JSON allows any length) is moved as ±inf, which
    it refuses as non-finite. Nothing here raises for an annotation's values.
    """
    w0, h0 = int(src_wh[0]), int(src_wh[1])
    w1, h1 = int(dst_wh[0]), int(dst_wh[1])
    sx, sy = w1 / w0, h1 / h0

    def box(b):
        scaled = _scaled_xy(b, sx, sy)
        return scaled if scaled is not None and len(scaled) == 4 else None

    def mask(m):  # the area rule: a new pixel is set when at least half of it was
        return cv2.resize(m.astype(np.uint8) * 255, (w1, h1), interpolation=cv2.INTER_AREA) >= 128

    out = _moved(anns, box, lambda p: _scaled_xy(p, sx, sy), (h0, w0), mask)
    for a in out:  # an area that is no finite number stays as it is (the lift does not read it)
        if isinstance(a, dict) and _is_number(a.get("area")) and math.isfinite(_as_float(a["area"])):
            a["area"] = float(a["area"]) * sx * sy
    return out


def _moved(anns: list, box, xy, mask_hw: tuple[int, int], mask) -> list:
    """Each annotation dict with its bbox, polygons and RLE mask (of size mask_hw) moved by the
    given maps: box(bbox) and xy(flat polygon) return None for what they cannot read, which then
    stays as it is for decode_instances to judge; mask((H, W) bool) returns the new mask. A
    polygon list is moved part by part, so a broken part does not lose the others."""
    out = []
    for ann in anns:
        if not isinstance(ann, Mapping):
            out.append(ann)
            continue
        a = dict(ann)
        moved_box = box(a.get("bbox"))
        if moved_box is not None:
            a["bbox"] = moved_box
        seg = a.get("segmentation")
        if isinstance(seg, (list, tuple)) and seg:
            polys = [seg] if all(_is_number(p) for p in seg) else seg
            a["segmentation"] = [q if (q := xy(p)) is not None else p for p in polys]
        elif (
            isinstance(seg, Mapping)
            and isinstance(seg.get("size"), (list, tuple))
            and list(seg["size"]) == list(mask_hw)
        ):
            try:
                m = _rle_dict_to_mask(dict(seg), *mask_hw)
            except (_Skip, TypeError, ValueError, OverflowError):  # decode_instances reports it
                m = None
            if m is not None:
                rle = mask_utils.encode(np.asfortranarray(mask(m).astype(np.uint8)))
                a["segmentation"] = {"size": list(rle["size"]), "counts": rle["counts"].decode("ascii")}
        out.append(a)
    return out


def _oriented_xy(values: object, orientation: int, w: int, h: int) -> list[float] | None:
    """A flat [x0, y0, x1, …] list of numbers in a raw W×H image moved as EXIF `orientation`
    turns that image upright (COCO's continuous coordinates); None when it is not such a list."""
    if not isinstance(values, (list, tuple)) or len(values) % 2 or not all(_is_number(v) for v in values):
        return None
    x, y = _floats(values[0::2]), _floats(values[1::2])
    u, v = {
        2: (w - x, y),
        3: (w - x, h - y),
        4: (x, h - y),
        5: (y, x),
        6: (h - y, x),
        7: (h - y, w - x),
        8: (y, w - x),
    }[orientation]
    return np.stack([u, v], axis=1).ravel().tolist()


def _oriented_mask(mask: np.ndarray, orientation: int) -> np.ndarray:
    """A raw (H, W) mask turned upright as Pillow's exif_transpose turns the image."""
    return {
        2: lambda m: m[:, ::-1],
        3: lambda m: m[::-1, ::-1],
        4: lambda m: m[::-1],
        5: lambda m: m.T,
        6: lambda m: np.rot90(m, -1),
        7: lambda m: np.rot90(m, 2).T,
        8: lambda m: np.rot90(m, 1),
    }[orientation](mask)


def orient_annotations(anns: list, raw_wh: Sequence[int], orientation: int) -> list:
    """One image's COCO annotations, made on the raw stored pixels (raw_wh = (W, H)), moved to the
    upright image that EXIF `orientation` (2-8; 1 = as stored) gives: boxes (their corners' min/max),
    polygons (each vertex) and RLE masks of the raw size (turned with the image). As
    rescale_annotations, entries this cannot read are passed on for decode_instances to judge."""
    if orientation not in range(2, 9):
        return list(anns)
    w, h = int(raw_wh[0]), int(raw_wh[1])

    def box(b):
        if not (isinstance(b, (list, tuple)) and len(b) == 4 and all(_is_number(v) for v in b)):
            return None
        x, y, bw, bh = (_as_float(v) for v in b)
        c = _oriented_xy([x, y, x + bw, y + bh], orientation, w, h)
        return [min(c[0], c[2]), min(c[1], c[3]), abs(c[2] - c[0]), abs(c[3] - c[1])]

    return _moved(
        anns, box, lambda p: _oriented_xy(p, orientation, w, h), (h, w), lambda m: _oriented_mask(m, orientation)
    )


def _scaled_xy(values: object, sx: float, sy: float) -> list[float] | None:
    """[x0·sx, y0·sy, x1·sx, …] of a flat list of numbers; None when it is not one."""
    if not isinstance(values, (list, tuple)) or not all(_is_number(v) for v in values):
        return None
    return [_as_float(v) * (sx if k % 2 == 0 else sy) for k, v in enumerate(values)]


def _rle_dict_to_mask(seg: dict, height: int, width: int) -> np.ndarray:
    """The (height, width) bool mask of a COCO RLE dict of that size (_Skip when malformed)."""
    return mask_utils.decode(_rle_dict_to_rle(seg, height, width)).astype(bool)


def decode_instances(
    anns: Sequence[Mapping], height: int, width: int, category_ids: Iterable[int] | None = None
) -> DecodedInstances:
    """Decode one image's COCO annotations into masks.

    anns: the image's annotation dicts (`segmentation`, `bbox` [x, y, w, h] in COCO pixel
    coordinates, `category_id`, optional `iscrowd`, `id`). height, width: the image size in
    pixels (from the JSON `images` entry). category_ids: the known category ids; when given,
    annotations of other categories are skipped.

    Returns DecodedInstances: masks are (height, width) bool. Bad annotations — polygons with
    < 3 points, RLEs whose size or run total does not match the image, NaN or negative-size
    boxes, unknown categories, empty masks, boxes outside the image — land in `skipped` as
    (ann_index, reason). A multi-part polygon keeps its valid parts. Raises GeometryError only
    for a bad image size or an `anns` that is not a list.
    """
    h, w = _check_size(height, width)
    if isinstance(anns, (str, bytes, Mapping)) or not isinstance(anns, Sequence):
        raise GeometryError(f"anns must be a list of annotation dicts, got {type(anns).__name__}")
    known = None if category_ids is None else frozenset(int(c) for c in category_ids)
    out = DecodedInstances(height=h, width=w, n_annotations=len(anns))
    for i, ann in enumerate(anns):
        try:
            out.instances.append(_decode_one(i, ann, h, w, known))
        except _Skip as e:
            out.skipped.append((i, str(e)))
        except (ValueError, TypeError, KeyError, OverflowError) as e:
            # pycocotools' own checks, or a field of an unexpected type: still one bad annotation.
            out.skipped.append((i, f"could not decode: {type(e).__name__}: {e}"))
    return out


def rasterize(
    instances: DecodedInstances | Sequence[Instance], height: int, width: int
) -> tuple[np.ndarray, np.ndarray]:
    """Resolve instance masks into one map.

    instances: decoded instances (masks (height, width) bool). Returns (instance_map (H, W)
    int32: the winning instance's ann_index, −1 where none; ignore_mask (H, W) bool: crowd
    pixels that no non-crowd instance covers). Overlaps: smallest mask area wins, ties to the
    lower ann_index (see the module doc for why). Boxes-only non-crowd instances paint nothing;
    a boxes-only crowd ignores its box's pixels.
    """
    h, w = _check_size(height, width)
    items = instances.instances if isinstance(instances, DecodedInstances) else list(instances)
    instance_map = np.full((h, w), -1, dtype=np.int32)
    ignore = np.zeros((h, w), dtype=bool)
    painted = []
    crowd = False
    for inst in items:
        if inst.has_mask and inst.mask_shape != (h, w):
            raise GeometryError(f"mask of annotation {inst.ann_index} has shape {inst.mask_shape}, expected {(h, w)}")
        if inst.iscrowd:
            crowd = True
            if inst.has_mask:
                inst.paint(ignore, True)
            else:
                ignore[coco_bbox_to_pixel_slice(inst.bbox_xywh, h, w)] = True
        elif inst.has_mask:
            painted.append(inst)
    # Painter's order: largest first, so the smallest (then the lowest index) is painted last.
    painted.sort(key=lambda s: (-s.area_px, -s.ann_index))
    for inst in painted:
        inst.paint(instance_map, np.int32(inst.ann_index))
    if crowd:  # else nothing is ignored: no pass over the map
        ignore &= instance_map < 0
    return instance_map, ignore


def category_index_table(decoded: DecodedInstances, category_to_index: Mapping[int, int]) -> np.ndarray:
    """Per-annotation contiguous category index, (n_annotations,) int32.

    Entry i is category_to_index[category_id of annotation i] for decoded annotations whose
    category is in the mapping, −1 otherwise (skipped annotations, unmapped categories).
    This is the `category_index_of_instance` table `label_points` expects.
    """
    table = np.full(decoded.n_annotations, -1, dtype=np.int32)
    for inst in decoded.instances:
        table[inst.ann_index] = int(category_to_index.get(inst.category_id, -1))
    return table


def _label_maps(instance_map: np.ndarray, ignore_mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The instance map as C-contiguous int32 and the ignore mask as bool, checked to be one (H, W)."""
    instance_map = np.ascontiguousarray(instance_map, dtype=np.int32)
    ignore_mask = np.ascontiguousarray(ignore_mask, dtype=bool)
    if instance_map.ndim != 2 or ignore_mask.shape != instance_map.shape:
        raise GeometryError(
            f"instance_map must be (H, W) and ignore_mask the same shape, got "
            f"{instance_map.shape} and {ignore_mask.shape}"
        )
    return instance_map, ignore_mask


def label_points(
    instance_map: np.ndarray,
    ignore_mask: np.ndarray,
    rows: np.ndarray,
    cols: np.ndarray,
    category_index_of_instance: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Per-point instance and semantic labels for kept points.

    instance_map: (H, W) int32 ann_index per pixel (−1 none); ignore_mask: (H, W) bool;
    rows, cols: (N,) integer pixel indices of the kept points (OpenCV: row i, col j);
    category_index_of_instance: (n_annotations,) int, the contiguous category index of each
    ann_index (−1 none), e.g. from `category_index_table`.
    Returns (instance (N,) int32, segment (N,) int32), −1 = none. Points on ignored (crowd)
    pixels get −1 for both: −1 is the ignore label in Pointcept-style training, so a crowd's
    points neither train nor penalise any class.
    """
    instance_map, ignore_mask = _label_maps(instance_map, ignore_mask)
    rows = np.asarray(rows)
    cols = np.asarray(cols)
    if rows.shape != cols.shape or rows.ndim != 1:
        raise GeometryError(f"rows and cols must be (N,) arrays of equal length, got {rows.shape}, {cols.shape}")
    if not (np.issubdtype(rows.dtype, np.integer) and np.issubdtype(cols.dtype, np.integer)):
        raise GeometryError(f"rows and cols must be integer arrays, got {rows.dtype}, {cols.dtype}")
    h, w = instance_map.shape
    if rows.size and (rows.min() < 0 or rows.max() >= h or cols.min() < 0 or cols.max() >= w):
        raise GeometryError(f"point pixel indices fall outside the {h}x{w} map")
    return label_pixels(instance_map, ignore_mask, rows.astype(np.int64) * w + cols, category_index_of_instance)


def label_pixels(
    instance_map: np.ndarray,
    ignore_mask: np.ndarray,
    pixel: np.ndarray,
    category_index_of_instance: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """`label_points` for points given by flat pixel index (row · W + col), e.g. `LiftResult.pixel`."""
    instance_map, ignore_mask = _label_maps(instance_map, ignore_mask)
    pixel = np.asarray(pixel)
    if pixel.ndim != 1 or not np.issubdtype(pixel.dtype, np.integer):
        raise GeometryError(f"pixel must be an (N,) integer array, got {pixel.dtype} {pixel.shape}")
    outside = f"point pixel indices fall outside the {instance_map.shape[0]}x{instance_map.shape[1]} map"
    table = np.ascontiguousarray(category_index_of_instance, dtype=np.int32).ravel()
    top = int(instance_map.max(initial=-1))
    if top >= table.size:
        raise GeometryError(f"instance_map holds ann_index {top} but the category table has {table.size} entries")
    if top < 0:  # no mask painted (boxes-only annotations): every point is −1 either way
        if pixel.size and (pixel.min() < 0 or pixel.max() >= instance_map.size):
            raise GeometryError(outside)
        return np.full(pixel.shape, -1, np.int32), np.full(pixel.shape, -1, np.int32)
    inst = np.empty(pixel.shape, np.int32)
    seg = np.empty(pixel.shape, np.int32)
    if not kernels.label_pixels(instance_map, ignore_mask, pixel, table, inst, seg):  # it checks the indices
        raise GeometryError(outside)
    return inst, seg
