"""A generic ONNX Runtime backend for models exported to ONNX (depth, focal, gravity heads).

The model comes from a local path or an fsspec URL (``s3://…``, ``https://…``) to one ``.onnx``
file; this backend never looks anything up in a model hub. A local file is handed to ONNX Runtime
by path so that weights saved as external data beside it (``model.onnx.data``, the dynamo
exporter's habit for large models) resolve; a remote file is read to bytes (it must then carry
its weights inside). Providers: CUDA when ONNX Runtime has it (``onnxruntime-gpu``), then CPU;
``options.device: cpu`` forces CPU, ``cuda`` fails without the CUDA provider.

The contract an exported model must follow
-----------------------------------------
Input ``image`` (``options.input_name``; a model with one other input uses that one):
float32 (or float16) (B, 3, h, w), RGB, ``(rgb / 255 − mean) / std`` with ``options.mean`` /
``options.std`` (default ImageNet: mean 0.485 0.456 0.406, std 0.229 0.224 0.225; give
mean 0,0,0 and std 1,1,1 for a model that takes [0, 1]). Padding is 0 in that normalised space
(the mean colour).

Input size (h, w):
- fixed: an export whose input has static h, w (ViT exports keep only the batch dynamic) runs at
  that size; ``options.input_size: [h, w]`` must then agree, and a model with dynamic h, w needs
  it to run every image at one size;
- dynamic, no ``input_size``: each image runs near its own size — scaled down to fit
  ``options.max_side`` (long side, pixels) when given, padded up to a multiple of
  ``options.multiple_of`` (default 1); images that come out the same size share one run.
Resizing (``options.resize``): ``pad`` (default) keeps the aspect ratio and pads, centred
(camera.plan_resize_pad); ``stretch`` resizes to (h, w) exactly (anisotropic: fx ≠ fy after
mapping back; angles a model reads from a stretched image are distorted, so prefer ``pad``).
A batch dimension fixed to N runs in chunks of N (the last one padded by repetition).

Optional input ``K``: float32 (B, 3, 3), the row's intrinsics in MODEL-INPUT pixels (for models
that take a focal, e.g. canonical-camera metric depth); rows without K fail with a RowError.

Outputs, by name (others are ignored):
- ``depth`` (B, h', w') or (B, 1, h', w'): planar depth over the whole model input (padding
  included; h', w' may differ from h, w — it is resized to (h, w) first, pixel-area convention).
  Metres (``options.depth: metric``, the default in the metric_depth stage) or relative in the
  spec's ``kind`` (``depth: relative``, the default in relative_depth; ``kind`` is then required).
  In other stages a depth output is ignored unless ``options.depth`` says what it is.
- ``valid`` or ``mask`` (B, h', w'): bool, or float/int with valid > ``options.valid_threshold``
  (0.5). Non-finite depth is invalid anyway.
- ``focal_px`` (B,), (B, 1) or (B, 2) (fx, fy): focal length in MODEL-INPUT pixels.
- ``fov_deg`` (B,) or (B, 1): field of view across the whole model input, its width
  (``options.fov_axis: x``, default) or height (``y``); f = 0.5·size / tan(fov / 2).
  Either one gives K with the principal point at the original image's centre, mapped back to
  ORIGINAL pixels through the resize plan (fx = f / sx, fy = f / sy).
- ``g_cam`` (B, 3): gravity (down) in the OpenCV camera frame, any length (normalised here).
- ``roll_pitch_rad`` (B, 2): GeoCalib's roll and pitch in radians (gravity.g_cam_from_geocalib).

Each stage needs its own output (at construction, else a ValueError naming what the model has):
intrinsics ← focal_px | fov_deg; relative_depth, metric_depth ← depth; gravity ← g_cam |
roll_pitch_rad. Every other output the model has fills its column too (``K``, ``g_cam``,
``depth_*``), unless ``options.emit`` lists the columns to keep.

Returned per image, at the original resolution: ``depth_metric`` + ``valid_metric`` or
``depth_rel`` + ``valid_rel`` + ``depth_rel_kind``, ``K`` (3, 3) float64 original pixels,
``g_cam`` (3,) unit.
"""

from __future__ import annotations

import math
import os
from collections import defaultdict

import cv2
import numpy as np

