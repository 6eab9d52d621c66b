"""`lift3d report`: the quality of a root's scenes where no ground truth exists.

A run over COCO or a folder of photos has no depth to compare with, but its objects have sizes the
world agrees on: people are about 1.7 m tall, dining tables 0.75 m, buses 3 m. The report puts the
lifted heights of each category (`objects.json` `height_m`, the box's extent along world z) beside
such typical heights, so a scale that is off (a metric model that reads indoor photos 30 % too far
away) shows as every category coming out too tall or too short. From the index it also reports,
for every committed scene, the distributions of the camera height, the calibration scale and its
residual, and how the floor and gravity were found.

Objects whose 2D box touches the image border are left out of the comparison by default: only
part of them is in the picture, so their height is a lower bound. Frustum boxes (boxes-only
annotations lifted without masks) are left out as well: the frustum of the 2D box between the
near and far depths inside it reaches the background behind the object, so its height is an upper
bound, often several times the object's (a bed 4 m "tall" on the ground-truth depth of SUN RGB-D
frames); comparing it would blame a right metric scale. Occlusion cannot be told from
the outputs and biases heights low as well; the medians are a sanity check, not a measurement.

The typical heights (`PRIORS`) are rough figures for whole, upright objects (standard furniture
and vehicle dimensions, adult body height); categories whose height depends on pose or which vary
too widely (food, balls, skis, birds, boats) have none. Give your own table with `priors=`.
"""

from __future__ import annotations

import json
import math
from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from pipeline.storage import Root, open_root
from pipeline.writer import OBJECTS_FILE, UNINDEXED_NOTE, no_run_json, read_index_and_unindexed, read_run_json


@dataclass(frozen=True)
class HeightPrior:
    """Typical height of a whole upright object of a category, metres: most lie in [low, high]."""

    low: float
    typical: float
    high: float


def _p(low: float, typical: float, high: float) -> HeightPrior:
    return HeightPrior(low, typical, high)


# COCO-2017 category names (Objects365 shares many; names are matched without case). Rough, for a
# sanity check: see the module doc.
PRIORS: dict[str, HeightPrior] = {
    "person": _p(1.0, 1.7, 1.95),  # low end: seated people
    "bicycle": _p(0.9, 1.05, 1.25),
    "car": _p(1.35, 1.5, 1.95),
    "motorcycle": _p(1.0, 1.15, 1.45),
    "bus": _p(2.8, 3.1, 4.4),  # to double-deckers
    "train": _p(3.4, 4.0, 4.8),
    "truck": _p(2.0, 3.0, 4.2),
    "traffic light": _p(0.6, 0.9, 1.3),  # the signal head
    "fire hydrant": _p(0.5, 0.75, 1.0),
    "stop sign": _p(0.6, 0.75, 0.95),  # the sign face
    "bench": _p(0.4, 0.8, 1.0),
    "cat": _p(0.2, 0.28, 0.45),
    "dog": _p(0.3, 0.55, 0.85),
    "horse": _p(1.4, 1.9, 2.4),  # withers to head up
    "sheep": _p(0.6, 0.85, 1.1),
    "cow": _p(1.2, 1.45, 1.8),
    "elephant": _p(2.2, 3.0, 4.0),
    "zebra": _p(1.2, 1.6, 2.1),
    "giraffe": _p(4.0, 5.0, 5.8),
    "backpack": _p(0.35, 0.45, 0.6),
    "handbag": _p(0.2, 0.3, 0.45),
    "suitcase": _p(0.45, 0.65, 0.8),
    "bottle": _p(0.15, 0.25, 0.35),
    "wine glass": _p(0.15, 0.2, 0.25),
    "cup": _p(0.07, 0.1, 0.15),
    "bowl": _p(0.05, 0.08, 0.15),
    "chair": _p(0.75, 0.9, 1.1),
    "couch": _p(0.7, 0.85, 1.0),
    "potted plant": _p(0.2, 0.5, 1.5),
    "bed": _p(0.4, 0.9, 1.4),  # with or without a headboard
    "dining table": _p(0.4, 0.75, 0.8),  # coffee tables too
    "toilet": _p(0.7, 0.78, 0.85),
    "tv": _p(0.35, 0.6, 1.0),
    "laptop": _p(0.2, 0.24, 0.3),  # open
    "microwave": _p(0.25, 0.3, 0.4),
    "oven": _p(0.5, 0.9, 1.0),
    "toaster": _p(0.18, 0.2, 0.25),
    "refrigerator": _p(1.4, 1.75, 1.95),
    "vase": _p(0.15, 0.3, 0.6),
}

