# Long-lived KubeRay cluster for interactive work and `ray job submit` (port-forward the dashboard, see
# jobs/README.md). Head: scheduling only (num-cpus 0). Worker groups scale from zero with the autoscaler:
#   cpu-workers: simulation, bag conversion, evaluation env actors   (custom Ray resource mobilewam_cpu)
#   gpu-workers: training, VAE/text encoding, policy inference        (custom Ray resource mobilewam_gpu)
# jobs.common.pool_resources("cpu" | "gpu") pins Ray tasks/actors to a group via these resources.
apiVersion: ray.io/v1
kind: RayCluster
metadata:
  name: mobilewam
  labels:
    app.kubernetes.io/name: mobilewam
spec:
  rayVersion: "2.61.0"
  # Ray 2.61 runs with token auth: KubeRay (>= 1.5.1) makes a Secret with a random token and sets
  # RAY_AUTH_MODE / RAY_AUTH_TOKEN in every Ray container (jobs/README.md: how to fetch it for `ray job`).
  authOptions:
    mode: token
  enableInTreeAutoscaling: true
  autoscalerOptions:
    upscalingMode: Default
    idleTimeoutSeconds: 300
    resources:
      requests: {cpu: 500m, memory: 512Mi}
      limits: {cpu: "1", memory: 1Gi}
  headGroupSpec:
    rayStartParams:
      num-cpus: "0"
    template:
      spec:
        securityContext: {runAsNonRoot: true, runAsUser: 1000, runAsGroup: 1000, fsGroup: 1000}
        containers:
          - name: ray-head
            image: mobilewam/mobilewam:0.1.0-ray2.61.0-cu128
            resources:
              requests: {cpu: "4", memory: 16Gi}
              limits: {cpu: "4", memory: 16Gi}
            ports:
              - {containerPort: 6379, name: gcs-server}
              - {containerPort: 8265, name: dashboard}
              - {containerPort: 10001, name: client}
            volumeMounts:
              - {name: shared, mountPath: /mnt/shared}
              - {name: dshm, mountPath: /dev/shm}
        volumes:
          - name: shared
            persistentVolumeClaim: {claimName: mobilewam-shared}
          - name: dshm
            emptyDir: {medium: Memory, sizeLimit: 4Gi}
  workerGroupSpecs:
    - groupName: cpu-workers
      replicas: 0
      minReplicas: 0
      maxReplicas: 8
      rayStartParams:
        num-cpus: "16"
        resources: '"{\"mobilewam_cpu\": 16}"'
      template:
        spec:
          securityContext: {runAsNonRoot: true, runAsUser: 1000, runAsGroup: 1000, fsGroup: 1000}
          containers:
            - name: ray-worker
              image: mobilewam/mobilewam:0.1.0-ray2.61.0-cu128
              env:
                - {name: VK_ICD_FILENAMES, value: /usr/share/vulkan/icd.d/lvp_icd.x86_64.json}
              resources:
                requests: {cpu: "16", memory: 64Gi}
                limits: {cpu: "16", memory: 64Gi}
              volumeMounts:
                - {name: shared, mountPath: /mnt/shared}
                - {name: dshm, mountPath: /dev/shm}
          volumes:
            - name: shared
              persistentVolumeClaim: {claimName: mobilewam-shared}
            - name: dshm
              emptyDir: {medium: Memory, sizeLimit: 16Gi}
    - groupName: gpu-workers
      replicas: 0
      minReplicas: 0
      maxReplicas: 2
      rayStartParams:
        num-cpus: "8"
        num-gpus: "1"
        resources: '"{\"mobilewam_gpu\": 1}"'
      template:
        spec:
          securityContext: {runAsNonRoot: true, runAsUser: 1000, runAsGroup: 1000, fsGroup: 1000}
          tolerations:
            - {key: nvidia.com/gpu, operator: Exists, effect: NoSchedule}
          containers:
            - name: ray-worker
              image: mobilewam/mobilewam:0.1.0-ray2.61.0-cu128
              env:
                - {name: VK_ICD_FILENAMES, value: /usr/share/vulkan/icd.d/nvidia_icd.json}
              resources:
                requests: {cpu: "8", memory: 64Gi, nvidia.com/gpu: "1"}
                limits: {cpu: "8", memory: 64Gi, nvidia.com/gpu: "1"}
              volumeMounts:
                - {name: shared, mountPath: /mnt/shared}
                - {name: dshm, mountPath: /dev/shm}
          volumes:
            - name: shared
              persistentVolumeClaim: {claimName: mobilewam-shared}
            - name: dshm
              emptyDir: {medium: Memory, sizeLimit: 16Gi}
