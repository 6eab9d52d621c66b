"""GeoCalib (cvg/GeoCalib) behind the backend interface: gravity and focal length from one image.

`GeoCalibBackend(spec)` builds `geocalib.GeoCalib(weights=...)` with `options.weights`, else
`spec["model"]`, else "pinhole" ("pinhole" | "distorted" download from the GitHub release into
torch.hub's cache; a path loads a local checkpoint).

Upstream contract (read from geocalib/extractor.py `GeoCalib.calibrate`, gravity.py, camera.py):
`calibrate(img, camera_model="pinhole", priors={"focal": tensor}, shared_intrinsics=False)` takes
a (3, H, W) RGB float tensor in [0, 1], resizes it to 320 internally and maps the camera back to
the original pixels. It returns `camera` (`.f` (1, 2) = fx, fy in pixels; `.c` fixed at (W/2,
H/2) in its integer-centred pixels, i.e. the image centre give or take half a pixel: GeoCalib does
not estimate the principal point) and `gravity` (`.rp` (1, 2) = roll, pitch in RADIANS; `.vec3d`
= from_rp(r, p) = [−sin r·cos p, −cos r·cos p, sin p] is the UP direction, never gravity). The
focal prior is in original pixels (calibrate scales it to its resized image).

Outputs: `g_cam` = gravity.g_cam_from_geocalib(roll, pitch) and `K` = (fx, fy, geometric centre
((W − 1)/2, (H − 1)/2)); distortion parameters of the non-pinhole camera models are not kept (we
model pinhole cameras only). In the gravity stage K is returned only for rows without one, so an
earlier intrinsics stage's K is not replaced; in the intrinsics stage K is the stage's column.

Batching: GeoCalib's batch > 1 only works with shared intrinsics (calibrate asserts a batch of one
otherwise), which would be wrong for a dataset of unrelated photos, so each image is calibrated
on its own inside `infer`. What parallelises GeoCalib is the actor pool's size
(`resources.concurrency`; several actors can share a GPU, it is a small model), not the batch;
the stage still hands whole batches to the backend so the rest of the pipeline stays batched.

Options: `weights`, `camera_model` ("pinhole" | "simple_radial" | "simple_divisional"),
`use_known_focal` (default True: a known K's mean focal is the focal prior), `device`.
"""

from __future__ import annotations

import numpy as np

from operators.backends.base import pick_device, require_module
from operators.geometry import camera, gravity
from operators.geometry.errors import GeometryError
from operators.stages.base import RowError

HINT = (
    "pip install --no-deps git+https://github.com/cvg/GeoCalib && pip install kornia matplotlib torchvision "
    "(--no-deps: its opencv-python would be a second OpenCV; docs/install-models.md)"
)
CAMERA_MODELS = ("pinhole", "simple_radial", "simple_divisional")


class GeoCalibBackend:
    """GeoCalib behind the backend interface (see the module docstring for the contract)."""

    # The packages __init__ imports (module, install hint), looked up before a local run starts.
    REQUIRES = (("torch", "pip install torch"), ("geocalib", HINT))
    # The `options:` names read below; config load rejects any other key.
    OPTIONS = frozenset({"weights", "camera_model", "use_known_focal", "device"})

    def __init__(self, spec: dict, model=None):
        self.spec = dict(spec)
        opts = dict(self.spec.get("options") or {})
        self.stage = self.spec.get("stage")
        self.weights = str(opts.get("weights") or self.spec.get("model") or "pinhole")
        self.camera_model = str(opts.get("camera_model", "pinhole"))
        if self.camera_model not in CAMERA_MODELS:
            raise ValueError(
                f"geocalib: options.camera_model must be one of {CAMERA_MODELS}, got {self.camera_model!r}"
            )
        self.use_known_focal = bool(opts.get("use_known_focal", True))
        self.torch = require_module("torch", "pip install torch")
        self.device = pick_device(opts.get("device"))
        self.model = model if model is not None else self._load()
        self.model.to(self.device).eval()

    def _load(self):
        module = require_module("geocalib", HINT)
        return module.GeoCalib(weights=self.weights)

    def infer(self, images: list[np.ndarray], Ks: list[np.ndarray | None]) -> list[dict]:
        """images: (H, W, 3) uint8 RGB; Ks: known K (focal prior) or None. One dict per image."""
        torch = self.torch
        results = []
        for img, K_known in zip(images, Ks, strict=True):
            h, w = img.shape[:2]
            x = torch.from_numpy(np.ascontiguousarray(img[..., :3])).to(self.device)
            x = x.permute(2, 0, 1).float().div_(255.0)
            priors = {}
            if K_known is not None and self.use_known_focal:
                K_in = camera.K_as_3x3(K_known)
                priors["focal"] = torch.tensor(0.5 * (K_in[0, 0] + K_in[1, 1]), dtype=torch.float32, device=self.device)
            with torch.inference_mode():
                out = self.model.calibrate(x, camera_model=self.camera_model, priors=priors, shared_intrinsics=False)
            roll, pitch = (float(v) for v in out["gravity"].rp.reshape(-1, 2)[0].tolist())
            fx, fy = (float(v) for v in out["camera"].f.reshape(-1, 2)[0].tolist())
            g = gravity.g_cam_from_geocalib(roll, pitch)
            if not np.all(np.isfinite(g)):
                raise RowError("GeoCalib returned a non-finite roll/pitch")
            row = {"g_cam": g}
            if K_known is None or self.stage == "intrinsics":
                try:
                    row["K"] = camera.make_K(fx, fy, (w - 1) / 2.0, (h - 1) / 2.0)
                except GeometryError as e:
                    raise RowError(f"GeoCalib returned an unusable focal: {e}") from None
            results.append(row)
        return results
