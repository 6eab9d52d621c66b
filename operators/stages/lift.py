"""The fuse + project + filter + lift stage: one row's model outputs → one scene dict.

The scene dict is the writer's contract (coord, color, normal, segment, instance, depth_mm,
camera, objects, summary); see pipeline/writer.py for the files it becomes.
"""

from __future__ import annotations

import json
import zlib

import numpy as np

from operators.geometry import annotations as ann_geo
from operators.geometry import kernels
from operators.geometry.boxes import frustum_box, object_boxes
from operators.geometry.errors import GeometryError
from operators.geometry.lift import FilterConfig, fuse_depth, lift_depth
from operators.stages.base import RowError, unexpected_reason


class LiftStage:
    """Builds scenes from rows that carry image, K, depth_metric (+ depth_rel) and g_cam.

    categories: the run's category table (COCO `categories`); `segment` is the index into it.
    """

    def __init__(
        self,
        categories: list[dict] | None = None,
        fusion_method: str | None = None,
        fusion_trim: float = 0.0,
        filters: FilterConfig = FilterConfig(),
        min_object_points: int = 20,
    ):
        self.categories = list(categories or [])
        self.cat_index = {int(c["id"]): i for i, c in enumerate(self.categories)}
        self.cat_name = {int(c["id"]): str(c.get("name", c["id"])) for c in self.categories}
        self.fusion_method = fusion_method
        self.fusion_trim = fusion_trim
        self.filters = filters
        self.min_object_points = min_object_points

    def lift_row(self, batch: dict, i: int) -> dict:
        """The scene dict of row i; raises RowError/GeometryError for a per-image failure."""
        image_id = str(batch["image_id"][i])
        rgb = batch["image"][i]
        K = np.asarray(batch["K"][i], dtype=np.float64)
        H, W = rgb.shape[:2]
        has_rel = "depth_rel" in batch
        depth_rel = batch["depth_rel"][i] if has_rel else None
        valid = np.asarray(batch["valid_metric"][i], dtype=bool)
        valid_rel = np.asarray(batch["valid_rel"][i], dtype=bool) if has_rel else None
        if has_rel:
            valid = valid & valid_rel
        depth_m, dvalid, cal = fuse_depth(
            depth_rel,
            str(batch["depth_rel_kind"][i]) if has_rel else None,
            batch["depth_metric"][i],
            valid,
            method=self.fusion_method if has_rel else None,
            trim=self.fusion_trim,
            valid_rel=valid_rel,
        )
        g = None
        gravity_method = "floor_plane"
        if "g_cam" in batch:
            gv = np.asarray(batch["g_cam"][i], dtype=np.float64)
            if np.all(np.isfinite(gv)):
                g, gravity_method = gv, str(batch["gravity_method"][i])
        # The depth map seeds the floor search (its sample), not the image id: the same frame under two
        # ids (a copy, a renamed dataset) found floors apart, 8-22 cm on sparse LiDAR frames where the
        # search picks among planes (QA). crc32 of the map: ~0.6 ms at 640×480, only without a gravity.
        seed = zlib.crc32(np.ascontiguousarray(depth_m).data) if g is None else 0
        res = lift_depth(
            rgb,
            depth_m,
            dvalid,
            K,
            g,
            self.filters,
            gravity_method=gravity_method,
            calibration=cal,
            seed=seed,
        )

        anns = _annotations(batch["annotations"][i]) if "annotations" in batch else []
        instance = segment = None
        objects: list[dict] = []
        skipped: list = []
        if anns:
            known = self.cat_index.keys() if self.categories else None
            decoded = ann_geo.decode_instances(anns, H, W, known)
            skipped = [{"annotation": int(k), "reason": r} for k, r in decoded.skipped]
            imap, ignore = ann_geo.rasterize(decoded, H, W)
            table = ann_geo.category_index_table(decoded, self.cat_index)
            instance, segment = ann_geo.label_pixels(imap, ignore, res.pixel, table)
            boxes = {
                b["instance"]: b
                for b in object_boxes(
                    res.coord,
                    instance,
                    self.min_object_points,
                    camera_center=res.world.t,
                    pixel_angle_rad=1.0 / float(min(K[0, 0], K[1, 1])),
                )
            }
            has_depth = None  # the kept pixels, for frustum boxes: made for the first boxes-only instance
            for inst in decoded.instances:
                if inst.iscrowd:
                    continue
                obj = {
                    "instance": inst.ann_index,
                    "annotation_id": inst.ann_id,
                    "category_id": inst.category_id,
                    "category": self.cat_name.get(inst.category_id, str(inst.category_id)),
                    "bbox_xywh": [float(v) for v in inst.bbox_xywh],
                    "mask_pixels": int(inst.area_px),
                }
                raw = anns[inst.ann_index] if isinstance(anns[inst.ann_index], dict) else {}
                if raw.get("mask_source"):  # a mask the box_masks stage made from the 2D box
                    obj["mask_source"] = str(raw["mask_source"])
                if type(raw.get("mask_outside_px")) is int:  # its pixels dropped beyond the box
                    obj["mask_outside_px"] = raw["mask_outside_px"]
                if inst.has_mask:
                    b = boxes.get(inst.ann_index) or {"n_points": 0, "reason": _no_points_reason(inst, res.pixel)}
                    obj.update(
                        {k: b.get(k) for k in ("n_points", "n_inliers", "aabb", "yaw_box", "height_m", "reason")}
                    )
                    obj["box_method"] = "mask_points"
                else:
                    if has_depth is None:
                        has_depth = res.depth_m > 0
                    fb, why = frustum_box(inst.bbox_xywh, res.depth_m, has_depth, K, res.world.R, res.world.t)
                    obj.update(fb or {"aabb": None, "yaw_box": None, "height_m": None})
                    obj.pop("corners_world", None)
                    obj["n_points"] = 0
                    if raw.get("mask_empty"):  # QA: such a box read as a plain boxes-only one
                        outside = obj.get("mask_outside_px")
                        got = (
                            f"a mask whose {outside} pixels all lay outside the box (grown by its margin)"
                            if outside
                            else "an empty mask"
                        )
                        empty = f"the box_masks stage ({raw['mask_empty']}) returned {got}"
                        why = f"{empty}; {why}" if why else empty
                    obj["reason"] = why
                    obj["box_method"] = "frustum"
                objects.append(obj)

        if instance is None:  # no annotations
            instance = np.full(len(res.coord), -1, np.int32)
            segment = np.full(len(res.coord), -1, np.int32)
        camera = {
            "image_id": image_id,
            "width": W,
            "height": H,
            "K": K.tolist(),
            "K_method": str(batch["K_method"][i]) if "K_method" in batch else None,
            **res.world.record(),
            "calibration": cal.record() if cal is not None else {"method": "metric_only", "scale": 1.0},
            "filters": res.counts,
            "provenance": json.loads(batch["provenance"][i])
            if "provenance" in batch and batch["provenance"][i]
            else {},
            "skipped_annotations": skipped,
        }
        # uint16 millimetres reach 65.535 m; farther depths are stored as 0 (invalid), never clipped
        # to a wrong value (the points in coord.npy keep them).
        depth_mm = np.empty(res.depth_m.shape, np.uint16)
        kernels.depth_millimetres(res.depth_m, depth_mm)
        summary = {
            "dataset": str(batch["dataset"][i]) if "dataset" in batch else "",
            "width": W,
            "height": H,
            "n_skipped_annotations": len(skipped),
            "scale": float(cal.scale) if cal is not None else 1.0,
            "calibration_abs_rel": float(cal.abs_rel) if cal is not None else 0.0,
            "camera_height_m": float(res.world.camera_height_m)
            if res.world.camera_height_m is not None
            else float("nan"),
            "origin_method": res.world.origin_method,
            "gravity_method": res.world.gravity_method,
        }
        return {
            "image_id": image_id,
            "coord": res.coord,
            "color": res.color,
            "normal": res.normal,
            "segment": segment,
            "instance": instance,
            "depth_mm": depth_mm,
            "camera": camera,
            "objects": objects,
            "summary": summary,
        }

    def scenes(self, batch: dict):
        """Yield (index, scene or None, error) for every row of the batch."""
        errs = batch.get("error")
        n = len(batch["image_id"])
        for i in range(n):
            if errs is not None and errs[i]:
                yield i, None, str(errs[i])
                continue
            try:
                yield i, self.lift_row(batch, i), ""
            except (GeometryError, RowError) as e:
                yield i, None, f"lift: {e}"
            except Exception as e:  # noqa: BLE001 — anything else is still this image's failure, not the batch's
                yield i, None, unexpected_reason("lift", e)


def _annotations(text):
    """The row's annotations, parsed from JSON text (empty for none); RowError when it is not JSON
    (decode_instances judges the rest)."""
    try:
        return json.loads(text or "[]")
    except (TypeError, ValueError) as e:
        raise RowError(f"annotations are not valid JSON: {e}") from None


def _no_points_reason(inst, pixel: np.ndarray) -> str:
    """Why a mask's instance has no point (pixel: the scene's points' flat pixel indices): its pixels
    were all filtered out, or the points on them all went to overlapping masks (QA: two identical
    masks, and the second read "no points survived filtering" while 3479 of its pixels had)."""
    on_mask = int(np.count_nonzero(inst.mask.reshape(-1)[pixel]))
    if not on_mask:
        return "no points survived filtering"
    return (
        f"its {on_mask} point(s) all went to overlapping masks (a pixel goes to the smallest mask covering "
        "it, ties to the lower annotation index)"
    )
