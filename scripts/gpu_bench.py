#!/usr/bin/env python3
"""GPU throughput of the full-size networks lift3d runs, with random weights (nothing is downloaded).

    python scripts/gpu_bench.py                  # one CUDA GPU; finishes in under 8 minutes
    PYTHONPATH=. python scripts/gpu_bench.py     # + end-to-end rows through operators/backends/hf.py
    python scripts/gpu_bench.py --dry-run        # tiny configs on the CPU: checks that the script runs

The configs are written out by hand with the sizes of the released checkpoints:
  depth-anything-v2-large  DINOv2-L/14 (hidden 1024, 24 layers, 16 heads, MLP 4096) with the DPT head of
                           Depth-Anything-V2-Large (features 256, neck 256/512/1024/1024, hooks 5/12/18/24);
                           input 518×686, what its processor makes of a 640×480 image (keep aspect, ×14).
                           The metric V2 checkpoints have the same network and cost the same.
  depth-pro                apple/DepthPro-hf: three DINOv2-L/16 encoders at 384 (patches, whole image,
                           FoV head), fusion 256, hooks 11/5; input 1536×1536.
  sam-vit-base / -huge     SAM image encoder ViT-B/16 (768, 12 layers, 12 heads, global attention 2/5/8/11) /
                           ViT-H/16 (1280, 32, 16, global 7/15/23/31) at 1024×1024, prompt encoder and
                           mask decoder of facebook/sam-vit-*, 3 box prompts per image.
For each network: images/s at batch 1/4/8/16 in fp16 and fp32 (torch's defaults: TF32 matmuls off,
cuDNN TF32 convolutions on; --tf32 allows TF32 matmuls too), mean GPU utilisation while it ran
(nvidia-smi, sampled every 100 ms) and peak allocated memory. A batch size that runs out of memory
is reported as OOM and the larger ones of that dtype, and as large ones of wider dtypes, are
skipped; a global time budget (--budget-s) skips what would not fit. Exits 0 with a message
where CUDA is absent (unless --dry-run).
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import datetime

DTYPE_NAMES = {"fp16": "float16", "bf16": "bfloat16", "fp32": "float32"}


# ----------------------------------------------------------------------------- architectures
@dataclass
class Arch:
    name: str
    family: str  # "depth_anything" | "depth_pro" | "sam"
    input_hw: tuple[int, int]
    expected_params_m: float | None  # the released checkpoint's size, as a check on the config
    build: Callable[[], object]
    boxes_per_image: int = 0


def _dinov2_large(**kw) -> dict:
    """The DINOv2 ViT-L/14 encoder both Depth Anything V2 Large and Depth Pro build on (their
    image and patch sizes differ: passed in)."""
    return dict(
        model_type="dinov2",
        hidden_size=1024,
        num_hidden_layers=24,
        num_attention_heads=16,
        mlp_ratio=4,
        layerscale_value=1.0,
        layer_norm_eps=1e-6,
        qkv_bias=True,
        use_swiglu_ffn=False,
        **kw,
    )


def _depth_anything_config(tiny: bool):
    from transformers import DepthAnythingConfig

    if tiny:
        backbone = dict(
            model_type="dinov2",
            image_size=252,
            patch_size=14,
            hidden_size=32,
            num_hidden_layers=4,
            num_attention_heads=2,
            mlp_ratio=2,
            out_indices=[1, 2, 3, 4],
            apply_layernorm=True,
            reshape_hidden_states=False,
        )
        return DepthAnythingConfig(
            backbone_config=backbone,
            patch_size=14,
            reassemble_hidden_size=32,
            neck_hidden_sizes=[8, 16, 32, 32],
            fusion_hidden_size=16,
            head_hidden_size=8,
        )
    backbone = _dinov2_large(
        image_size=518, patch_size=14, out_indices=[5, 12, 18, 24], apply_layernorm=True, reshape_hidden_states=False
    )
    return DepthAnythingConfig(
        backbone_config=backbone,
        patch_size=14,
        reassemble_hidden_size=1024,
        reassemble_factors=[4, 2, 1, 0.5],
        neck_hidden_sizes=[256, 512, 1024, 1024],
        fusion_hidden_size=256,
        head_hidden_size=32,
        depth_estimation_type="relative",
    )


def _depth_pro_config(tiny: bool):
    from transformers import DepthProConfig

    if tiny:
        enc = dict(
            model_type="dinov2",
            num_hidden_layers=2,
            hidden_size=16,
            num_attention_heads=1,
            patch_size=4,
            mlp_ratio=2,
        )
        return DepthProConfig(
            patch_size=32,
            fusion_hidden_size=16,
            intermediate_hook_ids=[1, 0],
            intermediate_feature_dims=[10, 8],
            scaled_images_ratios=[0.25, 0.5, 1.0],
            scaled_images_overlap_ratios=[0.0, 0.5, 0.25],
            scaled_images_feature_dims=[12, 12, 12],
            use_fov_model=True,
            image_model_config=enc,
            patch_model_config=enc,
            fov_model_config=enc,
        )
    enc = _dinov2_large(image_size=384, patch_size=16)
    return DepthProConfig(
        patch_size=384,
        fusion_hidden_size=256,
        intermediate_hook_ids=[11, 5],
        intermediate_feature_dims=[256, 256],
        scaled_images_ratios=[0.25, 0.5, 1.0],
        scaled_images_overlap_ratios=[0.0, 0.5, 0.25],
        scaled_images_feature_dims=[1024, 1024, 512],
        merge_padding_value=3,
        use_batch_norm_in_fusion_residual=False,
        use_bias_in_fusion_residual=True,
        use_fov_model=True,
        num_fov_head_layers=2,
        image_model_config=enc,
        patch_model_config=enc,
        fov_model_config=enc,
    )


def _sam_config(size: str):
    from transformers import SamConfig, SamMaskDecoderConfig, SamPromptEncoderConfig, SamVisionConfig

    if size == "tiny":
        vision = SamVisionConfig(
            hidden_size=32,
            output_channels=16,
            num_hidden_layers=2,
            num_attention_heads=2,
            image_size=256,
            patch_size=16,
            window_size=4,
            global_attn_indexes=[1],
            num_pos_feats=8,
            mlp_dim=64,
        )
        prompt = SamPromptEncoderConfig(hidden_size=16, image_size=256, patch_size=16, mask_input_channels=4)
        decoder = SamMaskDecoderConfig(
            hidden_size=16, mlp_dim=32, num_hidden_layers=2, num_attention_heads=2, iou_head_hidden_dim=16
        )
        return SamConfig(vision_config=vision, prompt_encoder_config=prompt, mask_decoder_config=decoder)
    layers, hidden, heads, glob = {
        "base": (12, 768, 12, [2, 5, 8, 11]),
        "huge": (32, 1280, 16, [7, 15, 23, 31]),
    }[size]
    vision = SamVisionConfig(
        hidden_size=hidden,
        output_channels=256,
        num_hidden_layers=layers,
        num_attention_heads=heads,
        image_size=1024,
        patch_size=16,
        mlp_ratio=4.0,
        window_size=14,
        global_attn_indexes=glob,
        num_pos_feats=128,
        use_abs_pos=True,
        use_rel_pos=True,
        qkv_bias=True,
    )
    prompt = SamPromptEncoderConfig(hidden_size=256, image_size=1024, patch_size=16, mask_input_channels=16)
    decoder = SamMaskDecoderConfig(
        hidden_size=256, mlp_dim=2048, num_hidden_layers=2, num_attention_heads=8, iou_head_hidden_dim=256
    )
    return SamConfig(vision_config=vision, prompt_encoder_config=prompt, mask_decoder_config=decoder)


def _plausible_fov(model):
    """Shift the random FoV head's last bias by +60 so it predicts a FoV the backend accepts (random
    weights put it near 0, often below); costs nothing and changes no shapes."""
    import torch

    head = getattr(getattr(model, "fov_model", None), "head", None)
    if head is not None:
        with torch.no_grad():
            last = [m for m in head.modules() if getattr(m, "bias", None) is not None]
            if last:
                last[-1].bias += 60.0
    return model


def architectures(tiny: bool) -> list[Arch]:
    """The networks to measure, full size or (tiny) small enough to run on a CPU in seconds."""
    import transformers as tf

    return [
        Arch(
            "depth-anything-v2-large",
            "depth_anything",
            (70, 98) if tiny else (518, 686),
            None if tiny else 335.3,
            lambda: tf.DepthAnythingForDepthEstimation(_depth_anything_config(tiny)),
        ),
        Arch(
            "depth-pro",
            "depth_pro",
            (128, 128) if tiny else (1536, 1536),
            None if tiny else 952.0,
            lambda: _plausible_fov(tf.DepthProForDepthEstimation(_depth_pro_config(tiny))),
        ),
        Arch(
            "sam-vit-base",
            "sam",
            (256, 256) if tiny else (1024, 1024),
            None if tiny else 93.7,
            lambda: tf.SamModel(_sam_config("tiny" if tiny else "base")),
            boxes_per_image=3,
        ),
        Arch(
            "sam-vit-huge",
            "sam",
            (256, 256) if tiny else (1024, 1024),
            None if tiny else 641.1,
            lambda: tf.SamModel(_sam_config("tiny" if tiny else "huge")),
            boxes_per_image=3,
        ),
    ]


def make_inputs(arch: Arch, batch: int, dtype, device) -> dict:
    import torch

    h, w = arch.input_hw
    x = torch.randn(batch, 3, h, w, device=device, dtype=dtype)
    if arch.family != "sam":
        return {"pixel_values": x}
    g = torch.Generator(device="cpu").manual_seed(0)
    lo = torch.rand(batch, arch.boxes_per_image, 2, generator=g) * (0.6 * w)
    size = torch.rand(batch, arch.boxes_per_image, 2, generator=g) * (0.4 * w) + 8
    boxes = torch.cat([lo, lo + size], dim=-1).to(device=device, dtype=dtype)
    return {"pixel_values": x, "input_boxes": boxes, "multimask_output": False}


# ----------------------------------------------------------------------------- GPU utilisation
class UtilSampler:
    """GPU utilisation and memory from `nvidia-smi -lms 100` in the background, averaged per window.

    Each sample is placed at the time nvidia-smi stamped it (its `timestamp` field, local wall
    clock, mapped onto perf_counter), not at the time this process read the line: a pipe flushed
    late would otherwise shift samples into the next window.
    """

    def __init__(self, gpu: str | None):
        self.samples: list[tuple[float, float, float]] = []  # (perf_counter, util %, memory MiB)
        self.proc = None
        self.source = "none"
        # wall clock − perf_counter, to place nvidia-smi's wall-clock stamps on the perf_counter axis
        self.offset = time.time() - time.perf_counter()
        if gpu is None or shutil.which("nvidia-smi") is None:
            return
        cmd = [
            "nvidia-smi",
            "--query-gpu=timestamp,utilization.gpu,memory.used",
            "--format=csv,noheader,nounits",
            "-i",
            gpu,
            "-lms",
            "100",
        ]
        try:
            self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        except OSError:
            return
        self.source = "nvidia-smi"
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            sample = self.parse(line, time.perf_counter())
            if sample is not None:
                self.samples.append(sample)

    def parse(self, line: str, read_at: float) -> tuple[float, float, float] | None:
        """(perf_counter time, util %, memory MiB) of one `timestamp, util, memory` line; None if
        it is not one. The read time stands in for a stamp that does not parse."""
        parts = [p.strip() for p in line.split(",")]
        try:
            util, mem = float(parts[1]), float(parts[2])
        except (ValueError, IndexError):
            return None
        try:  # e.g. "2026/12/12 20:45:01.123", in the machine's local time, as time.time() counts it
            at = datetime.strptime(parts[0], "%Y/%m/%d %H:%M:%S.%f").timestamp() - self.offset
        except ValueError:
            at = read_at
        if not read_at - 5 <= at <= read_at + 0.5:  # another time zone or clock: the stamp misleads
            at = read_at
        return at, util, mem

    def window(self, t0: float, t1: float) -> tuple[float | None, float | None]:
        """(mean utilisation %, max memory used MiB) of the samples taken in [t0, t1]."""
        inside = [s for s in self.samples if t0 <= s[0] <= t1]
        if not inside:
            return None, None
        return sum(s[1] for s in inside) / len(inside), max(s[2] for s in inside)

    def close(self) -> None:
        if self.proc is not None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()


def gpu_id_for_smi(torch) -> str | None:
    """The nvidia-smi -i argument of torch's current device (its UUID survives CUDA_VISIBLE_DEVICES)."""
    if not torch.cuda.is_available():
        return None
    props = torch.cuda.get_device_properties(torch.cuda.current_device())
    uuid = getattr(props, "uuid", None)
    if uuid is not None:
        text = str(uuid)
        return text if text.startswith(("GPU-", "MIG-")) else f"GPU-{text}"
    visible = os.environ.get("CUDA_VISIBLE_DEVICES", "").split(",")[0].strip()
    return visible or str(torch.cuda.current_device())