BORDER_PX = 2.0  # a 2D box this close to the image edge is cut off by it
MIN_INLIERS = 30  # fewer points than this give no height worth comparing
FALLBACK_BOXES = "boxes with a reason (objects.json says it)"
QUANTILES = (0.1, 0.25, 0.5, 0.75, 0.9)


def load_priors(path: str | Path) -> dict[str, HeightPrior]:
    """A priors table from JSON or YAML: ``{name: [low, typical, high]}`` or
    ``{name: {low, typical, high}}`` (metres). Raises ValueError naming a bad entry."""
    import yaml

    try:
        text = Path(path).read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise ValueError(f"{path}: not a text (UTF-8) JSON or YAML file ({e})") from None
    try:
        data = yaml.safe_load(text)  # JSON is YAML
    except yaml.YAMLError as e:  # a bug's exit 3 before (QA)
        raise ValueError(f"{path}: not valid JSON or YAML ({' '.join(str(e).split())})") from None
    if not isinstance(data, Mapping):
        raise ValueError(f"{path}: a priors table maps category names to [low, typical, high]")
    out: dict[str, HeightPrior] = {}
    for name, v in data.items():
        vals = [v.get(k) for k in ("low", "typical", "high")] if isinstance(v, Mapping) else v
        try:
            low, typical, high = (float(x) for x in vals)
        except (TypeError, ValueError):
            raise ValueError(f"{path}: {name!r} needs [low, typical, high] in metres, got {v!r}") from None
        if not 0 < low <= typical <= high or not math.isfinite(high):
            raise ValueError(f"{path}: {name!r} needs 0 < low <= typical <= high, got {v!r}")
        out[str(name)] = HeightPrior(low, typical, high)
    return out


def _quantiles(values: np.ndarray) -> dict[str, float | None]:
    v = values[np.isfinite(values)]
    if v.size == 0:
        return {f"p{round(q * 100)}": None for q in QUANTILES}
    return {f"p{round(q * 100)}": float(x) for q, x in zip(QUANTILES, np.quantile(v, QUANTILES), strict=True)}


def _column(index: pa.Table, name: str) -> np.ndarray:
    if name not in index.column_names:
        return np.array([], np.float64)
    return np.array([np.nan if x is None else x for x in index[name].to_pylist()], np.float64)


def _scene_stats(index: pa.Table) -> dict[str, Any]:
    """Distributions over every committed scene, from the index alone."""
    out: dict[str, Any] = {"scenes": index.num_rows}
    for col in ("camera_height_m", "scale", "calibration_abs_rel", "n_points", "n_objects"):
        v = _column(index, col)
        out[col] = {"n": int(np.isfinite(v).sum()), **_quantiles(v)}
    for col in ("origin_method", "gravity_method"):
        if col in index.column_names:
            out[col] = dict(Counter(str(x) for x in index[col].to_pylist()).most_common())
    skipped = np.nan_to_num(_column(index, "n_skipped_annotations"))
    # Annotations a scene could not use (a 3-number bbox, an unknown category, a broken RLE): the
    # image is lifted, the object is not; each scene's camera.json names them and why.
    out["skipped_annotations"] = {"annotations": int(skipped.sum()), "scenes": int(np.count_nonzero(skipped))}
    return out


def _sample(index: pa.Table, max_scenes: int) -> pa.Table:
    """At most max_scenes rows, spread over the root: ordered by the hash that ends every scene
    folder's name (sha1 of the image id), so the same root always gives the same sample."""
    if max_scenes <= 0 or index.num_rows <= max_scenes:
        return index
    dirs = index["scene_dir"].to_pylist()
    order = sorted(range(len(dirs)), key=lambda i: (dirs[i].rsplit("-", 1)[-1], dirs[i]))
    return index.take(pa.array(sorted(order[:max_scenes])))


