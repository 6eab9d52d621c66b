"""transformers depth backends: Depth Anything V2 (relative and metric), Depth Pro, ZoeDepth.

`HfDepthBackend(spec)` reads the checkpoint's config (`AutoConfig.from_pretrained(spec["model"])`,
a hub id or a local folder) and picks the family from its `model_type`:

- `depth_anything`: relative checkpoints predict affine-invariant DISPARITY (inverse depth) →
  `depth_rel`, `depth_rel_kind = "affine_invariant_disparity"`; metric checkpoints
  (`depth_estimation_type == "metric"`, `max_depth` 20 indoor / 80 outdoor) predict metres →
  `depth_metric`. Neither takes a focal length.
- `depth_pro`: canonical inverse depth and a field of view → `depth_metric` (metres) and `K`.
- `zoedepth`: metres → `depth_metric`.

Preprocessing is done here, following each family's transformers image processor (read from
transformers 5.27's `dpt/image_processing_pil_dpt.py`, `depth_pro/image_processing_depth_pro.py`,
`zoedepth/image_processing_pil_zoedepth.py`) with the numbers from the checkpoint's
`preprocessor_config.json` (defaults: the published checkpoints'). We do not call the processors:
Depth Pro's needs torchvision, which does not install beside our torch, and owning the resize
lets us batch and map outputs back to the original pixels ourselves.

Batching: images whose MODEL INPUT has the same shape (for Depth Anything / ZoeDepth: same aspect
ratio and size class; Depth Pro: always) run in one forward pass; other sizes run in their own
pass. We group rather than pad because these are ViTs: padding changes what every token attends
to, so a padded image would not give the same depth as the image alone.

Upsampling back to the original H×W is bilinear (align_corners=False, the pixel-area convention
of docs/conventions.md) for every family. transformers' post-processing uses bicubic for Depth
Anything and ZoeDepth; bicubic overshoots at depth edges (negative or sign-flipped values next to
discontinuities), which we would then have to mark invalid, so we do not follow it there.

Options (spec["options"]): `device` ("cuda", "cuda:1", "cpu"; default CUDA when available),
`dtype` ("float32", "float16", "bfloat16"; float16 needs CUDA; default float16 on CUDA for Depth
Anything and Depth Pro, float32 otherwise), `input_size` (Depth Anything: the target side, default
the processor's 518; Depth Pro: the square input side, default 1536; ZoeDepth: the target height,
width following the processor's 384:512 ratio).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from operators.backends.base import BackendUnavailable, pick_device, require_module
from operators.geometry import camera
from operators.stages.base import RowError, choice_option, whole_number_option

HINT = "install the hf extra: pip install -e '.[hf]' in the lift3d checkout (transformers>=4.45)"
FAMILIES = ("depth_anything", "depth_pro", "zoedepth")
DTYPES = ("float32", "float16", "bfloat16")

# ImageNet mean/std used by Depth Anything's processor; Depth Pro and ZoeDepth use 0.5/0.5 (to [-1, 1]).
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
HALF = (0.5, 0.5, 0.5)

# Depth Pro turns canonical inverse depth into depth with 1 / clamp(inv, 1e-4, 1e4) (its
# post-processing); a pixel at either bound carries no depth information, so it is not valid.
DEPTH_PRO_INV_RANGE = (1e-4, 1e4)
TORCH_MODES = {2: "bilinear", 3: "bicubic"}  # PIL resample codes in processor configs


def _looks_local(model: str) -> bool:
    """A path we should find on disk (as opposed to a hub id "org/name")."""
    return model.startswith(("/", ".", "~")) or "\\" in model or Path(model).expanduser().exists()


def _processor_config(model: str) -> dict:
    """The checkpoint's preprocessor_config.json as a dict ({} when it has none)."""
    local = Path(model).expanduser()
    if local.is_dir():
        f = local / "preprocessor_config.json"
        return json.loads(f.read_text()) if f.is_file() else {}
    from transformers.utils import cached_file

    path = cached_file(
        model,
        "preprocessor_config.json",
        _raise_exceptions_for_missing_entries=False,
        _raise_exceptions_for_connection_errors=False,
    )
    return json.loads(Path(path).read_text()) if path else {}


