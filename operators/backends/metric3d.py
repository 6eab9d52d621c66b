"""Metric3D v2 (YvanYin/Metric3D) behind the backend interface: metric depth from one image + K.

`Metric3DBackend(spec)` loads `torch.hub.load("yvanyin/metric3d", spec["model"], pretrain=True)`
(`metric3d_vit_small|large|giant2`, `metric3d_convnext_tiny|large`), or the same entry point from
a local clone (`options.hub_dir`, source="local") for machines without GitHub access.

Upstream contract (read from YvanYin/Metric3D hubconf.py `__main__` and mono/utils/do_test.py):
1. keep-ratio resize so the image fits the model input (H, W) = (616, 1064) for ViT models,
   (544, 1216) for ConvNeXt; the focal scales by the same factor;
2. pad to the input size with the mean colour [123.675, 116.28, 103.53], centred (half the padding
   top/left, the rest bottom/right), normalise with that mean and std [58.395, 57.12, 57.375] —
   the padding is then exactly 0, so we normalise first and pad with 0;
3. `pred_depth, confidence, out = model.inference({"input": x})` — (B, 1, H, W) at the padded
   input size, in a CANONICAL camera of focal 1000 px;
4. unpad, upsample bilinearly to the original size, de-canonicalise: depth · f_resized / 1000,
   clamp to [0, 300] m.
We use f_resized = (fx + fy)/2 of the resized image (do_test.py's `ori_focal`; hubconf's demo
uses fx — the same for square pixels). Pixels at or beyond the 300 m clamp, or at 0, are not
valid. The resize uses cv2 INTER_LINEAR like the demo, with the exact per-axis factors of
camera.ResizePlan for the focal.

All images pad to the same input, so a batch of any sizes runs in ONE forward pass.

Outputs: `depth_metric` (H, W) float32 metres, `valid_metric`. Metric3D needs K: a row without
one (no intrinsics stage before) fails with a RowError. The ViT models also return normals
(`out["prediction_normal"]`, 3 channels + confidence, camera frame); we do not return them (no
column holds normals; our normals come from the fused depth).

Options: `hub_dir` (a local clone of the repo), `input_size` ([H, W]), `max_depth_m` (default
300, upstream's clamp), `min_confidence` (drop pixels whose confidence is below; default none),
`device`, `dtype` ("float32" default; "float16"/"bfloat16" on CUDA).
"""

from __future__ import annotations

import importlib

import cv2
import numpy as np

from operators.backends.base import BackendUnavailable, pick_device, require_module
from operators.geometry import camera
from operators.stages.base import RowError

HINT = (
    "Metric3D loads through torch.hub from github.com/YvanYin/Metric3D and needs torchvision, "
    "mmcv 1.x (its mono/utils/comm.py imports mmcv.utils.collect_env) and timm: "
    "pip install torchvision 'mmcv<2' timm; for offline use clone the repo and set options.hub_dir "
    "(see docs/install-models.md)"
)
MEAN = np.array([123.675, 116.28, 103.53], dtype=np.float32)
STD = np.array([58.395, 57.12, 57.375], dtype=np.float32)
CANONICAL_FOCAL = 1000.0
INPUT_HW = {"vit": (616, 1064), "convnext": (544, 1216)}
DTYPES = ("float32", "float16", "bfloat16")


def _importable(name: str) -> bool:
    try:
        importlib.import_module(name)
    except (ImportError, RuntimeError, OSError):  # broken binary wheels raise the latter two
        return False
    return True


def check_hub_dependencies(modules: list[str | tuple[str, ...]], hint: str) -> None:
    """Raise BackendUnavailable unless each module (or one of each tuple of alternatives) imports."""
    missing = []
    for mod in modules:
        alts = (mod,) if isinstance(mod, str) else mod
        if not any(_importable(m) for m in alts):
            missing.append(" or ".join(alts))
    if missing:
        raise BackendUnavailable(f"missing {', '.join(missing)}; {hint}")


def hub_load(repo: str, entry: str, hub_dir: str | None, hint: str, **kwargs):
    """torch.hub.load from GitHub, or from a local clone when hub_dir is set; download and
    repository failures become BackendUnavailable with the hint."""
    import torch

    try:
        if hub_dir:
            return torch.hub.load(str(hub_dir), entry, source="local", **kwargs)
        return torch.hub.load(repo, entry, trust_repo=True, **kwargs)
    except (OSError, RuntimeError, ImportError) as e:  # URLError is an OSError
        raise BackendUnavailable(f"could not load {repo}:{entry} ({type(e).__name__}: {e}); {hint}") from None


