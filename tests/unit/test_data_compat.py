"""Data / model compatibility, refused before any step with one error naming both sides (training.compat):
debug latents for a pretrained world expert, 16-channel latents for a 48-channel model, another text width,
augmentation asked of a dataset without copies, an init folder whose config is not the preset's; accepted: a
dataset encoded with the init folder's own VAE and text encoder, the logged override, old manifests for debug
training.
"""
import json
import shutil

import pytest

from jobs.cli import main as cli
from mobilewam.config import get_preset
from mobilewam.weights import write_random_wan
from pipeline.manifest import IDENTITY_KEYS, data_identity, load_manifest
from training.config import get_train_preset
from training.data import open_dataset, synthetic_episodes, write_synthetic_dataset
from training.run import RunRequest, prepare_run


@pytest.fixture(scope="module")
def debug_ds(tmp_path_factory):
    path = str(tmp_path_factory.mktemp("compat") / "debug_ds")
    write_synthetic_dataset(path, episodes=2, steps=8)
    return path


@pytest.fixture(scope="module")
def pipe(tmp_path_factory):
    """A tiny pipeline root: transformer/ (the debug world expert), vae/, text_encoder/ + tokenizer/ (debug
    weights saved as real diffusers / transformers folders, so they load as a "real" pipeline's)."""
    from transformers import PreTrainedTokenizerFast

    from mobilewam.text import byte_tokenizer, load_text_encoder
    from mobilewam.vae import DebugVAEConfig, _debug_model

    root = tmp_path_factory.mktemp("compat") / "pipe"
    write_random_wan(root / "transformer", get_preset("debug").world, max_shard_size="100KB")
    _debug_model(DebugVAEConfig()).save_pretrained(str(root / "vae"))
    load_text_encoder("debug").model.save_pretrained(str(root / "text_encoder"))
    PreTrainedTokenizerFast(tokenizer_object=byte_tokenizer(), eos_token="</s>", pad_token="<pad>",
                            unk_token="<unk>").save_pretrained(str(root / "tokenizer"))
    return str(root)


def edited(src: str, dst, edit) -> str:
    shutil.copytree(src, dst)
    m = json.loads((dst / "manifest.json").read_text())
    edit(m)
    (dst / "manifest.json").write_text(json.dumps(m))
    return str(dst)


def refused(cfg, data, out) -> str:
    with pytest.raises(ValueError) as e:
        prepare_run(RunRequest(cfg, data, str(out), launcher="local"))
    assert not out.exists()  # nothing started, nothing written
    return str(e.value)