# ----------------------------------------------------------------------------- measuring
@dataclass
class Settings:
    batch_sizes: list[int]
    dtypes: list[str]
    min_time_s: float
    max_iters: int
    deadline: float  # perf_counter value after which nothing new starts
    device: str
    rows: list[dict] = field(default_factory=list)
    json_path: str | None = None  # rewritten after every row: a later crash or kill loses nothing
    header: dict = field(default_factory=dict)


def emit(s: Settings, row: dict) -> None:
    s.rows.append(row)
    print(format_row(row), flush=True)
    write_json(s)


def write_json(s: Settings, **extra) -> None:
    """The rows so far to s.json_path, atomically (temp file + rename)."""
    if not s.json_path:
        return
    tmp = f"{s.json_path}.tmp"
    with open(tmp, "w") as f:
        json.dump({**s.header, "rows": s.rows, **extra}, f, indent=1)
    os.replace(tmp, s.json_path)


def _why(e: BaseException) -> str:
    lines = str(e).splitlines()
    return f"{type(e).__name__}: {lines[0][:100] if lines else ''}"


def sync(torch, device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def measure(torch, arch: Arch, model, batch: int, dtype_name: str, s: Settings, util: UtilSampler) -> dict:
    """One (network, dtype, batch) setting: two warm-up passes, then passes until min_time_s."""
    dtype = getattr(torch, DTYPE_NAMES[dtype_name])
    cuda = s.device.startswith("cuda")
    inputs = make_inputs(arch, batch, dtype, s.device)
    if cuda:
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
    with torch.inference_mode():
        for _ in range(2):  # cuDNN autotuning and lazy initialisation happen here
            model(**inputs)
        sync(torch, s.device)
        n, t0 = 0, time.perf_counter()
        while True:
            model(**inputs)
            sync(torch, s.device)
            n += 1
            elapsed = time.perf_counter() - t0
            if (n >= 2 and elapsed >= s.min_time_s) or n >= s.max_iters:
                break
    t1 = time.perf_counter()
    mean_util, smi_mem = util.window(t0, t1)
    del inputs
    return {
        "images_per_s": n * batch / elapsed,
        "ms_per_batch": 1000 * elapsed / n,
        "iterations": n,
        "gpu_util_pct": mean_util,
        "peak_alloc_gib": torch.cuda.max_memory_allocated() / 2**30 if cuda else None,
        "peak_reserved_gib": torch.cuda.max_memory_reserved() / 2**30 if cuda else None,
        "smi_mem_gib": None if smi_mem is None else smi_mem / 1024,
    }


def free(torch, device: str) -> None:
    gc.collect()
    if device.startswith("cuda"):
        try:
            torch.cuda.empty_cache()
        except Exception as e:  # noqa: BLE001 - after a sticky CUDA error this raises too; the next row says so
            print(f"  (empty_cache failed: {_why(e)})", flush=True)


def run_arch(torch, arch: Arch, s: Settings, util: UtilSampler, backend_rows: bool, tmp: str) -> None:
    base = {"model": arch.name, "input": f"{arch.input_hw[0]}×{arch.input_hw[1]}"}
    if time.perf_counter() > s.deadline - 20:
        emit(s, {**base, "status": "skipped (time budget)"})
        return
    t = time.perf_counter()
    try:
        with torch.device(s.device):  # build on the GPU: random init of ~1 B parameters in a second
            model = arch.build().eval()
    except Exception as e:  # noqa: BLE001 - any failure of one network (another transformers) must not end the run
        emit(s, {**base, "status": f"build failed: {_why(e)}"})
        return
    params_m = sum(p.numel() for p in model.parameters()) / 1e6
    base["params_m"] = params_m
    base["build_s"] = round(time.perf_counter() - t, 1)
    if arch.expected_params_m and abs(params_m / arch.expected_params_m - 1) > 0.03:
        base["note"] = f"params differ from the released {arch.expected_params_m} M"
    ooms: dict[int, tuple[int, str]] = {}  # bytes per element -> (smallest batch that ran out, its dtype)
    for dtype_name in s.dtypes:
        dtype = getattr(torch, DTYPE_NAMES[dtype_name])
        stop = None
        try:
            model.to(dtype)
        except Exception as e:  # noqa: BLE001
            stop = f"skipped (conversion to {dtype_name} failed: {_why(e)})"
        per_image_s = None  # from the last batch size, to predict the next one's cost
        for bs in s.batch_sizes:
            row = {**base, "dtype": dtype_name, "batch": bs}
            predicted = None if per_image_s is None else per_image_s * bs * (2 + 2) + 2 * s.min_time_s
            left = s.deadline - time.perf_counter()
            if stop is not None:
                row["status"] = stop
            elif known := [(b, n) for size, (b, n) in ooms.items() if size <= dtype.itemsize and b <= bs]:
                # A dtype as wide at a batch as large needs as much memory as one that did not fit.
                b, name = min(known)
                row["status"] = f"skipped ({name} ran out of memory at batch {b})"
            elif left < 5 or (predicted is not None and predicted > left):
                row["status"] = "skipped (time budget)"
            else:
                try:
                    row.update(measure(torch, arch, model, bs, dtype_name, s, util))
                    row["status"] = "ok"
                    per_image_s = 1.0 / row["images_per_s"]
                except torch.cuda.OutOfMemoryError:
                    row["status"] = "OOM"
                    stop = f"skipped (OOM at batch {bs})"
                    if dtype.itemsize not in ooms or bs < ooms[dtype.itemsize][0]:
                        ooms[dtype.itemsize] = (bs, dtype_name)
                except Exception as e:  # noqa: BLE001 - e.g. an op without a kernel for this dtype on this device
                    row["status"] = f"error: {_why(e)}"
                    stop = "skipped (error at a smaller batch)"
                free(torch, s.device)
            emit(s, row)
    if backend_rows and arch.family in ("depth_anything", "depth_pro"):
        backend_row(torch, arch, model, s, tmp, base)
    del model
    free(torch, s.device)


def backend_row(torch, arch: Arch, model, s: Settings, tmp: str, base: dict) -> None:
    """The network behind HfDepthBackend.infer on 640×480 uint8 images: host-side resize, model,
    upsample back and the .cpu() copy, as the pipeline's actor runs it (fp16 on CUDA, batch 8)."""
    import numpy as np

    try:
        from operators.backends.hf import HfDepthBackend
    except ImportError as e:
        emit(s, {**base, "dtype": "-", "batch": 8, "status": f"backend row skipped ({e}; set PYTHONPATH=.)"})
        return
    cuda = s.device.startswith("cuda")
    dtype_name = "fp16" if cuda else "fp32"
    row = {**base, "dtype": dtype_name, "batch": 8, "model": f"{arch.name} + backend", "input": "640×480"}
    if time.perf_counter() > s.deadline - 40:
        emit(s, {**row, "status": "skipped (time budget)"})
        return
    folder = os.path.join(tmp, arch.name)
    try:
        model.to(getattr(torch, DTYPE_NAMES[dtype_name])).save_pretrained(folder)
        if arch.family == "depth_anything":
            size = arch.input_hw[0]
            proc = {
                "size": {"height": size, "width": size},
                "keep_aspect_ratio": True,
                "ensure_multiple_of": 14,
                "resample": 3,
                "image_mean": [0.485, 0.456, 0.406],
                "image_std": [0.229, 0.224, 0.225],
            }
            stage = "relative_depth"
        else:
            h, w = arch.input_hw
            proc = {
                "size": {"height": h, "width": w},
                "resample": 2,
                "image_mean": [0.5] * 3,
                "image_std": [0.5] * 3,
            }
            stage = "intrinsics"
        with open(os.path.join(folder, "preprocessor_config.json"), "w") as f:
            json.dump(proc, f)
        free(torch, s.device)
        options = {"device": s.device, "dtype": DTYPE_NAMES[dtype_name]}
        backend = HfDepthBackend({"model": folder, "stage": stage, "options": options})
        rng = np.random.default_rng(0)
        images = [rng.integers(0, 255, (480, 640, 3), dtype=np.uint8) for _ in range(8)]
        Ks = [None] * 8
        backend.infer(images, Ks)  # warm-up
        n, t0 = 0, time.perf_counter()
        while n < 2 or (time.perf_counter() - t0 < s.min_time_s and n < s.max_iters):
            backend.infer(images, Ks)
            n += 1
        elapsed = time.perf_counter() - t0
        row.update(images_per_s=8 * n / elapsed, ms_per_batch=1000 * elapsed / n, iterations=n, status="ok")
        row["host_threads"] = torch.get_num_threads()
        del backend
    except Exception as e:  # noqa: BLE001 - random weights can predict a FoV Depth Pro's post-processing refuses
        row["status"] = f"error: {_why(e)}"
    finally:
        shutil.rmtree(folder, ignore_errors=True)
        free(torch, s.device)
    emit(s, row)


# ----------------------------------------------------------------------------- output
HEADER = (
    f"{'model':<32} {'params':>7} {'input':>9} {'dtype':>5} {'batch':>5} {'img/s':>8} {'ms/batch':>9} "
    f"{'GPU %':>5} {'peak GiB':>8}  status"
)


def _num(v, fmt: str, width: int) -> str:
    return (
        f"{v:{width}{fmt}}"
        if isinstance(v, int | float) and not (isinstance(v, float) and math.isnan(v))
        else ("-".rjust(width))
    )


def format_row(r: dict) -> str:
    p = r.get("params_m")
    params = "-" if p is None else (f"{p:.0f}M" if p >= 10 else f"{p:.2f}M")
    status = r.get("status", "")
    if r["model"].endswith("+ backend") and status == "ok":
        status += " (HfDepthBackend.infer on uint8 images: host resize + net + upsample + .cpu())"
    if r.get("note"):
        status += f" ({r['note']})"
    return (
        f"{r['model']:<32} {params:>7} {r.get('input', '-'):>9} {r.get('dtype', '-'):>5} "
        f"{_num(r.get('batch'), 'd', 5)} {_num(r.get('images_per_s'), '.1f', 8)} "
        f"{_num(r.get('ms_per_batch'), '.1f', 9)} {_num(r.get('gpu_util_pct'), '.0f', 5)} "
        f"{_num(r.get('peak_alloc_gib'), '.2f', 8)}  {status}"
    )


def summary(rows: list[dict]) -> list[str]:
    """The best measured images/s of each network and dtype."""
    best: dict[tuple[str, str], dict] = {}
    for r in rows:
        if r.get("status") != "ok" or r["model"].endswith("+ backend"):
            continue
        key = (r["model"], r["dtype"])
        if key not in best or r["images_per_s"] > best[key]["images_per_s"]:
            best[key] = r
    return [
        f"  {m:<26} {d}: {r['images_per_s']:8.1f} images/s at batch {r['batch']}"
        + (f", {r['gpu_util_pct']:.0f} % GPU" if r.get("gpu_util_pct") is not None else "")
        for (m, d), r in best.items()
    ]


def main(argv: list[str] | None = None) -> int:
    """The command (module doc). The process-wide torch settings it changes, grad mode and TF32, are put
    back when it returns: called in a process that goes on (the tests), grad mode left off made a later
    ONNX export of a transformer take torch's fused inference path, which does not export."""
    try:
        import torch
    except ImportError:
        return _main(argv)
    grad, tf32 = torch.is_grad_enabled(), torch.backends.cuda.matmul.allow_tf32
    try:
        return _main(argv)
    finally:
        torch.set_grad_enabled(grad)
        torch.backends.cuda.matmul.allow_tf32 = tf32


def _main(argv: list[str] | None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dry-run", action="store_true", help="tiny configs on the CPU (checks the script runs)")
    ap.add_argument("--budget-s", type=float, default=420.0, help="stop starting new settings after this many s")
    ap.add_argument("--batch-sizes", default=None, help="comma list (default 1,4,8,16; dry run 1,2)")
    ap.add_argument("--dtypes", default="fp16,fp32", help="comma list of fp16, bf16, fp32")
    ap.add_argument("--models", default=None, help="comma list of network names (default: all)")
    ap.add_argument("--min-time-s", type=float, default=None, help="timed seconds per setting (default 2)")
    ap.add_argument("--tf32", action="store_true", help="allow TF32 matmuls for the fp32 rows")
    ap.add_argument("--no-backend", action="store_true", help="skip the HfDepthBackend end-to-end rows")
    ap.add_argument("--json", default=None, help="also write the rows as JSON to this file")
    args = ap.parse_args(argv)
    t_start = time.perf_counter()

    try:
        import torch
        import transformers
    except ImportError as e:
        print(f"gpu_bench: needs torch and transformers ({e}); nothing measured")
        return 0
    transformers.utils.logging.disable_progress_bar()  # save/load bars would break the table
    cuda = torch.cuda.is_available()
    if not cuda and not args.dry_run:
        print("gpu_bench: CUDA is not available on this machine: nothing to measure. Run it on a GPU host, or")
        print("  `python scripts/gpu_bench.py --dry-run` checks the script on the CPU with tiny configs.")
        return 0
    dtypes = [d.strip() for d in args.dtypes.split(",") if d.strip()]
    bad = [d for d in dtypes if d not in DTYPE_NAMES]
    if bad:
        ap.error(f"unknown dtypes {bad}; use {sorted(DTYPE_NAMES)}")
    default_bs = "1,2" if args.dry_run else "1,4,8,16"
    batch_sizes = [int(b) for b in (args.batch_sizes or default_bs).split(",")]
    device = "cuda" if cuda and not args.dry_run else "cpu"
    torch.backends.cuda.matmul.allow_tf32 = bool(args.tf32)
    torch.set_grad_enabled(False)
    archs = architectures(tiny=args.dry_run)
    if args.models:
        wanted = {m.strip() for m in args.models.split(",")}
        unknown = wanted - {a.name for a in archs}
        if unknown:
            ap.error(f"unknown models {sorted(unknown)}; known: {[a.name for a in archs]}")
        archs = [a for a in archs if a.name in wanted]
    s = Settings(
        batch_sizes=batch_sizes,
        dtypes=dtypes,
        min_time_s=args.min_time_s if args.min_time_s is not None else (0.2 if args.dry_run else 2.0),
        max_iters=5 if args.dry_run else 200,
        deadline=t_start + args.budget_s,
        device=device,
    )

    if device == "cuda":
        props = torch.cuda.get_device_properties(0)
        what = f"{props.name}, {props.total_memory / 2**30:.0f} GiB, {props.multi_processor_count} SMs"
    else:
        what = f"CPU ({os.cpu_count()} cores, torch threads {torch.get_num_threads()}) — DRY RUN, tiny configs"
    print(f"gpu_bench on {what}")
    print(
        f"  torch {torch.__version__} (CUDA {torch.version.cuda}), transformers {transformers.__version__}; "
        f"TF32 matmul {torch.backends.cuda.matmul.allow_tf32}, cuDNN TF32 {torch.backends.cudnn.allow_tf32}; "
        f"budget {args.budget_s:.0f} s"
    )
    util = UtilSampler(gpu_id_for_smi(torch) if device == "cuda" else None)
    print(f"  GPU utilisation from: {util.source}")
    print(HEADER, flush=True)
    tmp = tempfile.mkdtemp(prefix="lift3d-gpu-bench-")
    s.json_path = args.json
    s.header = {"device": what, "torch": torch.__version__, "transformers": transformers.__version__}
    try:
        for arch in archs:
            try:
                run_arch(torch, arch, s, util, not args.no_backend, tmp)
            except Exception as e:  # noqa: BLE001 - one network's failure keeps the others' rows
                emit(s, {"model": arch.name, "status": f"failed: {_why(e)}"})
    finally:
        util.close()
        shutil.rmtree(tmp, ignore_errors=True)
    print()
    print("best per network (images/s per GPU):")
    for line in summary(s.rows):
        print(line)
    total = time.perf_counter() - t_start
    print(f"total {total:.0f} s")
    write_json(s, total_s=total)
    return 0


if __name__ == "__main__":
    sys.exit(main())