def _size_hw(proc: dict, default: tuple[int, int]) -> tuple[int, int]:
    size = proc.get("size") or {}
    if isinstance(size, int):
        return size, size
    if "height" in size and "width" in size:
        return int(size["height"]), int(size["width"])
    return default


def _constrain_to_multiple(value: float, multiple: float) -> int:
    """Round to the nearest multiple (transformers' DPT/ZoeDepth rule), never below one multiple."""
    x = round(value / multiple) * multiple
    return int(max(x, math.ceil(multiple)))


def keep_aspect_size(h: int, w: int, target_hw: tuple[int, int], multiple: float) -> tuple[int, int]:
    """Model input (height, width) for an h×w image under transformers' `keep_aspect_ratio` rule.

    Both Depth Anything (DPT processor) and ZoeDepth scale "as little as possible": of the two
    factors target_h/h and target_w/w, the one closer to 1 is applied to both axes, then each side
    is rounded to the nearest multiple of `multiple`. So a large image gets its SHORTER side to the
    target (518 for Depth Anything V2) and a small one its LONGER side.
    """
    sh, sw = target_hw[0] / h, target_hw[1] / w
    if abs(1 - sw) < abs(1 - sh):
        sh = sw
    else:
        sw = sh
    return _constrain_to_multiple(sh * h, multiple), _constrain_to_multiple(sw * w, multiple)


def is_metric_checkpoint(conf: dict) -> bool:
    """Whether a checkpoint's config (config.json) predicts metres: all but relative Depth Anything."""
    return conf.get("model_type") != "depth_anything" or conf.get("depth_estimation_type") == "metric"


def checkpoint_problem(stage: str, model_id: str, conf: dict, kind: str | None = None) -> str | None:
    """Why a checkpoint whose config (config.json, as a dict) cannot serve `stage`, or None: an
    unsupported family, a camera stage without Depth Pro's FoV head, relative Depth Anything as
    metric depth, a relative kind the config names that the model does not predict. The backend
    refuses these when it loads; config load (`lift3d validate`) reads a local folder's config.json
    with the same rules, before Ray starts (QA: validate passed a SAM folder as metric_depth)."""
    family = conf.get("model_type")
    if family not in FAMILIES:
        return f"{stage}: hf model {model_id!r} is a {family!r}; supported: {FAMILIES}"
    metric = is_metric_checkpoint(conf)
    if stage == "intrinsics":
        if family != "depth_pro":
            return (
                f"intrinsics: hf model {model_id!r} ({family}) predicts no camera; use a Depth Pro checkpoint "
                "(e.g. apple/DepthPro-hf)"
            )
        if not conf.get("use_fov_model", False):
            return f"intrinsics: Depth Pro checkpoint {model_id!r} has no FoV head (use_fov_model)"
    elif stage == "metric_depth" and not metric:
        return (
            f"metric_depth: hf model {model_id!r} is a relative Depth Anything checkpoint (affine-invariant "
            "disparity); serve relative_depth with it, or use a -Metric- one"
        )
    elif stage == "relative_depth" and kind:
        predicts = "scale_invariant_depth" if metric else "affine_invariant_disparity"
        if kind != predicts:
            return f"relative_depth: kind {kind!r} configured, but {model_id!r} predicts {predicts!r}"
    return None


