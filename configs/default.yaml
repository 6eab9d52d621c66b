# The recommended permissive set (all weights under MIT / Apache-2.0 licences):
#   MoGe-2 (MIT): metric depth and intrinsics in one pass -> no separate fusion needed
#   GeoCalib (Apache-2.0): gravity (and a focal it does not override here)
#   SAM 2.1 (Apache-2.0): masks for boxes-only annotations (Objects365-style data)
# Weights download on first use (internet needed). Install: docs/install-models.md.
#   lift3d run configs/default.yaml --set source.path=photos/ --set output=out/photos
source: {type: folder, path: photos}
stages:
  intrinsics:     {backend: moge, model: Ruicheng/moge-2-vitl-normal, batch_size: 4,
                   resources: {num_gpus: 0.5, concurrency: 1}}      # fills K and depth_metric
  relative_depth: null
  metric_depth:   {backend: provided}
  gravity:        {backend: geocalib, model: pinhole, batch_size: 8,
                   resources: {num_gpus: 0.25, concurrency: 1}}
  box_masks:      {backend: hf, model: facebook/sam2.1-hiera-large, batch_size: 4,
                   resources: {num_gpus: 0.25, concurrency: 1}}
output: out/default
