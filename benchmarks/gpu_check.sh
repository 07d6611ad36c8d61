#!/usr/bin/env bash
# The GPU check (issue 18): run as is on a machine with one H100 / H200 (about 4-8 minutes); writes one JSON.
#   bash benchmarks/gpu_check.sh [OUT_JSON]        (default runs/benchmarks/gpu_check.json)
# Sections and goals: benchmarks/gpu_check.py (its docstring). The README's performance table takes its figures
# from this JSON once it has run. Needs the project installed with a CUDA build of torch (infra/docker/Dockerfile).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT="${1:-runs/benchmarks/gpu_check.json}"
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}" HF_HUB_OFFLINE=1 TOKENIZERS_PARALLELISM=false
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || {
  echo "gpu_check.sh: nvidia-smi failed: no NVIDIA GPU here (python benchmarks/gpu_check.py --tiny is the CPU dry run)" >&2
  exit 2
}
timeout 600 python benchmarks/gpu_check.py --out "$OUT"
