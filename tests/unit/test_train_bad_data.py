"""Datasets the project did not write, with values training must not take silently: each is refused with one
line naming the file and what is wrong (at start where the manifest shows it, else when the sample is read), and
a batch that still breaks the gradients stops the run before the optimiser step (no NaN weights exported)."""
import io
import json
import shutil
import tarfile

import numpy as np
import pytest

from jobs.cli import main as cli
from pipeline.manifest import sha256_file, verify
from training.data import ShardReader


def _copy(src, dst):
    shutil.copytree(src, dst)
    return dst


def _rewrite(ds, edit, shard=0):
    """Rewrite shard ``shard`` of dataset ``ds`` with ``edit(key, entry, array_or_bytes) -> new`` (members in
    order, npy decoded); the manifest's size and checksum follow (a lab's own writer would record them)."""
    m = json.loads((ds / "manifest.json").read_text())
    path = ds / "shards" / m["shards"][shard]["name"]
    members = []
    with tarfile.open(path) as tar:
        for mem in tar:
            data = tar.extractfile(mem).read()
            key, _, ext = mem.name.partition(".")
            val = np.load(io.BytesIO(data)) if ext.endswith(".npy") else data
            val = edit(key, ext, val)
            if isinstance(val, np.ndarray):
                buf = io.BytesIO()
                np.save(buf, val)
                val = buf.getvalue()
            members.append((mem.name, val))
    with tarfile.open(path, "w") as tar:
        for name, data in members:
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
    m["shards"][shard].update(bytes=path.stat().st_size, sha256=sha256_file(str(path)))
    (ds / "manifest.json").write_text(json.dumps(m))


def _train(ds, run, capsys, steps=2):
    rc = cli(["train", "--data", str(ds), "--out", str(run), "--config", "debug", "--max-steps", str(steps),
              "--workers", "1", "--set", "data.global_batch=4", "--set", "data.micro_batch=2"])
    return rc, capsys.readouterr().err


def test_nan_latent_is_refused_naming_the_sample(train_dataset, tmp_path, capsys):
    ds = _copy(train_dataset, tmp_path / "ds")

    def nan(key, entry, a):  # one value of every sample's latents (whichever sample is read first)
        if entry != "latents.npy":
            return a
        a = a.copy()
        a[0, 0, 0, 0] = np.nan
        return a
    for shard in range(len(json.loads((ds / "manifest.json").read_text())["shards"])):
        _rewrite(ds, nan, shard)
    rc, err = _train(ds, tmp_path / "run", capsys)
    assert rc == 2 and "latents.npy holds a non-finite value" in err and ".tar:" in err
    assert not (tmp_path / "run" / "deploy").exists()
    assert not verify(str(ds))["ok"]  # and verify finds it up front


def test_bf16_bits_stored_as_uint16_are_not_read_as_numbers(train_dataset, tmp_path, capsys):
    ds = _copy(train_dataset, tmp_path / "ds")
    _rewrite(ds, lambda k, e, v: v.astype(np.float32).view(np.uint32).astype(np.uint16) if e == "latents.npy" else v)
    rc, err = _train(ds, tmp_path / "run", capsys)
    assert rc == 2 and "latents.npy is uint16, not a float array" in err


def test_fractional_action_mask_is_refused(train_dataset, tmp_path, capsys):
    ds = _copy(train_dataset, tmp_path / "ds")
    _rewrite(ds, lambda k, e, v: v.astype(np.float32) * 0.5 if e == "action_mask.npy" else v)
    rc, err = _train(ds, tmp_path / "run", capsys)
    assert rc == 2 and "action_mask.npy must be 0 / 1" in err


def test_a_batch_that_breaks_the_gradients_stops_before_the_optimiser_step(train_dataset, tmp_path, capsys):
    """Finite but huge actions (3e38) pass the value checks; their loss overflows to inf: the run stops with one
    line before stepping, and nothing with broken weights is exported."""
    ds = _copy(train_dataset, tmp_path / "ds")
    for shard in range(len(json.loads((ds / "manifest.json").read_text())["shards"])):
        _rewrite(ds, lambda k, e, v: np.full_like(v, 3e38) if e == "actions.npy" else v, shard)
    rc, err = _train(ds, tmp_path / "run", capsys)
    assert rc == 2 and "step 1: the gradient norm is" in err and "no weight changed" in err
    assert not (tmp_path / "run" / "deploy").exists()