class HfDepthBackend:
    """One transformers depth checkpoint behind the backend interface (operators/backends/base.py).

    infer(images, Ks) → per image a dict at the ORIGINAL resolution:
      relative Depth Anything: depth_rel (H, W) float32 disparity, valid_rel, depth_rel_kind
      metric Depth Anything / ZoeDepth: depth_metric (H, W) float32 metres, valid_metric
      Depth Pro: depth_metric, valid_metric, K (3, 3) original pixels (when it predicts K), plus
        fov_deg (its predicted horizontal FoV), focal_px (the focal the depth was scaled with) and
        focal_source ("fov" or "K").
    A metric checkpoint serving the relative_depth stage returns its metres as depth_rel with kind
    scale_invariant_depth (exact up to the one scale the fusion fits).
    """

    # The packages __init__ imports (module, install hint), looked up before a local run starts.
    REQUIRES = (("torch", HINT), ("transformers", HINT))
    READS_HF_HUB = True  # a `model` that is a hub id loads through the Hugging Face cache
    # The `options:` names read below; config load rejects any other key.
    OPTIONS = frozenset({"device", "dtype", "input_size"})
    # Checked at config load (lift3d validate); input_size 0 fell back to the processor's size (QA).
    OPTION_CHECKS = {"dtype": choice_option(*DTYPES), "input_size": whole_number_option(1)}

    def __init__(self, spec: dict):
        self.spec = dict(spec)
        self.stage = self.spec.get("stage") or "metric_depth"
        self.options = dict(self.spec.get("options") or {})
        self.model_id = str(self.spec.get("model") or "")
        if not self.model_id:
            raise ValueError(f"{self.stage}: backend hf needs `model` (a hub id or a local checkpoint folder)")
        self.torch = require_module("torch", HINT)
        transformers = require_module("transformers", HINT)

        if _looks_local(self.model_id) and not Path(self.model_id).expanduser().is_dir():
            raise BackendUnavailable(
                f"{self.stage}: hf model folder {self.model_id!r} does not exist; point `model` at a "
                "folder saved with save_pretrained (config.json + weights) or at a hub id"
            )
        try:
            self.config = transformers.AutoConfig.from_pretrained(self.model_id)
            proc = _processor_config(self.model_id)
        except OSError as e:
            raise BackendUnavailable(
                f"{self.stage}: cannot load hf model {self.model_id!r} ({e}); download it first "
                "(`hf download <id>`) or point `model` at a saved checkpoint folder"
            ) from None
        self.family = self.config.model_type
        conf = self.config.to_dict()
        problem = checkpoint_problem(self.stage, self.model_id, conf, self.spec.get("kind"))
        if problem:
            raise ValueError(problem)
        self.metric = is_metric_checkpoint(conf)

        self.device = pick_device(self.options.get("device"))
        self.dtype = self._pick_dtype()
        self._setup_preprocessing(proc)
        try:
            model = transformers.AutoModelForDepthEstimation.from_pretrained(self.model_id, dtype=self.dtype)
        except OSError as e:
            raise BackendUnavailable(f"{self.stage}: cannot load hf weights {self.model_id!r} ({e})") from None
        self.model = model.to(self.device).eval()

    # --- construction helpers ----------------------------------------------------------------

    @property
    def rel_kind(self) -> str:
        return "scale_invariant_depth" if self.metric else "affine_invariant_disparity"

    def _pick_dtype(self):
        name = self.options.get("dtype")
        on_cuda = self.device.startswith("cuda")
        if name is None:
            name = "float16" if on_cuda and self.family in ("depth_anything", "depth_pro") else "float32"
        if name not in DTYPES:
            raise ValueError(f"{self.stage}: option dtype must be one of {DTYPES}, got {name!r}")
        if name == "float16" and not on_cuda:
            raise ValueError(
                f"{self.stage}: dtype float16 needs CUDA (device is {self.device!r}); use float32 or bfloat16"
            )
        return getattr(self.torch, name)

    def _setup_preprocessing(self, proc: dict) -> None:
        size = self.options.get("input_size")
        if self.family == "depth_anything":
            # depth-anything/*-hf: size 518×518, keep_aspect_ratio, ensure_multiple_of 14, bicubic.
            self.multiple = int(proc.get("ensure_multiple_of") or self.config.patch_size)
            self.target_hw = (int(size), int(size)) if size else _size_hw(proc, (518, 518))
            self.keep_aspect = bool(proc.get("keep_aspect_ratio", True))
            self.resample = _resample(proc.get("resample", 3))
            mean, std = proc.get("image_mean", IMAGENET_MEAN), proc.get("image_std", IMAGENET_STD)
        elif self.family == "depth_pro":
            # apple/DepthPro-hf: 1536×1536 = patch_size / min(scaled_images_ratios), mean = std = 0.5.
            native = round(self.config.patch_size / min(self.config.scaled_images_ratios))
            self.target_hw = (int(size), int(size)) if size else _size_hw(proc, (native, native))
            self.resample = _resample(proc.get("resample", 2))
            mean, std = proc.get("image_mean", HALF), proc.get("image_std", HALF)
        else:
            # Intel/zoedepth-*: reflect pad, then keep-aspect resize towards 384×512, multiple of 32.
            h, w = _size_hw(proc, (384, 512))
            self.target_hw = (int(size), round(int(size) * w / h)) if size else (h, w)
            self.multiple = proc.get("ensure_multiple_of") or 32
            self.keep_aspect = bool(proc.get("keep_aspect_ratio", True))
            self.zoe_pad = bool(proc.get("do_pad", True))
            self.resample = _resample(proc.get("resample", 2))
            mean, std = proc.get("image_mean", HALF), proc.get("image_std", HALF)
        self.mean = self.torch.tensor(mean, dtype=self.torch.float32).view(3, 1, 1)
        self.std = self.torch.tensor(std, dtype=self.torch.float32).view(3, 1, 1)

    # --- inference ---------------------------------------------------------------------------

    def infer(self, images: list[np.ndarray], Ks: list[np.ndarray | None]) -> list[dict]:
        """Per image a dict of columns at its original resolution (see the class docstring)."""
        if len(Ks) != len(images):
            raise ValueError(f"got {len(images)} images but {len(Ks)} intrinsics")
        inputs = [self._prepare(_rgb(img)) for img in images]
        groups: dict[tuple[int, ...], list[int]] = {}
        for i, x in enumerate(inputs):
            groups.setdefault(tuple(x.shape), []).append(i)
        results: list[dict | None] = [None] * len(images)
        with self.torch.inference_mode():
            for idx in groups.values():
                batch = self.torch.stack([inputs[i] for i in idx]).to(self.device, self.dtype)
                out = self.model(pixel_values=batch)
                depth = out.predicted_depth.float()
                fov = getattr(out, "field_of_view", None)
                for j, i in enumerate(idx):
                    fov_i = None if fov is None else float(fov.reshape(len(idx), -1)[j, 0])
                    results[i] = self._finish(depth[j], images[i].shape[:2], Ks[i], fov_i)
        return results

    def _prepare(self, image: np.ndarray):
        """(H, W, 3) uint8 → (3, h, w) float32 model input on the CPU."""
        torch = self.torch
        h, w = image.shape[:2]
        if self.family == "depth_anything":
            from PIL import Image

            # The DPT processor resizes the uint8 image with PIL, then rescales and normalises.
            mh, mw = keep_aspect_size(h, w, self.target_hw, self.multiple) if self.keep_aspect else self.target_hw
            resized = np.asarray(Image.fromarray(image).resize((mw, mh), Image.Resampling(self.resample)))
            x = torch.from_numpy(resized.astype(np.float32) / 255.0).permute(2, 0, 1)
            return (x - self.mean) / self.std
        x = torch.from_numpy(image.astype(np.float32) / 255.0).permute(2, 0, 1)
        if self.family == "depth_pro":
            # Depth Pro's processor normalises FIRST, then resizes (no antialias).
            x = (x - self.mean) / self.std
            return torch.nn.functional.interpolate(
                x[None], size=self.target_hw, mode=TORCH_MODES[self.resample], align_corners=False
            )[0]
        # ZoeDepth: rescale, reflect-pad (against edge artefacts), resize (align_corners=True), normalise.
        if self.zoe_pad:
            ph, pw = _zoe_pad(h, w)
            x = torch.from_numpy(np.pad(x.numpy(), ((0, 0), (ph, ph), (pw, pw)), mode="reflect"))
        ph_, pw_ = x.shape[1:]
        size = keep_aspect_size(ph_, pw_, self.target_hw, self.multiple) if self.keep_aspect else self.target_hw
        x = torch.nn.functional.interpolate(x[None], size=size, mode=TORCH_MODES[self.resample], align_corners=True)
        x = x[0]
        return (x - self.mean) / self.std

    def _upsample(self, m, hw: tuple[int, int]):
        return self.torch.nn.functional.interpolate(m[None, None], size=hw, mode="bilinear", align_corners=False)[0, 0]

    def _finish(self, pred, hw: tuple[int, int], K_in: np.ndarray | None, fov_deg: float | None) -> dict:
        """One image's raw model output (h, w) → its columns at the original (H, W)."""
        h, w = hw
        if self.family == "depth_pro":
            return self._finish_depth_pro(pred, hw, K_in, fov_deg)
        if self.family == "zoedepth" and self.zoe_pad:
            # Undo the reflect padding: upsample to the padded original size, then crop it off.
            ph, pw = _zoe_pad(h, w)
            d = self._upsample(pred, (h + 2 * ph, w + 2 * pw))[ph : ph + h, pw : pw + w]
        else:
            d = self._upsample(pred, hw)
        d = d.cpu().numpy().astype(np.float32)
        if not self.metric:
            return {"depth_rel": d, "valid_rel": np.isfinite(d), "depth_rel_kind": self.rel_kind}
        valid = np.isfinite(d) & (d > 0)
        return self._metric_columns(d, valid, {})

    def _metric_columns(self, d: np.ndarray, valid: np.ndarray, extra: dict) -> dict:
        if self.stage == "relative_depth":
            return {"depth_rel": d, "valid_rel": valid, "depth_rel_kind": self.rel_kind, **extra}
        return {"depth_metric": d, "valid_metric": valid, **extra}

    def _finish_depth_pro(self, inv_canonical, hw: tuple[int, int], K_in: np.ndarray | None, fov_deg: float | None):
        """Depth Pro: depth = f_px / (W · canonical inverse depth), f_px from the predicted
        horizontal FoV across the ORIGINAL width (f = 0.5·W / tan(fov/2), as its post-processing
        does), or fx of a known K — which only rescales the depth by f_known / f_pred."""
        h, w = hw
        f_pred = None
        if fov_deg is not None:
            if not (math.isfinite(fov_deg) and 0.0 < fov_deg < 180.0):
                raise RowError(f"Depth Pro predicted an impossible field of view ({fov_deg} degrees)")
            f_pred = camera.focal_from_fov(fov_deg, w)
        use_known = K_in is not None and self.stage != "intrinsics"
        if use_known:
            f, source = float(camera.K_as_3x3(K_in)[0, 0]), "K"
        elif f_pred is not None:
            f, source = f_pred, "fov"
        else:
            raise RowError("Depth Pro checkpoint has no FoV head and the row has no K: run an intrinsics stage first")
        lo, hi = DEPTH_PRO_INV_RANGE
        inv = self._upsample(inv_canonical * (w / f), hw)
        valid = (self.torch.isfinite(inv) & (inv > lo) & (inv < hi)).cpu().numpy()
        d = (1.0 / inv.clamp(lo, hi)).cpu().numpy().astype(np.float32)
        extra = {"fov_deg": fov_deg, "focal_px": f, "focal_source": source}
        if f_pred is not None and (self.stage == "intrinsics" or K_in is None):
            # Square pixels, principal point at the geometric centre (Depth Pro predicts only a FoV).
            extra["K"] = camera.make_K(f_pred, f_pred, (w - 1) / 2.0, (h - 1) / 2.0)
        if self.stage == "intrinsics":
            return {"depth_metric": d, "valid_metric": valid, **extra}
        return self._metric_columns(d, valid, extra)


def _resample(code: int) -> int:
    """A processor config's PIL resample code, checked against the two the models use."""
    if code not in TORCH_MODES:
        raise ValueError(f"hf preprocessor resample {code!r} unsupported; expected 2 (bilinear) or 3 (bicubic)")
    return int(code)


def _zoe_pad(h: int, w: int) -> tuple[int, int]:
    """ZoeDepth's reflect padding per side: int(√(size / 2) · 3) rows (from h) and columns (from w)."""
    return int(math.sqrt(h / 2) * 3), int(math.sqrt(w / 2) * 3)


def _rgb(image: np.ndarray) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise RowError(f"hf backend needs (H, W, 3) uint8 RGB, got {img.shape} {img.dtype}")
    return np.ascontiguousarray(img)