class Metric3DBackend:
    """Metric3D v2 behind the backend interface (see the module docstring for the contract)."""

    # The packages __init__ imports (module, install hint), looked up before a local run starts.
    # What loading the torch.hub repository imports (its model code needs torchvision, mmcv and timm;
    # _load checks them too, with the hint): `lift3d doctor` said ready and a run started Ray before
    # finding them missing.
    REQUIRES = (
        ("torch", "pip install torch"),
        ("torchvision", "pip install torchvision"),
        ("mmcv", "pip install 'mmcv<2'"),
        ("timm", "pip install timm"),
    )
    # The `options:` names read below; config load rejects any other key.
    OPTIONS = frozenset({"input_size", "max_depth_m", "min_confidence", "device", "dtype", "hub_dir"})

    def __init__(self, spec: dict, model=None):
        self.spec = dict(spec)
        opts = dict(self.spec.get("options") or {})
        self.name = str(self.spec.get("model") or "metric3d_vit_small")
        family = "convnext" if "convnext" in self.name.lower() else "vit"
        hw = opts.get("input_size") or INPUT_HW[family]
        self.input_wh = (int(hw[1]), int(hw[0]))
        self.max_depth = float(opts.get("max_depth_m", 300.0))
        self.min_confidence = None if opts.get("min_confidence") is None else float(opts["min_confidence"])
        self.torch = require_module("torch", "pip install torch")
        self.device = pick_device(opts.get("device"))
        dtype = opts.get("dtype") or "float32"
        if dtype not in DTYPES:
            raise ValueError(f"metric3d: options.dtype must be one of {DTYPES}, got {dtype!r}")
        if dtype != "float32" and not self.device.startswith("cuda"):
            raise ValueError(f"metric3d: dtype {dtype} needs a CUDA device")
        self.dtype = getattr(self.torch, dtype)
        self.hub_dir = opts.get("hub_dir")
        self.model = model if model is not None else self._load()
        self.model.to(self.device).eval()
        if self.dtype != self.torch.float32:
            self.model.to(self.dtype)

    def _load(self):
        check_hub_dependencies(["torchvision", "mmcv", "timm"], HINT)
        return hub_load("yvanyin/metric3d", self.name, self.hub_dir, HINT, pretrain=True)

    def infer(self, images: list[np.ndarray], Ks: list[np.ndarray | None]) -> list[dict]:
        """images: (H, W, 3) uint8 RGB; Ks: (3, 3) pixel intrinsics (required). One dict per image."""
        torch = self.torch
        if any(K is None for K in Ks):
            raise RowError("Metric3D needs K; configure an intrinsics stage")
        plans, focals, inputs = [], [], []
        for img, K in zip(images, Ks, strict=True):
            h, w = img.shape[:2]
            plan = camera.plan_resize_pad((w, h), self.input_wh, keep_ratio=True, center=True)
            K_in = plan.K_to_model(K)
            normalised = (np.asarray(img[..., :3], dtype=np.float32) - MEAN) / STD
            inputs.append(plan.apply_to_image(normalised, interpolation=cv2.INTER_LINEAR, pad_value=0.0))
            plans.append(plan)
            focals.append(0.5 * (K_in[0, 0] + K_in[1, 1]))
        x = torch.from_numpy(np.stack(inputs)).permute(0, 3, 1, 2).to(self.device, self.dtype)
        with torch.inference_mode():
            pred, conf, _ = self.model.inference({"input": x})
        results = []
        for j, plan in enumerate(plans):
            depth = self._to_original(pred[j : j + 1], plan) * (focals[j] / CANONICAL_FOCAL)
            depth = np.clip(depth, 0.0, self.max_depth)
            valid = np.isfinite(depth) & (depth > 0) & (depth < self.max_depth)
            if self.min_confidence is not None and conf is not None:
                valid &= self._to_original(conf[j : j + 1], plan) >= self.min_confidence
            results.append({"depth_metric": np.where(valid, depth, 0).astype(np.float32), "valid_metric": valid})
        return results

    def _to_original(self, maps, plan: camera.ResizePlan) -> np.ndarray:
        """(1, 1, h_in, w_in) model-input map → (H, W) float32 on the original pixels: drop the
        padding, then bilinear (align_corners=False, the pixel-area convention) to the original size."""
        F = self.torch.nn.functional
        rw, rh = plan.resized_wh
        m = maps.reshape(1, 1, maps.shape[-2], maps.shape[-1]).float()
        m = m[..., plan.pad_top : plan.pad_top + rh, plan.pad_left : plan.pad_left + rw]
        w, h = plan.original_wh
        return F.interpolate(m, (h, w), mode="bilinear", align_corners=False)[0, 0].cpu().numpy()
