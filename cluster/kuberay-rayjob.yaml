# A one-shot KubeRay RayJob: creates a cluster, runs one lift3d config, tears the cluster down.
# The config is mounted from a ConfigMap:  kubectl create configmap lift3d-run --from-file=run.yaml
# A killed job resumes: apply the same RayJob again with the same output root.
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: lift3d-coco
spec:
  entrypoint: python -m pipeline.cli run /config/run.yaml --no-progress
  shutdownAfterJobFinishes: true
  ttlSecondsAfterFinished: 600
  rayClusterSpec:
    rayVersion: "2.60.0"
    headGroupSpec:
      rayStartParams: {dashboard-host: "0.0.0.0", num-cpus: "0"}
      template:
        spec:
          containers:
            - name: ray-head
              image: YOUR_REGISTRY/lift3d:latest
              resources: {limits: {cpu: "4", memory: 16Gi}}
              volumeMounts: [{name: config, mountPath: /config}]
          volumes:
            - name: config
              configMap: {name: lift3d-run}
    workerGroupSpecs:
      - groupName: gpu
        replicas: 8
        minReplicas: 8
        maxReplicas: 8
        rayStartParams: {}
        template:
          spec:
            containers:
              - name: ray-worker
                image: YOUR_REGISTRY/lift3d:latest
                resources: {limits: {cpu: "8", memory: 32Gi, nvidia.com/gpu: "1"}}
