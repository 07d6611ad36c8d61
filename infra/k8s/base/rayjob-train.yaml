# RayJob train: FSDP2 training on Ray Train (one worker per GPU on gpu-workers); resumes from its checkpoints on a retry.
# KubeRay creates a cluster from rayClusterSpec (same shape as raycluster.yaml, groups scale from zero), submits
# the entrypoint, and deletes the cluster when the job ends (ttlSecondsAfterFinished later); a failed run is
# retried backoffLimit times on a fresh cluster. mobilewam.dev/* annotations state the job's widest set of Ray
# bundles (checked by infra/check_manifests.py to fit the worker groups).
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: mobilewam-train
  labels:
    app.kubernetes.io/name: mobilewam
    app.kubernetes.io/component: train
  annotations:
    mobilewam.dev/workers: "2"
    mobilewam.dev/worker-resources: '{"CPU": 4, "GPU": 1, "mobilewam_gpu": 0.001}'
spec:
  # --init-world: the pretrained Wan2.2-TI2V-5B-Diffusers folder on the shared volume (read once, by a fresh run;
  # a resumed run restores its own checkpoints). The dataset must be encoded with that folder's VAE.
  entrypoint: python -m jobs.train --data /mnt/shared/datasets/sim-settable --out /mnt/shared/runs/mobilewam-full --config paper --workers 2 --gpu --init-world /mnt/shared/models/Wan2.2-TI2V-5B-Diffusers --auto-resume
  runtimeEnvYAML: |
    env_vars:
      RAY_USAGE_STATS_ENABLED: "0"
      PYTHONUNBUFFERED: "1"
      TOKENIZERS_PARALLELISM: "false"
      HF_HOME: "/mnt/shared/cache/huggingface"
      TORCH_HOME: "/mnt/shared/cache/torch"
  # Created suspended: `kubectl apply -k` starts nothing; run it with
  #   kubectl patch rayjob mobilewam-train --type merge -p '{"spec":{"suspend":false}}'
  suspend: true
  shutdownAfterJobFinishes: true
  ttlSecondsAfterFinished: 600
  activeDeadlineSeconds: 604800
  backoffLimit: 3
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
        maxReplicas: 2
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