def _read_objects(
    root: Root, scene_dirs: list[str], chunk: int, tick: Callable[[int], None]
) -> tuple[dict[str, list], Counter]:
    """objects.json of each scene folder (several at a time on object stores); unreadable ones
    are counted by reason and skipped."""
    got: dict[str, list] = {}
    failed: Counter = Counter()
    for start in range(0, len(scene_dirs), chunk):
        part = scene_dirs[start : start + chunk]
        paths = {f"{d}/{OBJECTS_FILE}": d for d in part}
        try:
            blobs = root.read_many(paths)
        except (OSError, ValueError):  # one missing file fails a batched read: go one by one
            blobs = {}
            for p in paths:
                try:
                    blobs[p] = root.read_bytes(p)
                except (OSError, ValueError) as e:
                    failed[f"{OBJECTS_FILE} unreadable ({type(e).__name__})"] += 1
        for p, blob in blobs.items():
            try:
                objs = json.loads(blob)
            except ValueError:
                failed[f"{OBJECTS_FILE} is not JSON"] += 1
                continue
            if isinstance(objs, list):
                got[paths[p]] = objs
            else:
                failed[f"{OBJECTS_FILE} is not a list"] += 1
        tick(len(part))
    return got, failed


def _cut_off(bbox: object, width: float, height: float) -> bool | None:
    """Whether a COCO [x, y, w, h] box reaches the image border (unknown image size: False); None
    when the box is not four finite numbers."""
    if not (isinstance(bbox, list | tuple) and len(bbox) == 4):
        return None
    if not all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in bbox):
        return None
    if not (width > 0 and height > 0):
        return False
    x, y, w, h = (float(v) for v in bbox)
    return x <= BORDER_PX or y <= BORDER_PX or x + w >= width - BORDER_PX or y + h >= height - BORDER_PX


def _key(name: str) -> str:
    """Category names compared without case or extra spaces: Objects365 writes "Dining Table"."""
    return " ".join(name.lower().split())


def _category_rows(
    heights: dict[tuple[Any, str], list[float]], priors: Mapping[str, HeightPrior], min_objects: int
) -> list[dict]:
    """One row per category, keyed (category id, name): two categories of one name (Roboflow exports
    number a supercategory and its class alike) are two rows, each named with its id (QA: one merged row)."""
    by_key = {_key(k): v for k, v in priors.items()}
    names = Counter(name for _, name in heights)
    rows = []
    for (cid, name), hs in heights.items():
        v = np.asarray(hs, np.float64)
        q = _quantiles(v)
        shown = f"{name} (id {cid})" if names[name] > 1 else name
        row: dict[str, Any] = {"category": shown, "category_id": cid, "n": int(v.size), **q}
        prior = by_key.get(_key(name))
        if prior is not None:
            row["prior"] = {"low": prior.low, "typical": prior.typical, "high": prior.high}
            row["ratio"] = q["p50"] / prior.typical
            row["in_range"] = float(np.mean((v >= prior.low) & (v <= prior.high)))
            if v.size < min_objects:
                row["flag"] = "few"
            elif q["p50"] < prior.low:
                row["flag"] = "short"
            elif q["p50"] > prior.high:
                row["flag"] = "tall"
            else:
                row["flag"] = "ok"
        edges = np.linspace(0.0, max(float(np.max(v)), 1e-3) * 1.0001, 21)
        row["hist"] = {"edges_m": edges.round(4).tolist(), "counts": np.histogram(v, edges)[0].tolist()}
        rows.append(row)
    rows.sort(key=lambda r: (-r["n"], r["category"]))
    return rows


