"""Model stages: intrinsics, relative depth, metric depth, gravity.

Each stage is built once from its spec (a plain dict: backend, model, column, kind, options) and
called on batches; it adds its columns and a provenance record. The backends that need no weights
live here; model families (hf, onnx, moge, ...) plug in through the same interface.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from operators.backends.base import MODEL_BACKENDS, backend_class, load_backend
from operators.backends.input import check_size, decode_depth, vector3
from operators.geometry import camera
from operators.geometry.errors import GeometryError
from operators.geometry.exif import exif_orientation, intrinsics_from_exif, stored_wh
from operators.geometry.fusion import RELATIVE_KINDS
from operators.geometry.synthetic import noisy_metric, relative_from_metric
from operators.stages.base import (
    PLACEHOLDER,
    RowError,
    add_provenance,
    choice_option,
    errors_of,
    map_rows,
    meta_of,
    num_rows,
    number_option,
    object_column,
    parsed_option,
    require,
    unexpected_reason,
)


def _decoded_wh(batch: dict, i: int) -> tuple[int, int] | None:
    if "decoded_wh" not in batch:
        return None
    wh = tuple(int(v) for v in np.asarray(batch["decoded_wh"][i]).ravel())
    return wh if len(wh) == 2 and wh[0] > 0 else None


def _turned_by_exif(batch: dict, i: int, given: np.ndarray) -> str:
    """What to add to a size mismatch of a given map whose size is the upright image's turned a quarter:
    the file's EXIF orientation turned the image, and both files read W×H to the user (QA)."""
    try:
        orientation = exif_orientation(json.loads(batch["exif"][i] or "{}")) if "exif" in batch else 1
    except (TypeError, ValueError):
        return ""
    h, w = batch["image"][i].shape[:2]
    upright_wh = _decoded_wh(batch, i) or (w, h)  # as decoded, before decode.resize_above_pixels (review)
    if orientation < 5 or given.shape[:2] != upright_wh:  # rows = the upright width: the file as stored
        return ""
    return (
        f" (the image is turned upright by its EXIF orientation {orientation}: give depth, K and g_cam for the "
        "upright image, or strip the tag)"
    )


def _follow_downscale(depth: np.ndarray, batch: dict, i: int, inverse: bool = True) -> np.ndarray:
    """A depth input at the decoded image's size, resized to the downscaled image at the points
    K_resize puts its pixels' centres (camera.resize_depth: interpolated where the surface is smooth,
    the source pixel under the centre at edges, so no depths of two surfaces mix); other sizes pass
    through for check_size to judge. inverse: interpolate 1/value (depth), else the value (disparity)."""
    src = _decoded_wh(batch, i)
    h, w = batch["image"][i].shape[:2]
    if src is not None and src != (w, h) and depth.shape == (src[1], src[0]):
        return camera.resize_depth(depth, (w, h), inverse=inverse)
    return depth


def _seed(image_id: str) -> int:
    return int(hashlib.sha1(image_id.encode()).hexdigest()[:8], 16)


# What a model backend's per-image dict keys become as columns (besides the stage's own).
EXTRA_COLUMNS = ("K", "g_cam", "depth_metric", "valid_metric", "depth_rel", "valid_rel", "depth_rel_kind")
MODEL_FAILURES = (RowError, GeometryError, RuntimeError, ValueError, MemoryError)


_UNSET = object()


class UndeclaredOptionError(LookupError):
    """A backend read an option it does not declare: a bug here (config load checks the user's
    `options:` keys against the declared names, so an undeclared one would be ignored silently)."""


_FOV = number_option(0, camera.MAX_FOV_DEG, lo_open=True)  # wider is no pinhole: the lift refuses such a K
_AXIS = choice_option("x", "y", "diagonal", "long")
_K = parsed_option(camera.K_as_3x3)
UPSIDE_DOWN_Y = -0.5
"""A given g_cam whose image-y component is below this (a camera rolled more than 120° at zero pitch)
is refused as an up vector given for gravity (GravityStage)."""


