"""Builders of tiny random-weight transformers models, saved with `save_pretrained` to a folder.

Tests load them back through the real loading path (`from_pretrained(folder)`), so a backend is
exercised exactly as it would be with hub weights — only the numbers are meaningless. Each builder
also writes a `preprocessor_config.json` shaped like the real checkpoint's, with a smaller input
size so the tests stay fast. Configs follow /work/shared/ENVIRONMENT.md (transformers 5.27).

No pytest here; torch and transformers are imported inside the builders.
"""

from __future__ import annotations

import json
from pathlib import Path

IMAGENET_MEAN = [0.485, 0.456, 0.406]
IMAGENET_STD = [0.229, 0.224, 0.225]


def _save(model, folder: Path, processor: dict | None) -> Path:
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    model.save_pretrained(folder)
    if processor is not None:
        (folder / "preprocessor_config.json").write_text(json.dumps(processor, indent=2))
    return folder


def _seeded(seed: int) -> None:
    import torch

    torch.manual_seed(seed)


def build_depth_anything(
    folder: Path,
    metric: bool = False,
    max_depth: int = 20,
    input_size: int = 70,
    seed: int = 0,
    init_std: float = 0.2,
) -> Path:
    """Depth Anything V2-shaped model (DINOv2 backbone, patch 14). metric=True gives the metric
    head (`depth_estimation_type="metric"`, `max_depth`). The processor config mirrors
    depth-anything/Depth-Anything-V2-*-hf (keep aspect ratio, multiple of 14, bicubic, ImageNet
    mean/std) with `size` = input_size instead of 518. init_std (the weights' initializer_range) is
    larger than transformers' 0.02 so that the output varies over the image instead of being ~constant."""
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation

    _seeded(seed)
    extra = {"depth_estimation_type": "metric", "max_depth": max_depth} if metric else {}
    config = DepthAnythingConfig(
        backbone_config=dict(
            model_type="dinov2",
            image_size=252,
            patch_size=14,
            hidden_size=32,
            num_hidden_layers=4,
            num_attention_heads=2,
            intermediate_size=64,
            out_indices=[1, 2, 3, 4],
            reshape_hidden_states=False,
            initializer_range=init_std,
        ),
        patch_size=14,
        reassemble_hidden_size=32,
        neck_hidden_sizes=[8, 16, 32, 32],
        fusion_hidden_size=16,
        head_hidden_size=8,
        initializer_range=init_std,
        **extra,
    )
    model = DepthAnythingForDepthEstimation(config).eval()
    processor = {
        "image_processor_type": "DPTImageProcessor",
        "do_resize": True,
        "size": {"height": input_size, "width": input_size},
        "keep_aspect_ratio": True,
        "ensure_multiple_of": 14,
        "resample": 3,
        "do_rescale": True,
        "rescale_factor": 1 / 255,
        "do_normalize": True,
        "image_mean": IMAGENET_MEAN,
        "image_std": IMAGENET_STD,
        "do_pad": False,
    }
    return _save(model, folder, processor)


def build_depth_pro(folder: Path, use_fov_model: bool = True, seed: int = 0) -> Path:
    """Depth Pro-shaped model: patch 32 at ratios (0.25, 0.5, 1) → a 128×128 input (the real one:
    384 / 0.25 = 1536), with the FoV head. Processor config as apple/DepthPro-hf's (mean = std =
    0.5, bilinear) with size 128."""
    from transformers import DepthProConfig, DepthProForDepthEstimation

    _seeded(seed)
    d = dict(
        model_type="dinov2",
        num_hidden_layers=2,
        hidden_size=16,
        num_attention_heads=1,
        patch_size=4,
        intermediate_size=32,
    )
    config = DepthProConfig(
        patch_size=32,
        fusion_hidden_size=16,
        intermediate_hook_ids=[1, 0],
        intermediate_feature_dims=[10, 8],
        scaled_images_ratios=[0.25, 0.5, 1.0],
        scaled_images_overlap_ratios=[0.0, 0.5, 0.25],
        scaled_images_feature_dims=[12, 12, 12],
        use_fov_model=use_fov_model,
        image_model_config=d,
        patch_model_config=d,
        fov_model_config=d,
    )
    model = DepthProForDepthEstimation(config).eval()
    if use_fov_model:
        import torch

        # Random weights put the FoV near 0 (often negative); shift the head's output bias so the
        # tiny model predicts a plausible, still image-dependent, FoV of roughly 50–60 degrees.
        with torch.no_grad():
            model.fov_model.head.layers[-1].bias += 60.0
    processor = {
        "image_processor_type": "DepthProImageProcessor",
        "do_resize": True,
        "size": {"height": 128, "width": 128},
        "resample": 2,
        "do_rescale": True,
        "rescale_factor": 1 / 255,
        "do_normalize": True,
        "image_mean": [0.5, 0.5, 0.5],
        "image_std": [0.5, 0.5, 0.5],
    }
    return _save(model, folder, processor)


