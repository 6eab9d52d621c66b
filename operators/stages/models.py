"""Model stages: intrinsics, relative depth, metric depth, gravity.

Each stage is built once from its spec (a plain dict: backend, model, column, kind, options) and
called on batches; it adds its columns and a provenance record. The backends that need no weights
live here; model families (hf, onnx, moge, ...) plug in through the same interface.
"""

from __future__ import annotations

import hashlib

import numpy as np

from operators.backends.input import check_size, decode_depth, vector3
from operators.geometry import camera
from operators.geometry.errors import GeometryError
from operators.geometry.fusion import RELATIVE_KINDS
from operators.stages.base import PLACEHOLDER, RowError, add_provenance, map_rows, meta_of, require


def _seed(image_id: str) -> int:
    return int(hashlib.sha1(image_id.encode()).hexdigest()[:8], 16)


class _Stage:
    name = ""
    backends: tuple[str, ...] = ()

    def __init__(self, spec: dict):
        self.spec = dict(spec)
        self.backend = self.spec.get("backend")
        if self.backend not in self.backends:
            raise ValueError(f"{self.name}: unknown backend {self.backend!r}; available: {self.backends}")
        self.options = dict(self.spec.get("options") or {})

    def provenance(self) -> dict:
        return {"backend": self.backend, "model": self.spec.get("model"), "options": self.options}

    def _bytes(self, batch: dict, i: int, column: str) -> bytes:
        col = f"{column}_bytes"
        if col not in batch:
            raise RowError(f"source row has no {column!r} file")
        data = batch[col][i]
        if data is None or len(data) == 0:
            raise RowError(f"{column!r} is missing for this image")
        return bytes(data)


class IntrinsicsStage(_Stage):
    """Adds `K` (3, 3, pixels of the decoded image) and `K_method`."""

    name = "intrinsics"
    backends = ("input", "exif", "default_fov", "fake")

    def __call__(self, batch: dict) -> dict:
        require(batch, ["image"], self.name)
        column = self.spec.get("column") or "K"
        fov = float(self.options.get("fov_deg", 60.0))
        axis = self.options.get("axis", "x")
        fallback = self.options.get("fallback_fov_deg")

        def one(i: int) -> dict:
            h, w = batch["image"][i].shape[:2]
            if self.backend in ("input", "fake"):
                meta = meta_of(batch, i)
                if column not in meta:
                    raise RowError(f"source row has no {column!r} value")
                return {"K": camera.K_as_3x3(meta[column]), "K_method": self.backend}
            if self.backend == "default_fov":
                return {"K": camera.K_from_fov(fov, w, h, axis), "K_method": f"default_fov:{fov:g}deg:{axis}"}
            import json

            from operators.geometry.exif import intrinsics_from_exif

            res = intrinsics_from_exif(json.loads(batch["exif"][i] or "{}"), (w, h))
            if res.K_oriented is not None:
                return {"K": res.K_oriented, "K_method": f"exif:{res.method}"}
            if fallback is not None:
                return {
                    "K": camera.K_from_fov(float(fallback), w, h, axis),
                    "K_method": f"default_fov:{fallback}deg (no EXIF: {res.reason})",
                }
            raise RowError(f"no usable EXIF intrinsics: {res.reason}")

        batch = map_rows(batch, {"K": PLACEHOLDER["K"], "K_method": lambda: ""}, one, self.name)
        add_provenance(batch, self.name, self.provenance())
        return batch


class MetricDepthStage(_Stage):
    """Adds `depth_metric` (H, W) float32 metres and `valid_metric`."""

    name = "metric_depth"
    backends = ("input", "fake")

    def __call__(self, batch: dict) -> dict:
        require(batch, ["image"], self.name)
        column = self.spec.get("column") or "depth"

        def one(i: int) -> dict:
            meta = meta_of(batch, i)
            d = decode_depth(
                self._bytes(batch, i, column), meta.get(f"{column}_scale", meta.get("depth_scale")), column
            )
            check_size(d, batch["image"][i], column)
            valid = np.isfinite(d) & (d > 0)
            if self.backend == "fake":
                from operators.geometry.synthetic import noisy_metric

                d = noisy_metric(
                    d,
                    valid,
                    rel_noise=float(self.options.get("rel_noise", 0.0)),
                    blur_px=float(self.options.get("blur_px", 0.0)),
                    bias=float(self.options.get("bias", 1.0)),
                    rng=_seed(str(batch["image_id"][i])),
                )
            return {"depth_metric": d.astype(np.float32), "valid_metric": valid}

        out = {"depth_metric": PLACEHOLDER["depth_metric"], "valid_metric": PLACEHOLDER["valid_metric"]}
        batch = map_rows(batch, out, one, self.name)
        add_provenance(batch, self.name, self.provenance())
        return batch