def gravity_vector(value: object, what: str) -> np.ndarray:
    """A given g_cam as a unit vector; RowError for one that is no 3-vector or points up the image."""
    g = vector3(value, what)
    if g[1] < UPSIDE_DOWN_Y:
        # QA: an "up" vector given as gravity lifted the scene upside down (no floor found below the
        # camera, the origin at a percentile) without a word. A camera rolled past 120° is rarer by far
        # than a sign slip; EXIF-rotated photos are upright by then.
        raise RowError(
            f"{what} {np.round(g, 3).tolist()} points up the image (its y is {g[1]:+.2f}): lift3d's "
            "g_cam is gravity, pointing down (OpenCV camera: y down); an up vector? give its negative"
        )
    return g


# A constant given at load is checked as each row's value is: `value: [0, -1, 0]` passed validate and failed
# every image (QA).
_G = parsed_option(lambda v: gravity_vector(v, "value"))


class _Stage:
    """Shared by all stages: backend selection, the `provided` backend, and the model path."""

    name = ""
    # weightless backend -> {the `options:` name it reads (through _option, which enforces this):
    # the check of its value at config load (option_problems)}
    backends: dict[str, dict[str, Callable[[object], str | None]]] = {}
    primary: dict[str, str] = {}  # backend dict key -> column, for this stage's own outputs

    def __init__(self, spec: dict):
        self.spec = dict(spec)
        self.backend = self.spec.get("backend")
        self.options = dict(self.spec.get("options") or {})
        self.model = None
        if self.backend in MODEL_BACKENDS.get(self.name, {}):
            self.model = load_backend(self.name, self.spec)
        elif self.backend != "provided" and self.backend not in self.backends:
            known = (*self.backends, "provided", *MODEL_BACKENDS.get(self.name, {}))
            raise ValueError(f"{self.name}: unknown backend {self.backend!r}; available: {known}")

    def columns(self) -> list[str]:
        return list(self.primary.values())

    def _option(self, name: str, default: Any = None) -> Any:
        """`options[name]`, or default; only the names `backends` declares for this backend."""
        if name not in self.backends.get(self.backend, {}):
            raise UndeclaredOptionError(
                f"{self.name}: backend {self.backend!r} reads option {name!r} without declaring it in "
                f"{type(self).__name__}.backends"
            )
        return self.options.get(name, default)

    def _provided(self, batch: dict) -> dict:
        """`backend: provided` — an earlier stage's backend already filled these columns."""
        missing = [c for c in self.columns() if c not in batch]
        if missing:
            raise KeyError(
                f"{self.name}: backend `provided` but no earlier stage filled {missing}; configure a "
                "backend that produces them in an earlier stage"
            )
        return batch

    def _run_model(self, batch: dict) -> dict:
        """Run the model backend on the live rows in chunks of batch_size; a failing chunk is
        retried image by image, so one bad image fails alone."""
        errs = errors_of(batch)
        n = num_rows(batch)
        bs = int(self.spec.get("batch_size") or 8)
        live = [i for i in range(n) if not errs[i]]
        outs: dict[int, dict] = {}

        def infer(idx: list[int]) -> list[dict]:
            Ks = [np.asarray(batch["K"][i]) if "K" in batch else None for i in idx]
            res = self.model.infer([batch["image"][i] for i in idx], Ks)
            if len(res) != len(idx):
                raise RuntimeError(f"backend returned {len(res)} results for {len(idx)} images")
            return res

        for chunk in _chunks(live, bs, self.spec.get("max_batch_pixels"), batch["image"]):
            results = _call_or_one_by_one(infer, chunk, errs, self.name)
            for i, r in zip(chunk, results, strict=True):
                if r is None:
                    continue
                try:
                    outs[i] = self._check(r, batch["image"][i])
                except RowError as e:
                    errs[i] = f"{self.name}: {e}"
        # A backend's extra outputs fill only columns no earlier stage filled: a depth model's focal
        # guess must not overwrite K from a configured intrinsics stage.
        own = set(self.primary.values())
        # The stage's own columns exist in every batch, even one whose rows all failed: blocks of
        # one dataset must share a schema.
        cols = own | {c for r in outs.values() for c in r if c not in batch}
        for c in cols:
            make = PLACEHOLDER.get(c, lambda: "")
            batch[c] = object_column([outs[i][c] if i in outs and c in outs[i] else make() for i in range(n)])
        return batch

    def _check(self, r: dict, image: np.ndarray) -> dict:
        """Map a backend's dict to columns and reject unusable outputs (NaN maps, wrong sizes)."""
        out = {}
        for key, value in r.items():
            col = self.primary.get(key, key)
            if col not in self.primary.values() and col not in EXTRA_COLUMNS:
                continue
            out[col] = value
        for col in out:
            if col.startswith("depth_") and col != "depth_rel_kind":
                d = np.asarray(out[col], dtype=np.float32)
                check_size(d, image, col)
                vcol = col.replace("depth_", "valid_")
                valid = np.isfinite(d) & (d > 0) if col == "depth_metric" else np.isfinite(d)
                if vcol in out:
                    valid &= np.asarray(out[vcol], dtype=bool)
                if not valid.any():
                    raise RowError(f"model output {col} has no finite valid pixel")
                out[col], out[vcol] = np.where(valid, d, 0).astype(np.float32), valid
        kind_col = self.primary.get("kind")
        if kind_col and kind_col not in out:
            if not self.spec.get("kind"):
                raise RowError("backend did not say which relative kind it produced; set `kind:`")
            out[kind_col] = self.spec["kind"]
        if "K" in out:
            out["K"] = camera.K_as_3x3(out["K"])
        if "g_cam" in out:
            out["g_cam"] = vector3(out["g_cam"], "g_cam")
        return out

    def __call__(self, batch: dict) -> dict:
        if self.backend == "provided":
            return self._provided(batch)
        if self.model is None:
            return self._weightless(batch)
        require(batch, ["image"], self.name)
        batch = self._run_model(batch)
        method = f"{self.backend}:{self.spec.get('model') or ''}"
        for col in self.method_columns:
            batch[col] = np.array([method] * num_rows(batch), dtype=object)
        add_provenance(batch, self.name, self.provenance())
        return batch

    method_columns: tuple[str, ...] = ()

    def _weightless(self, batch: dict) -> dict:
        raise ValueError(f"{self.name}: backend {self.backend!r} needs a model")

    def provenance(self) -> dict:
        return {"backend": self.backend, "model": self.spec.get("model"), "options": self.options}

    def _value(self, batch: dict, i: int, column: str) -> object:
        """`options.value` (one value for every image, e.g. a known rig's K) or the row's column."""
        value = self._option("value", _UNSET)
        if value is not _UNSET:
            return value
        meta = meta_of(batch, i)
        if column not in meta:
            raise RowError(f"source row has no {column!r} value")
        v = meta[column]
        if isinstance(v, str):  # a text cell (CSV) of a column the source does not know to decode
            try:
                return json.loads(v)
            except json.JSONDecodeError as e:
                raise RowError(f"column {column!r} is not valid JSON ({e}): {v[:80]!r}") from None
        return v

    def _depth_input(self, batch: dict, i: int, column: str, inverse: bool = True) -> np.ndarray:
        """The depth-like map a source row names in `column`, decoded with its scale and brought
        to the (possibly downscaled) image's size; (H, W) float32. inverse: the map is a depth (a
        disparity: False), for the resampling (_follow_downscale)."""
        meta = meta_of(batch, i)
        h, w = batch["image"][i].shape[:2]
        wh = _decoded_wh(batch, i) or (w, h)  # as decoded: a map of that size follows a downscale
        # A column's own `<column>_scale`, else the row's `depth_scale`: the `depth` file's, which
        # another file shares only as an integer encoding (a float map of its own is metres).
        own = column == "depth" or f"{column}_scale" in meta
        scale = meta.get(f"{column}_scale", meta.get("depth_scale"))
        # An encoding is the file's own: `<column>_encoding`, or `depth_encoding` for the `depth` file only.
        encoding = meta.get(f"{column}_encoding", meta.get("depth_encoding") if column == "depth" else None)
        data = self._bytes(batch, i, column)
        d = _DECODED.get(
            batch[f"{column}_bytes"],
            i,
            (scale, own, column, wh, encoding),
            lambda: decode_depth(data, scale, column, image_wh=wh, scale_floats=own, encoding=encoding),
        )
        d = _follow_downscale(d, batch, i, inverse)
        try:
            check_size(d, batch["image"][i], column)
        except RowError as e:
            raise RowError(f"{e}{_turned_by_exif(batch, i, d)}") from None
        return d

    def _bytes(self, batch: dict, i: int, column: str) -> bytes:
        col = f"{column}_bytes"
        if col not in batch:
            raise RowError(f"source row has no {column!r} file")
        data = batch[col][i]
        if data is None or len(data) == 0:
            given = meta_of(batch, i).get(column)
            if given is not None and not isinstance(given, str):  # fetch reads path strings only
                raise RowError(f"{column!r} is {type(given).__name__} {str(given)[:40]}, not the path or URL of a file")
            raise RowError(f"{column!r} is missing for this image")
        return bytes(data)


