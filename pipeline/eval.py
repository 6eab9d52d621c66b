"""`lift3d eval`: run a config's stages in process on frames with ground truth and measure the errors.

The ground truth is a manifest (the `manifest` source's format: `image`, `depth` + `depth_scale`,
`K`, optional `g_cam`, `camera_height_m`, `annotations` with `boxes_3d`), or the shared data's
`rgbd_manifest.json` (a JSON list with `rgb`/`depth`/`depth_scale`/`K`/gravity fields), which is
converted first. Each frame goes through the same code the Ray pipeline runs — fetch_batch →
DecodeStage → every configured stage in pipeline order → LiftStage.lift_row — without Ray, and
its outputs are compared against the ground truth (operators/geometry/metrics.py):

- raw metric depth (`depth_metric`) and the lifted scene's calibrated, filtered depth: AbsRel,
  RMSE, δ<1.25, coverage, scale-factor error median(pred/gt) − 1;
- the calibration's scale against the scale the same method fits on the ground-truth depth;
- K against the true K (focal, principal point, FoV); g_cam against the true gravity (angle,
  roll, pitch); the camera height above the floor;
- Chamfer distance between the lifted cloud and the ground-truth cloud, in the camera frame
  (always) and in the gravity frame with the camera at the origin (when the truth has gravity);
- 3D boxes: centre error and axis-aligned IoU (in the scene's world frame) for annotations
  with a `boxes_3d` entry.

Ablation mode recalibrates each frame with every fusion method that fits its relative-depth
kind, with and without trimming, and reports the calibrated depth's errors per method.
"""

from __future__ import annotations

import contextlib
import fnmatch
import json
import math
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from operators.backends.base import BackendUnavailable
from operators.backends.input import decode_depth
from operators.geometry import metrics
from operators.geometry.camera import K_as_3x3, K_resize, resize_depth
from operators.geometry.errors import GeometryError
from operators.geometry.fusion import METHODS_FOR_KIND, calibrate
from operators.geometry.gravity import R_world_from_gravity
from operators.geometry.lift import FilterConfig
from operators.geometry.projection import backproject, project
from operators.stages.base import RowError
from operators.stages.decode import DecodeStage
from operators.stages.lift import LiftStage
from operators.stages.models import build_stage
from pipeline import rgbd_readers
from pipeline.config import ConfigError, ManifestSource, RunConfig, config_hash, load_config
from pipeline.runner import STAGE_ORDER, check_read_columns
from pipeline.sources import (
    FILE_COLUMNS,
    SourceError,
    check_categories,
    fetch_batch,
    file_columns,
    manifest_rows,
    max_file_bytes,
    some_names,
)
from pipeline.storage import json_report_path, write_json_report

ABLATION_TRIMS = (0.0, 0.1, 0.2)
CHAMFER_VOXEL_M = 0.05
BATCH_ROWS = 4

# Per-frame metrics in the summary and the printed table: (key, header, format).
TABLE_COLUMNS = (
    ("raw_abs_rel", "raw AbsRel", ".4f"),
    ("raw_delta1", "raw δ1", ".3f"),
    ("raw_scale_err", "raw scale", "+.3f"),
    ("depth_abs_rel", "AbsRel", ".4f"),
    ("depth_rmse", "RMSE m", ".3f"),
    ("depth_delta1", "δ1", ".3f"),
    ("depth_coverage", "cover", ".2f"),
    ("calib_scale_err", "cal scale", "+.4f"),
    ("focal_rel", "focal", "+.3f"),
    ("hfov_deg", "hFoV°", "+.2f"),
    ("pp_px", "pp px", ".1f"),
    ("gravity_deg", "grav°", ".3f"),
    ("camera_height_err_m", "height m", "+.3f"),
    ("chamfer_cam_m", "chamf cam", ".4f"),
    ("chamfer_world_m", "chamf wld", ".4f"),
    ("box_center_err_m", "box ctr m", ".3f"),
    ("box_iou", "box IoU", ".3f"),
)
SUMMARY_KEYS = (
    *(k for k, _, _ in TABLE_COLUMNS),
    "raw_rmse",
    "depth_scale_err",
    "calib_scale",
    "vfov_deg",
    "fx_rel",
    "fy_rel",
    "gravity_roll_deg",
    "gravity_pitch_deg",
    "chamfer_cam_accuracy_m",
    "chamfer_cam_completeness_m",
)
# Signed per-frame errors (prediction − truth, or a ratio − 1). Averaging them lets opposite errors
# cancel, so the summary reports `abs_<key>` (mean and median of |error|, the standard figure) and
# `<key>_bias` (of the signed values: which way the errors lean) instead of `<key>`.
SIGNED_KEYS = frozenset(
    {
        "raw_scale_err",
        "depth_scale_err",
        "calib_scale_err",
        "focal_rel",
        "fx_rel",
        "fy_rel",
        "hfov_deg",
        "vfov_deg",
        "gravity_roll_deg",
        "gravity_pitch_deg",
        "camera_height_err_m",
    }
)
ABLATION_KEYS = ("abs_rel", "delta1", "rmse", "scale_err")
ABLATION_SIGNED = frozenset({"scale_err"})  # summarized as abs_scale_err and scale_err_bias


