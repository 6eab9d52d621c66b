"""PerspectiveFields (jinlinyi/PerspectiveFields, package `perspective2d`) behind the backend
interface: gravity (roll, pitch) and intrinsics from one image.

`PerspectiveFieldsBackend(spec)` builds `PerspectiveFields(spec["model"])`, a version from its
model zoo (default "Paramnet-360Cities-edina-centered"); the constructor fetches the weights with
torch.hub.load_state_dict_from_url, so they are cached under $TORCH_HOME/hub/checkpoints.

Upstream contract (read from perspective2d/perspectivefields.py and
modeling/param_network/param_network.py): `inference_batch([img_bgr, ...])` takes BGR uint8
arrays of any sizes (each resized to 320×320) and runs one forward pass; each result holds
`pred_roll`, `pred_pitch` (DEGREES) and, from ParamNet, the camera:
- "centered" versions (config RECOVER_PP false, class ParamNet): `pred_vfov` in degrees (the
  network regresses vfov/90) and `pred_rel_focal = 1/2/tan(x)` with x = vfov/90 — a bug (x is
  not half the FoV in radians; the focal is 0.5/tan(vfov/2)). We compute the focal from
  `pred_vfov` instead: f = 0.5·H / tan(vfov/2), principal point at the centre.
- "uncentered" versions (ParamNetConvNextRegress): `pred_rel_cx`, `pred_rel_cy` (offsets of the
  principal point from the centre, fractions of W and H) and `pred_rel_focal` = f/H, solved from
  the predicted general vFoV → camera.K_from_height_relative.
- "PersNet-360Cities" has no ParamNet (fields only) and is rejected.

Outputs: `g_cam` = gravity.g_cam_from_perspective_fields(pred_roll, pred_pitch) and `K` (pixels of
the original image). Both are returned: in the gravity stage g_cam is the stage's own column and
K is returned only for rows without one (an earlier intrinsics stage's K is kept); in the
intrinsics stage K is the stage's own column.

Options: `device`.
"""

from __future__ import annotations

import math

import numpy as np

from operators.backends.base import pick_device, require_module
from operators.geometry import camera, gravity
from operators.geometry.errors import GeometryError
from operators.stages.base import RowError

HINT = (
    "pip install --no-deps git+https://github.com/jinlinyi/PerspectiveFields.git, then its runtime packages "
    "(--no-deps: it declares a second OpenCV; the commands are in docs/install-models.md)"
)
DEFAULT_VERSION = "Paramnet-360Cities-edina-centered"


def _scalar(value) -> float:
    return float(np.asarray(value.detach().cpu() if hasattr(value, "detach") else value).reshape(-1)[0])


class PerspectiveFieldsBackend:
    """PerspectiveFields ParamNet behind the backend interface (see the module docstring)."""

    # The packages __init__ imports (module, install hint), looked up before a local run starts.
    REQUIRES = (("torch", "pip install torch"), ("perspective2d", HINT))
    # The `options:` names read below; config load rejects any other key.
    OPTIONS = frozenset({"device"})

    def __init__(self, spec: dict, model=None):
        self.spec = dict(spec)
        opts = dict(self.spec.get("options") or {})
        self.stage = self.spec.get("stage")
        self.version = str(self.spec.get("model") or DEFAULT_VERSION)
        self.torch = require_module("torch", "pip install torch")
        self.device = pick_device(opts.get("device"))
        self.model = model if model is not None else self._load()
        self.model.to(self.device).eval()
        if not getattr(self.model, "param_on", True):
            raise ValueError(
                f"perspective_fields: {self.version!r} predicts only perspective fields (no roll/pitch/"
                "camera); use a Paramnet-* version"
            )
        cfg = getattr(self.model, "cfg", None)
        recover_pp = getattr(getattr(cfg, "MODEL", None), "RECOVER_PP", None)
        # The principal-point head and the focal bug go together: only the centred ParamNet has both
        # pred_vfov and the miscomputed pred_rel_focal.
        self.centered = (not recover_pp) if recover_pp is not None else "uncentered" not in self.version.lower()

    def _load(self):
        module = require_module("perspective2d", HINT)
        return module.PerspectiveFields(self.version)

    def infer(self, images: list[np.ndarray], Ks: list[np.ndarray | None]) -> list[dict]:
        """images: (H, W, 3) uint8 RGB; Ks: known K or None (decides whether K is returned)."""
        bgr = [np.ascontiguousarray(img[..., 2::-1]) for img in images]
        with self.torch.inference_mode():
            preds = self.model.inference_batch(bgr)
        results = []
        for img, K_known, pred in zip(images, Ks, preds, strict=True):
            h, w = img.shape[:2]
            try:
                g = gravity.g_cam_from_perspective_fields(_scalar(pred["pred_roll"]), _scalar(pred["pred_pitch"]))
                K = self._K(pred, w, h)
            except (GeometryError, KeyError) as e:
                raise RowError(f"PerspectiveFields output unusable: {type(e).__name__}: {e}") from None
            if not np.all(np.isfinite(g)):
                raise RowError("PerspectiveFields returned a non-finite roll/pitch")
            row = {"g_cam": g}
            if K_known is None or self.stage == "intrinsics":
                row["K"] = K
            results.append(row)
        return results

    def _K(self, pred: dict, w: int, h: int) -> np.ndarray:
        if self.centered:
            vfov = _scalar(pred["pred_vfov"])
            rel_focal = 0.5 / math.tan(math.radians(vfov) / 2.0) if 0.0 < vfov < 180.0 else float("nan")
            return camera.K_from_height_relative(rel_focal, 0.0, 0.0, w, h)
        return camera.K_from_height_relative(
            _scalar(pred["pred_rel_focal"]), _scalar(pred["pred_rel_cx"]), _scalar(pred["pred_rel_cy"]), w, h
        )