class _DecodedDepths:
    """The depth maps decoded from one batch's column, for the next stage that reads the same file.

    The relative and metric stages of an RGB-D source (or the demo's fake backends) both read the
    row's depth file: each decoded it (2.7 ms a 640×480 16-bit PNG here, a fifth of what those two
    stages cost in the demo). Entries are kept for one column array at a time (a batch's
    `<column>_bytes`: a new batch, or the same one after an Arrow round trip between stages, starts
    afresh), up to MAX_BYTES (a 16-row batch of 640×480 maps is 19 MB; of 16 MP ones, one map fits:
    the memo never costs a batch more than that), and hold that array, so no id is reused while they
    live. The maps are read-only: every caller copies before it changes one.
    """

    MAX_BYTES = 64 << 20

    def __init__(self) -> None:
        self._cells: np.ndarray | None = None
        self._maps: dict[tuple, np.ndarray] = {}
        self._nbytes = 0

    def get(self, cells: np.ndarray, i: int, how: tuple, decode: Callable[[], np.ndarray]) -> np.ndarray:
        """The map decoded from cells[i] as `how` (scale, column, image size) says: kept, or decode()'s
        (then kept within MAX_BYTES); read-only."""
        if cells is not self._cells:
            self._cells, self._maps, self._nbytes = cells, {}, 0
        key = (i, *how)
        depth = self._maps.get(key)
        if depth is None:
            depth = decode()
            depth.setflags(write=False)
            if self._nbytes + depth.nbytes <= self.MAX_BYTES:
                self._maps[key] = depth
                self._nbytes += depth.nbytes
        return depth


