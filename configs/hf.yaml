# pip-only: every model through transformers (the hf extra: pip install -e '.[hf]' in the checkout; make setup does it), no git installs.
#   Depth Pro (Apple research licence): metric depth + focal, in the intrinsics stage
#   Depth Anything V2 Small (Apache-2.0): relative depth = affine-invariant DISPARITY
#   SAM ViT-B (Apache-2.0): masks for boxes-only annotations
# Disparity is calibrated in disparity space (fusion.method disparity_scale_shift).
source: {type: folder, path: photos}
stages:
  intrinsics:     {backend: hf, model: apple/DepthPro-hf, batch_size: 2,
                   resources: {num_gpus: 0.5, concurrency: 1}}      # fills K and depth_metric
  relative_depth: {backend: hf, model: depth-anything/Depth-Anything-V2-Small-hf, batch_size: 8,
                   resources: {num_gpus: 0.25, concurrency: 1}}
  metric_depth:   {backend: provided}
  gravity:        {backend: floor_plane}
  box_masks:      {backend: hf, model: facebook/sam-vit-base, batch_size: 4,
                   resources: {num_gpus: 0.25, concurrency: 1}}
fusion: {method: disparity_scale_shift}
output: out/hf
