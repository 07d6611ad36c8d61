"""Decoupled deployment inference (one backbone pass + K/V cache) equals the full masked joint forward."""
import numpy as np
import pytest
import torch

from mobilewam.deploy_checkpoint import load_deploy_model, write_random_checkpoint
from mobilewam.config import apply_ablation, get_preset
from mobilewam.model.mobilewam import MobileWAM, build_model


@pytest.mark.parametrize("ablation", ["full", "wam_only", "two_experts_bidir"])
def test_cached_equals_joint(ablation, jitter):
    cfg = apply_ablation(get_preset("debug"), ablation)
    m = jitter(build_model(cfg, seed=1)).eval()
    g = torch.Generator().manual_seed(0)
    B, (h, w) = 3, cfg.latent_hw
    cur = torch.randn(B, 48, 1, h, w, generator=g)
    fut = torch.randn(B, 48, cfg.n_future, h, w, generator=g)
    text = torch.randn(B, cfg.text_len, cfg.world.text_dim, generator=g)
    state = torch.randn(B, cfg.action.state_dim, generator=g)
    x_a = torch.randn(B, cfg.action_tokens, 13, generator=g)
    tau = torch.rand(B, generator=g)
    with torch.no_grad():
        joint = m.forward_joint(cur, fut, torch.rand(B, generator=g), x_a, tau, text, state).actions
        cache = m.prefill(cur, m.text_cache(text), state)
        cached = m.action_velocity(cache, x_a, tau)
        assert (joint - cached).abs().max().item() <= 1e-5
        assert joint.abs().mean() > 1e-2
        # the whole 20-step sampler, cached vs backbone recomputed every step
        a = m.sample_actions(cur, m.text_cache(text), state, x_a)
        b = m.sample_actions_uncached(cur, text, state, x_a)
    assert (a - b).abs().max().item() <= 1e-5
    assert (a - x_a).abs().mean() > 0.05  # the sampler moved the noise


def _inputs(cfg, seed: int, text_batch: int):
    """(cur, text, state, noisy actions) of a batch of 2 (text of `text_batch` instructions), in this order."""
    g = torch.Generator().manual_seed(seed)
    h, w = cfg.latent_hw
    cur = torch.randn(2, 48, 1, h, w, generator=g)  # (B, C, 1, h, w)
    text = torch.randn(text_batch, cfg.text_len, cfg.world.text_dim, generator=g)
    state = torch.randn(2, cfg.action.state_dim, generator=g)
    x_a = torch.randn(2, cfg.action_tokens, 13, generator=g)
    return cur, text, state, x_a


def test_text_cache_of_one_instruction_serves_a_batch(jitter):
    cfg = get_preset("debug")
    m = jitter(build_model(cfg, seed=2)).eval()
    cur, text, state, x_a = _inputs(cfg, seed=3, text_batch=1)
    tau = torch.full((2,), 0.5)
    with torch.no_grad():
        a = m.action_velocity(m.prefill(cur, m.text_cache(text), state), x_a, tau)
        b = m.forward_joint(cur, None, None, x_a, tau, text.expand(2, -1, -1), state).actions
    assert (a - b).abs().max().item() <= 1e-5


def test_deployed_module_has_no_cof_or_video_head(tmp_path):
    path = write_random_checkpoint(tmp_path / "ckpt", "debug", seed=0)
    model, meta = load_deploy_model(path)
    names = [n for n, _ in model.named_parameters()]
    assert not any(n.startswith("cof.") for n in names)
    assert not any(n.startswith(("world.proj_out", "world.scale_shift_table")) for n in names)
    assert model.cof is None and model.deploy
    full = build_model(get_preset("debug"), seed=0)
    assert any(n.startswith("cof.") for n, _ in full.named_parameters())
    # the deployed weights are the trained model's, parameter for parameter
    sd = full.deploy_state_dict()
    assert set(sd) == set(model.state_dict())
    assert all(torch.equal(sd[k], v) for k, v in model.state_dict().items())
    with pytest.raises(RuntimeError, match="video head"):
        model.imagine_then_act(None, None, None, torch.zeros(1), None)


def test_deploy_checkpoint_with_wrong_keys_is_refused(tmp_path):
    from safetensors.torch import load_file, save_file

    path = write_random_checkpoint(tmp_path / "ckpt", "debug", seed=0)
    state = load_file(str(path / "model.safetensors"))
    state.pop(next(iter(state)))
    save_file(state, str(path / "model.safetensors"))
    with pytest.raises(ValueError, match="missing"):
        load_deploy_model(path)


def test_cached_sampling_with_single_threaded_steps_equals_uncached(jitter):
    """``step_threads`` (the CPU fast path of the denoising steps) changes where the steps run, not what they
    compute; the thread count is restored afterwards."""
    cfg = get_preset("debug")
    m = jitter(build_model(cfg, seed=4)).eval()
    cur, text, state, x_a = _inputs(cfg, seed=5, text_batch=2)
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        with torch.no_grad():
            a = m.sample_actions(cur, m.text_cache(text), state, x_a, step_threads=1)
            assert torch.get_num_threads() == 2
            b = m.sample_actions_uncached(cur, text, state, x_a)
    finally:
        torch.set_num_threads(before)
    assert (a - b).abs().max().item() <= 1e-5
    assert (a - x_a).abs().mean() > 0.05
