# Runtime environment for submitting a job from a checkout (laptop, CI, a dev box):
#   ray job submit --working-dir . --runtime-env jobs/runtime_env.yaml -- python -m jobs.NAME ARGS
# The project's dependencies must already be installed on every node (`pip install -e ".[sim,ros,lerobot]"`, or the
# container image infra/docker/Dockerfile); this ships only the checkout (`--working-dir .`, which honours
# .gitignore) and sets the environment. On KubeRay use jobs/runtime_env.cluster.yaml (the image has the code).
# HF_HUB_OFFLINE=1: weights come from local folders (nothing is downloaded); drop it to let jobs use the hub.
excludes:
  - ".git"
  - "**/__pycache__"
  - "*.egg-info"
  - ".pytest_cache"
  - "runs/"
  - "out/"
  - ".venv/"
  - ".whl/"
  - ".gl/"
env_vars:
  RAY_USAGE_STATS_ENABLED: "0"
  PYTHONUNBUFFERED: "1"
  TOKENIZERS_PARALLELISM: "false"
  HF_HUB_OFFLINE: "1"
