"""`make demo` / `lift3d demo`: synthetic RGB-D scenes with known answers, lifted end to end.

No weights are needed: the `fake` backends derive model-like outputs (relative depth with an
unknown scale, noisy metric depth) from each scene's exact depth, so the demo exercises the real
pipeline — Ray, fusion, projection, filtering, gravity alignment, annotation lifting, the writer
and the commit log — and then checks the lifted object heights against the truth.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from operators.geometry.synthetic import make_scene


def write_demo_data(
    folder: str | Path, n: int = 8, width: int = 320, height: int = 240, visibility: bool = True
) -> Path:
    """Render n scenes into `folder` (RGB PNG, depth PNG in mm, frames.jsonl, categories.json,
    truth.json). visibility: also work out which objects are seen whole (renders each object
    alone; costs a few extra renders per scene). Returns the manifest path."""
    folder = Path(folder)
    (folder / "rgb").mkdir(parents=True, exist_ok=True)
    (folder / "depth").mkdir(parents=True, exist_ok=True)
    truth, categories = {}, None
    lines = []
    for i in range(n):
        s = make_scene(seed=i, width=width, height=height, n_objects=4)
        categories = s.categories
        name = f"scene_{i:04d}"
        cv2.imwrite(str(folder / "rgb" / f"{name}.png"), cv2.cvtColor(s.rgb, cv2.COLOR_RGB2BGR))
        depth_mm = np.clip(np.round(np.where(s.valid, s.depth_m, 0) * 1000), 0, 65535).astype(np.uint16)
        cv2.imwrite(str(folder / "depth" / f"{name}.png"), depth_mm)
        image_id = f"demo/{name}"
        lines.append(
            json.dumps(
                {
                    "image_id": image_id,
                    "image": f"rgb/{name}.png",
                    "depth": f"depth/{name}.png",
                    "depth_scale": 1000,
                    "K": s.K.tolist(),
                    "g_cam": s.g_cam.tolist(),
                    "annotations": s.coco_annotations(image_id=i),
                }
            )
        )
        truth[image_id] = {
            "camera_height_m": s.camera_height_m,
            "objects": {
                idx: _visibility(s, idx) if visibility else {"category": o.category, "height_m": o.height_m}
                for idx, o in enumerate(s.objects)
            },
        }
    (folder / "frames.jsonl").write_text("\n".join(lines) + "\n")
    (folder / "categories.json").write_text(json.dumps({"categories": categories}))
    (folder / "truth.json").write_text(json.dumps(truth, indent=1))
    return folder / "frames.jsonl"


def _visibility(s, idx: int) -> dict:
    """True height of object idx, and whether it is seen whole (not cut by the border, not hidden)."""
    obj = s.objects[idx]
    alone = make_scene(
        seed=0,
        width=s.rgb.shape[1],
        height=s.rgb.shape[0],
        objects=[obj],
        room=False,
        roll_deg=s.roll_deg,
        pitch_deg=s.pitch_deg,
        camera_height_m=s.camera_height_m,
        principal_point=(s.K[0, 2], s.K[1, 2]),
        fov_deg=float(np.degrees(2 * np.arctan(0.5 * s.rgb.shape[1] / s.K[0, 0]))),
    )
    silhouette = alone.instance_map == 0
    visible = s.instance_map == idx
    border = silhouette[0].any() or silhouette[-1].any() or silhouette[:, 0].any() or silhouette[:, -1].any()
    frac = float(visible.sum() / max(1, silhouette.sum()))
    return {"category": obj.category, "height_m": obj.height_m, "whole": bool(not border and frac > 0.98)}


def demo_config(data: Path, output: str | Path) -> dict:
    """The demo's run config: relative depth with an unknown scale calibrated against noisy metric
    depth by the paper's mean-ratio rule; K and gravity from the manifest."""
    return {
        "source": {
            "type": "manifest",
            "path": str(data / "frames.jsonl"),
            "categories": str(data / "categories.json"),
        },
        "stages": {
            "intrinsics": {"backend": "input", "column": "K"},
            "relative_depth": {
                "backend": "fake",
                "column": "depth",
                "options": {"kind": "scale_invariant_depth", "scale": 3.0},
            },
            "metric_depth": {
                "backend": "fake",
                "column": "depth",
                "options": {"rel_noise": 0.05, "blur_px": 1.5},
            },
            "gravity": {"backend": "input", "column": "g_cam"},
        },
        "fusion": {"method": "mean_ratio"},
        "output": str(output),
        "ray": {"num_cpus": 2, "rows_per_block": 4},
    }


def height_report(output: str, truth_path: Path) -> list[dict]:
    """Lifted vs true object heights and camera heights, one row per object."""
    from pipeline.storage import open_root
    from pipeline.writer import load_scene

    truth = json.loads(Path(truth_path).read_text())
    root = open_root(output)
    rows = []
    for image_id, t in truth.items():
        try:
            scene = load_scene(root, image_id)
        except FileNotFoundError:
            continue
        for obj in scene["objects"]:
            true = t["objects"].get(str(int(obj["annotation_id"]) - 1))  # synthetic ann id = object index + 1
            if true is None or obj.get("height_m") is None:
                continue
            rows.append(
                {
                    "image_id": image_id,
                    "category": obj["category"],
                    "height_m": obj["height_m"],
                    "true_height_m": true["height_m"],
                    "whole": true.get("whole", False),
                    "camera_height_m": scene["camera"].get("camera_height_m"),
                    "true_camera_height_m": t["camera_height_m"],
                }
            )
    return rows


def split_fraction(image_ids: list[str]) -> float | None:
    """A `lift3d splits --val` that holds out at least one of these images and keeps one for train: the
    first of 0.1, 0.2, 0.25, 0.3, 0.4, 0.5 that does, or None (QA: the demo suggested 0.1, and none of its
    8 scenes' ids falls below it, so the command it printed was refused)."""
    from pipeline.splits import held_out

    for val in (0.1, 0.2, 0.25, 0.3, 0.4, 0.5):
        n = sum(held_out(i, val) for i in image_ids)
        if 0 < n < len(image_ids):
            return val
    return None
