# The paper's model choice: MoGe v1 (relative, scale-invariant) calibrated against Metric3D v2
# (metric) with s = mean(metric)/mean(relative); WildCamera intrinsics; PerspectiveFields gravity.
# Licences: MoGe MIT, Metric3D BSD-2 (commercial by inquiry), WildCamera Apache-2.0,
# PerspectiveFields Adobe research NON-COMMERCIAL. Install: docs/install-models.md (Metric3D
# needs mmcv 1.x and WildCamera mmcv 2: run one of them in its own runtime_env).
source: {type: coco, annotations: coco/annotations/instances_val2017.json, images: coco/val2017}
stages:
  intrinsics:     {backend: wildcamera, model: WildCamera, batch_size: 1,
                   resources: {num_gpus: 0.2, concurrency: 1}}
  relative_depth: {backend: moge, model: Ruicheng/moge-vitl, batch_size: 4,
                   resources: {num_gpus: 0.3, concurrency: 1}}
  metric_depth:   {backend: metric3d, model: metric3d_vit_large, batch_size: 4,
                   resources: {num_gpus: 0.3, concurrency: 1}}
  gravity:        {backend: perspective_fields, model: Paramnet-360Cities-edina-centered, batch_size: 8,
                   resources: {num_gpus: 0.2, concurrency: 1}}
  box_masks:      null
fusion: {method: mean_ratio}
output: out/paper
