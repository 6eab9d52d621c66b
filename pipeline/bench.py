"""`make bench` / `python -m pipeline.bench`: the CPU benchmark table of this machine.

Four parts, each in its own subprocess so that its thread settings and its peak RSS are its own:

  models   images/s of the model stages (hf Depth Anything V2 relative + metric, Depth Pro, SAM)
           through operators/backends, on tiny random-weight models (tests/tiny_models.py), with
           640×480 inputs: the numbers measure the stage and backend wrappers (resize, upsample,
           checks), not a real network.
  cpu      decoding and the CPU lifting stage (LiftStage.lift_row) in ms per megapixel per core,
           single-threaded, broken down by sub-step, against a plain NumPy reference (scale +
           back-projection + transform + colour gather) and the memory-bandwidth floor.
  e2e      images/s through Ray (runner.run, num_cpus=2) against a sequential in-process loop over
           the same batch functions (fetch → decode → stages → lift → write → commit), recorded from
           runner.build_dataset so the two cannot drift apart, on demo data; CPU time per image of
           every process involved, to separate Ray's own cost from contention on a shared machine.
  commits  loading 2 M committed ids on resume (commits.bench_load), before and after compaction.

Run it from the repository root (it imports tests.tiny_models). `--quick` is a smaller run.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.metadata as md
import json
import os
import platform
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import types
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # numpy loads inside the parts: `--help` and the JSON report do without it
    import numpy as np

REPO = Path(__file__).resolve().parents[1]
WIDTH, HEIGHT = 640, 480
MP = WIDTH * HEIGHT / 1e6

TARGET_LIFT_MS_PER_MP = 15.0  # per core, the whole lifting stage
ANCHOR_REFERENCE_MS_PER_MP = 56.0  # the plain-NumPy anchor
ANCHOR_FLOOR_MS_PER_MP = 1.6  # the memory-bandwidth floor
TARGET_RAY_SPEEDUP = 1.7  # Ray on 2 cores vs the sequential loop
MARKERS_REALISTIC = 125_000  # 2 M images in write tasks of 16 rows (RayConfig.rows_per_block default)

# Thread pools that read their size from the environment at import time.
SINGLE_THREAD_ENV = {
    name: "1"
    for name in (
        "OMP_NUM_THREADS",
        "OPENBLAS_NUM_THREADS",
        "MKL_NUM_THREADS",
        "VECLIB_MAXIMUM_THREADS",
        "NUMEXPR_NUM_THREADS",
    )
}


def sizes(quick: bool) -> dict:
    """How much work each part does; --quick keeps a run to about 1.5 minutes."""
    # e2e: blocks of the product's default size (ray.rows_per_block = 16), and enough of them that
    # both workers stay busy past the ramp-up; --quick uses blocks of 8.
    if quick:
        return dict(
            model_batches=1, batch=8, cpu_reps=3, e2e_n=32, e2e_rows=8, commit_ids=2_000_000, commit_markers=[1000]
        )
    return dict(
        model_batches=3, batch=8, cpu_reps=9, e2e_n=128, e2e_rows=16, commit_ids=2_000_000, commit_markers=[2000, 10000]
    )


# ----------------------------------------------------------------------------- small helpers
def rss_mib() -> float | None:
    """This process's resident set size now (VmRSS), or None off Linux."""
    try:
        with open("/proc/self/status") as f:
            return next(int(line.split()[1]) for line in f if line.startswith("VmRSS:")) / 1024.0
    except (OSError, StopIteration):
        return None


def reset_peak_rss() -> bool:
    """Reset VmHWM to the current RSS (Linux ≥ 4.0: `5` into /proc/self/clear_refs)."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def peak_rss_mib() -> float:
    """This process's own peak resident set size: VmHWM where /proc has it (ru_maxrss would include
    the spawning process's high-water mark, which Linux carries across fork + exec)."""
    try:
        with open("/proc/self/status") as f:
            return next(int(line.split()[1]) for line in f if line.startswith("VmHWM:")) / 1024.0
    except (OSError, StopIteration):
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def timed(fn: Callable[[], object], reps: int, warmup: int = 1) -> tuple[float, float]:
    """Median (wall seconds, CPU seconds of this process) of fn over `reps` calls, after `warmup`.

    CPU time counts every thread of this process and none of the other processes on the machine,
    so it stays comparable when other jobs share the cores (wall time does not).
    """
    for _ in range(warmup):
        fn()
    walls, cpus = [], []
    for _ in range(max(1, reps)):
        w, c = time.perf_counter(), time.process_time()
        fn()
        walls.append(time.perf_counter() - w)
        cpus.append(time.process_time() - c)
    return statistics.median(walls), statistics.median(cpus)


class Laps:
    """Consecutive (wall, CPU) intervals: each lap(name) records the time since the previous one."""

    def __init__(self) -> None:
        self.T: dict[str, tuple[float, float]] = {}
        self.last = (time.perf_counter(), time.process_time())

    def lap(self, name: str) -> None:
        now = (time.perf_counter(), time.process_time())
        self.T[name] = (now[0] - self.last[0], now[1] - self.last[1])
        self.last = now


def load_average() -> float | None:
    """The 1-minute load average (runnable processes), to flag runs on a busy machine."""
    try:
        return os.getloadavg()[0]
    except OSError:
        return None


def limit_threads() -> str:
    """Pin this process to one thread per library; returns what was done, for the table.

    The BLAS/OpenMP pools were sized by SINGLE_THREAD_ENV before numpy was imported (the parent
    sets it on this subprocess); OpenCV has its own pool, and threadpoolctl (when installed)
    re-limits any BLAS pool that ignored the environment.
    """
    import cv2

    cv2.setNumThreads(1)
    done = [f"env {'/'.join(k.split('_')[0] for k in SINGLE_THREAD_ENV)}=1", "cv2.setNumThreads(1)"]
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        done.append("threadpoolctl not installed")
    else:
        threadpool_limits(1)
        done.append("threadpoolctl limits=1")
    return ", ".join(done)


def object_column(values: list):
    from operators.stages.base import object_column as column

    return column(values)