def report(
    output: str | Root,
    storage_options: dict | None = None,
    max_scenes: int = 20_000,
    priors: Mapping[str, HeightPrior] | None = None,
    min_objects: int = 5,
    include_cut_off: bool = False,
    progress: bool = True,
    include_frustum: bool = False,
) -> dict[str, Any]:
    """The quality report of a root's committed scenes (see the module doc), as a JSON-able dict.

    max_scenes: objects are read from at most this many scenes (a fixed spread-out sample; 0 =
    all); the scene distributions always cover every committed scene. min_objects: a category with
    fewer compared objects is flagged "few" and left out of the overall scale ratio.
    include_cut_off: also compare objects whose 2D box touches the image border. include_frustum: also
    compare frustum boxes (module doc: their heights are upper bounds).
    Raises FileNotFoundError for a root without run.json.
    """
    root = open_root(output, storage_options)
    if read_run_json(root) is None:
        raise FileNotFoundError(no_run_json(root))
    priors = PRIORS if priors is None else priors
    index, unindexed = read_index_and_unindexed(root)
    if index.num_rows:
        # One row per image (the latest, should a retried task have listed an image again).
        last = {iid: n for n, iid in enumerate(index["image_id"].to_pylist())}
        index = index.take(pa.array(sorted(last.values())))
    sample = _sample(index, max_scenes)
    dirs = sample["scene_dir"].to_pylist() if sample.num_rows else []
    tick, stop = _progress(len(dirs)) if progress and len(dirs) > 200 else (lambda n: None, lambda: None)
    try:
        objects, failed = _read_objects(root, dirs, chunk=256, tick=tick)
    finally:
        stop()

    size = {}
    if sample.num_rows and "width" in sample.column_names and "height" in sample.column_names:
        for d, w, h in zip(dirs, sample["width"].to_pylist(), sample["height"].to_pylist(), strict=True):
            size[d] = (float(w or 0), float(h or 0))
    counts: Counter = Counter({"objects": 0, "compared": 0})  # in the JSON even when none
    methods: Counter = Counter()
    heights: dict[tuple[Any, str], list[float]] = {}  # (category id, name) -> heights
    for d, objs in objects.items():
        w, h = size.get(d, (0.0, 0.0))
        for o in objs:
            if not isinstance(o, Mapping):
                counts["not an object record"] += 1
                continue
            counts["objects"] += 1
            hm = o.get("height_m")
            if not isinstance(hm, int | float) or not math.isfinite(hm):
                counts["no height"] += 1
                continue
            # A frustum box (boxes-only annotations) keeps no points of its own: its height comes
            # from the depths inside the 2D box, so the point count does not apply. Its reason says
            # why it is one (the box_masks stage returned an empty mask, QA: such boxes were counted
            # as "no height", and --include-frustum left them out).
            if o.get("box_method") == "frustum":
                if not include_frustum:
                    counts["frustum boxes"] += 1
                    continue
            elif o.get("reason"):  # a box from too few points, or from the trimming's fallback
                counts[FALLBACK_BOXES] += 1
                continue
            else:
                n_pts = o.get("n_inliers") if o.get("n_inliers") is not None else o.get("n_points")
                if not isinstance(n_pts, int | float) or n_pts < MIN_INLIERS:
                    counts[f"fewer than {MIN_INLIERS} points"] += 1
                    continue
            cut = _cut_off(o.get("bbox_xywh"), w, h)
            if cut is None:
                counts["2D box unreadable"] += 1
                continue
            if cut and not include_cut_off:
                counts["cut off by the image border"] += 1
                continue
            counts["compared"] += 1
            methods[str(o.get("box_method"))] += 1
            cid = o.get("category_id")
            cid = cid if cid is None or type(cid) in (int, str) else str(cid)  # a key, whatever the file holds
            heights.setdefault((cid, str(o.get("category"))), []).append(float(hm))

    rows = _category_rows(heights, priors, min_objects)
    ratios = [r["ratio"] for r in rows if "ratio" in r and r["flag"] != "few"]
    overall = None
    if ratios:
        overall = {
            "median_ratio": float(np.median(ratios)),
            "categories": len(ratios),
            "objects": int(sum(r["n"] for r in rows if "ratio" in r and r["flag"] != "few")),
        }
    return {
        "output": str(root),
        "unindexed_scenes": unindexed,
        "scenes": _scene_stats(index),
        "objects": {
            "sampled_scenes": len(dirs),
            "read_scenes": len(objects),
            "unreadable_scenes": dict(failed),
            **{k: int(v) for k, v in counts.items()},
            "box_methods": dict(methods.most_common()),
            "include_cut_off": include_cut_off,
            "include_frustum": include_frustum,
        },
        "categories": rows,
        "height_ratio": overall,
    }


def _progress(total: int):
    from pipeline.progress import progress_bar

    p, task = progress_bar("reading objects", "scenes", total, counts=False)
    return (lambda n: p.update(task, advance=n)), p.stop