_DECODED = _DecodedDepths()


def _call_or_one_by_one(call, rows: list[int], errs: np.ndarray, stage: str) -> list:
    """call(rows) for a whole model call; if it fails, again image by image, so one bad image
    fails alone (its error set, its result None)."""
    try:
        return call(rows)
    except MODEL_FAILURES:
        out = []
        for i in rows:
            try:
                out.append(call([i])[0])
                continue
            except (RowError, GeometryError) as e:  # the image's own fault, as map_rows words it
                errs[i] = f"{stage}: {e}"
            except MODEL_FAILURES as e:
                errs[i] = unexpected_reason(stage, e)
            out.append(None)
        return out


def _chunks(rows: list[int], batch_size: int, max_pixels: int | None, images) -> list[list[int]]:
    """Split rows into model calls of ≤ batch_size images and ≤ max_pixels pixels (a call always
    holds at least one image), so a batch of panoramas cannot exhaust an actor's memory."""
    out, cur, px = [], [], 0
    for i in rows:
        n = int(images[i].shape[0]) * int(images[i].shape[1])
        if cur and (len(cur) >= batch_size or (max_pixels and px + n > max_pixels)):
            out.append(cur)
            cur, px = [], 0
        cur.append(i)
        px += n
    if cur:
        out.append(cur)
    return out


