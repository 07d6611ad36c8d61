# RayJob gen-sim: Simulation demonstrations -> WebDataset shards (sim env actors on cpu-workers, VAE encoding on gpu-workers).
# KubeRay creates a cluster from rayClusterSpec (same shape as raycluster.yaml, groups scale from zero), submits
# the entrypoint, and deletes the cluster when the job ends (ttlSecondsAfterFinished later); a failed run is
# retried backoffLimit times on a fresh cluster. mobilewam.dev/* annotations state the job's widest set of Ray
# bundles (checked by infra/check_manifests.py to fit the worker groups).
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: mobilewam-gen-sim
  labels:
    app.kubernetes.io/name: mobilewam
    app.kubernetes.io/component: gen-sim
  annotations:
    mobilewam.dev/workers: "64"
    mobilewam.dev/worker-resources: '{"CPU": 1, "mobilewam_cpu": 0.001}'
spec:
  entrypoint: python -m jobs.gen_sim --output /mnt/shared/datasets/sim-settable --workers 64 --quiet
  runtimeEnvYAML: |
    env_vars:
      RAY_USAGE_STATS_ENABLED: "0"
      PYTHONUNBUFFERED: "1"
      TOKENIZERS_PARALLELISM: "false"
      HF_HOME: "/mnt/shared/cache/huggingface"
      TORCH_HOME: "/mnt/shared/cache/torch"
  # Created suspended: `kubectl apply -k` starts nothing; run it with
  #   kubectl patch rayjob mobilewam-gen-sim --type merge -p '{"spec":{"suspend":false}}'
  suspend: true
  shutdownAfterJobFinishes: true
  ttlSecondsAfterFinished: 600
  activeDeadlineSeconds: 86400
  backoffLimit: 2
  submitterConfig:
    backoffLimit: 2
  # The submitter pod runs `ray job submit -- ENTRYPOINT` through a shell: it mounts the shared volume so that
  # globs in ENTRYPOINT (e.g. /mnt/shared/bags/*.bag) expand to the real files before submission.
  submitterPodTemplate:
    spec:
      restartPolicy: Never
      securityContext: {runAsNonRoot: true, runAsUser: 1000, runAsGroup: 1000}
      containers:
        - name: ray-job-submitter
          image: mobilewam/mobilewam:0.1.0-ray2.61.0-cu128
          resources:
            requests: {cpu: 500m, memory: 1Gi}
            limits: {cpu: "1", memory: 1Gi}
          volumeMounts:
            - {name: shared, mountPath: /mnt/shared, readOnly: true}
      volumes:
        - name: shared
          persistentVolumeClaim: {claimName: mobilewam-shared}
  rayClusterSpec:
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
        maxReplicas: 1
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
