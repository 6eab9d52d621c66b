"""Box-prompted masks with SAM (transformers `SamModel`) or SAM 2 (`Sam2Model`), for box_masks.

    backend.infer_boxes(images, boxes) -> list[(M, H, W) bool]

images: (H, W, 3) uint8 RGB; boxes: per image (M, 4) float [x0, y0, x1, y1] box edges in
continuous OpenCV pixel coordinates of that image (pixel centres at integers; a box covering
the whole image is [−0.5, −0.5, W − 0.5, H − 0.5]). M may be 0 (an empty (0, H, W) result, and
the image is not embedded). Boxes are clipped to the image.

`spec["model"]`: a hub id or local folder saved with `save_pretrained` (default
facebook/sam-vit-base); its config's model_type picks the family ("sam" or "sam2").
Options: `device`; `dtype` (float16 | bfloat16 | float32, CUDA only — default float16 on CUDA,
float32 on CPU always); `max_boxes_per_call` (64): boxes per prompt-decoder call;
`images_per_call` (4): images per vision-encoder call; `mask_threshold` (0.0, logits);
`revision`.

How one image goes through:
1. One image embedding per image (the vision encoder, batched over images).
   - SAM: `SamImageProcessorPil` (no torchvision needed) resizes the long side to the model's
     image_size L (the short side to int(s·size + 0.5)), normalises and pads right/bottom to L×L.
   - SAM 2: its image processor needs torchvision, so the preprocessing is done here as it does
     it: stretch to L×L (no aspect ratio kept), /255, normalise with the checkpoint's mean/std
     (read from its preprocessor_config.json when present, else ImageNet).
2. Boxes → model-input pixels by the exact pixel-area map of that resize,
   u' = (u + 0.5)·s − 0.5 (camera.ResizePlan.uv_to_model). SAM's prompt encoder adds 0.5 and
   divides by L, so a box edge at u lands at (u + 0.5)·s / L of the input: the right place.
   (The upstream processors scale u' = u·s, 0.5·(s − 1) model pixels off.)
3. All boxes of an image (chunked by max_boxes_per_call) in one prompt-decoder call on that
   embedding, multimask_output=False: low-resolution logits (1, M, 1, l, l).
4. Back to the original size as transformers' post_process_masks does: SAM — upsample the
   logits to L×L (bilinear, align_corners=False), crop the un-padded (resized_h, resized_w)
   corner, upsample to (H, W); SAM 2 — upsample straight to (H, W). Threshold at 0 logits.

The one-box case returns (1, H, W): the native SAM 2 predictor squeezes that dimension away for
a single box (facebookresearch/sam2 issues 101, 235, 262); the transformers models keep the
(batch, boxes, masks, h, w) layout and nothing here squeezes.
"""

from __future__ import annotations

import numpy as np

from operators.backends.base import BackendUnavailable, pick_device, require_module
from operators.geometry import camera
from operators.stages.base import RowError, choice_option, number_option, whole_number_option

DEFAULT_MODEL = "facebook/sam-vit-base"
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
_HINT = "install the hf extra: pip install -e '.[hf]' in the lift3d checkout (transformers>=4.45) and torch"
# Bound on float32 elements of full-resolution logits held at once while post-processing (1 GiB).
_UPSAMPLE_BUDGET = 2**28


FAMILIES = ("sam", "sam2")


def checkpoint_problem(model_id: str, conf: dict) -> str | None:
    """Why a checkpoint whose config (config.json, as a dict) is no box-promptable segmenter this
    backend runs, or None; config load reads a local folder's config.json with it (`lift3d validate`)."""
    family = conf.get("model_type")
    if family in FAMILIES:
        return None
    return f"sam backend: {model_id!r} is a {family!r} model, not sam or sam2"


def _dtype(torch, name: str | None, device: str):
    if not device.startswith("cuda"):
        return torch.float32
    table = {
        "float16": torch.float16,
        "fp16": torch.float16,
        "bfloat16": torch.bfloat16,
        "bf16": torch.bfloat16,
    }
    table.update({"float32": torch.float32, "fp32": torch.float32})
    if (name or "float16") not in table:
        raise ValueError(f"sam options.dtype must be one of {sorted(table)}, got {name!r}")
    return table[name or "float16"]


