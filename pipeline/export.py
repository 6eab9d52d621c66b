"""`lift3d export`: the committed scenes of an output root as LL3DA or TGNN training files.

Only committed scenes are read (:func:`pipeline.writer.read_index`), and both ROOT and OUT go
through :class:`pipeline.storage.Root`, so either may be a local folder or an object-store URL.
Every output file is a function of its scene alone (subsampling is seeded by the image id), so a
rerun overwrites with the same bytes. ``<scan>`` is the scene folder's name, ``<safe id>-<hash20>`` (10 hex
in older roots).
Labels: ``segment`` is the category's index in the run's category table, ``instance`` the
annotation's index in its image (both −1 = none; docs/conventions.md).

LL3DA (VoteNet/ScanNet style; Open3DA/LL3DA data/scannet/batch_load_scannet_data.py), all in OUT::

    <scan>_aligned_vert.npy  (N, 9) float32: x y z (m, world frame, z up), r g b (0-255), nx ny nz
    <scan>_sem_label.npy     (N,) int32: segment + 1 (0 = unannotated, ScanNet's rule)
    <scan>_ins_label.npy     (N,) int32: instance + 1 (0 = none)
    <scan>_aligned_bbox.npy  (K, 8) float32: cx cy cz dx dy dz label object_id, one row per instance
                             that has points, in instance order: the min/max box of ALL its points
                             (before subsampling, as upstream), label = its points' sem label,
                             object_id = instance (= ins_label − 1: upstream stores obj_id − 1)

TGNN (hanhung/TGNN prepare_data.py, PointGroup style), all in OUT::

    <scan>.pth  torch.save((coords, colors, sem_labels, instance_labels)): numpy arrays,
                coords (N, 3) float32 = xyz − its mean, colors (N, 3) float32 = rgb/127.5 − 1,
                sem_labels = segment, instance_labels = instance, (N,) int32, −100 = ignore

Both formats also get ``scans.txt`` (the exported scan names, sorted, one a line), ``labels.json``
(label → segment, category id and name, see :func:`label_table`; the root it came from, its format and
split share), and with a split ``scans_train.txt`` / ``scans_val.txt`` (the images ``lift3d splits``
puts on each side).

Subsampling (``max_points``; LL3DA's upstream caps scans at 50 000): a uniform random subset
without replacement, the same for every per-point array, kept in the original point order. The
"random" order is a fixed integer hash (splitmix64) of the point index and sha1(image_id), so the
choice is identical on every machine and numpy version (numpy's generators promise neither).

Reading the .pth files: torch ≥ 2.6 loads with ``weights_only=True`` by default, which refuses
numpy arrays. Pass ``torch.load(f, weights_only=False)`` (the files hold only arrays), or keep
the default inside ``torch.serialization.safe_globals([numpy.ndarray, bytearray])``. The arrays
are pickled as ``numpy.ndarray(shape, dtype, bytearray)`` rather than numpy 2's default reduction,
whose ``numpy._core`` module numpy 1.x (which TGNN-era code pins) cannot import, and written in torch's
legacy (pre-1.6) serialization format: TGNN pins torch 1.4.0 (its README), and torch < 1.6 refuses the zip
format every torch since writes by default ("is a zip archive (did you mean to use torch.jit.load()?)").
"""

from __future__ import annotations

import io
import json
import os
import pickle
import time
import types
from collections import Counter
from collections.abc import Mapping
from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pipeline.commits import COMMITS_DIR
from pipeline.config import absolute_path
from pipeline.sources import check_categories
from pipeline.splits import SHARE_FILE, held_out, last_share
from pipeline.storage import Root, check_relpath, open_root
from pipeline.writer import (
    CATEGORIES_FILE,
    INDEX_DIR,
    POINT_FILES,
    RUN_JSON,
    SCENES_DIR,
    UNINDEXED_NOTE,
    id_hash64,
    load_scene,
    no_run_json,
    read_categories,
    read_index_and_unindexed,
    read_run_json,
    scene_dir,
)

__all__ = [
    "FORMATS",
    "DEFAULT_MAX_POINTS",
    "TGNN_IGNORE",
    "LL3DA_MAX_OBJ",
    "ExportError",
    "ExportSummary",
    "scan_name",
    "subsample_indices",
    "aligned_boxes",
    "convert_scene",
    "scene_label_evidence",
    "label_table",
    "run_categories",
    "export",
]

FORMATS = ("ll3da", "tgnn")
DEFAULT_MAX_POINTS = {"ll3da": 50_000, "tgnn": 0}  # 0 = keep every point (TGNN's upstream keeps all)
TGNN_IGNORE = -100
# LL3DA's DatasetConfig.max_num_obj (Open3DA/LL3DA datasets/scannet_base_dataset.py): its loader copies the
# boxes into a (128, 6) array, `target_bboxes[0:K, :] = instance_bboxes[:, 0:6]`, which raises for K > 128.
LL3DA_MAX_OBJ = 128
SCANS_FILE = "scans.txt"
LABELS_FILE = "labels.json"
SPLIT_FILES = {"train": "scans_train.txt", "val": "scans_val.txt"}
"""The scans of each side of a --val split, one name a line, sorted: the images `lift3d splits` puts there."""


class ExportError(ValueError):
    """The export as a whole cannot run (no run, no committed scenes, OUT inside the run); the
    message says what to change."""


