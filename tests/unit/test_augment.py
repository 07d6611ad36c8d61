"""Image augmentation (pipeline.augment): augmented copies encoded at dataset build time, drawn by the loader with
probability data.augment_p. Same seed -> same augmented samples; p = 0 -> exactly the unaugmented data."""
import os

import numpy as np
import pytest
import torch

from mobilewam.config import get_preset
from pipeline.augment import AugmentSpec, augment_clip, draw_params
from pipeline.manifest import load_manifest, verify
from training.data import make_loader, open_dataset, resolve_model_config, write_synthetic_dataset

SYNTH = {"episodes": 2, "steps": 12}


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    base = tmp_path_factory.mktemp("augment")
    plain, aug = str(base / "plain"), str(base / "aug")
    write_synthetic_dataset(plain, **SYNTH)
    write_synthetic_dataset(aug, augment=AugmentSpec(copies=2, seed=7), **SYNTH)
    return plain, aug


def test_augment_clip_is_seeded_and_changes_pixels():
    rng = np.random.default_rng(0)
    clip = rng.integers(0, 256, (5, 32, 64, 3), dtype=np.uint8)
    spec = AugmentSpec(seed=1)
    a, b = augment_clip(clip, spec, "ep_000004", 0), augment_clip(clip, spec, "ep_000004", 0)
    assert a.dtype == np.uint8 and a.shape == clip.shape and np.array_equal(a, b)
    assert not np.array_equal(a, clip)
    assert not np.array_equal(a, augment_clip(clip, spec, "ep_000004", 1))  # another copy
    assert not np.array_equal(a, augment_clip(clip, spec, "ep_000008", 0))  # another sample
    assert not np.array_equal(a, augment_clip(clip, AugmentSpec(seed=2), "ep_000004", 0))  # another seed
    kinds = {draw_params(spec, f"ep_{i:06d}", 0)["corruption"] for i in range(40)}
    assert kinds == {"noise", "blur", "jpeg"}
    for i in range(6):  # mild: the mean pixel moves by a few levels, not a different image
        out = augment_clip(clip, spec, f"k{i}", 0).astype(np.float32)
        assert np.abs(out - clip).mean() < 60


def test_dataset_copies_are_reproducible_and_verified(datasets, tmp_path):
    _, aug = datasets
    m = load_manifest(aug)
    assert m["augment"]["copies"] == 2 and m["augment"]["seed"] == 7
    assert verify(aug)["ok"], verify(aug)["errors"][:3]
    again = str(tmp_path / "again")
    write_synthetic_dataset(again, augment=AugmentSpec(copies=2, seed=7), **SYNTH)
    names = [s["name"] for s in m["shards"]]
    assert names and [s["sha256"] for s in load_manifest(again)["shards"]] == [s["sha256"] for s in m["shards"]]
    assert all(os.path.getsize(os.path.join(aug, "shards", n)) > 0 for n in names)


def batches(data: str, p: float, seed: int = 0, n: int = 6) -> list[torch.Tensor]:
    info = open_dataset(data)
    cfg = resolve_model_config(get_preset("debug"), info)
    it = iter(make_loader(info, cfg, micro_batch=2, rank=0, world_size=1, start_sample=0, seed=seed,
                          augment_p=p))
    return [next(it)["latents"] for _ in range(n)]


def test_loader_draws_copies_with_probability_p(datasets):
    plain, aug = datasets
    clean = batches(plain, 0.0)
    # p = 0: exactly the data of the same dataset built without augmentation
    assert all(torch.equal(a, b) for a, b in zip(batches(aug, 0.0), clean))
    # same seed, same augmented samples; another seed, other draws (which samples are augmented, per seed: the
    # clean batches of the same seed have the same order)
    half = batches(aug, 0.5)
    assert all(torch.equal(a, b) for a, b in zip(half, batches(aug, 0.5)))

    def mask(seed):
        return [torch.equal(a[i], b[i]) for a, b in zip(batches(aug, 0.5, seed), batches(plain, 0.0, seed))
                for i in range(len(a))]
    same = mask(0)
    assert 0 < sum(same) < len(same)  # some samples augmented, some not
    assert mask(1) != same
    full = batches(aug, 1.0)
    assert not any(torch.equal(a[i], b[i]) for a, b in zip(full, clean) for i in range(len(a)))
    # the augmented latents stay latents of the same scene: closer to their clean sample than to another one
    d_same = (full[0][0] - clean[0][0]).abs().mean()
    d_other = (full[0][0] - clean[3][1]).abs().mean()
    assert d_same < d_other


def test_augment_p_needs_copies(datasets):
    plain, _ = datasets
    with pytest.raises(ValueError, match="no augmented copies"):
        batches(plain, 0.5)