from operators.backends.base import BackendUnavailable, require_module
from operators.geometry import camera
from operators.geometry.fusion import RELATIVE_KINDS
from operators.geometry.gravity import g_cam_from_geocalib
from operators.stages.base import RowError, choice_option, number_option, parsed_option, whole_number_option

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

FOCAL_OUTPUTS = ("focal_px", "fov_deg")
GRAVITY_OUTPUTS = ("g_cam", "roll_pitch_rad")
VALID_OUTPUTS = ("valid", "mask")
KNOWN_OUTPUTS = ("depth", *VALID_OUTPUTS, *FOCAL_OUTPUTS, *GRAVITY_OUTPUTS)
STAGE_NEEDS = {
    "intrinsics": FOCAL_OUTPUTS,
    "relative_depth": ("depth",),
    "metric_depth": ("depth",),
    "gravity": GRAVITY_OUTPUTS,
}
_ORT_HINT = "pip install onnxruntime (CPU) or onnxruntime-gpu (CUDA)"


def _read_model(model: str | None) -> str | bytes:
    """A local path (ONNX Runtime resolves external data beside it) or the bytes of a URL."""
    if not model:
        raise ValueError("onnx backend: set `model:` to the local path or URL of an exported .onnx file")
    model = str(model)
    local = model[len("file://") :] if model.startswith("file://") else model
    if "://" not in local:
        if not os.path.isfile(local):
            raise BackendUnavailable(
                f"onnx backend: model file {model!r} not found; the onnx backend loads only a local path "
                "or URL of an exported .onnx file (it never downloads from a model hub)"
            )
        return local
    import fsspec

    try:
        with fsspec.open(model, "rb") as f:
            return f.read()
    except FileNotFoundError:
        raise BackendUnavailable(f"onnx backend: model file {model!r} not found") from None


def _providers(ort, device: str | None) -> list[str]:
    available = ort.get_available_providers()
    has_cuda = "CUDAExecutionProvider" in available
    if device and str(device).startswith("cuda"):
        if not has_cuda:
            raise BackendUnavailable(
                f"device {device!r} requested but ONNX Runtime has no CUDAExecutionProvider "
                f"(available: {available}); pip install onnxruntime-gpu"
            )
        return ["CUDAExecutionProvider", "CPUExecutionProvider"]
    if device == "cpu" or not has_cuda:
        return ["CPUExecutionProvider"]
    return ["CUDAExecutionProvider", "CPUExecutionProvider"]


def _column_owner(column: str) -> str:
    """The column whose emission carries this one along (valid_* and the kind go with depth_*)."""
    if column == "depth_rel_kind":
        return "depth_rel"
    return column.replace("valid_", "depth_", 1) if column.startswith("valid_") else column


def _static(dim) -> int | None:
    return dim if isinstance(dim, int) and dim > 0 else None


_WHOLE = whole_number_option(1)


def _size_pair(v: object) -> None:
    if not isinstance(v, list | tuple) or len(v) != 2 or any(_WHOLE(x) for x in v):
        raise ValueError(f"must be [h, w], two whole numbers >= 1, got {v!r}")


def _three_numbers(v: object, positive: bool = False) -> None:
    ok = isinstance(v, list | tuple) and len(v) == 3
    ok = ok and all(isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x) for x in v)
    if not ok or (positive and min(v) <= 0):
        raise ValueError(f"must be three {'positive ' if positive else ''}numbers (R, G, B), got {v!r}")