def _num(v: float | None, fmt: str) -> str:
    return "—" if v is None else format(v, fmt)


def format_report(rep: Mapping[str, Any]) -> str:
    """The report as text: scene distributions, then one line per category."""
    s, o = rep["scenes"], rep["objects"]
    lines = [f"{rep['output']}: {s['scenes']} committed scenes"]
    if rep.get("unindexed_scenes"):
        lines.append("  note: " + UNINDEXED_NOTE.format(n=rep["unindexed_scenes"]))
    for col, label, fmt in (
        ("camera_height_m", "camera height m", ".2f"),
        ("scale", "calibration scale", ".3g"),
        ("calibration_abs_rel", "calibration AbsRel", ".3f"),
        ("n_points", "points per scene", ".0f"),
    ):
        d = s.get(col) or {}
        if d.get("n"):
            lines.append(
                f"  {label:<20} median {_num(d['p50'], fmt)}  p10–p90 {_num(d['p10'], fmt)}–{_num(d['p90'], fmt)}"
                f"  ({d['n']} scenes)"
            )
    for col in ("origin_method", "gravity_method"):
        if s.get(col):
            lines.append(f"  {col:<20} " + ", ".join(f"{k} {v}" for k, v in s[col].items()))
    sk = s.get("skipped_annotations") or {}
    if sk.get("annotations"):
        lines.append(
            f"  {'annotations skipped':<20} {sk['annotations']} in {sk['scenes']} scene(s): not lifted (broken or "
            "unknown; each scene's camera.json lists them under skipped_annotations, with the reason)"
        )
    fixed = ("objects", "compared", "sampled_scenes", "read_scenes")
    skipped = {k: v for k, v in o.items() if type(v) is int and k not in fixed}
    left_out = []  # how to bring back what was left out, where something was
    if o.get("cut off by the image border") and not o["include_cut_off"]:
        left_out.append("--include-cut-off")
    if o.get("frustum boxes"):
        left_out.append("--include-frustum (boxes-only annotations' frustum boxes: their heights are upper bounds)")
    cut = f" (to compare those too: {'; '.join(left_out)})" if left_out else ""
    lines.append(
        f"objects: {o.get('compared', 0)} compared of {o.get('objects', 0)} in {o['read_scenes']} scenes"
        + (f" (sampled {o['sampled_scenes']})" if o["sampled_scenes"] < s["scenes"] else "")
        + "".join(f"; {k} {v}" for k, v in skipped.items())
        + "".join(f"; unreadable: {k} {v}" for k, v in o["unreadable_scenes"].items())
        + cut
    )
    head = (
        f"  {'category':<16} {'n':>6} {'median':>7} {'p10–p90':>13} {'typical (range)':>19} {'ratio':>6} "
        f"{'in range':>8}  flag"
    )
    if rep["categories"]:  # a header over no rows read as a table left empty by mistake (QA)
        lines += [head, "  " + "-" * (len(head) - 2)]
    for r in rep["categories"]:
        pr = r.get("prior")
        typical = f"{pr['typical']:.2f} ({pr['low']:.2f}–{pr['high']:.2f})" if pr else "—"
        lines.append(
            f"  {r['category'][:16]:<16} {r['n']:>6} {_num(r['p50'], '.2f'):>7} "
            f"{_num(r['p10'], '.2f') + '–' + _num(r['p90'], '.2f'):>13} {typical:>19} "
            f"{_num(r.get('ratio'), '.2f'):>6} {_num(r.get('in_range'), '.0%'):>8}  {r.get('flag', '')}"
        )
    hr = rep["height_ratio"]
    if hr:
        n_cats = f"{hr['categories']} categor{'y' if hr['categories'] == 1 else 'ies'}"
        why = (
            "occlusion pulls it below 1"
            if hr["median_ratio"] <= 1
            else "above 1: taller than typical, as too large a depth scale makes them"
        )
        lines.append(
            f"median height / typical height over {n_cats} ({hr['objects']} objects): "
            f"{hr['median_ratio']:.2f} (1 = the typical sizes; {why})"
        )
    else:
        lines.append("no category has enough compared objects and a typical height to give an overall ratio")
    return "\n".join(lines)


__all__ = ["HeightPrior", "PRIORS", "load_priors", "report", "format_report"]
