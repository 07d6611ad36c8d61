"""Asymmetric joint-attention mask, proven by perturbation (paper Fig. 2c)."""
import pytest
import torch

from mobilewam.config import apply_ablation, get_preset
from mobilewam.model.mobilewam import build_model


def _inputs(cfg, B=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    h, w = cfg.latent_hw
    return dict(cur=torch.randn(B, 48, 1, h, w, generator=g), fut=torch.randn(B, 48, cfg.n_future, h, w, generator=g),
                tau_v=torch.rand(B, generator=g), x_a=torch.randn(B, cfg.action_tokens, 13, generator=g),
                tau_a=torch.rand(B, generator=g), text=torch.randn(B, cfg.text_len, cfg.world.text_dim, generator=g),
                state=torch.randn(B, cfg.action.state_dim, generator=g))


@pytest.fixture(params=["full", "two_experts_bidir"])
def model(request, jitter):
    cfg = apply_ablation(get_preset("debug"), request.param)
    return jitter(build_model(cfg, seed=0)).eval()


def _run(model, **kw):
    with torch.no_grad():
        return model.forward_joint(**kw, return_hidden=True)


def test_future_and_actions_do_not_change_current_frame(model):
    base = _inputs(model.cfg)
    ref = _run(model, **base)
    pert = dict(base, fut=base["fut"] + 3 * torch.randn_like(base["fut"]),
                x_a=base["x_a"] + 3 * torch.randn_like(base["x_a"]), tau_a=1 - base["tau_a"])
    out = _run(model, **pert)
    for a, b in zip(ref.hidden, out.hidden):  # every layer's current-frame hidden states
        assert torch.equal(a, b)
    # sanity: the perturbation does change what it is allowed to change
    assert (ref.video - out.video).abs().max() > 1e-3
    assert (ref.actions - out.actions).abs().max() > 1e-3


def test_actions_never_change_video(model):
    base = _inputs(model.cfg)
    ref = _run(model, **base)
    out = _run(model, **dict(base, x_a=torch.randn_like(base["x_a"]) * 5, tau_a=torch.rand(2)))
    assert torch.equal(ref.video, out.video)
    assert all(torch.equal(a, b) for a, b in zip(ref.hidden, out.hidden))


def test_future_video_never_changes_actions(model):
    base = _inputs(model.cfg)
    ref = _run(model, **base)
    out = _run(model, **dict(base, fut=torch.randn_like(base["fut"]) * 5, tau_v=torch.rand(2)))
    assert torch.equal(ref.actions, out.actions)
    # ...and the action tokens do read the current frame
    out2 = _run(model, **dict(base, cur=base["cur"] + 1.0))
    assert (ref.actions - out2.actions).abs().max() > 1e-4


def test_two_expert_masks_one_way(jitter):
    """m2l: manipulation tokens read locomotion tokens, never the reverse."""
    cfg = apply_ablation(get_preset("debug"), "two_experts_m2l")
    m = jitter(build_model(cfg, seed=0)).eval()
    base = _inputs(cfg)
    ref = _run(m, **base)
    loco, manip = list(cfg.action.loco_dims), list(cfg.action.manip_dims)
    x = base["x_a"].clone()
    x[..., manip] += 2.0  # only the manipulation expert's inputs change
    out = _run(m, **dict(base, x_a=x))
    assert torch.equal(ref.actions[..., loco], out.actions[..., loco])
    x = base["x_a"].clone()
    x[..., loco] += 2.0
    out = _run(m, **dict(base, x_a=x))
    assert (ref.actions[..., manip] - out.actions[..., manip]).abs().max() > 1e-5