# ------------------------------------------------------------------ ground truth manifests
def _is_rgbd_manifest(data: object) -> bool:
    return isinstance(data, list) and bool(data) and isinstance(data[0], dict) and "rgb" in data[0]


def convert_rgbd_manifest(path: Path) -> tuple[list[dict], list[dict]]:
    """Rows in the manifest source's format (absolute paths) and a category table, from the shared
    data's `rgbd_manifest.json` (a JSON list; paths relative to its folder).

    Per entry: image_id `<source>/<id>`, image, depth, depth_scale, K (and K_alt where given),
    g_cam from `gravity_cam_ydown` (SUN RGB-D), camera_height_m from `ground_plane_cam` (KITTI)
    or the folder's `derived/calib_gravity.json` floor check (SUN RGB-D), and for frames with 3D
    labels (SUN RGB-D label/N.txt, KITTI's derived JSON) boxes-only COCO `annotations` with one
    `boxes_3d` entry each ({annotation: index, corners_cam: 8×3 OpenCV camera metres}).
    """
    path = Path(path)
    root = path.parent
    entries = json.loads(path.read_text())
    if not _is_rgbd_manifest(entries):
        raise ValueError(f"{path}: not an rgbd_manifest.json list (entries with rgb/depth/K)")
    cat_ids: dict[str, int] = {}
    rows = []
    for n, e in enumerate(entries):
        try:
            row, boxes = _rgbd_entry(e, root)
        except (KeyError, IndexError, TypeError, ValueError, OSError, GeometryError) as exc:
            # One broken entry fails its frame (a missing field, a labels file gone), not the eval.
            why = f"no `{exc.args[0]}` field" if isinstance(exc, KeyError) else f"{type(exc).__name__}: {exc}"
            named = isinstance(e, dict) and e.get("source") is not None and e.get("id") is not None
            iid = f"{e['source']}/{e['id']}" if named else f"{path.name}[{n}]"
            rows.append({"image_id": iid, "error": f"ground truth: {path.name} entry {n}: {why}"})
            continue
        if boxes:
            anns, b3d = [], []
            for k, b in enumerate(boxes):
                cid = cat_ids.setdefault(b.category, len(cat_ids) + 1)
                x, y, w, h = b.bbox_xywh
                ann = {"id": k + 1, "category_id": cid, "bbox": [x, y, w, h], "area": w * h}
                anns.append({**ann, "iscrowd": 0})
                b3d.append({"annotation": k, "corners_cam": b.corners_cam.tolist()})
            row["annotations"] = anns
            row["boxes_3d"] = b3d
        rows.append(row)
    categories = [{"id": i, "name": n} for n, i in cat_ids.items()]
    return rows, categories


def _rgbd_entry(e: dict, root: Path) -> tuple[dict, list[rgbd_readers.Box3D]]:
    """One rgbd_manifest.json entry as a manifest row, and its 3D boxes (convert_rgbd_manifest)."""
    src, fid = str(e["source"]), str(e["id"])
    row: dict = {
        "image_id": f"{src}/{fid}",
        "image": str(root / e["rgb"]),
        "depth": str(root / e["depth"]),
        "depth_scale": float(e["depth_scale"]),
        "K": rgbd_readers.zero_based_K(np.asarray(e["K"], dtype=np.float64)).tolist(),
    }
    if e.get("K_alt") is not None:
        row["K_alt"] = e["K_alt"]
    g = e.get("gravity_cam_ydown")
    if g is not None:
        row["g_cam"] = (np.asarray(g, dtype=np.float64) / np.linalg.norm(g)).tolist()
    height = (e.get("ground_plane_cam") or {}).get("camera_height_m")
    boxes: list[rgbd_readers.Box3D] = []
    if src == "mmdet3d_sunrgbd_tests":
        calib = root / src / "derived" / "calib_gravity.json"
        if calib.is_file():
            height = json.loads(calib.read_text()).get(fid, {}).get("camera_height_above_floor_m", height)
        if e.get("labels") and e.get("Rtilt") is not None:
            boxes = rgbd_readers.read_sunrgbd_boxes(root / e["labels"], np.asarray(e["Rtilt"]))
    elif src == "mmdet3d_kitti_demo" and e.get("labels"):
        boxes = rgbd_readers.read_kitti_boxes(json.loads((root / e["labels"]).read_text()))
    if height is not None:
        row["camera_height_m"] = float(height)
    return row, boxes


