#!/usr/bin/env bash
# Set up (idempotent) and run the main job end to end on the embedded default. Prints where the report is.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export HF_HUB_OFFLINE=1 TOKENIZERS_PARALLELISM=false RAY_USAGE_STATS_ENABLED=0
mobilewam quickstart --out "${1:-out/quickstart}"