class IntrinsicsStage(_Stage):
    """Adds `K` (3, 3, pixels of the decoded image) and `K_method`."""

    name = "intrinsics"
    backends = {
        "input": {"value": _K},
        "exif": {"fallback_fov_deg": _FOV, "axis": _AXIS},
        "default_fov": {"fov_deg": _FOV, "axis": _AXIS},
        "fake": {"value": _K},
    }
    primary = {"K": "K"}
    method_columns = ("K_method",)

    def _weightless(self, batch: dict) -> dict:
        require(batch, ["image"], self.name)
        column = self.spec.get("column") or "K"
        # Each backend reads only the options it declares (input and fake: `value`, in _value).
        axis = self._option("axis", "x") if self.backend in ("default_fov", "exif") else "x"
        fov = float(self._option("fov_deg", 60.0)) if self.backend == "default_fov" else None
        fallback = self._option("fallback_fov_deg") if self.backend == "exif" else None

        def one(i: int) -> dict:
            h, w = batch["image"][i].shape[:2]
            if self.backend in ("input", "fake"):
                K = camera.K_as_3x3(self._value(batch, i, column))
                src = _decoded_wh(batch, i)
                if src is not None and src != (w, h):  # the image was downscaled at decode
                    K = camera.K_resize(K, src, (w, h))
                return {"K": K, "K_method": self.backend}
            if self.backend == "default_fov":
                return {"K": camera.K_from_fov(fov, w, h, axis), "K_method": f"default_fov:{fov:g}deg:{axis}"}
            # The EXIF describes the file as stored; the image here is upright (its Orientation
            # applied at decode) and maybe downscaled since: K for the stored size, then oriented
            # (intrinsics_from_exif), then rescaled to this image.
            tags = json.loads(batch["exif"][i] or "{}")
            upright = _decoded_wh(batch, i) or (w, h)
            res = intrinsics_from_exif(tags, stored_wh(tags, upright))
            if res.K_oriented is not None:
                K = res.K_oriented if upright == (w, h) else camera.K_resize(res.K_oriented, upright, (w, h))
                return {"K": K, "K_method": f"exif:{res.method}"}
            if fallback is not None:
                return {
                    "K": camera.K_from_fov(float(fallback), w, h, axis),
                    "K_method": f"default_fov:{fallback}deg ({res.reason})",
                }
            raise RowError(
                f"{res.reason}; set stages.intrinsics.options.fallback_fov_deg to use a field of view instead"
            )

        batch = map_rows(batch, {"K": PLACEHOLDER["K"], "K_method": lambda: ""}, one, self.name)
        add_provenance(batch, self.name, self.provenance())
        return batch


