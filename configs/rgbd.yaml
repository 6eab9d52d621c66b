# Lift an RGB-D dataset: sensor depth and known intrinsics from a manifest, no models.
# Each manifest row: {"image": "rgb/0001.png", "depth": "depth/0001.png", "depth_scale": 1000,
#                     "K": [fx, fy, cx, cy], "annotations": [...COCO annotations...]}
# Gravity comes from the floor plane (RANSAC on the depth grid's normals); give `g_cam` per row
# and set `gravity: {backend: input, column: g_cam}` when the dataset records it.
# Rows with annotations need the category table: add `categories: categories.json` (COCO's
# {"categories": [{"id", "name"}]}) to the source.
source: {type: manifest, path: frames.jsonl}
stages:
  intrinsics:   {backend: input, column: K}
  metric_depth: {backend: input, column: depth}
  gravity:      {backend: floor_plane}
filters:
  near_m: 0.1
  far_m: 10.0
  normal_smooth_px: 3   # sensor depth in millimetres: 1-pixel normals are noise (docs/conventions.md)
output: out/rgbd