@pytest.mark.parametrize("edit, words", [
    (lambda s: s["actions"]["q99"].__setitem__(0, float("nan")), "'q99' hold non-finite values"),
    (lambda s: s["state"].update(std=[None] * len(s["state"]["std"])), "'std' hold non-finite values"),
    (lambda s: s["actions"].update({k: v[:-1] for k, v in s["actions"].items() if k != "count"}),
     "'stats' of the action have"),
])
def test_bad_stats_refused_at_start_by_train_and_verify(train_dataset, tmp_path, capsys, edit, words):
    ds = _copy(train_dataset, tmp_path / "ds")
    m = json.loads((ds / "manifest.json").read_text())
    edit(m["stats"])
    (ds / "manifest.json").write_text(json.dumps(m))
    rc, err = _train(ds, tmp_path / "run", capsys)
    assert rc == 2 and words in err and "manifest.json" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "run").exists()
    rep = verify(str(ds))
    assert not rep["ok"] and any("stats" in e for e in rep["errors"])


def test_keys_with_folders_are_separate_samples_as_webdataset_reads_them(tmp_path):
    path = str(tmp_path / "s.tar")
    with tarfile.open(path, "w") as tar:
        for folder in ("part0", "part1"):
            for ext in ("latents.npy", "actions.npy", "action_mask.npy", "state.npy", "meta.json"):
                info = tarfile.TarInfo(f"{folder}/x.{ext}")
                info.size = 1
                tar.addfile(info, io.BytesIO(b"0"))
    members = ShardReader([path], [2])._members(0)
    assert [r["__key__"] for r in members] == ["part0/x", "part1/x"]


def test_missing_augmented_copy_found_when_the_shard_is_indexed(tmp_path):
    path = str(tmp_path / "s.tar")
    with tarfile.open(path, "w") as tar:
        for ext in ("latents.npy", "actions.npy", "action_mask.npy", "state.npy", "meta.json"):
            info = tarfile.TarInfo(f"k.{ext}")
            info.size = 1
            tar.addfile(info, io.BytesIO(b"0"))
    reader = ShardReader([path], [1], required=("latents.npy", "latents_aug0.npy"))
    with pytest.raises(ValueError, match=r"sample k lacks \['latents_aug0.npy'\]"):
        reader._members(0)


def test_verify_of_a_manifest_without_checksums_notes_it_and_types_samples(train_dataset, tmp_path):
    ds = _copy(train_dataset, tmp_path / "ds")
    m = json.loads((ds / "manifest.json").read_text())
    for s in m["shards"]:
        s.pop("bytes"), s.pop("sha256")
    (ds / "manifest.json").write_text(json.dumps(m))
    rep = verify(str(ds))
    assert rep["ok"] and len(rep["notes"]) == len(m["shards"]) and "not checked" in rep["notes"][0]
    m["shards"][0]["samples"] = str(m["shards"][0]["samples"])
    (ds / "manifest.json").write_text(json.dumps(m))
    rep = verify(str(ds))
    assert not rep["ok"] and any("'samples' must be an integer" in e for e in rep["errors"])


def test_verify_of_a_dataset_of_only_skipped_episodes_notes_it(train_dataset, tmp_path):
    ds = _copy(train_dataset, tmp_path / "ds")
    shutil.rmtree(ds / "shards")
    (ds / "shards").mkdir()
    m = json.loads((ds / "manifest.json").read_text())
    m.update(shards=[], stats=None)
    m["counts"]["samples"] = 0
    (ds / "manifest.json").write_text(json.dumps(m))
    rep = verify(str(ds))
    assert rep["ok"] and any("holds no samples" in n for n in rep["notes"])  # a KeyError text before
