"""The small interface every model backend implements, and the registry that finds them.

A backend is built once per actor (weights loaded in `__init__`, device chosen there from
options, never at import) and called on a list of images:

    backend.infer(images, Ks) -> list[dict]

images: (H, W, 3) uint8 RGB arrays of varying sizes; Ks: the rows' (3, 3) intrinsics in pixels
of those images, or None where no intrinsics stage ran before. Each returned dict is keyed by
COLUMN names, at the ORIGINAL resolution and in our conventions (docs/conventions.md):

    "depth_metric" (H, W) float32 metres, "valid_metric" (H, W) bool
    "depth_rel" (H, W) float32 in the kind's units, "valid_rel" (H, W) bool, "depth_rel_kind" str
    "K" (3, 3) float64, pixels of the original image
    "g_cam" (3,) unit gravity (pointing down), OpenCV camera frame

A backend fills its own stage's columns and may fill other stages' columns too (Depth Pro:
depth_metric + K; MoGe-2: depth_metric + K; GeoCalib: g_cam + K); later stages configured with
`backend: provided` then use them. ("depth", "valid", "kind" are accepted as the stage's own.)

Box-prompted segmenters (stage box_masks) implement instead

    backend.infer_boxes(images, boxes) -> list[np.ndarray]

boxes: per image an (M, 4) float array of [x0, y0, x1, y1] box edges in continuous OpenCV pixel
coordinates of that image (pixel centres at integers); returns per image (M, H, W) bool masks.

A failure confined to one image raises RowError from infer for a batch of one; the stage retries
a failed batch image by image so one bad image never fails the others. Missing packages or
weights raise EnvironmentError at construction, with the install hint.

Each backend class declares the `options:` names it reads, `OPTIONS = frozenset({...})`; config
load rejects any other key, so a misspelled option fails there instead of being ignored.
"""

from __future__ import annotations

import importlib
import importlib.util
from typing import Protocol

import numpy as np


class Backend(Protocol):
    def infer(self, images: list[np.ndarray], Ks: list[np.ndarray | None]) -> list[dict]: ...


class BackendUnavailable(EnvironmentError):
    """A backend's package or weights are missing; the message says how to install them."""


def require_module(module: str, hint: str):
    """Import `module` or raise BackendUnavailable with the install hint."""
    try:
        return importlib.import_module(module)
    except ImportError as e:
        raise BackendUnavailable(f"{module} is not installed ({e}); {hint}") from None


# stage -> backend name -> "module:Class". Model backends live in their own modules and import
# their heavy dependencies inside __init__.
MODEL_BACKENDS: dict[str, dict[str, str]] = {
    "intrinsics": {
        "hf": "operators.backends.hf:HfDepthBackend",  # Depth Pro: K (+ depth_metric)
        "onnx": "operators.backends.onnx:OnnxBackend",
        "moge": "operators.backends.moge:MoGeBackend",
        "wildcamera": "operators.backends.wildcamera:WildCameraBackend",
        "geocalib": "operators.backends.geocalib:GeoCalibBackend",
        "perspective_fields": "operators.backends.perspective_fields:PerspectiveFieldsBackend",
    },
    "relative_depth": {
        "hf": "operators.backends.hf:HfDepthBackend",
        "onnx": "operators.backends.onnx:OnnxBackend",
        "moge": "operators.backends.moge:MoGeBackend",
    },
    "metric_depth": {
        "hf": "operators.backends.hf:HfDepthBackend",
        "onnx": "operators.backends.onnx:OnnxBackend",
        "moge": "operators.backends.moge:MoGeBackend",
        "metric3d": "operators.backends.metric3d:Metric3DBackend",
        "crashtest": "operators.backends.testing:CrashTestBackend",  # tests only: kills its worker
        "crashtest_task": "operators.backends.testing:CrashTestBackend",  # the same, run in the task steps
    },
    "gravity": {
        "onnx": "operators.backends.onnx:OnnxBackend",
        "geocalib": "operators.backends.geocalib:GeoCalibBackend",
        "perspective_fields": "operators.backends.perspective_fields:PerspectiveFieldsBackend",
    },
    "box_masks": {
        "hf": "operators.backends.sam:SamBackend",
    },
}


