# The demo's config, as a file: relative depth with an unknown scale (fake backend, derived from
# exact depth) calibrated against noisy metric depth with the paper's mean-ratio rule.
# Generate its data first:  python -c "from pipeline.demo import write_demo_data; write_demo_data('demo_out/data')"
source: {type: manifest, path: demo_out/data/frames.jsonl, categories: demo_out/data/categories.json}
stages:
  intrinsics:     {backend: input, column: K}
  relative_depth: {backend: fake, column: depth, options: {kind: scale_invariant_depth, scale: 3.0}}
  metric_depth:   {backend: fake, column: depth, options: {rel_noise: 0.05, blur_px: 1.5}}
  gravity:        {backend: input, column: g_cam}
fusion: {method: mean_ratio}
output: demo_out/lifted_from_yaml