def machine() -> dict:
    """CPU model, cores, memory and the versions that matter for these numbers."""
    model = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    usable = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    try:
        mem_gib = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    except (ValueError, OSError, AttributeError):
        mem_gib = float("nan")
    quota = None
    try:
        raw = Path("/sys/fs/cgroup/cpu.max").read_text().split()
        if raw and raw[0] != "max":
            quota = round(int(raw[0]) / int(raw[1]), 2)
    except (OSError, ValueError, IndexError):
        pass
    vers = {"python": platform.python_version()}
    for pkg in ("numpy", "opencv-python-headless", "torch", "transformers", "ray", "pyarrow"):
        try:
            vers[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            pass
    return {
        "cpu": model,
        "cores": os.cpu_count(),
        "usable_cores": usable,
        "cgroup_cpu_quota": quota,
        "mem_gib": round(mem_gib, 1),
        "os": f"{platform.system()} {platform.release()}",
        "versions": vers,
    }


# ----------------------------------------------------------------------------- part: models
def part_models(work: Path, q: dict) -> dict:
    """Per-stage images/s of the hf backends on tiny random-weight models, 640×480 inputs."""
    import numpy as np
    import torch

    from operators.geometry.synthetic import make_scene
    from operators.stages.models import build_stage

    try:
        from tests import tiny_models
    except ImportError as e:
        raise SystemExit(f"models part: run from the repository root, it builds tests/tiny_models.py ({e})") from None

    folder = work / "tiny_models"
    t = time.perf_counter()
    paths = {
        "da_rel": tiny_models.build_depth_anything(folder / "da_rel"),
        "da_metric": tiny_models.build_depth_anything(folder / "da_metric", metric=True),
        "depth_pro": tiny_models.build_depth_pro(folder / "depth_pro"),
        "sam": tiny_models.build_sam(folder / "sam"),
    }
    build_s = time.perf_counter() - t
    bs = q["batch"]
    scenes = [make_scene(seed=s, width=WIDTH, height=HEIGHT, n_objects=3) for s in range(4)]
    images = [scenes[i % len(scenes)].rgb for i in range(bs)]
    boxes_only = [json.dumps(scenes[i % len(scenes)].coco_annotations(boxes_only=True)) for i in range(bs)]

    def batch() -> dict:
        return {
            "image_id": np.array([f"bench/{i}" for i in range(bs)], dtype=object),
            "image": object_column(images),
            "annotations": np.array(boxes_only, dtype=object),  # the SAM stage rewrites these
            "error": np.array([""] * bs, dtype=object),
        }

    specs = [
        ("relative_depth", "Depth Anything V2 (relative)", paths["da_rel"]),
        ("metric_depth", "Depth Anything V2 (metric)", paths["da_metric"]),
        ("intrinsics", "Depth Pro (K + metric depth)", paths["depth_pro"]),
        ("box_masks", "SAM ViT (3 boxes per image)", paths["sam"]),
    ]
    rows = []
    for stage_name, label, path in specs:
        spec = {"backend": "hf", "model": str(path), "batch_size": bs}
        t = time.perf_counter()
        stage = build_stage(stage_name, spec)
        load_s = time.perf_counter() - t
        holder: dict = {}

        def call(stage=stage, holder=holder) -> None:
            holder["out"] = stage(batch())

        per_batch, cpu_batch = timed(call, q["model_batches"])
        errors = [e for e in holder["out"]["error"] if e]
        backend = stage.model
        net = _forward_only_s(backend, images)
        rows.append(
            {
                "stage": stage_name,
                "model": label,
                "model_input": _model_input(backend),
                "params": sum(p.numel() for p in backend.model.parameters()),
                "load_s": round(load_s, 3),
                "images_per_s": bs / per_batch,
                "ms_per_image": 1000 * per_batch / bs,
                "cpu_ms_per_image": 1000 * cpu_batch / bs,
                "net_ms_per_image": None if net is None else 1000 * net / bs,
                "errors": errors[:2],
            }
        )
    return {
        "torch_threads": torch.get_num_threads(),
        "batch": bs,
        "build_models_s": round(build_s, 2),
        "rows": rows,
        "peak_rss_mib": peak_rss_mib(),
    }


def _model_input(backend) -> str:
    """The (h × w) the network sees for a 640×480 image."""
    from operators.backends.hf import keep_aspect_size

    fam = getattr(backend, "family", "")
    if fam == "depth_anything" and getattr(backend, "keep_aspect", False):
        h, w = keep_aspect_size(HEIGHT, WIDTH, backend.target_hw, backend.multiple)
        return f"{h}×{w}"
    if hasattr(backend, "target_hw"):
        return f"{backend.target_hw[0]}×{backend.target_hw[1]}"
    if hasattr(backend, "size"):
        return f"{backend.size}×{backend.size} (padded)"
    return "?"


def _forward_only_s(backend, images) -> float | None:
    """Median seconds of the depth network alone on the batch (no pre/post-processing)."""
    prepare = getattr(backend, "_prepare", None)
    if prepare is None:
        return None
    torch = backend.torch
    x = torch.stack([prepare(im) for im in images]).to(backend.device, backend.dtype)
    with torch.inference_mode():
        return timed(lambda: backend.model(pixel_values=x), 3)[0]


# ----------------------------------------------------------------------------- part: cpu
OBJECTS_SPEC = (
    ("chair", "box", (-1.2, 3.2), 0.3, (0.5, 0.5, 0.9), (150, 90, 40)),
    ("dining table", "box", (0.6, 4.0), -0.2, (1.4, 0.8, 0.75), (170, 130, 80)),
    ("person", "cylinder", (1.9, 5.5), 0.0, (0.22, 1.7), (200, 90, 70)),
)


def lift_scene():
    """The 640×480 scene of tests/unit/test_lift_synthetic.py (3 objects, roll 4°, pitch 18°)."""
    from operators.geometry.synthetic import SceneObject, make_scene

    objects = tuple(SceneObject(*o) for o in OBJECTS_SPEC)
    return make_scene(
        seed=3, width=WIDTH, height=HEIGHT, camera_height_m=1.6, roll_deg=4.0, pitch_deg=18.0, objects=objects
    )


def lift_batch(s, annotations: list | None) -> dict:
    """One row as the lift stage receives it: relative (scale-invariant, ×1/3) + noisy metric depth
    (5 % noise, 1.5 px blur, like the demo), K, given gravity and the scene's COCO annotations."""
    from operators.geometry.synthetic import noisy_metric, relative_from_metric

    rel, _ = relative_from_metric(s.depth_m, s.valid, "scale_invariant_depth", 3.0)
    metric = noisy_metric(s.depth_m, s.valid, rel_noise=0.05, blur_px=1.5, rng=7)
    return row_batch("synthetic/3", s.rgb, s.K, rel, s.valid, metric, s.valid, s.g_cam, annotations or [])


def row_batch(image_id: str, rgb, K, rel, valid_rel, metric, valid_metric, g_cam, annotations: list) -> dict:
    """A one-row batch as the lift stage receives it: scale-invariant relative depth, metric depth, K,
    gravity given (method "input") and COCO annotations."""
    import numpy as np

    one = lambda v: object_column([v])  # noqa: E731
    return {
        "image_id": np.array([image_id], dtype=object),
        "image": one(rgb),
        "K": one(K),
        "depth_rel": one(rel),
        "valid_rel": one(valid_rel),
        "depth_rel_kind": np.array(["scale_invariant_depth"], dtype=object),
        "depth_metric": one(metric),
        "valid_metric": one(valid_metric),
        "g_cam": one(g_cam),
        "gravity_method": np.array(["input"], dtype=object),
        "annotations": np.array([json.dumps(annotations)], dtype=object),
        "error": np.array([""], dtype=object),
    }


def box_mask(depth: np.ndarray, K: np.ndarray, corners_cam: np.ndarray) -> np.ndarray:
    """(H, W) bool: the pixels whose back-projected depth (metres, 0 = none) lies inside the box of
    corners_cam (8, 3) OpenCV camera metres (rgbd_readers._box_corners' order: corner 0 minus corners
    1, 2 and 4 spans the three axes)."""
    import numpy as np

    from operators.geometry.projection import backproject_map

    P = backproject_map(depth, K).astype(np.float64)
    c = corners_cam.mean(axis=0)
    inside = depth > 0
    for k in (1, 2, 4):
        axis = corners_cam[0] - corners_cam[k]
        half = np.linalg.norm(axis) / 2
        inside &= np.abs((P - c) @ (axis / (2 * half))) <= half
    return inside


def real_frames(shared: Path) -> list[tuple[str, list[dict], dict]]:
    """The SUN RGB-D frames of the shared data with 3D labels, as (image_id, categories, {variant:
    batch}) for LiftStage.lift_row: their Kinect depth as metric depth and, ×1/3, as scale-invariant
    relative depth (the calibration's scale is 3 exactly, so the cost is the real depth's: its holes,
    noise and object shapes), K and gravity from the labels; variants "none" (no annotations),
    "boxes" (the frames' 2D boxes, boxes-only: frustum boxes) and "masks" (each labelled object's
    pixels, those whose depth falls inside its 3D box, as RLE). [] when the data is not there."""
    import cv2
    import numpy as np
    from pycocotools import mask as mask_utils

    from operators.backends.input import decode_depth
    from pipeline.eval import convert_rgbd_manifest

    manifest = shared / "rgbd_manifest.json"
    if not manifest.is_file():
        return []
    rows, categories = convert_rgbd_manifest(manifest)
    out = []
    for row in rows:
        if not row["image_id"].startswith("mmdet3d_sunrgbd_tests/") or not row.get("boxes_3d"):
            continue
        rgb = cv2.cvtColor(cv2.imread(row["image"], cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        depth = decode_depth(Path(row["depth"]).read_bytes(), row["depth_scale"])
        K = np.asarray(row["K"], dtype=np.float64)
        valid = depth > 0
        masks = []
        for ann, b3d in zip(row["annotations"], row["boxes_3d"], strict=True):
            inside = box_mask(depth, K, np.asarray(b3d["corners_cam"]))
            if not inside.any():
                continue
            rle = mask_utils.encode(np.asfortranarray(inside.astype(np.uint8)))
            masks.append({**ann, "segmentation": {"size": rle["size"], "counts": rle["counts"].decode()}})
        boxes = [{**a, "segmentation": []} for a in row["annotations"]]
        rel, g_cam = depth / np.float32(3), np.asarray(row["g_cam"], dtype=np.float64)
        batches = {
            variant: row_batch(row["image_id"], rgb, K, rel, valid, depth, valid, g_cam, anns)
            for variant, anns in (("none", []), ("boxes", boxes), ("masks", masks))
        }
        out.append((row["image_id"], categories, batches))
    return out


def many_polygons(categories: list, width: int, height: int, n: int) -> list:
    """n COCO polygon annotations (ellipses of 12-28 vertices, 30-150 px across, seed 0) over a
    width × height image, for the per-object cost of a crowded image (COCO averages ~7 objects, some
    images hold dozens): they outline regions of the scene, not its objects, which costs the same."""
    import numpy as np

    rng = np.random.default_rng(0)
    anns = []
    for k in range(n):
        w, h = rng.uniform(30, 150, 2)
        x, y = rng.uniform(0, width - w), rng.uniform(0, height - h)
        t = np.sort(rng.uniform(0, 2 * np.pi, int(rng.integers(12, 29))))
        poly = np.c_[x + w / 2 * (1 + np.cos(t)), y + h / 2 * (1 + np.sin(t))].ravel()
        cat = categories[k % len(categories)]["id"]
        seg = [poly.tolist()]
        anns.append({"id": k + 1, "category_id": cat, "segmentation": seg, "bbox": [x, y, w, h], "iscrowd": 0})
    return anns


def lift_substeps(batch: dict, stage) -> dict[str, tuple[float, float]]:
    """(wall, CPU) seconds of each sub-step of LiftStage.lift_row on row 0, calling the same geometry
    functions in the same order as operators/stages/lift.py and operators/geometry/lift.py (keep in step)."""
    import numpy as np

    from operators.geometry import annotations as ann_geo
    from operators.geometry import filters, kernels
    from operators.geometry.boxes import object_boxes
    from operators.geometry.gravity import R_world_from_gravity, frame_from_heights
    from operators.geometry.lift import fuse_depth
    from operators.geometry.projection import ray_grid

    laps = Laps()
    rgb = batch["image"][0]
    K = np.asarray(batch["K"][0], dtype=np.float64)
    H, W = rgb.shape[:2]
    valid_rel = np.asarray(batch["valid_rel"][0], dtype=bool)
    valid = np.asarray(batch["valid_metric"][0], dtype=bool) & valid_rel
    depth_m, dvalid, cal = fuse_depth(
        batch["depth_rel"][0],
        str(batch["depth_rel_kind"][0]),
        batch["depth_metric"][0],
        valid,
        method=stage.fusion_method,
        trim=stage.fusion_trim,
        valid_rel=valid_rel,
    )
    laps.lap("fuse (calibrate, 2 compiled passes)")

    cfg = stage.filters
    keep = np.empty((H, W), bool)
    kernels.keep_mask(depth_m, dvalid, float(cfg.near_m), float(cfg.far_m), keep)
    laps.lap("keep mask (valid, range)")
    keep &= ~filters.depth_edges(depth_m, keep, cfg.edge_rtol, cfg.edge_method)
    laps.lap("depth edges (planar)")
    keep &= ~filters.flying_pixels(depth_m, keep, cfg.flying_rtol)
    laps.lap("flying pixels (5×5 median test)")

    n = int(np.count_nonzero(keep))
    g = np.asarray(batch["g_cam"][0], dtype=np.float64)
    R = R_world_from_gravity(g)
    xr, yr = ray_grid(K, H, W)
    coord, normal = np.empty((n, 3), np.float32), np.empty((n, 3), np.float32)
    color, pixel, normal_class = np.empty((n, 3), np.uint8), np.empty(n, np.int32), np.empty(n, np.uint8)
    cos_up = np.float32(np.cos(np.radians(15.0)))
    up_z = np.empty(n + 1, np.float32)
    R32 = R.astype(np.float32)
    _, n_up = kernels.lift_points(
        depth_m, keep, xr, yr, R32, rgb, cos_up, coord, normal, color, pixel, normal_class, depth_m, up_z
    )
    laps.lap("lift points (back-project, normals, rotate, gather)")
    frame = frame_from_heights(coord[:, 2], None, g, R, "input", floor_z=up_z[:n_up])
    coord[:, 2] += np.float32(frame.t[2])
    laps.lap("world frame (gravity given: floor height)")

    anns = json.loads(batch["annotations"][0] or "[]")
    known = stage.cat_index.keys() if stage.categories else None
    decoded = ann_geo.decode_instances(anns, H, W, known)
    laps.lap("annotations: decode RLE")
    imap, ignore = ann_geo.rasterize(decoded, H, W)
    table = ann_geo.category_index_table(decoded, stage.cat_index)
    instance, _segment = ann_geo.label_pixels(imap, ignore, pixel, table)
    laps.lap("annotations: rasterize + label")

    object_boxes(
        coord, instance, stage.min_object_points, camera_center=frame.t, pixel_angle_rad=1.0 / min(K[0, 0], K[1, 1])
    )
    laps.lap("3D boxes (object_boxes)")

    frame.record()
    cal.record()
    depth_out = np.empty((H, W), np.float32)
    kernels.kept_depth(depth_m, keep, depth_out)
    kernels.depth_millimetres(depth_out, np.empty((H, W), np.uint16))
    laps.lap("records + depth out + depth_mm")
    return laps.T


def reference_lift(rgb, depth_rel, scale: float, valid, K, R, t):
    """The plain, straightforward NumPy reference: scale the relative map, back-project every pixel
    (meshgrid), move the valid ones to the world and gather their colours (float64 meshgrid maths,
    as such code is usually written)."""
    import numpy as np

    d = depth_rel * scale
    h, w = d.shape
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    x = (u - K[0, 2]) / K[0, 0] * d
    y = (v - K[1, 2]) / K[1, 1] * d
    points = np.stack([x, y, d], axis=-1).reshape(-1, 3)
    m = valid.reshape(-1)
    world = points[m] @ R.T + t
    colours = rgb.reshape(-1, 3)[m]
    return world, colours


def memory_bandwidth_gbs() -> float:
    """Single-thread copy bandwidth, GB/s, counting bytes read + written (256 MiB buffers)."""
    import numpy as np

    src = np.ones(2**28 // 8, np.float64)
    dst = np.empty_like(src)
    np.copyto(dst, src)
    best = float("inf")
    for _ in range(5):  # the best run: other jobs on the machine only ever slow a copy down
        t = time.perf_counter()
        np.copyto(dst, src)
        best = min(best, time.perf_counter() - t)
    return 2 * src.nbytes / best / 1e9


@contextlib.contextmanager
def _png_decoder_off():
    """decode_image and the input backend's depth maps without operators/stages/png.py: the PNGs go
    to Pillow and OpenCV, as before it."""
    from operators.backends import input as input_backend
    from operators.stages import decode

    saved = decode.decode_png, input_backend.decode_png
    decode.decode_png = input_backend.decode_png = lambda *a, **k: None
    try:
        yield
    finally:
        decode.decode_png, input_backend.decode_png = saved


def part_cpu(work: Path, q: dict) -> dict:
    threads = limit_threads()
    import cProfile
    import pstats

    import cv2
    import numpy as np

    from operators.backends.input import decode_depth
    from operators.stages.decode import decode_image
    from operators.stages.lift import LiftStage
    from operators.stages.png import decode_png
    from pipeline.storage import open_root
    from pipeline.writer import write_scene

    reps = q["cpu_reps"]
    rows: list[dict] = []

    def add(group: str, name: str, wall_cpu: tuple[float, float], megapixels: float = MP, **extra) -> None:
        wall, cpu = wall_cpu
        rows.append(
            {
                "group": group,
                "step": name,
                "cpu_ms": 1000 * cpu,
                "wall_ms": 1000 * wall,
                "ms_per_mp": 1000 * cpu / megapixels,  # CPU time: per core, whatever else runs
                "wall_ms_per_mp": 1000 * wall / megapixels,
                **extra,
            }
        )

    # --- decode
    s = lift_scene()
    bgr = cv2.cvtColor(s.rgb, cv2.COLOR_RGB2BGR)
    encoded = {
        "PNG (synthetic render, cv2 default level)": cv2.imencode(".png", bgr)[1].tobytes(),
        "JPEG q90 (synthetic render)": cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes(),
    }
    shared = Path(os.environ.get("LIFT3D_SHARED_DATA", REPO.parent / "shared" / "data"))
    real = {
        "JPEG (COCO photo 000000142238)": shared / "coco_panopticapi_sample/sample_data/input_images/000000142238.jpg",
        "PNG (COCO photo 000000039769)": shared / "coco_hf_transformers_39769/000000039769.png",
    }
    for name, path in real.items():
        if path.is_file():
            encoded[name] = path.read_bytes()  # read in place, never copied into the repo
    for name, data in encoded.items():
        rgb, _, _ = decode_image(data)
        mp = rgb.shape[0] * rgb.shape[1] / 1e6
        add(
            "decode",
            f"decode {name} {rgb.shape[1]}×{rgb.shape[0]}",
            timed(lambda d=data: decode_image(d), reps),
            mp,
            bytes=len(data),
        )
        if decode_png(data) is not None:  # the same file through Pillow, as before operators/stages/png.py
            with _png_decoder_off():
                add("decode", f"  … by Pillow (no ISA-L path) {name}", timed(lambda d=data: decode_image(d), reps), mp)
    depth_png = cv2.imencode(".png", np.clip(np.round(s.depth_m * 1000), 0, 65535).astype(np.uint16))[1].tobytes()
    add(
        "decode",
        "decode depth PNG 16-bit (mm)",
        timed(lambda: decode_depth(depth_png, 1000.0), reps),
        bytes=len(depth_png),
    )
    if decode_png(depth_png) is not None:
        with _png_decoder_off():
            add("decode", "  … by OpenCV (no ISA-L path)", timed(lambda: decode_depth(depth_png, 1000.0), reps))

    # --- the lifting stage
    stage = LiftStage(categories=s.categories, fusion_method="mean_ratio")
    masks = lift_batch(s, s.coco_annotations())
    # The whole stage and its sub-steps alternate, call by call, so that both see the same spells of
    # a shared machine: timed one after the other, the whole read 17.5 ms beside sub-steps summing
    # 11.6 in one run (0.6-1.7 ms apart in others).
    scene = stage.lift_row(masks, 0)  # warm-up
    lift_substeps(masks, stage)
    whole_walls, whole_cpus = [], []
    steps: dict[str, list[tuple[float, float]]] = {}
    for _ in range(reps):
        w, c = time.perf_counter(), time.process_time()
        stage.lift_row(masks, 0)
        whole_walls.append(time.perf_counter() - w)
        whole_cpus.append(time.process_time() - c)
        for k, v in lift_substeps(masks, stage).items():
            steps.setdefault(k, []).append(v)
    whole = (statistics.median(whole_walls), statistics.median(whole_cpus))
    add(
        "lift",
        "LiftStage.lift_row (whole stage, masks)",
        whole,
        points=len(scene["coord"]),
        objects=len(scene["objects"]),
    )
    medians = {k: (statistics.median(w for w, _ in v), statistics.median(c for _, c in v)) for k, v in steps.items()}
    for k, v in medians.items():
        add("lift_step", k, v)
    add(
        "lift_step",
        "sum of sub-steps",
        (sum(w for w, _ in medians.values()), sum(c for _, c in medians.values())),
    )

    from operators.geometry.gravity import floor_plane_frame

    pts = scene["coord"]  # any (N, 3) cloud of this size: the RANSAC cost depends on its sample
    cam_pts = (pts - np.asarray(scene["camera"]["t"], np.float32)) @ np.asarray(scene["camera"]["R"], np.float32)
    cam_nrm = scene["normal"] @ np.asarray(scene["camera"]["R"], np.float32)
    add(
        "lift_alt",
        "world frame, floor_plane RANSAC (no gravity) + refit on all points",
        timed(lambda: floor_plane_frame(cam_pts, cam_nrm, None, stage.filters.gravity_sample, seed=0), reps),
    )
    boxes_only = lift_batch(s, s.coco_annotations(boxes_only=True))
    add(
        "lift_alt",
        "lift_row, boxes-only annotations (frustum boxes)",
        timed(lambda: stage.lift_row(boxes_only, 0), reps),
    )
    bare = lift_batch(s, [])
    no_annotations = timed(lambda: stage.lift_row(bare, 0), reps)
    add("lift_alt", "lift_row, no annotations", no_annotations)

    def crowded(label: str, batch: dict) -> dict:
        """A row for a batch of many annotations, with its per-object cost over none."""
        n = len(stage.lift_row(batch, 0)["objects"])
        wall_cpu = timed(lambda: stage.lift_row(batch, 0), reps)
        add("lift_alt", label.format(n=n), wall_cpu, per_object_ms=1000 * (wall_cpu[1] - no_annotations[1]) / max(n, 1))
        return batch

    many = crowded(
        "lift_row, {n} polygon annotations (regions of the same scene)",
        lift_batch(s, many_polygons(s.categories, WIDTH, HEIGHT, 20)),
    )
    # The same 20 regions as boxes only (segmentation [], as a boxes-only dataset such as Objects365
    # without a box-prompted segmenter): each gets a frustum box.
    boxes = [{**a, "segmentation": [], "area": a["bbox"][2] * a["bbox"][3]} for a in json.loads(many["annotations"][0])]
    crowded("lift_row, {n} boxes-only annotations (frustum boxes, the same regions)", lift_batch(s, boxes))

    # --- the real frames: SUN RGB-D's Kinect depth and its labelled objects (module doc of real_frames)
    real = real_frames(shared)
    if real:
        real_stage = LiftStage(categories=real[0][1], fusion_method="mean_ratio")
        labels = {
            "none": "no annotations",
            "boxes": "boxes-only annotations (their 2D boxes: frustum boxes)",
            "masks": "masks (each labelled object's pixels inside its 3D box)",
        }
        for variant, label in labels.items():
            walls, cpus, mps, points, objects = [], [], [], 0, 0
            for _iid, _cats, batches in real:
                b = batches[variant]
                lifted = real_stage.lift_row(b, 0)
                points += len(lifted["coord"])
                objects += len(lifted["objects"])
                wall, cpu = timed(lambda b=b: real_stage.lift_row(b, 0), reps)
                walls.append(wall)
                cpus.append(cpu)
                image = b["image"][0]
                mps.append(image.shape[0] * image.shape[1] / 1e6)
            n = len(real)
            h, w = real[0][2]["none"]["image"][0].shape[:2]
            add(
                "lift_real",
                f"lift_row, {n} real SUN RGB-D frames ({w}×{h}), {label}",
                (sum(walls) / n, sum(cpus) / n),
                sum(mps) / n,
                note=f"{points // n} points and {objects / n:.2g} objects a frame",
            )

    # --- reference and floor
    rel = masks["depth_rel"][0]
    valid = s.valid
    R, t = s.R_world_from_cam, s.t_world_from_cam
    add(
        "reference",
        "plain NumPy: scale + back-project + transform + colour gather",
        timed(lambda: reference_lift(s.rgb, rel, 3.0, valid, s.K, R, t), reps),
    )
    gbs = memory_bandwidth_gbs()
    # Minimal traffic of the reference: depth f32 + valid u8 + RGB in; xyz f32 + RGB out.
    floor_bytes = 4 + 1 + 3 + 12 + 3
    # Minimal traffic of the whole stage: rel + metric f32, 2 masks, RGB in; coord + normal f32,
    # colour, instance + segment i32, depth_mm u16 out.
    stage_bytes = 4 + 4 + 2 + 3 + 12 + 12 + 3 + 8 + 2
    for label, nbytes in (("reference", floor_bytes), ("whole-stage", stage_bytes)):
        floor_s = nbytes * WIDTH * HEIGHT / (gbs * 1e9)
        add(
            "floor",
            f"memory-bandwidth floor, {label} traffic ({nbytes} B/px at {gbs:.1f} GB/s)",
            (floor_s, floor_s),
        )

    # --- writing one scene (npy ×5, depth PNG, two JSON files; each atomic + fsync)
    root = open_root(str(work / "write_bench"))
    index_row = write_scene(root, scene)
    add(
        "write",
        "write_scene (5 npy + depth PNG + 2 JSON, fsync'd)",
        timed(lambda: write_scene(root, scene), reps),
        bytes=index_row["bytes_written"],
    )

    # --- the synthetic renderer the tests and the demo draw their scenes with (not part of a run)
    add("render", f"synthetic scene render (make_scene, 3 objects) {WIDTH}×{HEIGHT}", timed(lift_scene, reps))

    profile = []
    if 1000 * whole[1] / MP > TARGET_LIFT_MS_PER_MP:
        prof = cProfile.Profile()
        prof.enable()
        for _ in range(3):
            stage.lift_row(masks, 0)
        prof.disable()
        st = pstats.Stats(prof)
        entries = sorted(st.stats.items(), key=lambda kv: kv[1][2], reverse=True)[:12]  # by own time
        for (file, line, fn), (_cc, ncalls, tottime, cumtime, _callers) in entries:
            where = f"{Path(file).parent.name}/{Path(file).name}:{line}" if line else "builtin"
            profile.append(
                {
                    "function": fn,
                    "where": where,
                    "own_ms": 1000 * tottime / 3,
                    "cum_ms": 1000 * cumtime / 3,
                    "calls": ncalls // 3,
                }
            )
    return {
        "threads": threads,
        "image": f"{WIDTH}×{HEIGHT}",
        "megapixels": MP,
        "bandwidth_gbs": gbs,
        "rows": rows,
        "whole_ms_per_mp": 1000 * whole[1] / MP,
        "profile": profile,
        "peak_rss_mib": peak_rss_mib(),
    }


# ----------------------------------------------------------------------------- part: e2e
def e2e_config(data: Path, output: Path, rows_per_block: int | None = None) -> dict:
    """The demo's config (pipeline/demo.py) on the bench's demo data, Ray on 2 CPUs."""
    from pipeline.demo import demo_config

    raw = demo_config(data, output)
    raw["ray"]["num_cpus"] = 2
    if rows_per_block:
        raw["ray"]["rows_per_block"] = rows_per_block
    return raw


class PlanRecorder:
    """Stands in for `ray.data` while runner.build_dataset runs and records its map_batches calls, so
    the sequential loop runs exactly the batch functions, with exactly the arguments, of the Ray job."""

    class ActorPoolStrategy:
        def __init__(self, **_kwargs) -> None:
            pass

    def __init__(self) -> None:
        self.steps: list[tuple[object, dict, dict | None]] = []
        self.context = types.SimpleNamespace()  # the Dataset's DataContext: execution settings, no step

    def from_arrow(self, _table):
        return self

    def repartition(self, *_args, **_kwargs):
        return self

    def map_batches(self, fn, *, fn_kwargs=None, fn_constructor_kwargs=None, **_options):
        self.steps.append((fn, dict(fn_kwargs or {}), fn_constructor_kwargs))
        return self

    def __getattr__(self, name: str):
        raise AttributeError(
            f"runner.build_dataset calls ray.data / Dataset.{name}, which pipeline/bench.py's PlanRecorder "
            "does not know: add it there so the sequential loop still mirrors the Ray job"
        )


def record_plan(cfg, plan) -> PlanRecorder:
    """runner.build_dataset(cfg, plan) against a PlanRecorder, which is returned. Real Ray is never imported."""
    from pipeline import runner

    rec = PlanRecorder()
    fake = types.ModuleType("ray")
    fake.data = rec
    saved = sys.modules.get("ray")
    sys.modules["ray"] = fake
    try:
        runner.build_dataset(cfg, plan)
    finally:
        if saved is None:
            del sys.modules["ray"]
        else:
            sys.modules["ray"] = saved
    return rec


def recorded_steps(cfg, plan) -> list[tuple[str, Callable[[dict], dict]]]:
    """(label, batch → batch) for every map_batches of runner.build_dataset, in order; actor stages
    are constructed once here, as an actor would be."""
    from pipeline import heap, runner

    rec = record_plan(cfg, plan)
    calls = []
    for fn, kwargs, ctor in rec.steps:  # runner._run_steps: its steps one by one, to time each
        if fn is runner._run_steps:
            heap.keep_freed(kwargs["heap_keep_mib"])  # as _run_steps sets it in the Ray worker
        calls += [(f, kw, None) for f, kw in kwargs["steps"]] if fn is runner._run_steps else [(fn, kwargs, ctor)]
    steps = []
    for fn, kwargs, ctor in calls:
        label = str((ctor or kwargs).get("name") or getattr(fn, "__name__", "step").strip("_"))
        if ctor is not None:
            obj = fn(**ctor)
            steps.append((label, lambda b, obj=obj, kw=kwargs: obj(b, **kw)))
        else:
            steps.append((label, lambda b, fn=fn, kw=kwargs: fn(b, **kw)))
    return steps


def part_e2e_seq(work: Path, q: dict) -> dict:
    """The Ray job's own batch functions (recorded from runner.build_dataset), called one block after
    another in this one process."""
    threads = limit_threads() if os.environ.get("OMP_NUM_THREADS") == "1" else "library defaults"
    if os.environ.get("OMP_NUM_THREADS") == "1" and hasattr(os, "sched_setaffinity"):
        # One core: the scene writes run in a thread beside the lift (runner._lift_write), which on a
        # free second core made "one sequential loop" use ~1.1 cores. A copy runs on a core of its own.
        cores = sorted(os.sched_getaffinity(0))
        core = cores[(q.get("copy") or 0) % len(cores)]
        os.sched_setaffinity(0, {core})
        threads += f", pinned to core {core}"
    import numpy as np

    from pipeline import runner
    from pipeline.config import RunConfig

    data = work / "demo"
    tag = "seq_1t" if os.environ.get("OMP_NUM_THREADS") == "1" else "seq_mt"
    tag += f"_copy{q['copy']}" if q.get("copy") is not None else ""
    cfg = RunConfig.model_validate(e2e_config(data, work / f"{tag}_out", q.get("rows_per_block")))
    warm_cfg = RunConfig.model_validate(e2e_config(data, work / f"{tag}_warmup", q.get("rows_per_block")))
    plan = runner.plan_input(cfg, False, False)
    warm_plan = runner.plan_input(warm_cfg, False, False)
    table = plan.table
    steps = recorded_steps(cfg, plan)
    warm_steps = recorded_steps(warm_cfg, warm_plan)
    bs = cfg.ray.rows_per_block
    statuses: list[str] = []

    def run_block(tbl, steps, times: dict | None) -> None:
        batch = {c: np.array(tbl[c].to_pylist(), dtype=object) for c in tbl.column_names}
        laps = Laps()
        for name, fn in steps:
            batch = fn(batch)
            laps.lap(name)
        if times is not None:
            for k, (_w, c) in laps.T.items():
                times[k] = times.get(k, 0.0) + c
            statuses.extend(batch["status"])

    run_block(table.slice(0, bs), warm_steps, None)  # imports and caches, into another output root
    times: dict[str, float] = {}
    start_epoch = time.time()
    t0, c0 = time.perf_counter(), time.process_time()
    for start in range(0, table.num_rows, bs):
        run_block(table.slice(start, bs), steps, times)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    n = table.num_rows
    return {
        "threads": threads,
        "n": n,
        "ok": sum(1 for s in statuses if s == "ok"),
        "rows_per_block": bs,
        "steps": [name for name, _ in steps],
        "wall_s": wall,
        "window": [start_epoch, start_epoch + wall],  # the timed loop, epoch seconds
        "cpu_s": cpu,
        "images_per_s": n / wall,
        "cpu_ms_per_image": 1000 * cpu / n,
        # What one core would do if it had nothing else to run: the comparable number on a busy machine.
        "images_per_cpu_s": n / cpu,
        "cpu_ms_per_image_by_step": {k: 1000 * v / n for k, v in times.items()},
        "peak_rss_mib": peak_rss_mib(),
    }


class MemorySampler(threading.Thread):
    """Peak summed RSS and PSS of this process and all its descendants (Ray's GCS, raylet, workers).

    PSS splits shared pages (the object store in /dev/shm, shared libraries) between the processes
    that map them, so its sum is the machine's real cost; the RSS sum counts them once per process.

    The sampler shares the machine with what it measures, so it is kept light: RSS (/proc/PID/statm)
    every `interval_s`, PSS (smaps_rollup, a walk of every page table: ~3 ms of kernel time a Ray
    process here) and the list of descendants every `pss_every`-th sample. Reading PSS every 0.5 s
    took ~9 % of a core during the Ray job, which its workers then lacked. Its own CPU is `cpu_s()`,
    taken out of the driver's in cpu_delta.
    """

    def __init__(self, interval_s: float = 0.5, pss_every: int = 4):
        super().__init__(daemon=True)
        self.interval_s = interval_s
        self.pss_every = pss_every
        self.stop_event = threading.Event()
        self.peak_rss = 0
        self.peak_pss = 0
        self.peak_procs = 0
        self.available = True
        self._cpu = 0.0  # this thread's CPU seconds so far (one float: read and written whole)

    def cpu_s(self) -> float:
        return self._cpu

    @staticmethod
    def processes() -> list:
        import psutil

        me = psutil.Process()
        return [me, *me.children(recursive=True)]

    def cpu_by_process(self) -> dict[int, tuple[str, float]] | None:
        """pid → (name, user + system CPU seconds) of this process ("driver", less this sampler's CPU)
        and its live descendants (Ray's GCS, raylet, workers titled ray::<task>, Ray Data's actors)."""
        try:
            import psutil
        except ImportError:
            return None
        me = os.getpid()
        out = {}
        for p in self.processes():
            try:
                ct = p.cpu_times()
                name = "driver" if p.pid == me else p.name()
            except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess):
                continue
            out[p.pid] = (name, ct.user + ct.system - (self.cpu_s() if p.pid == me else 0.0))
        return out

    @staticmethod
    def cpu_delta(before: dict | None, after: dict | None) -> dict[str, float] | None:
        """CPU seconds per process name between two cpu_by_process() snapshots (new processes in full)."""
        if before is None or after is None:
            return None
        out: dict[str, float] = {}
        for pid, (name, cpu) in after.items():
            # A worker is titled ray::<task> while it runs one and ray::IDLE between tasks.
            label = "Ray workers" if name.startswith(("ray::MapBatches", "ray::IDLE")) else name
            out[label] = out.get(label, 0.0) + cpu - (before[pid][1] if pid in before else 0.0)
        return dict(sorted(out.items(), key=lambda kv: -kv[1]))

    def sample(self, procs: list | None = None, pss: bool = True) -> tuple[int, int, int]:
        """(summed RSS, summed PSS or 0 when not pss, processes read) of procs (default: all now)."""
        import psutil

        rss = total_pss = n = 0
        for p in self.processes() if procs is None else procs:
            try:
                if pss:
                    mi = p.memory_full_info()
                    total_pss += getattr(mi, "pss", mi.rss)
                else:
                    mi = p.memory_info()
            except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess):
                continue
            rss += mi.rss
            n += 1
        return rss, total_pss, n

    def run(self) -> None:
        try:
            import psutil  # noqa: F401
        except ImportError:
            self.available = False
            return
        k = 0
        procs: list = []
        while not self.stop_event.is_set():
            full = k % self.pss_every == 0
            if full:
                procs = self.processes()  # workers come and go: the list is refreshed with the PSS
            rss, pss, n = self.sample(procs, pss=full)
            self.peak_rss, self.peak_pss = max(self.peak_rss, rss), max(self.peak_pss, pss)
            self.peak_procs = max(self.peak_procs, n)
            k += 1
            self._cpu = time.thread_time()
            self.stop_event.wait(self.interval_s)

    def finish(self) -> dict:
        self.stop_event.set()
        self.join(timeout=10)
        if not self.available:
            return {"pss_mib": None, "rss_mib": None, "processes": None}
        return {
            "pss_mib": self.peak_pss / 2**20,
            "rss_mib": self.peak_rss / 2**20,
            "processes": self.peak_procs,
            "sampler_cpu_s": self.cpu_s(),
        }


def steady_span(times: list[float], counts: list[int], concurrency: int) -> float | None:
    """Images/s of a run whose commits (time, images) came from `concurrency` tasks at a time, once
    every one of them had committed its first block: the images of the commits after the first
    `concurrency` (in time order), over the time from the last of those to the last commit. None
    with too few commits.

    Counting from the first commit alone credits the other tasks' first blocks, all but done by
    then, to the window: two tasks in step over 8 blocks of 16 (commits in pairs at P, 2P, 3P, 4P)
    read 112 images in 3P, 17 % over their true 32 a period; counted from the second commit, 96 in 3P."""
    if concurrency < 1:
        raise ValueError(f"concurrency must be ≥ 1, got {concurrency}")
    order = sorted(range(len(times)), key=times.__getitem__)
    if len(order) <= concurrency:
        return None
    start = times[order[concurrency - 1]]
    span = times[order[-1]] - start
    if span <= 0:
        return None
    return sum(counts[i] for i in order[concurrency:]) / span


def steady_rate(output: Path, concurrency: int) -> float | None:
    """steady_span of a run's commit markers (start-up and ramp-up left out); concurrency: the
    write tasks that ran at once (the job's CPUs)."""
    from pipeline.commits import CommitLog
    from pipeline.storage import open_root

    t = CommitLog(open_root(str(output))).read_table(["key", "committed_at"])
    if t.num_rows == 0:
        return None
    g = t.group_by("key").aggregate([("committed_at", "min"), ("key", "count")])
    times = [x.timestamp() for x in g["committed_at_min"].to_pylist()]
    return steady_span(times, g["key_count"].to_pylist(), concurrency)


def part_e2e_ray(work: Path, q: dict) -> dict:
    os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    os.environ.setdefault("RAY_AUTH_MODE", "disabled")
    sampler = MemorySampler()
    sampler.start()
    import ray
    from ray.data import DataContext

    from pipeline import runner
    from pipeline.config import RunConfig
    from pipeline.storage import open_root
    from pipeline.writer import read_index

    data = work / "demo"
    t = time.perf_counter()
    ray.init(
        address="local",
        num_cpus=2,
        include_dashboard=False,
        log_to_driver=False,
        configure_logging=False,
        object_store_memory=runner.object_store_bytes(),  # as a run's private Ray (ulimit -v)
    )
    init_s = time.perf_counter() - t
    DataContext.get_current().enable_progress_bars = False  # this process is a script, not a library
    time.sleep(1.0)
    idle = sampler.sample()
    runs = []
    outputs = []
    for label in ("cold (first job after ray.init)", "warm (second job, same workers)"):
        out = work / f"ray_out_{len(runs)}"
        cfg = RunConfig.model_validate(e2e_config(data, out, q.get("rows_per_block")))
        before = sampler.cpu_by_process()
        s = runner.run(cfg, progress=False)
        by_proc = sampler.cpu_delta(before, sampler.cpu_by_process())
        cpu = None if by_proc is None else sum(by_proc.values())
        runs.append(
            {
                "run": label,
                "ok": s.ok,
                "failed": s.failed,
                "failures": dict(s.failures),
                "wall_s": s.wall_s,
                "images_per_s": s.ok / s.wall_s if s.wall_s else 0.0,
                "steady_images_per_s": steady_rate(out, int(cfg.ray.num_cpus)),
                # CPU of the driver and every Ray process (GCS, raylet, workers) over the job.
                "cpu_s": cpu,
                "cpu_ms_per_image": None if cpu is None or not s.ok else 1000 * cpu / s.ok,
                "cpu_ms_per_image_by_process": None
                if by_proc is None or not s.ok
                else {k: 1000 * v / s.ok for k, v in by_proc.items()},
            }
        )
        outputs.append(out)
    # What Ray's processes burn between jobs (heartbeats, metrics, Ray Data's actors), once warm.
    idle_s = 3.0
    before = sampler.cpu_by_process()
    time.sleep(idle_s)
    idle_cpu = sampler.cpu_delta(before, sampler.cpu_by_process())
    t = time.perf_counter()
    ray.shutdown()
    shutdown_s = time.perf_counter() - t
    mem = sampler.finish()

    index = read_index(open_root(str(outputs[0])))
    per_scene = index["bytes_written"].to_pylist() if index.num_rows else []
    files: dict[str, list[int]] = {}
    for path in (outputs[0] / "scenes").rglob("*"):
        if path.is_file():
            files.setdefault(path.name, []).append(path.stat().st_size)
    inputs = [p.stat().st_size for p in (data / "rgb").glob("*.png")] + [
        p.stat().st_size for p in (data / "depth").glob("*.png")
    ]
    n_points = index["n_points"].to_pylist() if index.num_rows else []
    return {
        "init_s": init_s,
        "shutdown_s": shutdown_s,
        "rows_per_block": cfg.ray.rows_per_block,
        "concurrency": int(cfg.ray.num_cpus),
        "runs": runs,
        "memory": {**mem, "idle_pss_mib": idle[1] / 2**20, "idle_rss_mib": idle[0] / 2**20},
        # Share of one core Ray's processes burn while no job runs (heartbeats, metrics, actors).
        "idle_cpu_pct_of_core": None if idle_cpu is None else 100 * sum(idle_cpu.values()) / idle_s,
        "driver_peak_rss_mib": peak_rss_mib(),
        "output": {
            "scenes": len(per_scene),
            "bytes_per_scene": statistics.mean(per_scene) if per_scene else None,
            "points_per_scene": statistics.mean(n_points) if n_points else None,
            "file_bytes": {k: statistics.mean(v) for k, v in sorted(files.items())},
            "input_bytes_per_scene": 2 * statistics.mean(inputs) if inputs else None,
        },
    }


# ----------------------------------------------------------------------------- part: commits
def part_commits(work: Path, q: dict) -> dict:
    from pipeline.commits import bench_load

    results = []
    for i, m in enumerate(q["commit_markers"]):
        last = i == len(q["commit_markers"]) - 1
        results.append(bench_load(q["commit_ids"], n_markers=m, compact=last))
    out = {"runs": results, "peak_rss_mib": peak_rss_mib()}
    if len(results) >= 2:
        a, b = results[0], results[-1]
        per_marker = (b["load_s"] - a["load_s"]) / (b["n_markers"] - a["n_markers"])
        out["per_marker_ms"] = 1000 * per_marker
        out["extrapolated_load_s"] = b["load_s"] + per_marker * (MARKERS_REALISTIC - b["n_markers"])
    return out


BIG_W, BIG_H = 4608, 3456  # 15.9 MP: just under decode.resize_above_pixels (16 MP), the largest image a stage sees


def next_image(stage, batch: dict, root) -> dict:
    """One more lift_row of batch row 0 and write_scene of it into root: the CPU ms of each, the kernel's
    share and minor page faults of both, and the RSS after."""
    from pipeline.writer import write_scene

    r0, c0 = resource.getrusage(resource.RUSAGE_SELF), time.process_time()
    scene = stage.lift_row(batch, 0)
    c1 = time.process_time()
    write_scene(root, scene)
    c2, r1 = time.process_time(), resource.getrusage(resource.RUSAGE_SELF)
    del scene
    return {
        "lift_cpu_ms": 1000 * (c1 - c0),
        "write_cpu_ms": 1000 * (c2 - c1),
        "sys_ms": 1000 * (r1.ru_stime - r0.ru_stime),
        "minor_faults": r1.ru_minflt - r0.ru_minflt,
        "rss_after_mib": rss_mib(),
    }


def part_big(work: Path, q: dict) -> dict:
    """Memory and time of the lifting stage and the writer on one image at the decode cap (16 MP)."""
    limit_threads()
    import numpy as np

    from operators.geometry.synthetic import SceneObject, make_scene
    from operators.stages.lift import LiftStage
    from pipeline import heap
    from pipeline.config import RayConfig
    from pipeline.storage import open_root
    from pipeline.writer import write_scene

    objects = tuple(SceneObject(*o) for o in OBJECTS_SPEC)
    s = make_scene(
        seed=3, width=BIG_W, height=BIG_H, camera_height_m=1.6, roll_deg=4.0, pitch_deg=18.0, objects=objects
    )
    batch = lift_batch(s, s.coco_annotations())
    stage = LiftStage(categories=s.categories, fusion_method="mean_ratio")
    stage.lift_row(lift_batch(lift_scene(), []), 0)  # compiled kernels loaded, imports done
    del s
    inputs = sum(v[0].nbytes for v in batch.values() if isinstance(v[0], np.ndarray))
    base = rss_mib()
    can_reset = reset_peak_rss()
    c0, t0 = time.process_time(), time.perf_counter()
    scene = stage.lift_row(batch, 0)
    cpu, wall = time.process_time() - c0, time.perf_counter() - t0
    lift_peak = peak_rss_mib()
    out_bytes = sum(v.nbytes for v in scene.values() if isinstance(v, np.ndarray))
    held = rss_mib()
    reset_peak_rss()
    c0 = time.process_time()
    row = write_scene(open_root(str(work / "big_write")), scene)
    write_cpu = time.process_time() - c0
    write_peak = peak_rss_mib()
    mp = BIG_W * BIG_H / 1e6
    n_points, written = int(len(scene["coord"])), row["bytes_written"]
    del scene, row
    # The next image of a worker: with glibc's defaults each array of this size is a fresh mapping,
    # faulted in page by page; with ray.heap_keep_mib the heap keeps what the last image freed.
    again = open_root(str(work / "big_write_again"))
    defaults = next_image(stage, batch, again)
    keep_mib = RayConfig().heap_keep_mib
    kept = None
    if heap.keep_freed(keep_mib):
        next_image(stage, batch, again)  # what the defaults gave back to the kernel comes into the heap once
        kept = next_image(stage, batch, again)
        kept["mib"] = keep_mib
    return {
        "next_image_defaults": defaults,
        "next_image_kept": kept,
        "image": f"{BIG_W}×{BIG_H}",
        "megapixels": mp,
        "points": n_points,
        "lift_cpu_ms": 1000 * cpu,
        "lift_wall_ms": 1000 * wall,
        "lift_ms_per_mp": 1000 * cpu / mp,
        "write_cpu_ms": 1000 * write_cpu,
        "inputs_mib": inputs / 2**20,
        "scene_mib": out_bytes / 2**20,
        "bytes_written_mib": written / 2**20,
        "rss_before_mib": base,
        "lift_peak_over_before_mib": (lift_peak - base) if can_reset and base is not None else None,
        "write_peak_over_held_mib": (write_peak - held) if can_reset and held is not None else None,
        "peak_rss_mib": max(lift_peak, write_peak),
    }


PARTS = {
    "models": part_models,
    "cpu": part_cpu,
    "e2e_seq": part_e2e_seq,
    "e2e_seq_threads": part_e2e_seq,
    "e2e_ray": part_e2e_ray,
    "commits": part_commits,
    "big": part_big,
}


# ----------------------------------------------------------------------------- driver
def run_part(
    name: str, work: Path, quick: bool, single_thread: bool, rows_per_block: int | None = None, copy: int | None = None
) -> dict:
    """Run one part in a fresh interpreter; returns its result dict, or {"error": ...}."""
    out = work / f"result_{name}{'' if copy is None else f'_copy{copy}'}.json"
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    env.setdefault("RAY_AUTH_MODE", "disabled")
    if single_thread:
        env.update(SINGLE_THREAD_ENV)
    cmd = [sys.executable, "-m", "pipeline.bench", "--part", name, "--work", str(work), "--out", str(out)]
    if quick:
        cmd.append("--quick")
    if rows_per_block:
        cmd += ["--rows-per-block", str(rows_per_block)]
    if copy is not None:
        cmd += ["--copy", str(copy)]
    before = other_processes_cpu()
    t = time.perf_counter()
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t
    after = other_processes_cpu()
    other = None
    if before is not None and after is not None and wall > 0:
        # CPU the rest of the machine used meanwhile, as a fraction of all cores.
        used = sum(cpu - before[key] for key, cpu in after.items() if key in before)
        other = max(0.0, used) / (wall * (os.cpu_count() or 1))
    if proc.returncode != 0 or not out.is_file():
        tail = (proc.stderr or proc.stdout or "").strip().splitlines()[-15:]
        return {"error": f"exit {proc.returncode}", "log": tail, "part_wall_s": wall, "other_load": other}
    res = json.loads(out.read_text())
    res["part_wall_s"] = wall
    res["other_load"] = other
    return res


def run_parallel_seq(work: Path, quick: bool, rows_per_block: int | None, copies: int) -> dict:
    """The sequential loop in `copies` independent processes at once (no Ray, nothing shared but the
    machine): how much faster two cores really run this work than one. On a VM whose two vCPUs
    share a physical core (or a CPU quota) this is well below 2×, and no scheduler can beat it."""
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(copies) as ex:
        futs = [ex.submit(run_part, "e2e_seq", work, quick, True, rows_per_block, i) for i in range(copies)]
        runs = [f.result() for f in futs]
    bad = [r for r in runs if "error" in r]
    if bad:
        return bad[0]
    start = min(r["window"][0] for r in runs)
    end = max(r["window"][1] for r in runs)
    overlap = max(0.0, min(r["window"][1] for r in runs) - max(r["window"][0] for r in runs))
    n = sum(r["n"] for r in runs)
    return {
        "copies": copies,
        "n": n,
        "wall_s": end - start,
        "images_per_s": n / (end - start),
        "overlap_frac": overlap / (end - start),
        "cpu_ms_per_image": sum(1000 * r["cpu_s"] for r in runs) / n,
        "part_wall_s": max(r["part_wall_s"] for r in runs),
        "other_load": None,  # each copy counts the other as "other": not measurable this way
    }


def _stream_loop(mib: int, seconds: float, core: int | None, out) -> None:
    """`a += 1` over a float32 array of mib MiB for `seconds`, pinned to core; puts the passes done."""
    import numpy as np

    if core is not None and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {core})
    a = np.ones(mib * 2**18, np.float32)
    passes = 0
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        a += 1
        passes += 1
    out.put(passes)


def streaming_scaling(sizes_mib: tuple[int, ...] = (4, 16, 64), seconds: float = 1.5) -> dict:
    """How much more streaming work two processes do than one, per array size (one array each): on a
    machine whose cores share an L3, arrays that overflow it together run at the speed of memory,
    which one core can nearly fill (docs/benchmarks.md, tenth session). It bears on the two-loop
    ceiling of a pipeline that touches tens of MB an image."""
    import multiprocessing as mp

    cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else list(range(os.cpu_count() or 1))
    ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
    l3 = None
    try:
        raw = Path("/sys/devices/system/cpu/cpu0/cache/index3/size").read_text().strip()
        l3 = int(raw[:-1]) / 1024 if raw.endswith("K") else int(raw) / 2**20
    except (OSError, ValueError):
        pass
    rows = []
    for mib in sizes_mib:
        work = {}
        for n in (1, 2):
            out = ctx.Queue()
            procs = [
                ctx.Process(target=_stream_loop, args=(mib, seconds, cores[i % len(cores)] if n > 1 else None, out))
                for i in range(n)
            ]
            for proc in procs:
                proc.start()
            work[n] = sum(out.get(timeout=seconds + 60) for _ in procs)
            for proc in procs:
                proc.join()
        rows.append({"mib": mib, "one": work[1], "two": work[2], "ratio": work[2] / max(work[1], 1)})
    return {"l3_mib": l3, "cores": len(cores), "sizes": rows}


def other_processes_cpu() -> dict[tuple[int, float], float] | None:
    """(pid, start time) → user + system CPU seconds of every user-space process but this one, or None
    without psutil. A part's own processes (its interpreter, Ray's GCS, raylet and workers) start after
    one snapshot and are gone by the next, so the processes in both are the others: jobs that ran
    before the part and still ran after it. Kernel threads are left out: the writeback our fsyncs
    cause runs in them (machine-wide /proc/stat counted it, and Ray's workers, as others' load)."""
    try:
        import psutil
    except ImportError:
        return None
    me = os.getpid()
    out = {}
    for p in psutil.process_iter():
        try:
            if p.pid == me or p.pid == 2 or p.ppid() == 2:  # kthreadd and its kernel threads
                continue
            ct = p.cpu_times()
            out[(p.pid, p.create_time())] = ct.user + ct.system
        except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess):
            continue
    return out