TEST_BACKENDS = frozenset({"crashtest", "crashtest_task"})
"""Backends for the test suite: accepted in configs, left out of the lists users are shown."""


def backend_class(stage: str, backend: str | None) -> type:
    """The class of a model backend (importing its module, not its heavy packages). Each declares
    `OPTIONS`, a frozenset of the `options:` names it reads; config load rejects any other."""
    table = MODEL_BACKENDS.get(stage, {})
    if backend not in table:
        raise ValueError(f"{stage}: no model backend {backend!r}; available: {sorted(set(table) - TEST_BACKENDS)}")
    module, cls = table[backend].split(":")
    return getattr(importlib.import_module(module), cls)


def missing_packages(stage: str, spec: dict) -> list[str]:
    """What this Python lacks of the packages a model backend imports when it starts (its class's
    `REQUIRES`), each with its install hint. Looked up with importlib.util.find_spec: nothing is
    imported, so a check costs milliseconds, not torch's import."""
    out = []
    for module, hint in getattr(backend_class(stage, spec.get("backend")), "REQUIRES", ()):
        try:
            found = importlib.util.find_spec(module) is not None
        except (ImportError, ValueError):
            found = False
        if not found:
            out.append(f"{module} is not installed; {hint}")
    return out


_TRUE = {"1", "ON", "YES", "TRUE"}  # huggingface_hub's reading of its boolean variables


def offline_hub_model(stage: str, spec: dict) -> str | None:
    """Why a stage cannot load its model here, when that is known before any actor starts: its backend
    reads the Hugging Face hub (`READS_HF_HUB`), `model` is a hub id (org/name, not a local path),
    HF_HUB_OFFLINE or TRANSFORMERS_OFFLINE is set, and the cache holds no snapshot of it. Else None.
    Offline, each model actor failed to start with ~130 lines of Ray's logs before the same message."""
    import os

    model = spec.get("model")
    if not getattr(backend_class(stage, spec.get("backend")), "READS_HF_HUB", False):
        return None
    if not isinstance(model, str) or "://" in model or model.count("/") != 1 or model.startswith(("/", ".", "~")):
        return None
    if os.path.exists(os.path.expanduser(model)):
        return None
    if not any(os.environ.get(v, "").upper() in _TRUE for v in ("HF_HUB_OFFLINE", "TRANSFORMERS_OFFLINE")):
        return None
    from huggingface_hub import constants

    snapshots = os.path.join(constants.HF_HUB_CACHE, "models--" + model.replace("/", "--"), "snapshots")
    if os.path.isdir(snapshots) and os.listdir(snapshots):
        return None
    return (
        f"{stage}: cannot load {spec.get('backend')} model {model!r} (offline: HF_HUB_OFFLINE is set and the "
        f"Hugging Face cache {constants.HF_HUB_CACHE} holds no snapshot of it); download it first "
        f"(`hf download {model}`) or point `model` at a saved checkpoint folder"
    )


def load_backend(stage: str, spec: dict) -> Backend:
    """Build the model backend named by spec["backend"] for `stage`."""
    return backend_class(stage, spec.get("backend"))(dict(spec, stage=stage))


def pick_device(requested: str | None = None) -> str:
    """'cuda' when available (or requested), else 'cpu'; called from a backend's __init__."""
    import torch

    if requested:
        if requested.startswith("cuda") and not torch.cuda.is_available():
            raise BackendUnavailable(f"device {requested!r} requested but CUDA is not available")
        return requested
    return "cuda" if torch.cuda.is_available() else "cpu"
