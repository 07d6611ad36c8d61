#!/usr/bin/env bash
# One-time (idempotent) set-up of a fresh Debian 12 / Python 3.11 machine: system packages for CPU rendering
# (Mesa lavapipe from bookworm-backports: SAPIEN needs a Vulkan device), CPU torch, and the project.
set -euo pipefail
cd "$(dirname "$0")/.."
SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"

if command -v apt-get >/dev/null 2>&1 && [ -z "${MOBILEWAM_SKIP_APT:-}" ]; then
  if ! dpkg -s mesa-vulkan-drivers 2>/dev/null | grep -q '^Version: 2[4-9]'; then
    if ! grep -rqs "bookworm-backports" /etc/apt/sources.list /etc/apt/sources.list.d/; then
      echo "deb http://deb.debian.org/debian bookworm-backports main" | $SUDO tee /etc/apt/sources.list.d/backports.list >/dev/null
    fi
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq -t bookworm-backports mesa-vulkan-drivers libvulkan1 >/dev/null
  fi
  # a C++ compiler: Inductor's CPU backend (TrainConfig.compile, on in the settable benchmark) builds its kernels
  if ! command -v g++ >/dev/null 2>&1; then
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq g++ >/dev/null
  fi
fi

PY=${PYTHON:-python3}
# CPU build of torch from the local wheel cache; the project keeps torch as a range.
$PY -c "import torch, sys; sys.exit(0 if torch.__version__.startswith('2.13.0') else 1)" 2>/dev/null \
  || $PY -m pip install -q torch==2.13.0
$PY -m pip install -q -e ".[sim,ros,lerobot,dev,infra]"
