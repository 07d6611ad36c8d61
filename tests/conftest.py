"""Shared test set-up: offline hubs, no Ray usage stats, `gpu` tests run only where CUDA exists; the fixtures
several test kinds share (a private local Ray, the synthetic training dataset)."""
import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")

import pytest  # noqa: E402
import torch  # noqa: E402

# One intra-op thread per test process: the models under test are tiny (threading only adds overhead), and
# tests that start several processes (FSDP ranks, Ray workers) would otherwise oversubscribe 2 cores.
torch.set_num_threads(1)


def pytest_collection_modifyitems(config, items):
    if torch.cuda.is_available():
        return
    skip = pytest.mark.skip(reason="needs a CUDA device")
    for item in items:
        if "gpu" in item.keywords:
            item.add_marker(skip)


def _jitter(model, scale: float = 0.05, seed: int = 0):
    """Move every parameter away from its initialisation (zero heads, cloned experts, zero routers), so a
    test sees a model in which every path matters, as after training."""
    import torch

    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn(p.shape, generator=g) * scale)
    return model


@pytest.fixture
def jitter():
    return _jitter


# The synthetic dataset of every training test (unit, numerics, distributed, integration): built once per session.
TRAIN_SYNTH = {"episodes": 8, "steps": 24, "n_future": 4}


@pytest.fixture(scope="session")
def train_dataset(tmp_path_factory):
    from training.data import write_synthetic_dataset

    path = str(tmp_path_factory.getbasetemp() / "mobilewam_train_ds")
    write_synthetic_dataset(path, **TRAIN_SYNTH)
    return path


@pytest.fixture(scope="module")
def ray_session():
    """A private local Ray (2 CPUs, no dashboard) for one test module; yields the ``ray`` module."""
    import ray

    ray.init(num_cpus=2, include_dashboard=False)
    try:
        yield ray
    finally:
        ray.shutdown()
