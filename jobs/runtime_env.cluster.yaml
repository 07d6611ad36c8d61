# Runtime environment of the KubeRay RayJobs (copied verbatim into each RayJob's spec.runtimeEnvYAML;
# infra/check_manifests.py fails when they drift apart). The image already contains the project, so no
# working_dir is shipped; caches live on the shared volume so every pod reuses downloaded weights.
env_vars:
  RAY_USAGE_STATS_ENABLED: "0"
  PYTHONUNBUFFERED: "1"
  TOKENIZERS_PARALLELISM: "false"
  HF_HOME: "/mnt/shared/cache/huggingface"
  TORCH_HOME: "/mnt/shared/cache/torch"
