# syntax=docker/dockerfile:1.7
# MobileWAM runtime image: CUDA + the project installed + Vulkan set up so SAPIEN/ManiSkill render on NVIDIA GPUs.
# One image for every pod (head, GPU workers, CPU workers) and every job. Build from the repository root:
#   docker build -f infra/docker/Dockerfile -t mobilewam/mobilewam:0.1.0-ray2.61.0-cu128 .
# The tag must equal the `image:` in infra/k8s (infra/check_manifests.py checks IMAGE_TAG and RAY_VERSION below).
ARG CUDA_BASE=nvidia/cuda:12.8.1-cudnn-runtime-ubuntu22.04
FROM ${CUDA_BASE}

ARG RAY_VERSION=2.61.0
ARG TORCH_VERSION=2.13.0
ARG PYTHON_VERSION=3.11
ARG IMAGE_TAG=0.1.0-ray2.61.0-cu128
ARG USER_UID=1000

LABEL org.opencontainers.image.title="mobilewam" \
      org.opencontainers.image.version="${IMAGE_TAG}" \
      io.ray.version="${RAY_VERSION}"

# The NVIDIA container runtime mounts the graphics (Vulkan/EGL) driver libraries only when asked (graphics).
ENV DEBIAN_FRONTEND=noninteractive \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    RAY_USAGE_STATS_ENABLED=0 \
    NVIDIA_VISIBLE_DEVICES=all \
    NVIDIA_DRIVER_CAPABILITIES=compute,utility,graphics,video

# Python 3.11 (the tested interpreter), Vulkan loader + EGL/GL (SAPIEN), ffmpeg (videos), wget (KubeRay probes).
# Mesa lavapipe is the Vulkan device of CPU-only pods; SAPIEN failed with Mesa 22 and works with Mesa 25
# (docs/field-notes.md), so it comes from the kisak-mesa PPA rather than the distribution. Which ICD a pod uses
# is chosen by VK_ICD_FILENAMES in infra/k8s (nvidia_icd.json on gpu-workers, lvp_icd.x86_64.json on cpu-workers).
RUN apt-get update \
 && apt-get install -y --no-install-recommends software-properties-common ca-certificates gnupg \
 && add-apt-repository -y ppa:deadsnakes/ppa \
 && add-apt-repository -y ppa:kisak/kisak-mesa \
 && apt-get update \
 && apt-get install -y --no-install-recommends \
      python${PYTHON_VERSION} python${PYTHON_VERSION}-venv python${PYTHON_VERSION}-dev \
      libvulkan1 vulkan-tools mesa-vulkan-drivers libegl1 libgl1 libglvnd0 libglx0 libxext6 libx11-6 \
      ffmpeg wget curl tini git \
 && rm -rf /var/lib/apt/lists/*

# Vulkan ICD + EGL vendor files for the NVIDIA driver: the driver libraries are injected at run time by the
# container toolkit (NVIDIA_DRIVER_CAPABILITIES includes graphics), these JSON files tell the loaders to use them.
RUN mkdir -p /usr/share/vulkan/icd.d /usr/share/glvnd/egl_vendor.d \
 && printf '%s\n' '{' '  "file_format_version": "1.0.0",' \
      '  "ICD": {"library_path": "libGLX_nvidia.so.0", "api_version": "1.3.277"}' '}' \
      > /usr/share/vulkan/icd.d/nvidia_icd.json \
 && printf '%s\n' '{' '  "file_format_version": "1.0.0",' \
      '  "ICD": {"library_path": "libEGL_nvidia.so.0"}' '}' \
      > /usr/share/glvnd/egl_vendor.d/10_nvidia.json

# Non-root user `ray` (uid 1000, the KubeRay convention); the venv is owned by it.
RUN useradd --create-home --uid ${USER_UID} --shell /bin/bash ray \
 && python${PYTHON_VERSION} -m venv /opt/venv \
 && chown -R ray:ray /opt/venv \
 && mkdir -p /mnt/shared && chown ray:ray /mnt/shared
ENV PATH=/opt/venv/bin:${PATH} \
    HOME=/home/ray
USER ray
WORKDIR /home/ray/mobilewam

# Heavy, rarely changing dependencies first (cached layer): CUDA torch and the pinned Ray.
RUN pip install --upgrade pip setuptools wheel \
 && pip install "torch==${TORCH_VERSION}" "ray[default,train,data]==${RAY_VERSION}"

# The project itself (sim + ROS extras). jobs/ is a package, so `python -m jobs.NAME` works from any directory.
# (README.m[d]: pyproject names README.md as the readme; the glob keeps the build working before it exists.)
COPY --chown=ray:ray pyproject.toml README.m[d] ./
COPY --chown=ray:ray mobilewam ./mobilewam
COPY --chown=ray:ray pipeline ./pipeline
COPY --chown=ray:ray training ./training
COPY --chown=ray:ray jobs ./jobs
RUN pip install ".[sim,ros,lerobot]" "ray[default,train,data]==${RAY_VERSION}" \
 && python -c "import ray, mobilewam, jobs.common; assert ray.__version__ == '${RAY_VERSION}', ray.__version__"

ENTRYPOINT ["/usr/bin/tini", "--"]
CMD ["bash"]
