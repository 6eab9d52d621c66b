# A long-lived KubeRay RayCluster with GPU workers; submit runs with
#   kubectl port-forward svc/lift3d-head-svc 8265:8265 &
#   lift3d submit configs/default.yaml --address http://127.0.0.1:8265 --set output=s3://BUCKET/run1
apiVersion: ray.io/v1
kind: RayCluster
metadata:
  name: lift3d
spec:
  rayVersion: "2.60.0"
  headGroupSpec:
    rayStartParams:
      dashboard-host: "0.0.0.0"
      num-cpus: "0"                 # the head schedules no work
    template:
      spec:
        containers:
          - name: ray-head
            image: YOUR_REGISTRY/lift3d:latest
            resources:
              limits: {cpu: "4", memory: 16Gi}
              requests: {cpu: "4", memory: 16Gi}
            ports:
              - {containerPort: 6379, name: gcs}
              - {containerPort: 8265, name: dashboard}
            env:
              - {name: AWS_REGION, value: us-west-2}
  workerGroupSpecs:
    - groupName: gpu
      replicas: 4
      minReplicas: 0
      maxReplicas: 16
      rayStartParams: {}
      template:
        spec:
          containers:
            - name: ray-worker
              image: YOUR_REGISTRY/lift3d:latest
              resources:
                limits: {cpu: "8", memory: 32Gi, nvidia.com/gpu: "1"}
                requests: {cpu: "8", memory: 32Gi, nvidia.com/gpu: "1"}
          tolerations:
            - {key: nvidia.com/gpu, operator: Exists, effect: NoSchedule}
