"""WildCamera (ShngJZ/WildCamera) behind the backend interface: intrinsics from one image.

`WildCameraBackend(spec)` loads `torch.hub.load("ShngJZ/WildCamera", "WildCamera", pretrained=True)`
(or the same entry point from a local clone: `options.hub_dir`, source="local").

Upstream contract (read from WildCamera/newcrfs/newcrf_incidencefield.py `NEWCRFIF.inference` and
tools/calibrator.py): `K, incidence = model.inference(pil_rgb, wtassumption=False)` resizes the PIL
image to 640×480, predicts the incidence field, RANSAC-fits K (4 DoF: fx, fy, cx, cy;
`wtassumption=True`: 1 DoF, square pixels and a centred principal point) and maps it back with
K_original = diag(640/W, 480/H, 1)⁻¹ · K_640, returning a 3×3 numpy array in original pixels.

Pixel convention: WildCamera's coordinates put the centre of pixel column j at u = j + 0.5 (its
grid is `linspace(-1 + 1/w, 1 - 1/w, w)` in [-1, 1] coordinates that map to pixels by
u = (x + 1)·w/2, in both the calibrator and the training targets `intrinsic2incidence`) — the
image edges are at 0 and W, which is also why a pure scaling maps its K between resolutions. Ours
puts that centre at u = j, so cx = cx_wild − 0.5 and cy = cy_wild − 0.5; focal lengths are equal.

One image per call upstream (PIL in, RANSAC per image): we loop. Outputs: `K` (it serves the
intrinsics stage only; a known K is not an input to WildCamera).

Options: `wtassumption` (bool, default False), `hub_dir`, `device`.
"""

from __future__ import annotations

import numpy as np

from operators.backends.base import pick_device, require_module
from operators.backends.metric3d import check_hub_dependencies, hub_load
from operators.geometry import camera
from operators.geometry.errors import GeometryError
from operators.stages.base import RowError

HINT = (
    "WildCamera loads through torch.hub from github.com/ShngJZ/WildCamera and needs torchvision, "
    "mmcv 2 (mmcv.cnn.ConvModule; its README pins mmcv==2.0.0), timm, einops and matplotlib: "
    "pip install torchvision mmcv==2.0.0 timm einops matplotlib; for offline use clone the repo "
    "and set options.hub_dir (see docs/install-models.md)"
)


def K_from_wildcamera(K_wild: object) -> np.ndarray:
    """Our K (3, 3, pixels, pixel centres at integers) from WildCamera's K (pixel centres at
    integers + 0.5): the principal point moves by −0.5 px on both axes, focals are unchanged."""
    return camera.K_crop(camera.K_as_3x3(K_wild), 0.5, 0.5)


class WildCameraBackend:
    """WildCamera behind the backend interface (see the module docstring for the contract)."""

    # The packages __init__ imports (module, install hint), looked up before a local run starts.
    # And what the repository's hubconf imports (_load checks them too, with the hint): `lift3d doctor`
    # said ready and a run started Ray before finding them missing.
    REQUIRES = (
        ("torch", "pip install torch"),
        ("PIL", "pip install pillow"),
        ("torchvision", "pip install torchvision"),
        ("mmcv", "pip install mmcv==2.0.0"),
        ("timm", "pip install timm"),
        ("einops", "pip install einops"),
        ("matplotlib", "pip install matplotlib"),
    )
    # The `options:` names read below; config load rejects any other key.
    OPTIONS = frozenset({"wtassumption", "hub_dir", "device"})

    def __init__(self, spec: dict, model=None):
        self.spec = dict(spec)
        opts = dict(self.spec.get("options") or {})
        self.wtassumption = bool(opts.get("wtassumption", False))
        self.hub_dir = opts.get("hub_dir")
        self.torch = require_module("torch", "pip install torch")
        self.image_module = require_module("PIL.Image", "pip install pillow")
        self.device = pick_device(opts.get("device"))
        self.model = model if model is not None else self._load()
        self.model.to(self.device).eval()

    def _load(self):
        check_hub_dependencies(["torchvision", "mmcv", "timm", "einops", "matplotlib"], HINT)
        return hub_load("ShngJZ/WildCamera", "WildCamera", self.hub_dir, HINT, pretrained=True)

    def infer(self, images: list[np.ndarray], Ks: list[np.ndarray | None]) -> list[dict]:
        """images: (H, W, 3) uint8 RGB; Ks: not used (WildCamera takes no prior). One dict per image."""
        results = []
        for img in images:
            pil = self.image_module.fromarray(np.ascontiguousarray(img[..., :3], dtype=np.uint8))
            with self.torch.inference_mode():
                K_wild, _ = self.model.inference(pil, wtassumption=self.wtassumption)
            try:
                K = K_from_wildcamera(np.asarray(K_wild, dtype=np.float64))
            except GeometryError as e:
                raise RowError(f"WildCamera returned an unusable K: {e}") from None
            results.append({"K": K})
        return results