def build_zoedepth(folder: Path, height: int = 64, width: int = 96, seed: int = 0, init_std: float = 0.5) -> Path:
    """ZoeDepth-shaped model (small DINOv2 backbone, patch 16, one metric bin head). Processor
    config as Intel/zoedepth-*'s (reflect padding, keep aspect ratio, multiple of 32, bilinear,
    mean = std = 0.5) with size height×width instead of 384×512. init_std as in build_depth_anything."""
    from transformers import Dinov2Config, ZoeDepthConfig, ZoeDepthForDepthEstimation

    _seeded(seed)
    backbone = Dinov2Config(
        image_size=32,
        patch_size=16,
        hidden_size=8,
        num_hidden_layers=2,
        num_attention_heads=2,
        intermediate_size=16,
        out_features=["stage1", "stage2"],
        reshape_hidden_states=False,
        initializer_range=init_std,
    )
    config = ZoeDepthConfig(
        backbone_config=backbone,
        backbone=None,
        neck_hidden_sizes=[4, 4],
        fusion_hidden_size=6,
        bottleneck_features=6,
        num_out_features=[6, 6, 6, 6],
        initializer_range=init_std,
    )
    model = ZoeDepthForDepthEstimation(config).eval()
    processor = {
        "image_processor_type": "ZoeDepthImageProcessor",
        "do_resize": True,
        "size": {"height": height, "width": width},
        "keep_aspect_ratio": True,
        "ensure_multiple_of": 32,
        "resample": 2,
        "do_pad": True,
        "do_rescale": True,
        "rescale_factor": 1 / 255,
        "do_normalize": True,
        "image_mean": [0.5, 0.5, 0.5],
        "image_std": [0.5, 0.5, 0.5],
    }
    return _save(model, folder, processor)


def build_sam(folder: Path, seed: int = 0) -> Path:
    """SAM-shaped model (ViT image encoder at 256×256, patch 16) with the processor config of
    facebook/sam-vit-base (longest edge resized to 256 here instead of 1024, padded to square)."""
    from transformers import (
        SamConfig,
        SamMaskDecoderConfig,
        SamModel,
        SamPromptEncoderConfig,
        SamVisionConfig,
    )

    _seeded(seed)
    config = SamConfig(
        vision_config=SamVisionConfig(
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
        ),
        prompt_encoder_config=SamPromptEncoderConfig(
            hidden_size=16, image_size=256, patch_size=16, mask_input_channels=4
        ),
        mask_decoder_config=SamMaskDecoderConfig(
            hidden_size=16, mlp_dim=32, num_hidden_layers=2, num_attention_heads=2, iou_head_hidden_dim=16
        ),
    )
    model = SamModel(config).eval()
    processor = {
        "image_processor_type": "SamImageProcessor",
        "do_resize": True,
        "size": {"longest_edge": 256},
        "mask_size": {"longest_edge": 64},
        "resample": 2,
        "do_rescale": True,
        "rescale_factor": 1 / 255,
        "do_normalize": True,
        "image_mean": IMAGENET_MEAN,
        "image_std": IMAGENET_STD,
        "do_pad": True,
        "pad_size": {"height": 256, "width": 256},
        "mask_pad_size": {"height": 64, "width": 64},
        "do_convert_rgb": True,
    }
    return _save(model, folder, processor)