class RelativeDepthStage(_Stage):
    """Adds `depth_rel` (H, W) float32, `valid_rel` and `depth_rel_kind`."""

    name = "relative_depth"
    backends = ("input", "fake")

    def __call__(self, batch: dict) -> dict:
        require(batch, ["image"], self.name)
        column = self.spec.get("column") or "depth"

        def one(i: int) -> dict:
            meta = meta_of(batch, i)
            kind = self.spec.get("kind") or meta.get(f"{column}_kind") or meta.get("depth_rel_kind")
            if self.backend == "fake":
                kind = self.options.get("kind", "scale_invariant_depth")
            if kind not in RELATIVE_KINDS:
                raise RowError(f"relative depth kind unknown ({kind!r}); set stages.relative_depth.kind")
            raw = decode_depth(
                self._bytes(batch, i, column), meta.get(f"{column}_scale", meta.get("depth_scale")), column
            )
            check_size(raw, batch["image"][i], column)
            valid = np.isfinite(raw) & (raw > 0)
            if self.backend == "fake":
                from operators.geometry.synthetic import relative_from_metric

                raw, _ = relative_from_metric(
                    raw,
                    valid,
                    kind,
                    float(self.options.get("scale", 3.0)),
                    float(self.options.get("shift", 0.0)),
                )
            return {"depth_rel": raw.astype(np.float32), "valid_rel": valid, "depth_rel_kind": kind}

        out = {
            "depth_rel": PLACEHOLDER["depth_rel"],
            "valid_rel": PLACEHOLDER["valid_rel"],
            "depth_rel_kind": lambda: "",
        }
        batch = map_rows(batch, out, one, self.name)
        add_provenance(batch, self.name, self.provenance())
        return batch


class GravityStage(_Stage):
    """Adds `g_cam` (3,) unit gravity in the camera frame (NaN = find the floor) and `gravity_method`."""

    name = "gravity"
    backends = ("input", "floor_plane", "fake")

    def __call__(self, batch: dict) -> dict:
        column = self.spec.get("column") or "g_cam"
        noise_deg = float(self.options.get("noise_deg", 0.0))

        def one(i: int) -> dict:
            if self.backend == "floor_plane":
                return {"g_cam": np.full(3, np.nan), "gravity_method": "floor_plane"}
            meta = meta_of(batch, i)
            if column not in meta:
                raise RowError(f"source row has no {column!r} value")
            g = vector3(meta[column], column)
            if self.backend == "fake" and noise_deg > 0:
                rng = np.random.default_rng(_seed(str(batch["image_id"][i])))
                axis = np.cross(g, rng.standard_normal(3))
                axis /= np.linalg.norm(axis)
                a = np.radians(noise_deg)
                g = g * np.cos(a) + np.cross(axis, g) * np.sin(a)  # rotate by exactly noise_deg
            return {"g_cam": g, "gravity_method": self.backend}

        batch = map_rows(batch, {"g_cam": PLACEHOLDER["g_cam"], "gravity_method": lambda: ""}, one, self.name)
        add_provenance(batch, self.name, self.provenance())
        return batch


STAGES = {
    "intrinsics": IntrinsicsStage,
    "relative_depth": RelativeDepthStage,
    "metric_depth": MetricDepthStage,
    "gravity": GravityStage,
}


def build_stage(name: str, spec: dict):
    """The stage object for a config entry; raises ValueError on an unknown stage or backend."""
    if name not in STAGES:
        raise ValueError(f"unknown stage {name!r}; stages: {list(STAGES)}")
    try:
        return STAGES[name](spec)
    except GeometryError as e:
        raise ValueError(f"{name}: {e}") from None
