# `ray up cluster/ray-up-aws.yaml` — a head node plus autoscaled GPU workers on AWS.
# Every node runs the same image with lift3d installed; outputs go to S3.
cluster_name: lift3d
max_workers: 16
idle_timeout_minutes: 10

provider:
  type: aws
  region: us-west-2
  cache_stopped_nodes: false

docker:
  # Build from this repo: pip install torch (CUDA) then `pip install .[hf,s3]` (see cluster/README.md)
  image: YOUR_REGISTRY/lift3d:latest
  container_name: lift3d
  run_options: ["--ulimit nofile=65536:65536"]

available_node_types:
  head:
    node_config: {InstanceType: m6i.2xlarge}
    resources: {}
  gpu_worker:
    min_workers: 0
    max_workers: 16
    node_config: {InstanceType: g5.2xlarge}   # 1x A10G 24 GB, 8 vCPU
    resources: {}

head_node_type: head

setup_commands:
  - python -c "import pipeline, operators; print('lift3d', pipeline.__file__)"
  - lift3d doctor   # compiles the lifting kernels once per node (numba cache)

head_start_ray_commands:
  - ray stop
  - ray start --head --port=6379 --dashboard-host=0.0.0.0 --autoscaling-config=~/ray_bootstrap_config.yaml --disable-usage-stats
worker_start_ray_commands:
  - ray stop
  - ray start --address=$RAY_HEAD_IP:6379 --disable-usage-stats
