"""mobilewam.vae / mobilewam.text: debug configs (shapes, determinism, causality, normalisation) and the
real-folder loading code path (a saved tiny model loaded back from disk, no hub)."""
import numpy as np
import pytest
import torch

from mobilewam.text import byte_tokenizer, clean_prompt, load_text_encoder
from mobilewam.vae import load_vae


@pytest.fixture(scope="module")
def vae():
    return load_vae("debug")


@pytest.fixture(scope="module")
def clip():
    rng = np.random.default_rng(0)
    return rng.integers(0, 256, (2, 5, 32, 64, 3), dtype=np.uint8)


def test_vae_shapes_and_determinism(vae, clip):
    state = torch.random.get_rng_state()
    other = load_vae("debug")
    assert torch.equal(state, torch.random.get_rng_state()), "load_vae('debug') must not touch the global RNG"
    z = vae.encode(clip)
    assert z.shape == (2, 48, 2, 2, 4) and z.dtype == np.float32
    assert vae.z_dim == 48 and vae.spec == "debug"
    np.testing.assert_array_equal(z, other.encode(clip))
    assert vae.latent_shape(9, 64, 128) == (48, 3, 4, 8)


def test_vae_is_normalised_mode(vae, clip):
    x = torch.from_numpy(clip).permute(0, 4, 1, 2, 3).float() / 127.5 - 1.0
    with torch.no_grad():
        mode = vae.model.encode(x).latent_dist.mode()
    mean = torch.tensor(vae.model.config.latents_mean).view(1, 48, 1, 1, 1)
    std = torch.tensor(vae.model.config.latents_std).view(1, 48, 1, 1, 1)
    np.testing.assert_allclose(vae.encode(clip), ((mode - mean) / std).numpy(), rtol=1e-5, atol=1e-5)


def test_vae_current_frame_latent_is_causal(vae, clip):
    # latent 0 of a clip = the latent of the current frame alone (what deployment computes)
    whole = vae.encode(clip)
    alone = vae.encode(clip[:, :1])
    np.testing.assert_allclose(whole[:, :, :1], alone, atol=1e-5)
    changed = clip.copy()
    changed[:, 1:] = 255 - changed[:, 1:]
    np.testing.assert_allclose(vae.encode(changed)[:, :, 0], whole[:, :, 0], atol=1e-5)
    assert np.abs(vae.encode(changed)[:, :, 1] - whole[:, :, 1]).max() > 1e-3


def test_vae_decode_and_errors(vae, clip):
    out = vae.decode(vae.encode(clip))
    assert out.shape == clip.shape and out.dtype == np.uint8
    with pytest.raises(ValueError, match="1 \\+ 4k"):
        vae.encode(clip[:, :3])
    with pytest.raises(ValueError, match="multiple of 16"):
        vae.encode(clip[:, :, :24])
    with pytest.raises(ValueError, match="uint8"):
        vae.encode(clip.astype(np.float32))
    with pytest.raises(FileNotFoundError, match="no such folder"):
        load_vae("/nonexistent/wan")


def test_vae_loads_from_local_diffusers_folder(vae, clip, tmp_path):
    vae.model.save_pretrained(tmp_path / "vae")
    loaded = load_vae(str(tmp_path))
    assert loaded.spec == str(tmp_path)
    np.testing.assert_array_equal(loaded.encode(clip), vae.encode(clip))


@pytest.fixture(scope="module")
def text():
    return load_text_encoder("debug")


def test_text_shapes_cut_to_real_length(text):
    prompts = ["pick up the red cup", "open the fridge", "é"]
    embs = text.encode(prompts)
    # byte-level tokens + EOS
    assert [e.shape for e in embs] == [(len(p.encode()) + 1, 32) for p in prompts]
    assert all(e.dtype == np.float32 and np.isfinite(e).all() for e in embs)
    assert text.dim == 32 and text.spec == "debug"
    assert not np.allclose(embs[0][:5], embs[1][:5])
    assert text.encode(["x" * 900])[0].shape == (512, 32)
    assert clean_prompt("  open&amp;close \n now ") == "open&close now"


def test_text_deterministic_and_batch_independent(text):
    a = text.encode(["pick up the red cup", "go"])
    b = load_text_encoder("debug").encode(["pick up the red cup"])
    np.testing.assert_array_equal(a[0], b[0])
    assert load_text_encoder("debug:16").encode(["go"])[0].shape == (3, 16)
    with pytest.raises(ValueError, match="debug:D_MODEL"):
        load_text_encoder("debug:wide")


def test_text_loads_from_local_wan_folder(text, tmp_path):
    from transformers import PreTrainedTokenizerFast

    text.model.save_pretrained(tmp_path / "text_encoder")
    tok = PreTrainedTokenizerFast(tokenizer_object=byte_tokenizer(), pad_token="<pad>", eos_token="</s>",
                                  unk_token="<unk>")
    tok.save_pretrained(tmp_path / "tokenizer")
    loaded = load_text_encoder(str(tmp_path))
    prompts = ["pick up the red cup", "open the fridge door"]
    for a, b in zip(loaded.encode(prompts), text.encode(prompts)):
        np.testing.assert_allclose(a, b, atol=1e-6)
    with pytest.raises(FileNotFoundError, match="text_encoder"):
        load_text_encoder(str(tmp_path / "tokenizer"))