def test_debug_latents_for_a_pretrained_world_expert(debug_ds, tmp_path, capsys):
    transformer = str(write_random_wan(tmp_path / "wan", get_preset("debug").world))  # no vae/: the official one
    msg = refused(get_train_preset("debug", init_world=transformer), debug_ds, tmp_path / "run")
    assert f"{debug_ds}/manifest.json" in msg and "the debug VAE" in msg  # the data side
    assert "model preset 'debug'" in msg and transformer in msg and "official Wan2.2 VAE" in msg  # the model side
    assert "the latents come from the debug VAE (random weights), not the official Wan2.2 VAE" in msg  # the problem
    assert "allow_encoder_mismatch" in msg and "\n" not in msg
    # the same through the CLI: exit 2, one line on stderr; nothing written
    assert cli(["train", "--data", debug_ds, "--out", str(tmp_path / "cli"), "--init-world", transformer]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "the debug VAE" in err[0] and not (tmp_path / "cli").exists()
    # the override accepts it (warned on stderr), and the run's Job records the init source
    job = prepare_run(RunRequest(get_train_preset("debug", init_world=transformer, allow_encoder_mismatch=True),
                                 debug_ds, str(tmp_path / "ok"), launcher="local"))
    assert job.init["path"] == transformer and job.init["expects_vae"]["kind"] == "wan2.2"
    assert "WARNING (allow_encoder_mismatch)" in capsys.readouterr().err


def test_sixteen_channel_latents_for_a_48_channel_model(debug_ds, tmp_path):
    def to16(m):
        m["z_dim"] = m["latent"]["channels"] = m["vae_identity"]["z_dim"] = 16
    data = edited(debug_ds, tmp_path / "ds16", to16)
    msg = refused(get_train_preset("debug"), data, tmp_path / "run")
    assert f"{data}/manifest.json" in msg and "16-channel latents for a world expert taking 48" in msg
    assert "model preset 'debug'" in msg
    # never accepted by the encoder override
    msg = refused(get_train_preset("debug", allow_encoder_mismatch=True), data, tmp_path / "run2")
    assert "16-channel" in msg


def test_other_text_width_and_missing_augmented_copies(tmp_path, debug_ds):
    data = str(tmp_path / "ds_text16")
    write_synthetic_dataset(data, episodes=1, steps=8, text_encoder="debug:16")
    msg = refused(get_train_preset("debug"), data, tmp_path / "run")
    assert "'debug:16'" in msg and "width 16" in msg and "text embeddings of width 16 for world.text_dim 32" in msg
    msg = refused(get_train_preset("debug", **{"data.augment_p": 0.5}), debug_ds, tmp_path / "run2")
    assert "no augmented copies" in msg and "data.augment_p=0" in msg


def test_init_folder_must_match_the_preset(debug_ds, tmp_path):
    folder = write_random_wan(tmp_path / "wan3", get_preset("debug", **{"world.num_layers": 3}).world)
    msg = refused(get_train_preset("debug", init_world=str(folder), allow_encoder_mismatch=True), debug_ds,
                  tmp_path / "run")
    assert str(folder) in msg and "num_layers=3" in msg and "model preset 'debug' (num_layers=4)" in msg


def test_data_encoded_with_the_folders_own_vae_and_text_encoder_fits(pipe, tmp_path):
    from mobilewam.text import load_text_encoder
    from mobilewam.vae import load_vae
    from pipeline.shards import DatasetWriter, WindowSpec

    data = str(tmp_path / "ds_pipe")
    with DatasetWriter(data, WindowSpec.from_model(get_preset("debug")), load_vae(pipe), load_text_encoder(pipe),
                       robot="fetch", source="sim", augment=None) as w:
        for ep in synthetic_episodes(1, 8):
            w.add_episode(ep)
    ident = data_identity(load_manifest(data))
    assert ident["vae"]["kind"] == "other" and ident["text"]["kind"] == "umt5" and not ident["legacy"]
    job = prepare_run(RunRequest(get_train_preset("debug", init_world=pipe), data, str(tmp_path / "run"),
                                 launcher="local"))
    assert job.init["expects_vae"]["config_sha256"] == ident["vae"]["config_sha256"]
    # the transformer/ subfolder given: its pipeline's vae/ is found beside it
    assert prepare_run(RunRequest(get_train_preset("debug", init_world=f"{pipe}/transformer"), data,
                                  str(tmp_path / "run1"), launcher="local")).init["expects_vae"]["kind"] == "other"
    # the same latents for a folder without vae/: the official Wan2.2 VAE is expected, these are not its latents
    bare = shutil.copytree(f"{pipe}/transformer", tmp_path / "bare")
    msg = refused(get_train_preset("debug", init_world=str(bare)), data, tmp_path / "run2")
    assert "not the official Wan2.2 VAE" in msg and str(bare) in msg


def test_old_manifest_loads_for_debug_training(debug_ds, tmp_path):
    def strip(m):
        for k in IDENTITY_KEYS:
            m.pop(k, None)
        m["text_encoder"] = {"spec": m["text_encoder"]["spec"], "dim": m["text_encoder"]["dim"]}
    data = edited(debug_ds, tmp_path / "old", strip)
    ident = data_identity(open_dataset(data).manifest)
    assert ident["legacy"] and ident["vae"]["kind"] == "debug" and ident["latent"]["channels"] == 48
    assert ident["vae"]["config_sha256"] == data_identity(load_manifest(debug_ds))["vae"]["config_sha256"]
    job = prepare_run(RunRequest(get_train_preset("debug"), data, str(tmp_path / "run"), launcher="local"))
    assert job.init is None
