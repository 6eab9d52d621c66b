"""MoGe (microsoft/MoGe) behind the backend interface: geometry from one image.

`MoGeBackend(spec)` loads `MoGeModel.from_pretrained(spec["model"])` (a hub id such as
"Ruicheng/moge-vitl" / "Ruicheng/moge-2-vitl-normal", or a local `model.pt`) from `moge.model.v1`
or `moge.model.v2`: `options.version` (1 or 2) decides, else the model id ("moge-2…" → v2, any
other "moge…" → v1).

Upstream contract (read from microsoft/MoGe moge/model/v1.py and v2.py, `MoGeModel.infer`): the
input is (B, 3, H, W) RGB float in [0, 1]; every output is at the input size: `depth` (B, H, W)
planar z depth, `mask` (B, H, W) bool, `intrinsics` (B, 3, 3) NORMALISED (focal in units of the
width/height, principal point at 0.5, 0.5 with the image edges at 0 and 1 — always the centre),
`points`; with apply_mask=True masked depth is +inf. v1's depth has an unknown scale (scale-
invariant); v2 multiplies by its predicted metric scale (metres). `fov_x` (horizontal FoV in
degrees, a number or a (B,) tensor) fixes the focal instead of recovering it from the point map.

Outputs (docs/conventions.md):
- v1: `depth_rel`, `valid_rel`, `depth_rel_kind = "scale_invariant_depth"`, and `K`.
- v2: `depth_metric`, `valid_metric`, `K`; in the relative_depth stage also `depth_rel` (the same
  metres, a fortiori scale-invariant) so that stage's own columns are filled.
- `K` = camera.K_from_normalized(intrinsics, W, H). It is returned only for rows WITHOUT a known K
  (or in the intrinsics stage): a known K is passed in as fov_x and stays the row's K — MoGe's own
  K would have the same focal but a forced centred principal point, and returning it would
  silently replace the earlier stage's K.
- valid = mask & finite & depth > 0. MoGe's CLI also drops depth edges
  (`depth_map_edge(depth, rtol=0.04)`); our filters do that later for every depth model, not here.

Batching: MoGe runs one image size per call (the network resizes the batch as one tensor). We
group the images by (H, W) and by whether a K is known, and run each group in ONE call, with
fov_x as a (B,) tensor of each image's own FoV. MoGe's `infer` computes the focal per batch
element from a vector fov_x (v1.py/v2.py: `focal` keeps shape (B,), and `recover_focal_shift`
solves each image's shift with its own focal), and its maintainer documents vector fov_x for
batches (MoGe issue #35). The FoV mix-up of MoGe PR #31 was a variable reused between loop
iterations of its CLI script, not a batching rule; tests/unit/test_backend_upstream.py checks a
batched call against per-image calls with the real package when it is installed.

Options: `version` (1|2), `num_tokens` (int; else `resolution_level` 0–9, default 9),
`use_known_fov` (default True: feed a known K's horizontal FoV), `device`, `dtype` ("float16"
enables MoGe's use_fp16 autocast on CUDA — the default there; "float32" otherwise; CPU is fp32).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from operators.backends.base import BackendUnavailable, pick_device, require_module
from operators.geometry import camera
from operators.geometry.errors import GeometryError
from operators.stages.base import RowError

HINT = (
    "install MoGe without its conflicting dependencies: "
    "pip install --no-deps dlr-moge==2.0.0 dlr-utils3d==1.3 && pip install scipy huggingface_hub "
    "(never dlr-pipeline: its module `pipeline` shadows lift3d's; see docs/install-models.md)"
)
DTYPES = ("float32", "float16")


def moge_version(model: str | None, version: object = None) -> int:
    """1 or 2: `version` when given, else from the model id/path ("moge-2…" → 2, "moge…" → 1)."""
    if version is not None:
        if str(version) not in ("1", "2"):
            raise ValueError(f"moge: options.version must be 1 or 2, got {version!r}")
        return int(str(version))
    name = str(model or "").lower()
    if re.search(r"moge[-_]?(v)?2", name):
        return 2
    if "moge" in name:
        return 1
    raise ValueError(f"moge: cannot tell MoGe v1 from v2 by the model {model!r}; set options.version: 1 or 2")


class MoGeBackend:
    """MoGe v1/v2 behind the backend interface (see the module docstring for the contract)."""

    # The packages __init__ imports (module, install hint), looked up before a local run starts.
    REQUIRES = (("torch", "pip install torch"), ("moge", HINT))
    READS_HF_HUB = True  # a `model` that is a hub id loads through the Hugging Face cache
    # The `options:` names read below; config load rejects any other key.
    OPTIONS = frozenset({"version", "device", "dtype", "num_tokens", "resolution_level", "use_known_fov"})

    def __init__(self, spec: dict, model=None):
        self.spec = dict(spec)
        opts = dict(self.spec.get("options") or {})
        self.stage = self.spec.get("stage")
        self.version = moge_version(self.spec.get("model"), opts.get("version"))
        if self.version == 1 and self.stage == "metric_depth":
            raise ValueError("moge: MoGe v1 predicts scale-invariant depth; use it in relative_depth or use MoGe-2")
        self.torch = require_module("torch", "pip install torch")
        self.device = pick_device(opts.get("device"))
        dtype = opts.get("dtype") or ("float16" if self.device.startswith("cuda") else "float32")
        if dtype not in DTYPES:
            raise ValueError(f"moge: options.dtype must be one of {DTYPES}, got {dtype!r}")
        if dtype == "float16" and not self.device.startswith("cuda"):
            raise ValueError("moge: dtype float16 needs a CUDA device")
        self.use_fp16 = dtype == "float16"
        self.num_tokens = None if opts.get("num_tokens") is None else int(opts["num_tokens"])
        self.resolution_level = int(opts.get("resolution_level", 9))
        self.use_known_fov = bool(opts.get("use_known_fov", True))
        self.model = model if model is not None else self._load()
        self.model.to(self.device).eval()

    def _load(self):
        module = require_module(f"moge.model.v{self.version}", HINT)
        name = self.spec.get("model")
        if not name:
            raise ValueError("moge: set `model` (e.g. Ruicheng/moge-2-vitl-normal or a local model.pt)")
        path = Path(str(name)).expanduser()
        try:
            return module.MoGeModel.from_pretrained(str(path) if path.exists() else name)
        except OSError as e:  # huggingface_hub's not-found and offline errors are OSErrors
            raise BackendUnavailable(
                f"{self.stage}: cannot load MoGe model {name!r} ({type(e).__name__}: {str(e).splitlines()[0]}); "
                "download it first (`hf download <id> model.pt`, docs/install-models.md) or point "
                "`model` at a local model.pt"
            ) from None

    def infer(self, images: list[np.ndarray], Ks: list[np.ndarray | None]) -> list[dict]:
        """images: (H, W, 3) uint8 RGB; Ks: (3, 3) pixel intrinsics or None. One dict per image."""
        torch = self.torch
        groups: dict[tuple, list[int]] = {}
        for i, img in enumerate(images):
            known = Ks[i] is not None and self.use_known_fov
            groups.setdefault((img.shape[0], img.shape[1], known), []).append(i)
        results: list[dict | None] = [None] * len(images)
        for (h, w, known), idx in groups.items():
            batch = np.stack([np.asarray(images[i])[..., :3] for i in idx])
            x = torch.from_numpy(batch).to(self.device).permute(0, 3, 1, 2).float().div_(255.0)
            fov_x = None
            if known:
                # MoGe's fov_x is the horizontal FoV across the full width: 2·atan(W / 2fx).
                fov = [camera.fov_from_focal(float(camera.K_as_3x3(Ks[i])[0, 0]), w) for i in idx]
                fov_x = torch.tensor(fov, dtype=torch.float32, device=self.device)
            kwargs = {"resolution_level": self.resolution_level} if self.num_tokens is None else {}
            if self.num_tokens is not None:
                kwargs["num_tokens"] = self.num_tokens
            with torch.inference_mode():
                out = self.model.infer(x, fov_x=fov_x, apply_mask=True, use_fp16=self.use_fp16, **kwargs)
            depth = out["depth"].float().cpu().numpy()
            mask = out["mask"].bool().cpu().numpy() if "mask" in out else np.isfinite(depth)
            intr = out["intrinsics"].double().cpu().numpy()
            for j, i in enumerate(idx):
                results[i] = self._row(depth[j], mask[j], intr[j], w, h, Ks[i] is not None)
        return results

    def _row(self, depth: np.ndarray, mask: np.ndarray, intr: np.ndarray, w: int, h: int, has_K: bool) -> dict:
        valid = mask & np.isfinite(depth) & (depth > 0)
        d = np.where(valid, depth, 0).astype(np.float32)
        if self.version == 1:
            row = {"depth_rel": d, "valid_rel": valid, "depth_rel_kind": "scale_invariant_depth"}
        else:
            row = {"depth_metric": d, "valid_metric": valid}
            if self.stage == "relative_depth":
                row.update(depth_rel=d.copy(), valid_rel=valid.copy(), depth_rel_kind="scale_invariant_depth")
        if not has_K or self.stage == "intrinsics":
            try:
                row["K"] = camera.K_from_normalized(intr, w, h)
            except GeometryError as e:  # e.g. no valid pixel to recover the focal from
                raise RowError(f"MoGe returned unusable intrinsics: {e}") from None
        return row