def fmt_table(headers: list[str], rows: list[list], right: set[int] | None = None) -> str:
    right = right if right is not None else set(range(1, len(headers)))
    cells = [[str(c) for c in r] for r in rows]
    widths = [max(len(h), *(len(r[i]) for r in cells)) if cells else len(h) for i, h in enumerate(headers)]

    def line(vals: list[str]) -> str:
        return "  ".join(
            v.rjust(w) if i in right else v.ljust(w) for i, (v, w) in enumerate(zip(vals, widths, strict=True))
        )

    out = [line(headers), line(["-" * w for w in widths])]
    out += [line(r) for r in cells]
    return "\n".join("  " + x for x in out)


def f1(x, nd: int = 1) -> str:
    return "-" if x is None else f"{x:.{nd}f}"


def report(results: dict, mach: dict, quick: bool, total_s: float) -> str:
    """The printed table: one section per part, then the verdicts against the targets."""
    lines: list[str] = []
    quota = f", cgroup quota {mach['cgroup_cpu_quota']} CPUs" if mach["cgroup_cpu_quota"] else ""
    lines.append(
        f"lift3d benchmark ({'quick' if quick else 'full'}) on {mach['cpu']}, {mach['cores']} cores "
        f"({mach['usable_cores']} usable{quota}), {mach['mem_gib']} GiB, {mach['os']}"
    )
    lines.append("  " + ", ".join(f"{k} {val}" for k, val in mach["versions"].items()))
    verdicts: list[str] = []
    busy = [n for n, r in results.items() if (r.get("other_load") or 0) > 0.1]
    if busy:
        lines.append(
            f"  WARNING: other processes used the CPUs during {', '.join(busy)} (see 'others' per part): "
            "wall times there are inflated; CPU-time columns are the comparable ones"
        )

    def ok(name: str) -> bool:
        r = results.get(name)
        if r is None:
            return False
        if "error" in r:
            lines.append(f"  part {name} FAILED ({r['error']}):")
            lines.extend("    " + x for x in r.get("log", []))
            return False
        return True

    def others(name: str) -> str:
        load = results.get(name, {}).get("other_load")
        return "" if load is None else f"; others used {100 * load:.0f} % of the machine meanwhile"

    # 1. models
    lines.append("")
    lines.append(f"1. Model stages on tiny random-weight models, {WIDTH}×{HEIGHT} inputs, CPU")
    if ok("models"):
        m = results["models"]
        lines.append(
            f"   batch {m['batch']}, torch threads {m['torch_threads']}; peak RSS {m['peak_rss_mib']:.0f} MiB"
            + others("models")
        )
        rows = [
            [
                r["stage"],
                r["model"],
                r["model_input"],
                f"{r['params'] / 1e6:.2f} M",
                f1(r["images_per_s"]),
                f1(r["ms_per_image"]),
                f1(r["cpu_ms_per_image"]),
                f1(r["net_ms_per_image"]),
                "; ".join(r["errors"]) or "-",
            ]
            for r in m["rows"]
        ]
        heads = [
            "stage",
            "model (hf backend)",
            "net input",
            "params",
            "images/s",
            "wall ms/img",
            "CPU ms/img",
            "net ms/img",
            "errors",
        ]
        lines.append(fmt_table(heads, rows, right={3, 4, 5, 6, 7}))
        lines.append(
            "   net ms/img: the network alone (wall); wall ms/img − net ms/img is the backend's resize, upsample "
            "and checks at 640×480, which a GPU does not remove (CPU ms/img sums both torch threads: not comparable)"
        )

    # 2. cpu
    lines.append("")
    lines.append(f"2. Decode and the CPU lifting stage, one thread, {WIDTH}×{HEIGHT} = {MP:.3f} MP")
    if ok("cpu"):
        c = results["cpu"]
        lines.append(f"   threads: {c['threads']}; peak RSS {c['peak_rss_mib']:.0f} MiB" + others("cpu"))
        rows = []
        for r in c["rows"]:
            name = ("  " + r["step"]) if r["group"] == "lift_step" else r["step"]
            notes = []
            if "bytes" in r:
                notes.append(f"{r['bytes'] / 1024:.0f} KiB")
            if "points" in r:
                notes.append(f"{r['points']} points, {r['objects']} objects")
            if "note" in r:
                notes.append(r["note"])
            if "per_object_ms" in r:
                notes.append(f"{r['per_object_ms']:.2f} ms an object over none")
            rows.append([name, f1(r["cpu_ms"], 2), f1(r["ms_per_mp"]), f1(r["wall_ms"], 2), ", ".join(notes)])
        lines.append(fmt_table(["step", "CPU ms", "ms/MP/core", "wall ms", "notes"], rows, right={1, 2, 3}))
        ref = next(r for r in c["rows"] if r["group"] == "reference")
        floor = next(r for r in c["rows"] if r["group"] == "floor")
        whole = c["whole_ms_per_mp"]
        lines.append(
            f"   anchors from the issue: plain NumPy ~{ANCHOR_REFERENCE_MS_PER_MP:g} ms/MP (here "
            f"{ref['ms_per_mp']:.1f}), bandwidth floor ~{ANCHOR_FLOOR_MS_PER_MP:g} ms/MP (here "
            f"{floor['ms_per_mp']:.1f} at {c['bandwidth_gbs']:.1f} GB/s)"
        )
        verdict = f"lifting stage {whole:.0f} ms/MP/core (CPU time) vs target ≤ {TARGET_LIFT_MS_PER_MP:g}: " + (
            "MET" if whole <= TARGET_LIFT_MS_PER_MP else f"NOT MET ({whole / TARGET_LIFT_MS_PER_MP:.0f}× over)"
        )
        lines.append("   " + verdict)
        verdicts.append(verdict)
        if c["profile"]:
            lines.append("   where lift_row's time goes (cProfile, own time per call, top 12):")
            prow = [
                [p["function"][:60], p["where"], f1(p["own_ms"], 2), f1(p["cum_ms"], 2), p["calls"]]
                for p in c["profile"]
            ]
            lines.append(fmt_table(["function", "where", "own ms", "cum ms", "calls"], prow, right={2, 3, 4}))

    # 3. e2e
    lines.append("")
    n = results.get("e2e_seq", {}).get("n", "?")
    lines.append(f"3. End to end, {n} demo images {WIDTH}×{HEIGHT} (fake backends, mean-ratio fusion, write, commit)")
    seq_ok, ray_ok = ok("e2e_seq"), ok("e2e_ray")
    rows = []

    def seq_row(label: str, r: dict) -> list:
        return [
            label,
            f1(r["wall_s"], 2),
            f1(r["images_per_s"], 2),
            "-",
            f1(r["cpu_ms_per_image"], 0),
            f1(r["images_per_cpu_s"], 2),
            f"{r['peak_rss_mib']:.0f} MiB RSS",
            f"{100 * (r.get('other_load') or 0):.0f} %",
        ]

    for name, label in (
        ("e2e_seq", "sequential loop, 1 thread"),
        ("e2e_seq_threads", "sequential, library threads"),
    ):
        if name in results and (name == "e2e_seq" and seq_ok or name != "e2e_seq" and ok(name)):
            rows.append(seq_row(label, results[name]))
        if name == "e2e_seq" and ok("e2e_seq_after"):
            rows.append(seq_row("sequential loop, 1 thread, again after Ray", results["e2e_seq_after"]))
        if name == "e2e_seq" and ok("e2e_seq_x2"):
            r = results["e2e_seq_x2"]
            rows.append(
                [
                    f"2 sequential loops at once (no Ray), {100 * r['overlap_frac']:.0f} % overlap",
                    f1(r["wall_s"], 2),
                    f1(r["images_per_s"], 2),
                    "-",
                    f1(r["cpu_ms_per_image"], 0),
                    f1(1000 / r["cpu_ms_per_image"], 2),
                    "",
                    "–",
                ]
            )
    if ray_ok:
        r = results["e2e_ray"]
        for run in r["runs"]:
            fails = f", {run['failed']} failed" if run["failed"] else ""
            cpu_ms = run["cpu_ms_per_image"]
            rows.append(
                [
                    f"Ray, {run['run']}{fails}",
                    f1(run["wall_s"], 2),
                    f1(run["images_per_s"], 2),
                    f1(run["steady_images_per_s"], 2),
                    f1(cpu_ms, 0),
                    f1(None if not cpu_ms else 1000 / cpu_ms, 2),
                    "",
                    f"{100 * (r.get('other_load') or 0):.0f} %",
                ]
            )
        mem = r["memory"]
        rows[-1][6] = f"{f1(mem['pss_mib'], 0)} MiB PSS, {mem['processes']} procs"
    if rows:
        heads = [
            "pipeline",
            "wall s",
            "images/s",
            "steady img/s",
            "CPU ms/img",
            "img/CPU-s",
            "peak memory",
            "others",
        ]
        lines.append(fmt_table(heads, rows, right={1, 2, 3, 4, 5, 7}))
        lines.append(
            "   CPU ms/img: all CPU the pipeline's processes used (Ray: driver, GCS, raylet, workers) per "
            "image; others: CPU of the processes that ran before and after the part (other jobs), % of the machine"
        )
    if ray_ok:
        r = results["e2e_ray"]
        mem = r["memory"]
        lines.append(
            f"   ray.init {r['init_s']:.1f} s and ray.shutdown {r['shutdown_s']:.1f} s are outside the "
            f"walls; rows_per_block {r['rows_per_block']}; steady = images after the first marker of each of the "
            f"{r.get('concurrency', '?')} write tasks at once / time from the last of those to the last marker; "
            f"Ray idle {f1(mem['idle_pss_mib'], 0)} MiB PSS, peak "
            f"{f1(mem['pss_mib'], 0)} MiB PSS / {f1(mem['rss_mib'], 0)} MiB RSS summed (PSS read every 2 s; "
            f"this memory sampler used {f1(mem.get('sampler_cpu_s'), 2)} CPU s, left out of the driver's)"
        )
    if ray_ok:
        r = results["e2e_ray"]
        by_proc = r["runs"][-1].get("cpu_ms_per_image_by_process") or {}
        top = ", ".join(f"{k} {v:.0f}" for k, v in list(by_proc.items())[:7])
        lines.append(
            f"   Ray warm job, CPU ms/image by process: {top}; Ray idle between jobs burns "
            f"{f1(r.get('idle_cpu_pct_of_core'), 0)} % of a core"
        )
    if seq_ok:
        steps = results["e2e_seq"]["cpu_ms_per_image_by_step"]
        lines.append("   sequential CPU ms/image by step: " + ", ".join(f"{k} {v:.1f}" for k, v in steps.items()))
    if seq_ok and ray_ok:
        s1 = results["e2e_seq"]
        loops = [s1] + ([results["e2e_seq_after"]] if ok("e2e_seq_after") else [])
        seq_rate = statistics.mean(r["images_per_s"] for r in loops)
        seq_cpu = statistics.mean(r["cpu_ms_per_image"] for r in loops)
        warm = results["e2e_ray"]["runs"][-1]
        ratio_wall = warm["images_per_s"] / seq_rate
        ratio_steady = (warm["steady_images_per_s"] or 0.0) / seq_rate
        measured = max(ratio_wall, ratio_steady)
        against = "the loops before and after it" if len(loops) > 1 else "the loop"
        verdict = (
            f"Ray / sequential ({against}): {ratio_wall:.2f}× (warm job) and {ratio_steady:.2f}× (steady) "
            f"measured vs target ≥ {TARGET_RAY_SPEEDUP:g}×: " + ("MET" if measured >= TARGET_RAY_SPEEDUP else "NOT MET")
        )
        if warm["cpu_ms_per_image"]:
            eff = seq_cpu / warm["cpu_ms_per_image"]
            verdict += f"; CPU per image Ray/sequential {1 / eff:.2f}× → at most {2 * eff:.2f}× on 2 idle cores"
        lines.append("   " + verdict)
        verdicts.append(verdict)
        if ok("e2e_seq_x2"):
            x2 = results["e2e_seq_x2"]["images_per_s"] / s1["images_per_s"]
            best = max(warm["images_per_s"], warm["steady_images_per_s"] or 0.0)
            ceiling = (
                f"machine ceiling: 2 independent sequential loops run {x2:.2f}× one loop on these "
                f"{os.cpu_count()} vCPUs (2.00× on 2 real cores); Ray reaches "
                f"{best / results['e2e_seq_x2']['images_per_s']:.0%} of that ceiling"
            )
            lines.append("   " + ceiling)
            verdicts.append(ceiling)
    st = results.get("stream")
    if st and "error" not in st and st.get("sizes"):
        l3 = f"{st['l3_mib']:.0f} MiB L3" if st.get("l3_mib") else "L3 of unknown size"
        sizes = " / ".join(f"{r['mib']}" for r in st["sizes"])
        ratios = " / ".join(f"{r['ratio']:.2f}×" for r in st["sizes"])
        lines.append(
            f"   memory: two processes streaming over {sizes} MiB each do {ratios} the work of one ({l3}): "
            "work whose arrays overflow the cache together does not run twice as fast on two cores here"
        )

    # 4. memory, resume, output
    lines.append("")
    lines.append("4. Peak memory, resume and output size")
    mem_rows = []
    for name, label in (
        ("models", "model stages (torch + 4 tiny models)"),
        ("cpu", "decode + lift"),
        ("e2e_seq", "sequential loop"),
        ("commits", "commit-log load, 2 M ids"),
    ):
        if name in results and "error" not in results[name]:
            mem_rows.append([label, f"{results[name]['peak_rss_mib']:.0f} MiB RSS"])
    if ray_ok:
        r = results["e2e_ray"]
        mem_rows.append(["Ray job (driver + all Ray processes)", f"{f1(r['memory']['pss_mib'], 0)} MiB PSS"])
        mem_rows.append(["Ray driver alone", f"{r['driver_peak_rss_mib']:.0f} MiB RSS"])
    if mem_rows:
        lines.append(fmt_table(["part", "peak"], mem_rows))
    if ok("big"):
        b = results["big"]
        lines.append(
            f"   one {b['image']} image ({b['megapixels']:.1f} MP, the decode cap), {b['points']:,} points: lift "
            f"{b['lift_cpu_ms']:.0f} ms CPU ({b['lift_ms_per_mp']:.0f} ms/MP); inputs {b['inputs_mib']:.0f} MiB, scene "
            f"{b['scene_mib']:.0f} MiB; peak RSS during the lift {f1(b['lift_peak_over_before_mib'], 0)} MiB above "
            f"the inputs held before it, during write_scene {f1(b['write_peak_over_held_mib'], 0)} MiB above the "
            f"scene held ({b['bytes_written_mib']:.0f} MiB written, {b['write_cpu_ms']:.0f} ms CPU)"
        )
        nd, nk = b.get("next_image_defaults"), b.get("next_image_kept")
        if nd:

            def lifted(n: dict) -> str:
                return (
                    f"lift {n['lift_cpu_ms']:.0f} + write {n['write_cpu_ms']:.0f} ms CPU ({n['sys_ms']:.0f} of it in "
                    f"the kernel), {n['minor_faults']:,} page faults, RSS after {f1(n['rss_after_mib'], 0)} MiB"
                )

            lines.append(f"   the next image in the same process, glibc's malloc defaults: {lifted(nd)}")
            if nk:
                lines.append(f"   the next image with ray.heap_keep_mib = {nk['mib']}: {lifted(nk)}")
            else:
                lines.append("   ray.heap_keep_mib: not settable here (no glibc mallopt)")
    if ok("commits"):
        c = results["commits"]
        rows = []
        for run in c["runs"]:
            rows.append(
                [
                    f"{run['n_ids']:,} ids in {run['n_markers']:,} markers",
                    f1(run["write_s"], 1),
                    f1(run["load_s"], 2),
                    f"{run['ids_per_s']:,}" if run["ids_per_s"] else "-",
                ]
            )
            if "load_compacted_s" in run:
                rows.append(
                    [
                        f"  after compact() ({f1(run['compact_s'], 1)} s) into one file",
                        "-",
                        f1(run["load_compacted_s"], 2),
                        f"{round(run['n_ids'] / run['load_compacted_s']):,}",
                    ]
                )
        if "extrapolated_load_s" in c:
            rows.append(
                [
                    f"  extrapolated: {MARKERS_REALISTIC:,} markers (2 M ids / 16 per task), uncompacted",
                    "-",
                    f1(c["extrapolated_load_s"], 1),
                    f"({c['per_marker_ms']:.2f} ms/marker)",
                ]
            )
        lines.append(fmt_table(["resume: CommitLog.load()", "write s", "load s", "ids/s"], rows))
        lines.append("   " + others("commits").lstrip("; "))
    if ray_ok:
        o = results["e2e_ray"]["output"]
        if o["bytes_per_scene"]:
            files = ", ".join(f"{k} {v / 1024:.0f}" for k, v in o["file_bytes"].items())
            lines.append(
                f"   output: {o['bytes_per_scene'] / 2**20:.2f} MiB per scene ({o['points_per_scene']:.0f} "
                f"points; KiB per file: {files}); its inputs (RGB + depth PNG) "
                f"{o['input_bytes_per_scene'] / 2**20:.2f} MiB"
            )
    lines.append("")
    lines.append(f"bench wall time {total_s:.0f} s")
    lines.extend("  " + v for v in verdicts)
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m pipeline.bench", description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a smaller run (about 1.5 minutes)")
    ap.add_argument(
        "--parts", default="models,cpu,e2e,commits,big", help="comma list of models,cpu,e2e,commits,big (16 MP memory)"
    )
    ap.add_argument("--json", type=Path, help="also write every result as JSON here")
    ap.add_argument(
        "--rows-per-block",
        type=int,
        help="e2e: images per Ray block / write task (default 16, the product default; --quick 8)",
    )
    ap.add_argument("--keep", type=Path, help="work in this folder and keep it (default: a temp folder, removed)")
    ap.add_argument("--part", choices=sorted(PARTS), help=argparse.SUPPRESS)
    ap.add_argument("--work", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--copy", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    q = sizes(args.quick)
    q["rows_per_block"] = args.rows_per_block or q["e2e_rows"]
    q["copy"] = args.copy

    if args.part:  # a child: run one part, write its JSON
        res = PARTS[args.part](args.work, q)
        args.out.write_text(json.dumps(res, default=str))
        return 0

    wanted = {p.strip() for p in args.parts.split(",") if p.strip()}
    unknown = wanted - {"models", "cpu", "e2e", "commits", "big"}
    if unknown:
        ap.error(f"unknown parts {sorted(unknown)}")
    work = args.keep or Path(tempfile.mkdtemp(prefix="lift3d-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    mach = machine()
    print(f"lift3d bench: {mach['cpu']}, {mach['cores']} cores; working in {work}", flush=True)
    results: dict = {}
    try:
        plan = []
        if "models" in wanted:
            plan.append(("models", False))
        if "cpu" in wanted:
            plan.append(("cpu", True))
        if "e2e" in wanted:
            t = time.perf_counter()
            from pipeline.demo import write_demo_data

            write_demo_data(work / "demo", n=q["e2e_n"], width=WIDTH, height=HEIGHT, visibility=False)
            print(f"  demo data: {q['e2e_n']} scenes in {time.perf_counter() - t:.1f} s", flush=True)
            plan.append(("e2e_seq", True))
            plan.append(("e2e_seq_x2", True))
            if (os.cpu_count() or 1) > 1:
                plan.append(("stream", True))
            if not args.quick:
                plan.append(("e2e_seq_threads", False))
            plan.append(("e2e_ray", False))
            # The loop again after Ray: this machine's speed drifts by tens of percent over minutes,
            # so Ray is compared with the mean of a loop before and one after it.
            plan.append(("e2e_seq_after", True))
        if "commits" in wanted:
            plan.append(("commits", False))
        if "big" in wanted:
            plan.append(("big", True))
        for name, single in plan:
            print(f"  running {name} ...", end="", flush=True)
            if name == "e2e_seq_x2":
                results[name] = run_parallel_seq(work, args.quick, args.rows_per_block, 2)
            elif name == "e2e_seq_after":
                results[name] = run_part("e2e_seq", work, args.quick, True, args.rows_per_block, copy=2)
            elif name == "stream":
                t = time.perf_counter()
                try:
                    results[name] = streaming_scaling(seconds=0.5 if args.quick else 1.5)
                except Exception as e:  # noqa: BLE001 — a probe that failed must not take the table with it
                    results[name] = {"error": f"{type(e).__name__}: {e}"}
                results[name]["part_wall_s"] = time.perf_counter() - t
            else:
                results[name] = run_part(name, work, args.quick, single, args.rows_per_block)
            status = "failed" if "error" in results[name] else "done"
            print(f" {status} in {results[name]['part_wall_s']:.1f} s", flush=True)
    finally:
        if args.keep is None:
            shutil.rmtree(work, ignore_errors=True)
    total = time.perf_counter() - t0
    print()
    print(report(results, mach, args.quick, total))
    if args.json:
        args.json.write_text(
            json.dumps({"machine": mach, "quick": args.quick, "results": results}, indent=1, default=str)
        )
    return 1 if any("error" in r for r in results.values()) else 0


if __name__ == "__main__":
    sys.exit(main())