class MetricDepthStage(_Stage):
    """Adds `depth_metric` (H, W) float32 metres and `valid_metric`."""

    name = "metric_depth"
    backends = {
        "input": {},
        "fake": {
            "delay_s": number_option(0),
            "rel_noise": number_option(0, 1 / 3, hi_open=True),  # noisy_metric keeps depth > 0 below 1/3
            "blur_px": number_option(0),
            "bias": number_option(0, lo_open=True),
        },
    }
    primary = {"depth": "depth_metric", "valid": "valid_metric"}

    def _weightless(self, batch: dict) -> dict:
        require(batch, ["image"], self.name)
        column = self.spec.get("column") or "depth"

        def one(i: int) -> dict:
            d = self._depth_input(batch, i, column)
            valid = np.isfinite(d) & (d > 0)
            if self.backend == "fake":
                delay_s = self._option("delay_s")
                if delay_s:  # a model's latency, for tests that need pacing
                    time.sleep(float(delay_s))
                d = noisy_metric(
                    d,
                    valid,
                    rel_noise=float(self._option("rel_noise", 0.0)),
                    blur_px=float(self._option("blur_px", 0.0)),
                    bias=float(self._option("bias", 1.0)),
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
    backends = {
        "input": {},
        "fake": {
            "kind": choice_option(*RELATIVE_KINDS),
            "scale": number_option(0, lo_open=True),
            "shift": number_option(),
        },
    }
    primary = {"depth": "depth_rel", "valid": "valid_rel", "kind": "depth_rel_kind"}

    def _weightless(self, batch: dict) -> dict:
        require(batch, ["image"], self.name)
        column = self.spec.get("column") or "depth"

        def one(i: int) -> dict:
            meta = meta_of(batch, i)
            kind = self.spec.get("kind") or meta.get(f"{column}_kind") or meta.get("depth_rel_kind")
            if self.backend == "fake":
                kind = self._option("kind", "scale_invariant_depth")
            if kind not in RELATIVE_KINDS:
                raise RowError(f"relative depth kind unknown ({kind!r}); set stages.relative_depth.kind")
            # the fake backend reads metric depth; an input disparity is affine on planes as it is
            disparity = self.backend != "fake" and kind == "affine_invariant_disparity"
            raw = self._depth_input(batch, i, column, inverse=not disparity)
            valid = np.isfinite(raw) & (raw > 0)
            if self.backend == "fake":
                raw, _ = relative_from_metric(
                    raw,
                    valid,
                    kind,
                    float(self._option("scale", 3.0)),
                    float(self._option("shift", 0.0)),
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
    backends = {
        "input": {"value": _G},
        "floor_plane": {},
        "fake": {"value": _G, "noise_deg": number_option(0, 180)},
    }
    primary = {"g_cam": "g_cam"}
    method_columns = ("gravity_method",)

    def _weightless(self, batch: dict) -> dict:
        column = self.spec.get("column") or "g_cam"
        noise_deg = float(self._option("noise_deg", 0.0)) if self.backend == "fake" else 0.0

        def one(i: int) -> dict:
            if self.backend == "floor_plane":
                return {"g_cam": np.full(3, np.nan), "gravity_method": "floor_plane"}
            g = gravity_vector(self._value(batch, i, column), column)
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


class BoxMasksStage(_Stage):
    """Boxes-only annotations → masks from a box-prompted segmenter (SAM), written back into the
    row's `annotations` as compressed RLE with `"mask_source": "<backend>:<model>"`. A mask's pixels
    beyond its box (grown by a margin: annotations.clip_mask_to_box) are dropped, their count kept as
    `"mask_outside_px"`."""

    name = "box_masks"
    backends = {}
    primary = {}

    def __call__(self, batch: dict) -> dict:
        if self.backend == "provided" or self.model is None:
            return batch
        require(batch, ["image", "annotations"], self.name)
        from pycocotools import mask as mask_utils

        from operators.geometry.annotations import box_prompt, clip_mask_to_box

        errs = errors_of(batch)
        source = f"{self.backend}:{self.spec.get('model') or ''}"
        todo, anns_of, boxes_of = [], {}, {}
        for i in range(num_rows(batch)):
            if errs[i]:
                continue
            try:
                anns = json.loads(batch["annotations"][i] or "[]")
            except json.JSONDecodeError as e:
                errs[i] = f"{self.name}: annotations are not valid JSON ({e})"
                continue
            if not isinstance(anns, list):
                continue
            # Only boxes the lift would read are prompted (a bad or off-image box would fail the
            # whole image in the segmenter, or come back with a mask made up at the border); the
            # others stay boxes-only, and the lift records why it skips them.
            H, W = batch["image"][i].shape[:2]
            prompts = {k: box_prompt(a["bbox"], H, W) for k, a in enumerate(anns) if _boxes_only(a)}
            idx = [k for k, b in prompts.items() if b is not None]
            if not idx:
                continue
            todo.append(i)
            anns_of[i] = (anns, idx)
            boxes_of[i] = np.array([prompts[k] for k in idx], dtype=np.float64)

        def infer(rows: list[int]) -> list[np.ndarray]:
            return self.model.infer_boxes([batch["image"][i] for i in rows], [boxes_of[i] for i in rows])

        bs = int(self.spec.get("batch_size") or 8)
        for chunk in _chunks(todo, bs, self.spec.get("max_batch_pixels"), batch["image"]):
            masks = _call_or_one_by_one(infer, chunk, errs, self.name)
            for i, m in zip(chunk, masks, strict=True):
                if m is None:
                    continue
                anns, idx = anns_of[i]
                for k, mask, box in zip(idx, m, boxes_of[i], strict=True):
                    mask, outside = clip_mask_to_box(mask, box)
                    if outside:
                        anns[k]["mask_outside_px"] = outside
                    if not mask.any():  # stays boxes-only (the frustum rule still boxes it), saying why
                        anns[k]["mask_empty"] = source
                        continue
                    rle = mask_utils.encode(np.asfortranarray(mask.astype(np.uint8)))
                    anns[k]["segmentation"] = {"size": list(rle["size"]), "counts": rle["counts"].decode("ascii")}
                    anns[k]["mask_source"] = source
                batch["annotations"][i] = json.dumps(anns)
        add_provenance(batch, self.name, self.provenance())
        return batch


def _boxes_only(ann: object) -> bool:
    """A non-crowd annotation with a box and no mask."""
    if not isinstance(ann, dict) or ann.get("iscrowd") or not isinstance(ann.get("bbox"), list):
        return False
    seg = ann.get("segmentation")
    return not seg


STAGES = {
    "intrinsics": IntrinsicsStage,
    "relative_depth": RelativeDepthStage,
    "metric_depth": MetricDepthStage,
    "gravity": GravityStage,
    "box_masks": BoxMasksStage,
}


def option_problems(stage: str, backend: str, options: dict) -> list[str]:
    """One message per option value a backend would refuse (or misread) when it runs, by the checks
    a weightless backend's stage declares (`backends`) or a model backend's class (`OPTION_CHECKS`,
    where it has them; what only its model can tell, it judges when it loads)."""
    checks = STAGES[stage].backends.get(backend) if stage in STAGES else {}
    if checks is None:  # not weightless: a model backend's own, if it has any
        checks = getattr(backend_class(stage, backend), "OPTION_CHECKS", {}) if backend in MODEL_BACKENDS[stage] else {}
    out = []
    for key, value in options.items():
        problem = checks[key](value) if key in checks and value is not None else None
        if problem:
            out.append(f"stages.{stage}.options.{key}: {problem}")
    return out


def backend_options(stage: str, backend: str) -> frozenset[str]:
    """The `options:` names `backend` reads in `stage`: a weightless backend's from its stage
    class's `backends`, a model backend's from its class's OPTIONS; `provided` reads none.
    Raises ValueError on an unknown stage or backend."""
    if stage not in STAGES:
        raise ValueError(f"unknown stage {stage!r}; stages: {list(STAGES)}")
    if backend == "provided":
        return frozenset()
    weightless = STAGES[stage].backends
    if backend in weightless:
        return frozenset(weightless[backend])
    return backend_class(stage, backend).OPTIONS


def build_stage(name: str, spec: dict):
    """The stage object for a config entry; raises ValueError on an unknown stage or backend."""
    if name not in STAGES:
        raise ValueError(f"unknown stage {name!r}; stages: {list(STAGES)}")
    try:
        return STAGES[name](spec)
    except GeometryError as e:
        raise ValueError(f"{name}: {e}") from None