# ----------------------------------------------------------------------------- one scene
def scan_name(folder: str) -> str:
    """The scan name of a scene folder: its last component, ``<safe id>-<hash>`` (unique, file-name safe)."""
    return folder.rstrip("/").rsplit("/", 1)[-1]


def _split_lists(scan_ids: Mapping[str, str], share: float, whence: str, notes: list[str]) -> dict[str, list[str]]:
    """{"train": scans, "val": scans} of a share > 0 (each image where splits.held_out puts it), else {}; a
    line in `notes` says which share, and whether a side is empty (a loader fails on an empty split)."""
    if share <= 0:
        return {}
    sides: dict[str, list[str]] = {"train": [], "val": []}
    for scan in sorted(scan_ids):
        sides["val" if held_out(scan_ids[scan], share) else "train"].append(scan)
    whence = f", the share of {whence}" if whence else ""
    empty = [side for side, names in sides.items() if not names]
    if empty:  # a loader fails on an empty split, as `lift3d splits` refuses one
        notes.append(
            f"no split lists written: {SPLIT_FILES[empty[0]]} would list no scan of these {len(scan_ids)} "
            f"(--val {share:g}{whence}); choose another --val"
        )
        return {}
    notes.append(
        f"{SPLIT_FILES['train']}: {len(sides['train'])} scans, {SPLIT_FILES['val']}: {len(sides['val'])} "
        f"(--val {share:g}{whence}: the images `lift3d splits` puts on each side)"
    )
    return sides


def _stock_loader_note(fmt: str, scans: list[str]) -> str | None:
    """A note when TGNN's stock loader would merge these scans (QA): it keys a scan by the 12 characters
    from the first `scene` in its path (its file name here; docs/conventions.md). LL3DA's stock loader
    needs a subclass for every export (its NYU40 classes), which the docs and the README say."""
    if fmt != "tgnn" or not scans:
        return None
    keys = {f[f.find("scene") :][:12] for f in (f"{s}.pth" for s in scans)}
    if len(keys) == len(scans):
        return None
    return (
        f"TGNN's stock loader keys a scan by the 12 characters from the first `scene` in its path: these "
        f"{len(scans)} scans give {len(keys)} key(s), and scans of one key overwrite each other; point a dataset "
        "subclass at scans.txt and labels.json (docs/conventions.md, Export)"
    )


def _splitmix64(x: np.ndarray) -> np.ndarray:
    """splitmix64's finaliser on uint64 (wrapping arithmetic): a bijection, so distinct inputs get distinct keys."""
    x = x + np.uint64(0x9E3779B97F4A7C15)
    x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return x ^ (x >> np.uint64(31))


def subsample_indices(n: int, max_points: int, image_id: str) -> np.ndarray | None:
    """Sorted indices of ``max_points`` of ``n`` points drawn without replacement, or None to keep all
    (``max_points`` 0 or ≥ n). Deterministic per ``image_id`` on any machine (module doc)."""
    if max_points <= 0 or n <= max_points:
        return None
    seed = np.uint64(id_hash64(image_id))
    keys = _splitmix64(np.arange(n, dtype=np.uint64) ^ seed)
    return np.sort(np.argpartition(keys, max_points - 1)[:max_points])