class OnnxBackend:
    """ONNX Runtime session for one exported model; see the module docstring for the contract."""

    # The packages __init__ imports (module, install hint), looked up before a local run starts.
    REQUIRES = (("onnxruntime", _ORT_HINT),)
    # The `options:` names read below; config load rejects any other key.
    OPTIONS = frozenset(
        {
            "device",
            "input_name",
            "input_size",
            "resize",
            "multiple_of",
            "max_side",
            "mean",
            "std",
            "fov_axis",
            "valid_threshold",
            "depth",
            "emit",
        }
    )
    # Checked at config load (`lift3d validate`), before a model actor starts: each was a ValueError
    # in __init__, which a run meets only once Ray has started its actors (QA).
    OPTION_CHECKS = {
        "input_size": parsed_option(_size_pair),
        "resize": choice_option("pad", "stretch"),
        "multiple_of": whole_number_option(1),
        "max_side": number_option(0, lo_open=True),
        "mean": parsed_option(_three_numbers),
        "std": parsed_option(lambda v: _three_numbers(v, positive=True)),
        "fov_axis": choice_option("x", "y"),
        "valid_threshold": number_option(),
        "depth": choice_option("metric", "relative", "ignore"),
    }

    def __init__(self, spec: dict):
        ort = require_module("onnxruntime", _ORT_HINT)
        self.spec = dict(spec)
        self.stage = self.spec.get("stage")
        opts = dict(self.spec.get("options") or {})
        self.options = opts
        self.session = ort.InferenceSession(
            _read_model(self.spec.get("model")), providers=_providers(ort, opts.get("device"))
        )
        inputs = {i.name: i for i in self.session.get_inputs()}
        outputs = [o.name for o in self.session.get_outputs()]

        # --- inputs
        name = opts.get("input_name", "image")
        if name not in inputs:
            others = [n for n in inputs if n != "K"]
            if "input_name" in opts or len(others) != 1:
                raise ValueError(f"onnx model has no input {name!r}; its inputs: {list(inputs)}")
            name = others[0]
        self.input_name = name
        shape = list(inputs[name].shape)
        if len(shape) != 4 or shape[1] not in (3, "3"):
            raise ValueError(f"onnx input {name!r} must be (B, 3, h, w), got {shape}")
        self.input_dtype = np.float16 if inputs[name].type == "tensor(float16)" else np.float32
        self.batch_fixed = _static(shape[0])
        static_hw = (_static(shape[2]), _static(shape[3]))
        size = opts.get("input_size")
        if size is not None:
            size = tuple(int(v) for v in size)
            if len(size) != 2 or min(size) <= 0:
                raise ValueError(f"onnx options.input_size must be [h, w], got {opts.get('input_size')!r}")
            if any(s is not None and s != v for s, v in zip(static_hw, size, strict=True)):
                raise ValueError(f"onnx options.input_size {list(size)} != the model input {shape}")
        elif all(static_hw):
            size = static_hw
        elif any(static_hw):
            raise ValueError(f"onnx input {shape} has one fixed spatial size; set options.input_size: [h, w]")
        self.input_hw: tuple[int, int] | None = size
        self.takes_K = "K" in inputs
        extra = [n for n in inputs if n not in (name, "K")]
        if extra:
            raise ValueError(f"onnx model has inputs {extra} this backend cannot feed (only {name!r}, 'K')")
        self.resize = opts.get("resize", "pad")
        if self.resize not in ("pad", "stretch"):
            raise ValueError(f"onnx options.resize must be 'pad' or 'stretch', got {self.resize!r}")
        self.multiple_of = int(opts.get("multiple_of", 1))
        self.max_side = opts.get("max_side")
        self.mean = np.asarray(opts.get("mean", IMAGENET_MEAN), np.float32).reshape(3)
        self.std = np.asarray(opts.get("std", IMAGENET_STD), np.float32).reshape(3)
        self.fov_axis = opts.get("fov_axis", "x")
        if self.fov_axis not in ("x", "y"):
            raise ValueError(f"onnx options.fov_axis must be 'x' or 'y', got {self.fov_axis!r}")
        self.valid_threshold = float(opts.get("valid_threshold", 0.5))

        # --- outputs
        needs = STAGE_NEEDS.get(self.stage)
        if needs and not any(n in outputs for n in needs):
            raise ValueError(
                f"onnx model for stage {self.stage!r} needs an output named {' or '.join(map(repr, needs))}; "
                f"the model's outputs are {outputs} (see operators/backends/onnx.py for the contract)"
            )
        if not any(n in outputs for n in KNOWN_OUTPUTS):
            raise ValueError(f"onnx model has none of the outputs {list(KNOWN_OUTPUTS)}; it has {outputs}")
        default_depth = {"metric_depth": "metric", "relative_depth": "relative"}.get(self.stage, "ignore")
        self.depth_mode = opts.get("depth", default_depth)
        if self.depth_mode not in ("metric", "relative", "ignore"):
            raise ValueError(f"onnx options.depth must be metric|relative|ignore, not {self.depth_mode!r}")
        if self.depth_mode == "relative" and self.spec.get("kind") not in RELATIVE_KINDS:
            raise ValueError(
                f"onnx relative depth needs `kind:` in {list(RELATIVE_KINDS)}, got {self.spec.get('kind')!r}"
            )
        wanted = set(FOCAL_OUTPUTS + GRAVITY_OUTPUTS)
        if self.depth_mode != "ignore":
            wanted |= {"depth", *VALID_OUTPUTS}
        self.outputs = [o for o in outputs if o in wanted]
        if not self.outputs:
            raise ValueError(
                f"onnx model outputs {outputs} give nothing for stage {self.stage!r}; set options.depth "
                "to metric or relative to use its depth"
            )
        self.emit = set(opts["emit"]) if opts.get("emit") else None

    # --- planning and pre-processing

    def plan(self, width: int, height: int) -> camera.ResizePlan:
        """How a (width × height) original becomes this model's input."""
        if self.input_hw is not None:
            h, w = self.input_hw
            return camera.plan_resize_pad((width, height), (w, h), keep_ratio=self.resize == "pad")
        s = 1.0
        if self.max_side:
            s = min(1.0, float(self.max_side) / max(width, height))
        target = (max(1, round(width * s)), max(1, round(height * s)))
        return camera.plan_resize_pad((width, height), target, keep_ratio=True, multiple_of=self.multiple_of)

    def _prepare(self, image: np.ndarray, plan: camera.ResizePlan) -> np.ndarray:
        """(3, h, w) normalised input; padding is 0 after normalising (the mean colour)."""
        x = plan.apply_to_image(image).astype(np.float32)
        x = (x * np.float32(1 / 255) - self.mean) / self.std
        rw, rh = plan.resized_wh
        x[: plan.pad_top] = 0.0
        x[plan.pad_top + rh :] = 0.0
        x[:, : plan.pad_left] = 0.0
        x[:, plan.pad_left + rw :] = 0.0
        return np.ascontiguousarray(x.transpose(2, 0, 1))

    # --- inference

    def infer(self, images: list[np.ndarray], Ks: list[np.ndarray | None]) -> list[dict]:
        """Per image a dict of columns at the original resolution (see the module docstring)."""
        plans = [self.plan(im.shape[1], im.shape[0]) for im in images]
        groups: dict[tuple[int, int], list[int]] = defaultdict(list)
        for i, p in enumerate(plans):
            groups[p.model_wh].append(i)
        results: list[dict | None] = [None] * len(images)
        for idx in groups.values():
            raw = self._run(
                [self._prepare(images[i], plans[i]) for i in idx],
                [Ks[i] for i in idx] if Ks else [None] * len(idx),
                [plans[i] for i in idx],
            )
            for j, i in enumerate(idx):
                results[i] = self._outputs({k: v[j] for k, v in raw.items()}, plans[i])
        return results

    def _run(self, xs: list[np.ndarray], Ks: list, plans: list[camera.ResizePlan]) -> dict[str, np.ndarray]:
        """One session.run per chunk (the whole group when the batch is dynamic)."""
        n = len(xs)
        feeds = {self.input_name: np.stack(xs).astype(self.input_dtype, copy=False)}
        if self.takes_K:
            if any(K is None for K in Ks):
                raise RowError("onnx model takes K but the row has none; configure an intrinsics stage first")
            K_model = [p.K_to_model(K) for K, p in zip(Ks, plans, strict=True)]
            feeds["K"] = np.stack(K_model).astype(np.float32)
        step = self.batch_fixed or n
        chunks = []
        for start in range(0, n, step):
            feed = {k: v[start : start + step] for k, v in feeds.items()}
            short = step - len(feed[self.input_name])
            if short:  # a fixed batch size: repeat the last image, drop its outputs after
                feed = {k: np.concatenate([v, np.repeat(v[-1:], short, axis=0)]) for k, v in feed.items()}
            out = self.session.run(self.outputs, feed)
            chunks.append([np.asarray(o)[: step - short] for o in out])
        return {name: np.concatenate([c[j] for c in chunks]) for j, name in enumerate(self.outputs)}

    def _to_original(self, m: np.ndarray, plan: camera.ResizePlan, interpolation: int) -> np.ndarray:
        """A map over the whole model input → the original image's pixels."""
        mw, mh = plan.model_wh
        if m.shape != (mh, mw):
            m = cv2.resize(m, (mw, mh), interpolation=interpolation)
        m = plan.unpad(m)
        ow, oh = plan.original_wh
        if m.shape != (oh, ow):
            m = cv2.resize(np.ascontiguousarray(m), (ow, oh), interpolation=interpolation)
        return m

    def _outputs(self, raw: dict[str, np.ndarray], plan: camera.ResizePlan) -> dict:
        out: dict = {}
        if "depth" in raw:
            d = np.asarray(raw["depth"], np.float32)
            if d.ndim == 3 and d.shape[0] == 1:
                d = d[0]
            if d.ndim != 2:
                raise RowError(f"onnx output 'depth' per image must be (h, w) or (1, h, w), got {d.shape}")
            depth = self._to_original(d, plan, cv2.INTER_LINEAR)
            valid = np.isfinite(depth)
            vname = next((v for v in VALID_OUTPUTS if v in raw), None)
            if vname is not None:
                v = np.asarray(raw[vname])
                v = v[0] if v.ndim == 3 and v.shape[0] == 1 else v
                v = (v > self.valid_threshold) if v.dtype != bool else v
                # Centre-aligned like the depth's INTER_LINEAR (INTER_NEAREST would shift the mask).
                valid &= self._to_original(v.astype(np.uint8), plan, cv2.INTER_NEAREST_EXACT).astype(bool)
            if self.depth_mode == "metric":
                out.update(depth_metric=depth, valid_metric=valid & (depth > 0))
            else:
                out.update(depth_rel=depth, valid_rel=valid, depth_rel_kind=self.spec["kind"])
        focal = self._focal_model(raw, plan)
        if focal is not None:
            ow, oh = plan.original_wh
            # The principal point is the original image's centre, placed in model pixels so the
            # plan maps it back exactly.
            cx, cy = plan.uv_to_model(np.array([[(ow - 1) / 2.0, (oh - 1) / 2.0]]))[0]
            out["K"] = plan.K_to_original(camera.make_K(focal[0], focal[1], cx, cy))
        if "g_cam" in raw:
            g = np.asarray(raw["g_cam"], np.float64).reshape(-1)
            n = np.linalg.norm(g) if g.size == 3 else float("nan")
            if not (np.isfinite(n) and n > 1e-9):
                raise RowError(f"onnx output 'g_cam' is not a finite non-zero 3-vector: {g.tolist()}")
            out["g_cam"] = g / n
        elif "roll_pitch_rad" in raw:
            rp = np.asarray(raw["roll_pitch_rad"], np.float64).reshape(-1)
            if rp.size != 2 or not np.all(np.isfinite(rp)):
                raise RowError(f"onnx output 'roll_pitch_rad' must be 2 finite angles, got {rp.tolist()}")
            out["g_cam"] = g_cam_from_geocalib(rp[0], rp[1])
        if self.emit is not None:
            out = {k: v for k, v in out.items() if _column_owner(k) in self.emit}
        return out

    def _focal_model(self, raw: dict, plan: camera.ResizePlan) -> tuple[float, float] | None:
        """(fx, fy) in model-input pixels from focal_px or fov_deg, or None without either."""
        if "focal_px" in raw:
            f = np.asarray(raw["focal_px"], np.float64).reshape(-1)
            if f.size not in (1, 2):
                raise RowError(f"onnx output 'focal_px' per image must be 1 or 2 numbers, got {f.size}")
            fx, fy = (f[0], f[0]) if f.size == 1 else (f[0], f[1])
        elif "fov_deg" in raw:
            fov = np.asarray(raw["fov_deg"], np.float64).reshape(-1)
            if fov.size != 1 or not (np.isfinite(fov[0]) and 0 < fov[0] < 180):
                raise RowError(f"onnx output 'fov_deg' must be one angle in (0, 180), got {fov.tolist()}")
            mw, mh = plan.model_wh
            fx = fy = camera.focal_from_fov(float(fov[0]), mw if self.fov_axis == "x" else mh)
        else:
            return None
        if not (math.isfinite(fx) and math.isfinite(fy) and fx > 0 and fy > 0):
            raise RowError(f"onnx focal output must be positive and finite, got {fx}, {fy}")
        return float(fx), float(fy)