class SamBackend:
    """SAM / SAM 2 box → mask; see the module docstring."""

    # The packages __init__ imports (module, install hint), looked up before a local run starts.
    REQUIRES = (("torch", _HINT), ("transformers", _HINT))
    READS_HF_HUB = True  # a `model` that is a hub id loads through the Hugging Face cache
    # The `options:` names read below; config load rejects any other key.
    OPTIONS = frozenset({"revision", "device", "dtype", "max_boxes_per_call", "images_per_call", "mask_threshold"})
    OPTION_CHECKS = {  # at config load (lift3d validate), not when the actor starts
        "dtype": choice_option("float16", "fp16", "bfloat16", "bf16", "float32", "fp32"),
        "max_boxes_per_call": whole_number_option(1),
        "images_per_call": whole_number_option(1),
        "mask_threshold": number_option(),
    }

    def __init__(self, spec: dict):
        self.torch = torch = require_module("torch", _HINT)
        transformers = require_module("transformers", _HINT)
        self.spec = dict(spec)
        opts = dict(self.spec.get("options") or {})
        self.model_id = str(self.spec.get("model") or DEFAULT_MODEL)
        kw = {"revision": opts["revision"]} if opts.get("revision") else {}
        try:
            config = transformers.AutoConfig.from_pretrained(self.model_id, **kw)
        except OSError as e:
            raise BackendUnavailable(
                f"SAM model {self.model_id!r} not found ({e}); give a hub id (e.g. {DEFAULT_MODEL}, "
                "facebook/sam2.1-hiera-large) or a folder saved with save_pretrained"
            ) from None
        self.family = config.model_type
        if self.family == "sam":
            cls = transformers.SamModel
            self.size = int(config.vision_config.image_size)
        elif self.family == "sam2":
            cls = transformers.Sam2Model
            self.size = int(config.prompt_encoder_config.image_size)
        else:
            raise ValueError(checkpoint_problem(self.model_id, config.to_dict()))
        self.device = pick_device(opts.get("device"))
        self.dtype = _dtype(torch, opts.get("dtype"), self.device)
        self.model = cls.from_pretrained(self.model_id, dtype=self.dtype, **kw).to(self.device).eval()
        self.max_boxes = int(opts.get("max_boxes_per_call", 64))
        self.images_per_call = int(opts.get("images_per_call", 4))
        self.threshold = float(opts.get("mask_threshold", 0.0))
        if self.max_boxes < 1 or self.images_per_call < 1:
            raise ValueError("sam options max_boxes_per_call and images_per_call must be >= 1")
        if self.family == "sam":
            self.processor = self._sam_processor(transformers, kw)
        else:
            self.mean, self.std = self._sam2_normalisation(kw)

    def _sam_processor(self, transformers, kw: dict):
        L = self.size
        try:
            proc = transformers.SamImageProcessorPil.from_pretrained(self.model_id, **kw)
        except OSError:  # a checkpoint saved without its processor: SAM's defaults at this size
            proc = transformers.SamImageProcessorPil(size={"longest_edge": L}, pad_size={"height": L, "width": L})
        pad = proc.pad_size
        longest = proc.size["longest_edge"] if "longest_edge" in proc.size else None
        if longest != L or (pad["height"], pad["width"]) != (L, L) or not proc.do_pad:
            raise ValueError(
                f"sam backend: the processor of {self.model_id!r} (size {dict(proc.size)}, pad {dict(pad)}) "
                f"does not make the {L}x{L} input its model takes"
            )
        return proc

    def _sam2_normalisation(self, kw: dict) -> tuple[np.ndarray, np.ndarray]:
        from transformers.image_processing_base import ImageProcessingMixin

        try:
            cfg, _ = ImageProcessingMixin.get_image_processor_dict(self.model_id, **kw)
        except OSError:
            cfg = {}
        size = cfg.get("size") or {}
        if size and (size.get("height"), size.get("width")) != (self.size, self.size):
            raise ValueError(f"sam2 backend: processor size {size} != the model's {self.size}x{self.size} input")
        if cfg.get("do_normalize", True):
            mean, std = cfg.get("image_mean", IMAGENET_MEAN), cfg.get("image_std", IMAGENET_STD)
        else:
            mean, std = (0.0, 0.0, 0.0), (1.0, 1.0, 1.0)
        return np.asarray(mean, np.float32), np.asarray(std, np.float32)

    # --- the interface

    def infer_boxes(self, images: list[np.ndarray], boxes: list[np.ndarray]) -> list[np.ndarray]:
        """Per image an (M, H, W) bool mask per box (see the module docstring)."""
        return self._run(images, boxes, binarize=True)

    def _run(self, images: list[np.ndarray], boxes: list[np.ndarray], binarize: bool) -> list[np.ndarray]:
        """The masks (binarize) or the (M, H, W) float32 logits at the original resolution."""
        if len(images) != len(boxes):
            raise ValueError(f"sam: {len(images)} images but {len(boxes)} box arrays")
        checked = [self._check_boxes(b, im) for im, b in zip(images, boxes, strict=True)]
        results: list[np.ndarray | None] = [None] * len(images)
        todo = []
        for i, (im, b) in enumerate(zip(images, checked, strict=True)):
            if len(b):
                todo.append(i)
            else:
                results[i] = np.zeros((0, *im.shape[:2]), bool if binarize else np.float32)
        torch = self.torch
        with torch.inference_mode():
            for start in range(0, len(todo), self.images_per_call):
                chunk = todo[start : start + self.images_per_call]
                pixel_values, plans = self._preprocess([images[i] for i in chunk])
                embeddings = self._embed(pixel_values)
                for j, i in enumerate(chunk):
                    emb = [e[j : j + 1] for e in embeddings] if self.family == "sam2" else embeddings[j : j + 1]
                    results[i] = self._decode(emb, checked[i], plans[j], binarize)
        return results

    @staticmethod
    def _check_boxes(b, image: np.ndarray) -> np.ndarray:
        """(M, 4) float64 boxes clipped to the image's extent [−0.5, W − 0.5] × [−0.5, H − 0.5]."""
        arr = np.asarray(b if b is not None else np.zeros((0, 4)), dtype=np.float64)
        if arr.size == 0:
            return np.zeros((0, 4))
        if arr.ndim != 2 or arr.shape[1] != 4:
            raise RowError(f"boxes must be (M, 4) [x0, y0, x1, y1], got shape {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise RowError("boxes contain non-finite coordinates")
        if np.any(arr[:, 2] < arr[:, 0]) or np.any(arr[:, 3] < arr[:, 1]):
            raise RowError("boxes must have x1 >= x0 and y1 >= y0")
        h, w = image.shape[:2]
        lo, hi = np.array([-0.5, -0.5] * 2), np.array([w - 0.5, h - 0.5] * 2)
        return np.clip(arr, lo, hi)

    def _preprocess(self, images: list[np.ndarray]):
        """Pixel values (B, 3, L, L) on the device and each image's ResizePlan to that input."""
        torch = self.torch
        L = self.size
        if self.family == "sam":
            feats = self.processor(images=images, input_data_format="channels_last", return_tensors="pt")
            plans = []
            for im, (rh, rw) in zip(images, feats["reshaped_input_sizes"].tolist(), strict=True):
                h, w = im.shape[:2]
                plans.append(camera.ResizePlan((w, h), (int(rw), int(rh)), (L, L), 0, 0))
            pixel_values = feats["pixel_values"]
        else:
            plans = [camera.plan_resize_pad(im.shape[1::-1], (L, L), keep_ratio=False) for im in images]
            xs = [
                ((p.apply_to_image(im).astype(np.float32) / 255 - self.mean) / self.std).transpose(2, 0, 1)
                for im, p in zip(images, plans, strict=True)
            ]
            pixel_values = torch.from_numpy(np.ascontiguousarray(np.stack(xs)))
        return pixel_values.to(self.device, self.dtype), plans

    def _embed(self, pixel_values):
        return self.model.get_image_embeddings(pixel_values)

    def _decode(self, emb, boxes: np.ndarray, plan: camera.ResizePlan, binarize: bool) -> np.ndarray:
        torch = self.torch
        model_boxes = plan.uv_to_model(boxes.reshape(-1, 2)).reshape(-1, 4)
        outs = []
        for start in range(0, len(model_boxes), self.max_boxes):
            # float32 boxes: the prompt encoder normalises by L before casting to the model dtype,
            # so half precision never rounds the pixel coordinates.
            b = torch.as_tensor(model_boxes[start : start + self.max_boxes], dtype=torch.float32)
            out = self.model(image_embeddings=emb, input_boxes=b[None].to(self.device), multimask_output=False)
            low = out.pred_masks[0, :, :1].float()  # (k, 1, l, l) logits, never squeezed to (l, l)
            outs.extend(self._upsample(low, plan, binarize))
        return np.concatenate(outs)

    def _upsample(self, low, plan: camera.ResizePlan, binarize: bool) -> list[np.ndarray]:
        """(k, 1, l, l) low-resolution logits → (k, H, W) at the original size, in pieces that
        keep the full-resolution float logits under _UPSAMPLE_BUDGET elements."""
        F = self.torch.nn.functional
        W, H = plan.original_wh
        rw, rh = plan.resized_wh
        L = self.size
        step = max(1, _UPSAMPLE_BUDGET // (H * W))
        pieces = []
        for s in range(0, low.shape[0], step):
            x = low[s : s + step]
            if self.family == "sam":
                x = F.interpolate(x, (L, L), mode="bilinear", align_corners=False)[..., :rh, :rw]
            x = F.interpolate(x, (H, W), mode="bilinear", align_corners=False)[:, 0]
            pieces.append((x > self.threshold if binarize else x).cpu().numpy())
        return pieces