def _point_arrays(scene: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """The scene's per-point arrays in the writer's dtypes; ValueError for a scene that breaks the
    writer's contract (wrong shapes or lengths, labels below −1, non-finite coordinates, no points)."""
    arrays = {}
    for name, (dtype, tail) in POINT_FILES.items():
        if name not in scene:
            raise ValueError(f"scene has no {name!r}")
        arr = np.asarray(scene[name])
        if arr.ndim != 1 + len(tail) or arr.shape[1:] != tail:
            raise ValueError(
                f"{name} has shape {arr.shape}, expected (N{',' if tail else ''}{','.join(map(str, tail))})"
            )
        if arr.dtype != dtype:
            if not np.can_cast(arr.dtype, dtype, "safe"):
                raise ValueError(f"{name} has dtype {arr.dtype}, expected {dtype}")
            arr = arr.astype(dtype)
        arrays[name] = arr
    n = len(arrays["coord"])
    if n == 0:
        raise ValueError("scene has no points")
    for name, arr in arrays.items():
        if len(arr) != n:
            raise ValueError(f"{name} has {len(arr)} points, coord has {n}")
    if not np.isfinite(arrays["coord"]).all():
        raise ValueError("coord has non-finite values")
    for name in ("segment", "instance"):
        if int(arrays[name].min()) < -1:
            raise ValueError(f"{name} has values below -1 (the writer's 'none')")
    return arrays


def _instance_labels(segment: np.ndarray, instance: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(ids, labels): every instance id that has points, ascending, and the label (segment + 1) most
    of its points carry (the lift gives all of an instance's points one segment; ties to the lower)."""
    m = instance >= 0
    if not m.any():
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    ins, lab = instance[m].astype(np.int64), segment[m].astype(np.int64) + 1
    base = int(lab.max()) + 1
    keys, counts = np.unique(ins * base + lab, return_counts=True)  # one key per (instance, label) pair
    pair_ins, pair_lab = keys // base, keys % base
    order = np.lexsort((pair_lab, -counts, pair_ins))
    pair_ins, pair_lab = pair_ins[order], pair_lab[order]
    first = np.r_[True, pair_ins[1:] != pair_ins[:-1]]
    return pair_ins[first], pair_lab[first]


def _boxes(coord: np.ndarray, instance: np.ndarray, ids: np.ndarray, labels: np.ndarray) -> np.ndarray:
    rows = np.zeros((len(ids), 8), np.float32)
    if len(ids) == 0:
        return rows
    sel = np.flatnonzero(instance >= 0)
    sel = sel[np.argsort(instance[sel], kind="stable")]
    grouped = instance[sel]
    starts = np.flatnonzero(np.r_[True, grouped[1:] != grouped[:-1]])  # one group per id in `ids`
    pts = coord[sel].astype(np.float64)
    lo, hi = np.minimum.reduceat(pts, starts, axis=0), np.maximum.reduceat(pts, starts, axis=0)
    rows[:, 0:3] = (lo + hi) / 2
    rows[:, 3:6] = hi - lo
    rows[:, 6] = labels
    rows[:, 7] = ids
    return rows


def aligned_boxes(coord: np.ndarray, segment: np.ndarray, instance: np.ndarray) -> np.ndarray:
    """(K, 8) float32 rows ``[cx, cy, cz, dx, dy, dz, label, object_id]``, one per instance with points
    (ascending id): the axis-aligned min/max box of its points in coord's frame, full extents,
    label = segment + 1 of its points, object_id = the instance id (0-based, as upstream's obj_id − 1)."""
    return _boxes(coord, instance, *_instance_labels(segment, instance))


def _npy(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(arr), allow_pickle=False)
    return buf.getvalue()


def _ll3da_files(points: dict[str, np.ndarray], scan: str, keep: np.ndarray | None, boxes: np.ndarray) -> dict:
    if keep is not None:
        points = {k: v[keep] for k, v in points.items()}
    vert = np.empty((len(points["coord"]), 9), np.float32)
    vert[:, 0:3] = points["coord"]
    vert[:, 3:6] = points["color"]
    vert[:, 6:9] = points["normal"]
    return {
        f"{scan}_aligned_vert.npy": _npy(vert),
        f"{scan}_sem_label.npy": _npy((points["segment"] + 1).astype(np.int32)),
        f"{scan}_ins_label.npy": _npy((points["instance"] + 1).astype(np.int32)),
        f"{scan}_aligned_bbox.npy": _npy(boxes),
    }


class _Numpy1Pickler(pickle.Pickler):
    """Pickles an ndarray as ``numpy.ndarray(shape, dtype, bytearray)``: globals that numpy 1.x and 2.x
    both have (numpy 2's own reduction names ``numpy._core``; module doc). The bytearray keeps the
    loaded arrays writable."""

    def reducer_override(self, obj):
        if type(obj) is np.ndarray:
            a = np.ascontiguousarray(obj)
            return np.ndarray, (a.shape, a.dtype.str, bytearray(a.data))
        return NotImplemented


def _numpy1_dump(obj, file, protocol=None) -> None:
    _Numpy1Pickler(file, protocol=protocol).dump(obj)


# torch.save wants a module with a Pickler (and, for the legacy format, a dump)
_PICKLE_MODULE = types.ModuleType("lift3d_numpy1_pickle")
_PICKLE_MODULE.Pickler = _Numpy1Pickler
_PICKLE_MODULE.dump = _numpy1_dump


def tgnn_unfit(sem: np.ndarray, ins: np.ndarray) -> str | None:
    """Why TGNN's stock instance training (hanhung/TGNN instance_seg) stops on a scan of these exported labels,
    or None. Its loader reads instance − 1 (data.py), so instance 0 becomes −1 and is dropped with the
    unlabelled points (unet_ins.py keeps > −1); its DiscriminativeLoss takes the pairs of the instances left
    and fails on fewer than two (loss.py: the empty list of pairs is a 1-D tensor, an IndexError), and its
    centre loss, over the points of those instances outside segments 0 and 1, is the NaN mean of nothing
    when there are none."""
    left = ins >= 1
    if np.unique(ins[left]).size < 2:
        return "pairs"
    if not np.any(left & (sem != 0) & (sem != 1)):
        return "centre"
    return None


def _tgnn_files(
    points: dict[str, np.ndarray], scan: str, keep: np.ndarray | None
) -> tuple[dict[str, bytes], str | None]:
    import torch  # lazily: only this format needs it

    if keep is not None:
        points = {k: v[keep] for k, v in points.items()}
    xyz = points["coord"].astype(np.float64)
    coords = (xyz - xyz.mean(axis=0)).astype(np.float32)
    colors = points["color"].astype(np.float32) / np.float32(127.5) - np.float32(1.0)
    sem = np.where(points["segment"] >= 0, points["segment"], TGNN_IGNORE).astype(np.int32)
    ins = np.where(points["instance"] >= 0, points["instance"], TGNN_IGNORE).astype(np.int32)
    buf = io.BytesIO()
    # The legacy (pre-1.6) format, not the zip one: torch < 1.6, which TGNN pins (1.4.0, its README), refuses a
    # zip file ("is a zip archive (did you mean to use torch.jit.load()?)"); every later torch reads both.
    # Pickle protocol 2, torch's default. It writes each array's bytes as latin-1 text, two bytes for every
    # byte >= 0x80 (files ~1.7x their arrays, QA), but protocols 3 and 4 write them with opcodes (BINBYTES,
    # FRAME) that torch's weights_only unpickler refuses, and the safe_globals recipe (module doc) needs it.
    torch.save((coords, colors, sem, ins), buf, pickle_module=_PICKLE_MODULE, _use_new_zipfile_serialization=False)
    return {f"{scan}.pth": buf.getvalue()}, tgnn_unfit(sem, ins)


@dataclass
class _Converted:
    files: dict[str, bytes]
    evidence: Counter
    n_points: int
    n_boxes: int
    # objects.json records whose instance has no points: (frustum boxes, masks, frustum boxes of an empty SAM mask)
    n_pointless: tuple[int, int, int]
    unfit: str | None = None  # tgnn: why TGNN's stock training stops on this scan (tgnn_unfit)


def _pointless(objects: Any, ids: np.ndarray) -> tuple[int, int, int]:
    """(boxes-only objects, masked objects, boxes-only objects whose box_masks mask came back empty) of
    objects.json whose instance has no point: no box row."""
    have = set(ids.tolist())
    if not isinstance(objects, list):
        return 0, 0, 0
    none = [o for o in objects if isinstance(o, Mapping) and o.get("instance") not in have]
    frustum = [o for o in none if o.get("box_method") == "frustum"]
    empty = sum(1 for o in frustum if str(o.get("reason") or "").startswith("the box_masks stage"))
    return len(frustum) - empty, len(none) - len(frustum), empty


def _convert(scene: Mapping[str, Any], fmt: str, scan: str | None, max_points: int | None) -> _Converted:
    if fmt not in FORMATS:
        raise ValueError(f"unknown export format {fmt!r}; choose one of {', '.join(FORMATS)}")
    image_id = scene.get("image_id")
    scan = scan or scan_name(scene_dir(image_id))
    points = _point_arrays(scene)
    ids, labels = _instance_labels(points["segment"], points["instance"])
    cap = DEFAULT_MAX_POINTS[fmt] if max_points is None else max_points
    keep = subsample_indices(len(points["coord"]), cap, image_id)
    unfit = None
    if fmt == "ll3da":  # boxes from every point, before subsampling, as upstream
        files = _ll3da_files(points, scan, keep, _boxes(points["coord"], points["instance"], ids, labels))
    else:
        files, unfit = _tgnn_files(points, scan, keep)
    n = len(points["coord"]) if keep is None else len(keep)
    objects = scene.get("objects")
    return _Converted(files, _evidence(objects, ids, labels), n, len(ids), _pointless(objects, ids), unfit)


def convert_scene(
    scene: Mapping[str, Any], fmt: str, scan: str | None = None, max_points: int | None = None
) -> dict[str, bytes]:
    """One loaded scene (:func:`pipeline.writer.load_scene`) as ``{path relative to OUT: bytes}``.

    ``scan`` defaults to the name of the scene's folder; ``max_points`` to the format's default
    (:data:`DEFAULT_MAX_POINTS`; 0 keeps all). Raises ValueError for a scene that breaks the
    writer's contract.
    """
    return _convert(scene, fmt, scan, max_points).files


# ----------------------------------------------------------------------------- label table
def scene_label_evidence(scene: Mapping[str, Any]) -> Counter:
    """``Counter{(label, category_id, name): objects}`` over the scene's objects.json records whose
    instance has points: which category each label (segment + 1) stands for, as the scene saw it."""
    points = _point_arrays(scene)
    return _evidence(scene.get("objects"), *_instance_labels(points["segment"], points["instance"]))


def _evidence(objects: Any, ids: np.ndarray, labels: np.ndarray) -> Counter:
    label_of = dict(zip(ids.tolist(), labels.tolist(), strict=True))
    evidence: Counter = Counter()
    for obj in objects if isinstance(objects, list) else []:
        if not isinstance(obj, Mapping):
            continue
        inst, cid = obj.get("instance"), obj.get("category_id")
        if isinstance(inst, int) and isinstance(cid, int) and label_of.get(inst, 0) > 0:
            evidence[(label_of[inst], cid, str(obj.get("category", cid)))] += 1
    return evidence


def label_table(evidence: Counter, categories: list[dict] | None = None, where: str = "") -> tuple[dict, list[str]]:
    """labels.json's document and notes for the user.

    With the run's category table (``categories``, COCO ``{id, name}`` dicts, in the run's order),
    label L is ``categories[L − 1]`` for every category, seen or not. Without it, or when the
    scenes' objects contradict it (the table file changed since the run), the labels are those the
    exported scenes' objects show, each with the category most of its objects carry.
    """
    notes: list[str] = []
    if categories:
        clash = [
            (lab, cid)
            for lab, cid, _ in sorted(evidence)
            if lab > len(categories) or int(categories[lab - 1]["id"]) != cid
        ]
        if not clash:
            entries = [
                {"label": i + 1, "segment": i, "category_id": int(c["id"]), "name": str(c.get("name", c["id"]))}
                for i, c in enumerate(categories)
            ]
            return _labels_doc(entries, f"the run's category table ({where})"), notes
        lab, cid = clash[0]
        notes.append(
            f"the run's category table ({where}) disagrees with the scenes' objects (label {lab} is category "
            f"{cid} in the scenes): {LABELS_FILE} lists the labels the scenes show instead"
        )
    best: dict[int, tuple[int, int, str]] = {}
    for (lab, cid, name), n in sorted(evidence.items()):
        if lab not in best or n > best[lab][0]:
            best[lab] = (n, cid, name)
    entries = [
        {"label": lab, "segment": lab - 1, "category_id": cid, "name": name} for lab, (_, cid, name) in best.items()
    ]
    if not categories and where:  # where: why there is none, or the file of an empty table
        why = f"the run's category table ({where}) is empty" if categories is not None else where
        notes.append(f"{why}; {LABELS_FILE} lists only the categories of the exported scenes' objects")
    return _labels_doc(sorted(entries, key=lambda e: e["label"]), "the exported scenes' objects.json"), notes


def _labels_doc(entries: list[dict], source: str) -> dict:
    return {
        "source": source,
        "ll3da": "sem_label and bbox label = label = segment + 1, 0 = unannotated; ins_label = instance + 1, 0 = none",
        "tgnn": f"sem_labels = segment, instance_labels = instance, {TGNN_IGNORE} = ignore",
        "labels": entries,
    }


def run_categories(run_json: Mapping[str, Any], storage_options: Mapping[str, Any] | None) -> tuple[list | None, str]:
    """(categories, where) of the run's category table, as its run.json config names it, or
    (None, why not): for roots started before the table was kept in the root (categories.json).
    A COCO source's table sits inside its annotations JSON (often GBs), so it is not read here;
    relative paths resolve against the working directory, as the run did."""
    src = (run_json.get("config") or {}).get("source") or {}
    kind = src.get("type")
    if kind == "manifest" and src.get("categories"):
        path = str(src["categories"])
    elif kind == "index" and src.get("path"):
        path = str(src["path"]).rstrip("/") + "/categories.json"
    else:
        why = {"coco": "inside its annotations JSON, not re-read", "folder": "none (a folder source)"}
        return None, f"the run's category table: {why.get(kind, 'not named in run.json')}"
    try:
        full = absolute_path(path)
        folder, name = full.rsplit("/", 1)
        data = json.loads(open_root(folder or "/", storage_options).read_bytes(name))
        items = data.get("categories", []) if isinstance(data, dict) else data
        return check_categories(items, path), path
    except (OSError, ValueError, ImportError) as e:  # SourceError and JSON errors are ValueErrors
        return None, f"the run's category table {path} is unreadable ({type(e).__name__}: {e})"


# ----------------------------------------------------------------------------- the export
@dataclass
class ExportSummary:
    """What an export did: scenes exported, failures (image id → reason), the label table's source."""

    fmt: str
    out: str
    exported: int = 0
    failed: dict[str, str] = field(default_factory=dict)
    points: int = 0
    boxes: int = 0
    pointless: int = 0  # objects without points of their own (frustum boxes of boxes-only annotations)
    pointless_masks: int = 0  # masked objects that kept no point (filtered out, or taken by overlapping masks)
    pointless_empty: int = 0  # frustum boxes whose box_masks stage returned an empty mask
    labels_source: str = ""
    notes: list[str] = field(default_factory=list)
    wall_s: float = 0.0

    def line(self) -> str:
        what = "box or instance" if self.fmt == "ll3da" else "instance"  # tgnn has no boxes
        return (
            f"exported {self.exported} scene(s) as {self.fmt} to {self.out}: {self.points} points"
            + (f", {self.boxes} boxes" if self.fmt == "ll3da" else "")
            + f"; {len(self.failed)} failed; {self.wall_s:.1f} s"
            + (
                f"\n{self.pointless} object(s) have no points of their own (boxes-only annotations: frustum boxes) "
                f"and so no {what} here; a box_masks stage (SAM) gives them masks"
                if self.pointless
                else ""
            )
            + (
                f"\n{self.pointless_empty} object(s) got an empty mask from the box_masks stage (frustum boxes: "
                f"the `reason` in each scene's objects.json) and so have no {what} here"
                if self.pointless_empty
                else ""
            )
            + (
                f"\n{self.pointless_masks} masked object(s) kept no point (filtered out, or their pixels went to "
                f"overlapping masks: the `reason` in each scene's objects.json) and so have no {what} here"
                if self.pointless_masks
                else ""
            )
        )


def _same_place(a: Root, b: Root) -> tuple[str, str] | None:
    """Comparable full paths of two roots on the same filesystem kind, else None."""
    if type(a.fs) is not type(b.fs):
        return None
    if a.is_local:
        return os.path.realpath(a.fs_root), os.path.realpath(b.fs_root)
    return a.fs_root.rstrip("/"), b.fs_root.rstrip("/")


SCAN_SUFFIXES = {
    "ll3da": ("_aligned_vert.npy", "_sem_label.npy", "_ins_label.npy", "_aligned_bbox.npy"),
    "tgnn": (".pth",),
}
"""The files a scan gets in OUT, by format (_ll3da_files, _tgnn_files)."""


def _listed_scans(dst: Root) -> list[str]:
    """The scan names an earlier export's scans.txt in dst lists ([] without one)."""
    try:
        return dst.read_bytes(SCANS_FILE).decode("utf-8", "replace").split()
    except FileNotFoundError:
        return []


def _stale_scans(dst: Root, scans: set[str], fmt: str) -> list[str]:
    """Remove the files of the scans an earlier export to dst listed in its scans.txt that are not in
    `scans` (a smaller --limit left the old ones beside the new list, and LL3DA globs the folder);
    returns those scans. Only files named as an export of this format names a listed scan's are removed
    (_check_same_root has made sure the list is an export's of this format)."""
    stale = sorted(s for s in set(_listed_scans(dst)) - scans if _flat_name(s))
    dst.remove_many(f"{scan}{suffix}" for scan in stale for suffix in SCAN_SUFFIXES[fmt])  # missing ones are fine
    return stale


def _root_identity(src: Root, run_json: Mapping[str, Any]) -> dict:
    """What names the run root an export came from, in labels.json: run.json is written once, so its hash,
    creation time and root_id stay the root's across moves and copies; the path is for the message. Roots
    made before run.json had a root_id are told apart by the first two alone (two of one config made in
    the same second were one root to an export)."""
    ident = {"root": str(src), "config_hash": run_json.get("config_hash"), "created_at": run_json.get("created_at")}
    if isinstance(run_json.get("root_id"), str):
        ident["root_id"] = run_json["root_id"]
    return ident


def _same_root(a: Mapping[str, Any], b: Mapping[str, Any]) -> bool:
    keys = ["config_hash", "created_at"] + (["root_id"] if "root_id" in a and "root_id" in b else [])
    return all(a.get(k) == b.get(k) for k in keys)


def _is_export_labels(doc: Any) -> bool:
    """Whether a labels.json document is one an export wrote (_labels_doc's keys; older exports' too)."""
    return isinstance(doc, dict) and isinstance(doc.get("labels"), list) and "ll3da" in doc and "tgnn" in doc


def _check_same_root(dst: Root, ident: dict, fmt: str) -> dict | None:
    """ExportError when OUT holds an export of another run root (its labels.json says whose): this one would
    remove that export's scans (_stale_scans) and replace its labels (QA: two roots exported into one folder
    left only the second's, with a note that blamed a smaller --limit); or an export of another format; or a
    scans.txt or labels.json that no export wrote (QA: an LL3DA data folder's own scans.txt was taken for an
    earlier export's, and the files of every scan it listed removed). Exports written before labels.json
    named their root are taken as this root's, those before it named its format by their files. Returns the
    earlier export's labels.json document, None without one."""
    try:
        raw = dst.read_bytes(LABELS_FILE)
    except FileNotFoundError:
        raw = None
    if raw is None:
        if dst.exists(SCANS_FILE):  # an export writes labels.json first: this list is not one of ours
            raise ExportError(
                f"--out {dst} holds a {SCANS_FILE} but no {LABELS_FILE}: not a lift3d export (or one cut short, or "
                f"whose {LABELS_FILE} was removed), whose files this one would take for an earlier export's and "
                f"remove; export into a folder of its own, or, if the folder is lift3d's, remove its {SCANS_FILE} "
                "and export again"
            )
        return None
    try:
        doc = json.loads(raw)
    except ValueError:
        doc = None
    if not _is_export_labels(doc):
        raise ExportError(
            f"--out {dst} holds a {LABELS_FILE} that no lift3d export wrote: this export would replace it (and "
            f"remove the files of the scans a {SCANS_FILE} there lists); export into a folder of its own"
        )
    had = doc.get("format") or _format_of_files(dst)  # exports before labels.json named it: by their files
    if had not in (None, fmt):
        raise ExportError(
            f"--out {dst} holds a --format {had} export (its {LABELS_FILE} or files say so): one folder, one "
            f"format; export --format {fmt} into a folder of its own"
        )
    prev = doc.get("exported_from")
    if not isinstance(prev, dict):
        return doc
    if not _same_root(prev, ident) and prev.get("root") == ident["root"]:  # it named this very path (QA)
        raise ExportError(
            f"--out {dst} holds an export of an earlier run root at {ident['root']} (made "
            f"{prev.get('created_at')}, as its {LABELS_FILE} says); the root there now was made anew "
            f"({ident.get('created_at')}). This export would remove the earlier one's scans and replace its "
            "labels: export into a new folder, or remove that one first"
        )
    if not _same_root(prev, ident):
        raise ExportError(
            f"--out {dst} holds an export of another run root ({prev.get('root')}, as its {LABELS_FILE} says): "
            "this export would remove its scans and replace its labels; export each root into a folder of its own"
        )
    return doc


def _share_of(doc: Mapping[str, Any]) -> float:
    """The split share an earlier export's labels.json records (`val`), 0 without one."""
    v = doc.get("val")
    return float(v) if isinstance(v, int | float) and not isinstance(v, bool) and 0 < v < 1 else 0.0


def _format_of_files(dst: Root) -> str | None:
    """The format of an export whose labels.json does not name it, by the files of the first scan in its
    scans.txt; None when that says nothing."""
    first = next(iter(_listed_scans(dst)), None)
    if first is None or not _flat_name(first):
        return None
    for fmt, suffixes in SCAN_SUFFIXES.items():
        if dst.exists(f"{first}{suffixes[0]}"):
            return fmt
    return None


def _flat_name(name: str) -> bool:
    """Whether a scans.txt line is a file name an export could have written (not a hand-edited path)."""
    try:
        return "/" not in name and check_relpath(name) == name
    except ValueError:
        return False


def _check_out(src: Root, dst: Root, fmt: str) -> None:
    """ExportError when OUT is the run root itself, inside one of its own folders, or another run's root."""
    paths = _same_place(src, dst)
    if paths is not None:
        root, out = paths
        if out == root:
            raise ExportError(f"--out {dst} is the run root itself: pick another folder (e.g. {src}/export_{fmt})")
        # A run's own folders (its _runs journal, crash records and split files too): nothing to mix in there.
        for sub in (SCENES_DIR, INDEX_DIR, COMMITS_DIR, "_runs", "_crashes", "splits"):
            inside = f"{root}/{sub}"
            if out == inside or out.startswith(inside + "/"):
                raise ExportError(f"--out {dst} is inside the run's {sub}/ folder: pick a folder outside {src}/{sub}")
    if dst.exists(RUN_JSON):  # QA: scan files were written flat beside another run's run.json
        raise ExportError(
            f"--out {dst} is the output root of a lift3d run (it holds {RUN_JSON}): pick a folder of its own"
        )


def _progress(total: int):
    from pipeline.progress import progress_bar

    return progress_bar("exporting", "scenes", total)


def export(
    root: str | Root,
    out: str | Root,
    fmt: str,
    *,
    max_points: int | None = None,
    limit: int | None = None,
    storage_options: Mapping[str, Any] | None = None,
    workers: int = 4,
    progress: bool = False,
    val: float | None = None,
) -> ExportSummary:
    """Export the committed scenes of ``root`` into ``out`` in format ``fmt`` (module doc).

    ``val``: the share of the scenes listed in scans_val.txt, the others in scans_train.txt, each image on
    the side `lift3d splits` puts it (splits.held_out); None, the share of the root's last split
    (splits/share.json) when it is > 0, else the share OUT's last export used (labels.json's `val`), else none; 0, no
    split lists (an earlier export's are removed, as they are when a side would be empty).

    Scenes go in image-id order (``limit`` takes the first ones), ``workers`` at a time (threads:
    the time goes to I/O and numpy). A scene that cannot be read, converted or written is recorded
    in the summary's ``failed`` and the export goes on. ``storage_options`` apply to both roots.
    Raises ExportError for an export that cannot start.
    """
    t0 = time.time()
    if fmt not in FORMATS:
        raise ExportError(f"unknown export format {fmt!r}; choose one of {', '.join(FORMATS)}")
    if max_points is not None and max_points < 0:
        raise ExportError(f"--max-points must be >= 0 (0 keeps every point), got {max_points}")
    if limit is not None and limit < 1:
        raise ExportError(f"--limit must be >= 1, got {limit}")
    if workers < 1:
        raise ExportError(f"--workers must be >= 1, got {workers}")
    if val is not None and not 0.0 <= val < 1.0:
        raise ExportError(f"--val must be in [0, 1), got {val}")
    src = open_root(root, storage_options)
    try:
        dst = open_root(out, storage_options)
    except ValueError as e:  # a file where the folder should be: say it is --out, not a run root
        raise ExportError(f"--out: {str(e).removeprefix('root ')}") from None
    _check_out(src, dst, fmt)
    run_json = read_run_json(src)
    if run_json is None:
        raise ExportError(no_run_json(src))
    ident = _root_identity(src, run_json)
    earlier = _check_same_root(dst, ident, fmt) or {}
    # The label table first, so that a broken one is known before any scene is converted.
    table_notes: list[str] = []
    try:
        stored = read_categories(src)  # roots written since lift3d keeps the table beside run.json
    except (OSError, ValueError) as e:
        stored = None
        table_notes.append(f"{src}/{CATEGORIES_FILE} is unreadable ({e}); the labels come from elsewhere")
    if stored is not None:
        categories, where = stored, f"{src}/{CATEGORIES_FILE}"
    else:
        categories, where = run_categories(run_json, storage_options)
    if fmt == "tgnn":
        try:
            import torch  # noqa: F401 - fail here, not once per scene
        except ImportError as e:
            raise ExportError(f"--format tgnn needs torch ({e}): pip install torch") from None
    table, unindexed = read_index_and_unindexed(src)
    # Each scene where the index says it is: a root's older scenes have 10-hex folder names (writer.scene_dir)
    folders = {
        i: d
        for i, d in zip(table.column("image_id").to_pylist(), table.column("scene_dir").to_pylist(), strict=True)
        if isinstance(i, str) and i
    }
    ids = sorted(folders)
    if not ids:
        more = f"; {UNINDEXED_NOTE.format(n=unindexed)}" if unindexed else ""
        raise ExportError(f"{src} has no committed scenes yet (`lift3d status {src}` counts them){more}")
    if limit is not None:
        ids = ids[:limit]
    if dst.is_local:  # QA: an OUT that cannot be made failed every scene, after claiming labels.json
        try:
            os.makedirs(dst.path(), exist_ok=True)
        except OSError as e:
            raise ExportError(f"--out {dst}: cannot create it ({e.strerror or e})") from None

    # Without --val: the root's split share, else the one this folder's last export used (a plain re-export
    # removed the lists of an earlier --val export, review), else none.
    root_share = last_share(src)
    share = val if val is not None else (root_share or _share_of(earlier))
    whence = (
        ""
        if val is not None
        else f"the root's last split ({SHARE_FILE})"
        if root_share
        else "this folder's last export"
    )
    summary = ExportSummary(fmt=fmt, out=str(dst))
    evidence: Counter = Counter()
    scans: list[str] = []
    scan_ids: dict[str, str] = {}  # scan → its image id, for the split lists
    crowded: dict[str, int] = {}  # ll3da scans with more boxes than LL3DA's loader takes
    unfit: dict[str, list[str]] = {}  # tgnn scans TGNN's stock training stops on, by why (tgnn_unfit)
    bar = _progress(len(ids)) if progress else None

    def one(image_id: str):
        folder = folders[image_id] or scene_dir(image_id)  # the index names it (older roots: 10-hex names)
        scan = scan_name(folder)
        try:
            done = _convert(load_scene(src, image_id, folder), fmt, scan, max_points)
        except Exception as e:  # noqa: BLE001 - any reason is this scene's failure; the others go on
            return image_id, scan, f"{type(e).__name__}: {e}", None
        try:
            dst.write_many_atomic(done.files)
        except OSError as e:
            return image_id, scan, f"writing to {dst}: {type(e).__name__}: {e}", None
        return image_id, scan, None, done

    def record(result) -> None:
        image_id, scan, error, done = result
        if error is not None:
            summary.failed[image_id] = error
        else:
            summary.exported += 1
            summary.points += done.n_points
            summary.boxes += done.n_boxes
            summary.pointless += done.n_pointless[0]
            summary.pointless_masks += done.n_pointless[1]
            summary.pointless_empty += done.n_pointless[2]
            evidence.update(done.evidence)
            if scan not in scan_ids:  # two ids in one old 10-hex folder (writer._OLD_HASH_HEX): one scan, as splits
                scans.append(scan)
            if scan not in scan_ids or image_id < scan_ids[scan]:  # its side is the smallest id's, as splits
                scan_ids[scan] = image_id
            if fmt == "ll3da" and done.n_boxes > LL3DA_MAX_OBJ:
                crowded[scan] = done.n_boxes
            if done.unfit is not None:
                unfit.setdefault(done.unfit, []).append(scan)
        if bar is not None:
            bar[0].update(bar[1], advance=1, ok=summary.exported, failed=len(summary.failed))

    try:
        # At most `workers` scenes in flight: a 16 MP scene holds ~0.5 GiB while it converts.
        with ThreadPoolExecutor(max_workers=workers) as pool:
            pending: set = set()
            for image_id in ids:
                pending.add(pool.submit(one, image_id))
                if len(pending) >= workers:
                    finished, pending = wait(pending, return_when=FIRST_COMPLETED)
                    for fut in finished:
                        record(fut.result())
            for fut in pending:
                record(fut.result())
    finally:
        if bar is not None:
            bar[0].stop()

    doc, notes = label_table(evidence, categories, where)
    doc = {"exported_from": ident, "format": fmt, "val": share, **doc}
    summary.labels_source, summary.notes = doc["source"], table_notes + notes
    if unindexed:
        summary.notes.append(UNINDEXED_NOTE.format(n=unindexed))
    if (stock := _stock_loader_note(fmt, scans)) is not None:
        summary.notes.append(stock)
    if unfit:
        pairs, centre = sorted(unfit.get("pairs", [])), sorted(unfit.get("centre", []))
        summary.notes.append(
            f"{len(pairs) + len(centre)} scan(s) would stop TGNN's stock instance training (its loader reads "
            "instance - 1, dropping instance 0): "
            + "; ".join(
                part
                for part in (
                    f"{len(pairs)} keep fewer than 2 instances, where its DiscriminativeLoss fails (e.g. {pairs[0]})"
                    if pairs
                    else "",
                    f"{len(centre)} keep none outside segments 0 and 1, where its centre loss is NaN (e.g. {centre[0]})"
                    if centre
                    else "",
                )
                if part
            )
            + "; leave them out of its training list, or shift the instances in a dataset subclass"
        )
    if crowded:
        most = max(sorted(crowded), key=crowded.get)
        summary.notes.append(
            f"{len(crowded)} scan(s) have more than {LL3DA_MAX_OBJ} boxes (the most: {crowded[most]} in {most}): "
            f"LL3DA's loader fails on them (DatasetConfig.max_num_obj = {LL3DA_MAX_OBJ}); raise max_num_obj in "
            "your dataset subclass"
        )
    if summary.exported:  # a run where everything failed keeps the previous export's lists
        stale = _stale_scans(dst, set(scans), fmt)
        if stale:
            summary.notes.append(
                f"removed the files of {len(stale)} scan(s) an earlier export to {dst} wrote and this one does not "
                f"hold (a smaller --limit, or scenes that failed now), so a loader globbing {dst} finds only this "
                "export's scans"
            )
        sides = _split_lists(scan_ids, share, whence, summary.notes)
        old_sides = [f for side, f in SPLIT_FILES.items() if side not in sides and dst.exists(f)]
        if old_sides:  # an earlier export's split, which would not match this scans.txt
            dst.remove_many(old_sides)
            why = (
                "a side would be empty"
                if share > 0
                else "--val 0 now"
                if val == 0
                else f"no --val, and neither {SHARE_FILE} nor this folder's {LABELS_FILE} gives a share"
            )
            summary.notes.append(f"removed {' and '.join(old_sides)} of an earlier export's split ({why})")
        # labels.json before scans.txt: a scans.txt whose labels.json is missing read as a whole export (QA)
        lists = [
            (LABELS_FILE, (json.dumps(doc, indent=1, ensure_ascii=False) + "\n").encode()),
            *((SPLIT_FILES[side], "".join(f"{s}\n" for s in names).encode()) for side, names in sides.items()),
            (SCANS_FILE, "".join(f"{s}\n" for s in sorted(scans)).encode()),
        ]
        for name, data in lists:
            try:
                dst.write_bytes_atomic(name, data)
            except OSError as e:  # a full disk: said with the file, as a scene's write is (a bare OSError, QA)
                raise OSError(
                    e.errno,
                    f"--out {dst}: cannot write {name} ({e.strerror or e}); the {summary.exported} scans are written: "
                    "make room and export again",
                ) from None
    summary.failed = dict(sorted(summary.failed.items()))
    summary.wall_s = time.time() - t0
    return summary