def write_manifest(
    rows: list[dict],
    folder: Path,
    categories: list[dict] | None = None,
) -> tuple[Path, Path | None]:
    """Write rows as `gt.jsonl` (and `categories.json`) in `folder`; returns their paths.

    Use it to make degraded variants of a ground-truth manifest, e.g. an extra `K_wrong` column
    read by `stages.intrinsics: {backend: input, column: K_wrong}`.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    man = folder / "gt.jsonl"
    man.write_text("".join(json.dumps(r) + "\n" for r in rows))
    cats = None
    if categories:
        cats = folder / "categories.json"
        cats.write_text(json.dumps({"categories": categories}))
    return man, cats


def load_gt_rows(gt_manifest: str | Path, file_columns: Sequence[str] = FILE_COLUMNS) -> tuple[list[dict], list[dict]]:
    """(rows, categories) of a ground-truth manifest in either format (paths made absolute).

    A JSONL/CSV/Parquet manifest takes its category table from a `categories.json` beside it. A
    row the manifest source marks as bad (a cell that is not valid JSON, a repeated id) keeps its
    reason as `error`; `evaluate` lists such rows as failed instead of evaluating them.
    file_columns: the columns that name files (relative paths are read from the manifest's folder).
    ValueError (naming `--gt`) when the manifest as a whole cannot be read.
    """
    if "://" in str(gt_manifest):  # a Path read `s3://b/gt.jsonl` as the local `s3:/b/gt.jsonl` (QA)
        raise ValueError(f"--gt {gt_manifest}: give a local manifest file (eval reads its frames from local disk)")
    # Absolute, so relative image paths survive the rewrite into a temporary manifest.
    gt_manifest = Path(gt_manifest).resolve()
    if gt_manifest.is_dir():
        raise ValueError(f"--gt {gt_manifest} is a folder; give the ground-truth manifest file in it")
    if not gt_manifest.is_file():
        raise ValueError(f"ground-truth manifest not found: {gt_manifest}")
    if gt_manifest.suffix.lower() == ".json":
        try:
            data = json.loads(gt_manifest.read_text(encoding="utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise ValueError(f"--gt {gt_manifest}: not valid JSON ({e})") from None
        if _is_rgbd_manifest(data):
            return convert_rgbd_manifest(gt_manifest)
    cats = gt_manifest.parent / "categories.json"  # as write_manifest leaves it
    src = ManifestSource(path=str(gt_manifest), categories=str(cats) if cats.is_file() else None)
    try:
        source_rows = manifest_rows(src, None, file_columns)
    except SourceError as e:  # worded for a run's config: here the file came from --gt
        msg = str(e).replace("source.path: ", "--gt: ", 1).replace("source.categories", "categories.json", 1)
        raise ValueError(msg) from None
    table = source_rows.table.to_pylist()
    rows = []
    for r in table:
        row = {"image_id": r["image_id"], "image": r["uri"], **json.loads(r["meta"] or "{}")}
        if r["annotations"]:
            row["annotations"] = json.loads(r["annotations"])
        if r["error"]:
            row["error"] = r["error"]
        rows.append(row)
    return rows, source_rows.categories


def _config_categories(path: str) -> list[dict]:
    """The config's `source.categories`, the category table of ground truth with no categories.json
    beside it; ValueError naming the field when it cannot be read."""
    where = f"source.categories of the config ({path}, read as no categories.json lies beside --gt)"
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{where}: cannot read it ({type(e).__name__}: {e})") from None
    try:
        return check_categories(data.get("categories", []) if isinstance(data, dict) else data, where)
    except SourceError as e:
        raise ValueError(str(e)) from None


# ------------------------------------------------------------------ per-frame evaluation
def _nan_to_none(x: object) -> object:
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _nan_to_none(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_nan_to_none(v) for v in x]
    return x


def _gt_of_row(batch: dict, i: int) -> dict:
    """Ground truth of row i: depth (H, W) metres, K, g_cam, camera height, 3D boxes; RowError
    naming the field when one is malformed (the frame fails, the others are evaluated).

    An image that the decode downscaled (decode.resize_above_pixels) is lifted at its new size: the
    true depth and K follow it as the depth inputs do (camera.resize_depth, K_resize), so the scene
    is scored at the resolution a run writes."""
    meta = json.loads(batch["meta"][i] or "{}")
    data = batch["depth_bytes"][i]
    if not data:
        raise RowError("ground truth has no `depth` file")
    depth = decode_depth(
        bytes(data), meta.get("depth_scale"), "ground-truth depth", encoding=meta.get("depth_encoding")
    )
    if not np.any(np.isfinite(depth) & (depth > 0)):
        raise RowError("ground-truth depth has no valid pixel (every value is 0 or not finite)")
    if "K" not in meta:
        raise RowError("ground truth has no `K`")
    try:
        K = K_as_3x3(meta["K"])
    except GeometryError as e:
        raise RowError(f"ground-truth `K`: {e}") from None
    h, w = batch["image"][i].shape[:2]
    decoded = batch["decoded_wh"][i] if "decoded_wh" in batch else None
    src = tuple(int(v) for v in np.asarray(decoded).ravel()) if decoded is not None else (w, h)
    if len(src) == 2 and src != (w, h) and depth.shape == (src[1], src[0]):
        depth = resize_depth(depth, (w, h))
        K = K_resize(K, src, (w, h))
    return {
        "depth": depth,
        "K": K,
        "g_cam": _gt_gravity(meta.get("g_cam")),
        "camera_height_m": _gt_number(meta.get("camera_height_m"), "camera_height_m"),
        "boxes_3d": _gt_boxes(meta.get("boxes_3d"), _n_annotations(batch, i)),
    }


def _gt_number(value: object, name: str) -> float | None:
    """A ground-truth scalar as a finite float (None when absent), from a number or its text (a CSV
    cell); RowError otherwise (true, a word, a list)."""
    if value is None:
        return None
    if isinstance(value, str):
        try:
            value = float(value)
        except ValueError:
            pass
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise RowError(f"ground-truth `{name}` must be a finite number, got {json.dumps(value, default=str)[:80]}")
    return float(value)


def _gt_gravity(value: object) -> np.ndarray | None:
    """The ground truth's `g_cam` as (3,) float64 (None when absent); RowError unless it is three
    finite numbers, not all zero."""
    if value is None:
        return None
    ok = isinstance(value, list | tuple) and len(value) == 3
    ok = ok and all(not isinstance(v, bool) and isinstance(v, int | float) for v in value)
    g = np.asarray(value, dtype=np.float64) if ok else None
    if g is None or not np.all(np.isfinite(g)) or not np.any(g):
        raise RowError(
            f"ground-truth `g_cam` must be three finite numbers, not all 0, got {json.dumps(value, default=str)[:80]}"
        )
    return g


def _n_annotations(batch: dict, i: int) -> int:
    anns = batch["annotations"][i] if "annotations" in batch else None
    try:
        value = json.loads(anns) if isinstance(anns, str) and anns else anns
    except json.JSONDecodeError:
        return 0
    return len(value) if isinstance(value, list) else 0


def _gt_boxes(value: object, n_annotations: int | None = None) -> list[dict]:
    """The ground truth's `boxes_3d`: a list of {annotation: index, corners_cam: 8×3}; RowError
    otherwise, and for an index past the row's n_annotations annotations (when given)."""
    if value is None:
        return []
    if not isinstance(value, list) or not all(isinstance(b, dict) for b in value):
        raise RowError(
            "ground-truth `boxes_3d` must be a list of {annotation, corners_cam} objects, got "
            f"{json.dumps(value, default=str)[:80]}"
        )
    for n, b in enumerate(value):
        ann = b.get("annotation")
        if isinstance(ann, bool) or not isinstance(ann, int | float) or not float(ann).is_integer():
            raise RowError(f"ground-truth boxes_3d[{n}]: `annotation` must be an annotation index, got {ann!r}")
        if n_annotations is not None and not 0 <= int(ann) < n_annotations:
            raise RowError(
                f"ground-truth boxes_3d[{n}]: annotation index {int(ann)} is not one of the row's "
                f"{n_annotations} annotation(s)"
            )
        try:
            corners = np.asarray(b.get("corners_cam"), dtype=np.float64)
        except (TypeError, ValueError):
            corners = np.empty(0)
        if corners.shape != (8, 3) or not np.all(np.isfinite(corners)):
            raise RowError(f"ground-truth boxes_3d[{n}]: `corners_cam` must be 8×3 finite metres")
    return value


def _calibration_inputs(batch: dict, i: int) -> tuple[np.ndarray, str, np.ndarray, np.ndarray] | None:
    """(depth_rel, kind, depth_metric, valid) of row i as LiftStage fuses them; None without depth_rel."""
    if "depth_rel" not in batch:
        return None
    valid = np.asarray(batch["valid_metric"][i], dtype=bool) & np.asarray(batch["valid_rel"][i], dtype=bool)
    return batch["depth_rel"][i], str(batch["depth_rel_kind"][i]), batch["depth_metric"][i], valid


def _box_metrics(scene: dict, gt_boxes: list[dict], R: np.ndarray, t: np.ndarray) -> dict:
    """Centre error (camera frame, m) and AABB IoU (scene world frame) of the boxes with GT."""
    by_instance = {o["instance"]: o for o in scene["objects"]}
    errs, ious, missing = [], [], 0
    for b in gt_boxes:
        obj = by_instance.get(int(b["annotation"]))
        aabb = obj.get("aabb") if obj else None
        if not aabb:
            missing += 1
            continue
        corners_cam = np.asarray(b["corners_cam"], dtype=np.float64)
        c_pred_cam = (np.asarray(aabb["center"], dtype=np.float64) - t) @ R  # Rᵀ(c − t)
        errs.append(metrics.box_center_error(c_pred_cam, corners_cam.mean(axis=0)))
        gc, gs = metrics.aabb_of_points(corners_cam @ R.T + t)
        ious.append(metrics.aabb_iou(aabb["center"], aabb["size"], gc, gs))
    return {
        "box_center_err_m": metrics.summarize(errs)["mean"],
        "box_iou": metrics.summarize(ious)["mean"],
        "n_boxes": len(errs),
        "n_boxes_missing": missing,
    }


def _points_depth_map(points_cam: np.ndarray, K: np.ndarray, H: int, W: int) -> np.ndarray:
    """(H, W) float32 planar depth of camera-frame points at the pixels K projects them to (0 = none).

    The lift back-projects pixel (i, j) with this K, so projecting its point returns (j, i) up to
    float32 rounding of the world coordinates; rounding to the nearest pixel recovers it.
    """
    uv, z = project(points_cam, K)
    ok = np.all(np.isfinite(uv), axis=1) & (z > 0)
    cols = np.rint(uv[ok, 0]).astype(np.int64)
    rows = np.rint(uv[ok, 1]).astype(np.int64)
    inside = (cols >= 0) & (cols < W) & (rows >= 0) & (rows < H)
    out = np.zeros((H, W), np.float32)
    out[rows[inside], cols[inside]] = z[ok][inside]
    return out


def evaluate_frame(batch: dict, i: int, scene: dict, filters: FilterConfig, chamfer_voxel_m: float) -> dict:
    """All metrics of one lifted frame against the ground truth carried by its row."""
    gt = _gt_of_row(batch, i)
    gdepth = gt["depth"]
    H, W = gdepth.shape
    out: dict = {"image_id": str(batch["image_id"][i]), "width": W, "height": H}

    vm = np.asarray(batch["valid_metric"][i], dtype=bool)
    raw = np.where(vm, np.asarray(batch["depth_metric"][i], dtype=np.float32), 0.0)
    if raw.shape != gdepth.shape:
        raise RowError(f"depth_metric {raw.shape} and ground-truth depth {gdepth.shape} differ")
    m = metrics.depth_metrics(raw, gdepth)
    out.update(raw_abs_rel=m["abs_rel"], raw_rmse=m["rmse"], raw_delta1=m["delta1"])
    out["raw_scale_err"] = metrics.scale_factor_error(raw, gdepth)

    cam = scene["camera"]
    R = np.asarray(cam["R"], dtype=np.float64)
    t = np.asarray(cam["t"], dtype=np.float64)
    coord = np.asarray(scene["coord"], dtype=np.float64)
    pred_cam = (coord - t) @ R  # the scene's points back in the camera frame: Rᵀ(P − t)

    # The scene's depth: its calibrated, filtered points at their pixels (float, from the points
    # rather than the stored uint16 `depth_mm`, which holds 0 beyond 65.535 m — counted apart).
    dep = _points_depth_map(pred_cam, np.asarray(cam["K"]), H, W)
    m = metrics.depth_metrics(dep, gdepth)
    out.update(
        depth_abs_rel=m["abs_rel"],
        depth_rmse=m["rmse"],
        depth_delta1=m["delta1"],
        depth_coverage=m["coverage"],
    )
    out["depth_scale_err"] = metrics.scale_factor_error(dep, gdepth)
    out["depth_mm_beyond_range_px"] = int(np.count_nonzero((scene["depth_mm"] == 0) & (dep > 65.535)))

    cal = cam["calibration"]
    out["calib_method"] = cal.get("method")
    out["calib_scale"] = float(cal.get("scale", 1.0))
    out["calib_scale_err"] = float("nan")
    inputs = _calibration_inputs(batch, i)
    if inputs is not None and cal.get("method") not in (None, "metric_only"):
        rel, kind, _, valid = inputs
        try:  # the scale the same method (and trim) fits on the true depth: what a perfect metric map would give
            oracle = calibrate(
                rel, kind, gdepth, valid & (gdepth > 0), method=cal["method"], trim=float(cal.get("trim") or 0.0)
            )
            out["calib_scale_err"] = metrics.relative_error(out["calib_scale"], oracle.scale)
        except GeometryError as e:
            out["calib_scale_note"] = f"oracle fit failed: {e}"

    ke = metrics.intrinsics_errors(cam["K"], gt["K"], W, H)
    # fx and fy apart too: their mean (the table's `focal`) halves an error of one of them (QA)
    out.update({k: ke[k] for k in ("focal_rel", "fx_rel", "fy_rel", "pp_px", "hfov_deg", "vfov_deg")})

    out["gravity_method"] = cam.get("gravity_method")
    out["gravity_deg"] = out["gravity_roll_deg"] = out["gravity_pitch_deg"] = float("nan")
    if gt["g_cam"] is not None:
        ge = metrics.gravity_errors(np.asarray(cam["g_cam"]), gt["g_cam"])
        out["gravity_deg"] = ge["angle_deg"]
        out["gravity_roll_deg"], out["gravity_pitch_deg"] = ge["roll_deg"], ge["pitch_deg"]
    h_pred = cam.get("camera_height_m")
    out["camera_height_err_m"] = (
        float(h_pred) - gt["camera_height_m"]
        if h_pred is not None and gt["camera_height_m"] is not None
        else float("nan")
    )

    # Clouds: the scene's points in the camera frame against the true depth
    # back-projected with the true K, limited to the range the scene keeps (far points are cut
    # by design, not an error of the lift).
    gmask = (gdepth >= filters.near_m) & (gdepth <= filters.far_m)
    gt_cam, _, _ = backproject(gdepth, gt["K"], gmask)
    ch = metrics.chamfer_distance(pred_cam, gt_cam, chamfer_voxel_m)
    out.update(
        chamfer_cam_m=ch["chamfer"],
        chamfer_cam_accuracy_m=ch["accuracy"],
        chamfer_cam_completeness_m=ch["completeness"],
    )
    out["chamfer_world_m"] = float("nan")
    if gt["g_cam"] is not None:
        # Gravity frames with the camera at the origin: rotation errors count, the origin's height does not.
        R_gt = R_world_from_gravity(gt["g_cam"])
        ch = metrics.chamfer_distance(coord - t, gt_cam @ R_gt.T, chamfer_voxel_m)
        out["chamfer_world_m"] = ch["chamfer"]

    out.update(box_center_err_m=float("nan"), box_iou=float("nan"), n_boxes=0)
    if gt["boxes_3d"]:
        out.update(_box_metrics(scene, gt["boxes_3d"], R, t))
    out["n_points"] = int(len(coord))
    return out


def ablation_frame(batch: dict, i: int, trims: Sequence[float] = ABLATION_TRIMS) -> dict:
    """Calibrated-depth errors of row i for every fusion method fitting its relative kind × trims.

    Uses the same `calibrate` the lift stage calls, on the same inputs, before the lift's filters
    (so every method is scored on the same pixels). Returns {"method[ trim t]": {abs_rel, delta1,
    rmse, scale_err}} plus "metric_only" (the raw metric map).
    """
    gt = _gt_of_row(batch, i)["depth"]
    inputs = _calibration_inputs(batch, i)
    if inputs is None:
        raise RowError("ablation needs relative depth: the row has no depth_rel")
    rel, kind, met, valid = inputs
    out = {}
    raw = np.where(valid, met, 0.0)
    m = metrics.depth_metrics(raw, gt)
    out["metric_only"] = {
        "abs_rel": m["abs_rel"],
        "delta1": m["delta1"],
        "rmse": m["rmse"],
        "scale_err": metrics.scale_factor_error(raw, gt),
    }
    for method in METHODS_FOR_KIND[kind]:
        for trim in trims:
            name = method if trim == 0 else f"{method} trim {trim:g}"
            try:
                cal = calibrate(rel, kind, met, valid, method=method, trim=trim)
            except GeometryError as e:
                out[name] = {"error": str(e)}
                continue
            m = metrics.depth_metrics(cal.depth_m, gt)
            out[name] = {
                "abs_rel": m["abs_rel"],
                "delta1": m["delta1"],
                "rmse": m["rmse"],
                "scale_err": metrics.scale_factor_error(cal.depth_m, gt),
            }
    return out


# ------------------------------------------------------------------ the run
def summarize_frames(frames: Sequence[dict], keys: Sequence[str], signed: frozenset = SIGNED_KEYS) -> dict:
    """{key: {mean, median, n}} over the frames defining it; a signed key gives `abs_<key>` (of
    |value|) and `<key>_bias` (of the signed values) instead."""
    out = {}
    for k in keys:
        values = [f.get(k) for f in frames]
        if k in signed:
            out[f"abs_{k}"] = metrics.summarize(None if v is None else abs(v) for v in values)
            out[f"{k}_bias"] = metrics.summarize(values)
        else:
            out[k] = metrics.summarize(values)
    return out


def _batches(rows: list[dict], n: int):
    for start in range(0, len(rows), n):
        chunk = rows[start : start + n]
        yield {k: np.array([r[k] for r in chunk], dtype=object) for k in chunk[0]}


def evaluate(
    cfg: RunConfig,
    gt_manifest: str | Path,
    ablation: bool = False,
    frames: Sequence[str] | None = None,
    chamfer_voxel_m: float = CHAMFER_VOXEL_M,
    trims: Sequence[float] = ABLATION_TRIMS,
) -> dict:
    """Evaluate a config's stages on the frames of a ground-truth manifest, in process (no Ray).

    cfg: a run config; its `source` and `output` are ignored, the frames come from gt_manifest
    (either format, see load_gt_rows), `limit` applies. frames: fnmatch patterns on image_id
    (None = all). Returns a JSON-able report: {config_hash, gt, frames: [per-frame metrics],
    failed: [{image_id, error}], summary: {metric: {mean, median, n}} (a signed error as
    `abs_<metric>` of |error| and `<metric>_bias` of the signed values, see SIGNED_KEYS), ablation
    (if asked): {per_frame: {image_id: {method: metrics}}, summary: {method: {abs_rel, delta1,
    rmse, abs_scale_err, scale_err_bias: {mean, median, n}}}}, wall_s}. NaN (undefined) metrics
    are null.
    """
    t0 = time.time()
    if ablation and cfg.stages.relative_depth is None:
        raise ValueError("--ablation compares fusion methods: configure a stages.relative_depth to calibrate")
    files = file_columns(cfg)
    rows, categories = load_gt_rows(gt_manifest, files)
    if not categories and getattr(cfg.source, "categories", None):
        categories = _config_categories(cfg.source.categories)
    every = [str(r["image_id"]) for r in rows]
    if frames:
        rows = [r for r in rows if any(fnmatch.fnmatchcase(str(r["image_id"]), p) for p in frames)]
    if cfg.limit is not None:
        rows = rows[: cfg.limit]
    if not rows:
        which = f" matching {list(frames)}" if frames else ""
        # QA: a glob by a folder name (`SUN*`) matched nothing and the ids it should have used went unsaid.
        one_each: dict[str, str] = {}  # the first id of each source
        for image_id in every:
            one_each.setdefault(image_id.split("/", 1)[0], image_id)
        ids = f" (ids such as {some_names(list(one_each.values()))}; --frames globs match the whole id)"
        ids = ids if frames and every else ""
        raise ValueError(f"no frames to evaluate in {gt_manifest}{which}{ids}")
    # Rows the source already rejected (a malformed cell) fail with its reason, as in a run.
    failed = [{"image_id": str(r["image_id"]), "error": r["error"]} for r in rows if r.get("error")]
    rows = [r for r in rows if not r.get("error")]
    with tempfile.TemporaryDirectory(prefix="lift3d-eval-") as tmp:
        # Through the manifest source itself, so rows reach the stages exactly as in a run.
        man, cats = write_manifest(rows, Path(tmp), categories)
        table = manifest_rows(ManifestSource(path=str(man), categories=str(cats) if cats else None), None, files)
        check_read_columns(cfg, table.table, f"--gt {gt_manifest}")  # a typo failed every frame, exit 1 (QA)
        src_rows, categories = table.table.to_pylist(), table.categories or categories

    stages = [
        (n, build_stage(n, getattr(cfg.stages, n).model_dump(mode="json")))
        for n in STAGE_ORDER
        if getattr(cfg.stages, n) is not None
    ]
    filters = FilterConfig(**cfg.filters.model_dump())
    fusion = cfg.fusion
    lift = LiftStage(categories, fusion_method=fusion.method, fusion_trim=fusion.trim, filters=filters)
    decode = DecodeStage(cfg.decode.max_pixels, cfg.decode.resize_above_pixels)  # as the run's _decode step
    max_bytes = max_file_bytes(cfg.decode.max_pixels)

    per_frame, abl = [], {}
    for batch in _batches(src_rows, BATCH_ROWS):
        batch = fetch_batch(batch, cfg.storage_options, max_bytes=max_bytes, file_columns=files)
        batch = decode(batch)
        for _, stage in stages:
            batch = stage(batch)
        for i, scene, err in lift.scenes(batch):
            iid = str(batch["image_id"][i])
            if scene is None:
                failed.append({"image_id": iid, "error": err})
                if ablation and err.startswith("lift: "):
                    # Its depths arrived and the lift failed after them (a floor not found, too few points):
                    # the ablation scores the calibration, which needs neither (QA: such frames were left out).
                    with contextlib.suppress(RowError, GeometryError):
                        abl[iid] = ablation_frame(batch, i, trims)
                continue
            try:
                per_frame.append(evaluate_frame(batch, i, scene, filters, chamfer_voxel_m))
                if ablation:
                    abl[iid] = ablation_frame(batch, i, trims)
            except (RowError, GeometryError) as e:
                failed.append({"image_id": iid, "error": f"eval: {e}"})

    report = {
        "config_hash": config_hash(cfg),
        "gt": str(gt_manifest),
        "stages": {n: f"{getattr(cfg.stages, n).backend}" for n, _ in stages},
        "fusion": cfg.fusion.model_dump(),
        "frames": per_frame,
        "failed": failed,
        "summary": summarize_frames(per_frame, SUMMARY_KEYS),
    }
    if ablation:
        methods = list(dict.fromkeys(m for f in abl.values() for m in f))
        report["ablation"] = {
            "per_frame": abl,
            "summary": {
                m: summarize_frames([f[m] for f in abl.values() if m in f], ABLATION_KEYS, ABLATION_SIGNED)
                for m in methods
            },
        }
    report["wall_s"] = time.time() - t0
    return _nan_to_none(report)


# ------------------------------------------------------------------ output
def _fmt(v: object, spec: str) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    if isinstance(v, (int, float)):
        return format(v, spec)
    return str(v)


def format_report(report: dict, per_frame: bool = True) -> list[tuple[str, list[str], list[list[str]]]]:
    """The report as (title, headers, rows) tables: per-frame metrics with mean/median, ablation."""
    heads = ["frame"] + [h for _, h, _ in TABLE_COLUMNS]
    body = []
    if per_frame:
        for f in report["frames"]:
            body.append([f["image_id"]] + [_fmt(f.get(k), s) for k, _, s in TABLE_COLUMNS])
    summary = report["summary"]
    for stat in ("mean", "median"):  # of |error| for the signed columns (of the value for the others)
        body.append(
            [f"{stat} |·|"]
            + [
                _fmt(summary[f"abs_{k}"][stat], s.lstrip("+")) if k in SIGNED_KEYS else _fmt(summary[k][stat], s)
                for k, _, s in TABLE_COLUMNS
            ]
        )
    body.append(
        ["bias (signed mean)"]
        + [_fmt(summary[f"{k}_bias"]["mean"], s) if k in SIGNED_KEYS else "" for k, _, s in TABLE_COLUMNS]
    )
    # Columns are summarised over the frames that define them (a camera height needs a known floor,
    # a box error annotated frames): how many each is of.
    body.append(
        ["frames (n)"] + [str(summary[f"abs_{k}" if k in SIGNED_KEYS else k]["n"]) for k, _, _ in TABLE_COLUMNS]
    )
    tables = [("lift3d eval", heads, body)]
    if report.get("ablation"):
        rows = []
        for m, s in report["ablation"]["summary"].items():
            rows.append(
                [
                    m,
                    _fmt(s["abs_rel"]["mean"], ".4f"),
                    _fmt(s["abs_rel"]["median"], ".4f"),
                    _fmt(s["delta1"]["mean"], ".3f"),
                    _fmt(s["rmse"]["mean"], ".3f"),
                    _fmt(s["abs_scale_err"]["mean"], ".4f"),
                    _fmt(s["scale_err_bias"]["mean"], "+.4f"),
                    str(s["abs_rel"]["n"]),
                ]
            )
        tables.append(
            (
                "fusion ablation (calibrated depth before filtering)",
                [
                    "method",
                    "AbsRel mean",
                    "AbsRel median",
                    "δ1 mean",
                    "RMSE m",
                    "|scale err| mean",
                    "scale bias",
                    "frames",
                ],
                rows,
            )
        )
    return tables


def print_report(report: dict, per_frame: bool = True) -> None:
    """Print the report's tables with rich (plain text when the output is not a terminal)."""
    from rich.console import Console
    from rich.table import Table
    from rich.text import Text

    console = Console(width=250)
    for title, heads, rows in format_report(report, per_frame):
        table = Table(title=title, show_lines=False)
        for k, h in enumerate(heads):
            table.add_column(h, justify="left" if k == 0 else "right", no_wrap=True)
        for r in rows:
            table.add_row(*(Text(c) for c in r))  # as text: an id like `scan [v2]` is no markup
        console.print(table)
    for f in report["failed"]:
        line = Text("failed", style="red")
        line.append(f" {f['image_id']}: {f['error']}")  # plain: `[fx, fy, cx, cy]` in a reason stays
        console.print(line, highlight=False)
    n_ok, n_failed = len(report["frames"]), len(report["failed"])
    console.print(f"{n_ok} frame(s) evaluated, {n_failed} failed, {report['wall_s']:.1f}s", highlight=False)


def eval_command(
    config: Path,
    gt: str | Path,
    out_json: str | Path | None,
    ablation: bool,
    set_: list[str],
    frames: list[str] | None = None,
) -> int:
    """`lift3d eval CONFIG --gt MANIFEST [--json OUT] [--ablation] [--set k=v] [--frames GLOB]`.

    Prints the tables, writes the JSON report when asked, and returns the exit code: 0 when every
    frame was evaluated, 1 when some failed (or none did) or a model would not load (as `lift3d run`),
    2 for a bad config or manifest.
    """
    import sys

    try:
        cfg = load_config(config, set_)
        if out_json is not None:
            out_json = json_report_path(str(out_json))
        report = evaluate(cfg, gt, ablation=ablation, frames=frames or None)
    except BackendUnavailable as e:
        print(f"a model stage could not start: {e}", file=sys.stderr)
        return 1
    except (ConfigError, ValueError) as e:
        print(str(e), file=sys.stderr)
        return 2
    why = None
    if out_json is not None:  # before the tables: what printing does cannot lose the report
        written, why = write_json_report(Path(out_json), json.dumps(report, indent=1, allow_nan=False))
    print_report(report)
    if why:
        print(f"--json {out_json}: the report could not be written there ({why}); it is in {written}", file=sys.stderr)
        return 2
    if out_json is not None:
        print(f"report written to {out_json}")
    return 0 if report["frames"] and not report["failed"] else 1
