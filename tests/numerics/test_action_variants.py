"""The action head's options: clean-chunk ("sample") prediction and the FiLM state path.

Both must keep deployment exact (cached inference == the joint forward), and each must do what it claims:
a sample head is trained on the clean chunk and sampled through v = (x_tau - a_hat) / tau; the FiLM path
lets the action expert read the state even with the proprio context token silenced.
"""
import numpy as np
import pytest
import torch

from mobilewam.config import get_preset
from mobilewam.model.flow import interpolate
from mobilewam.model.mobilewam import build_model
from mobilewam.normalize import STATE_STD_FLOOR, Normalizer, Stats
from mobilewam.types import Batch


def _inputs(cfg, B=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    h, w = cfg.latent_hw
    return dict(cur=torch.randn(B, 48, 1, h, w, generator=g),
                text=torch.randn(B, cfg.text_len, cfg.world.text_dim, generator=g),
                state=torch.randn(B, cfg.action.state_dim, generator=g),
                x_a=torch.randn(B, cfg.action_tokens, cfg.action.action_dim, generator=g),
                tau=torch.rand(B, generator=g) * 0.9 + 0.05)


@pytest.mark.parametrize("overrides", [{"action_pred": "sample"}, {"action.state_film": True},
                                       {"action_pred": "sample", "action.state_film": True,
                                        "action.experts_layout": "two"}])
def test_cached_inference_equals_the_joint_forward(overrides, jitter):
    cfg = get_preset("debug").replace(**overrides)
    m = jitter(build_model(cfg, seed=1)).eval()
    x = _inputs(cfg)
    with torch.no_grad():
        head = m.forward_joint(x["cur"], None, None, x["x_a"], x["tau"], x["text"], x["state"]).actions
        joint = m.head_velocity(x["x_a"], head, x["tau"])
        cached = m.action_velocity(m.prefill(x["cur"], m.text_cache(x["text"]), x["state"]), x["x_a"], x["tau"])
        a = m.sample_actions(x["cur"], m.text_cache(x["text"]), x["state"], x["x_a"])
        b = m.sample_actions_uncached(x["cur"], x["text"], x["state"], x["x_a"])
    assert (joint - cached).abs().max().item() <= 1e-5
    assert joint.abs().mean() > 1e-2
    assert (a - b).abs().max().item() <= 1e-5
    if cfg.action_pred == "sample":  # the sampler's last step lands on the head's clean-chunk prediction
        assert not torch.allclose(joint, head)


def test_sample_head_velocity_is_the_flow_velocity():
    m = build_model(get_preset("debug").replace(action_pred="sample"), seed=0)
    g = torch.Generator().manual_seed(4)
    a, eps = torch.randn(5, 4, 13, generator=g), torch.randn(5, 4, 13, generator=g)
    tau = torch.tensor([0.05, 0.2, 0.5, 0.8, 1.0])
    v = m.head_velocity(interpolate(a, eps, tau), a, tau)  # a perfect clean-chunk head
    assert torch.allclose(v, eps - a, atol=1e-5)
    assert torch.equal(build_model(get_preset("debug"), seed=0).head_velocity(a, eps, tau), eps)  # velocity head


@pytest.mark.parametrize("pred", ["velocity", "sample"])
def test_action_loss_target_follows_the_head(pred):
    """A fresh model's action head outputs exactly 0 (zero-initialised proj_out), so its action loss is the
    mean square of the target: the clean chunk for "sample", eps - a for "velocity"."""
    cfg = get_preset("debug").replace(action_pred=pred, video_loss=False, **{"cof.enabled": False})
    m = build_model(cfg, seed=0)
    g = torch.Generator().manual_seed(2)
    B, (h, w) = 4, cfg.latent_hw
    actions = torch.randn(B, cfg.action_tokens, 13, generator=g) * 3.0
    batch = Batch(torch.randn(B, 48, 1 + cfg.n_future, h, w, generator=g), actions,
                  torch.ones(B, cfg.action_tokens), torch.randn(B, cfg.action.state_dim, generator=g),
                  torch.randn(B, cfg.text_len, cfg.world.text_dim, generator=g))
    with torch.no_grad():
        _, metrics = m.loss(batch, generator=torch.Generator().manual_seed(0))
    sample_target = float((actions ** 2).mean())  # ~9
    if pred == "sample":
        assert metrics["loss_action"].item() == pytest.approx(sample_target, rel=1e-5)
    else:  # E (eps - a)^2 = 1 + 9: not the clean-chunk target
        assert metrics["loss_action"].item() > sample_target + 0.5


@pytest.mark.parametrize("film", [False, True])
def test_state_film_reads_the_state_without_the_context_token(film, jitter):
    cfg = get_preset("debug").replace(**{"action.state_film": film})
    m = jitter(build_model(cfg, seed=3)).eval()
    with torch.no_grad():
        m.state_proj.weight.zero_()  # the proprio context token no longer depends on the state
        m.state_proj.bias.zero_()
        x = _inputs(cfg, B=2)
        tc = m.text_cache(x["text"])
        v1 = m.action_velocity(m.prefill(x["cur"], tc, x["state"]), x["x_a"], x["tau"])
        v2 = m.action_velocity(m.prefill(x["cur"], tc, x["state"] + 1.0), x["x_a"], x["tau"])
    if film:
        assert (v1 - v2).abs().mean() > 1e-3
    else:
        assert torch.equal(v1, v2)


def test_state_std_floor_bounds_jittering_dims():
    st = Stats(mean=np.array([0.0, 1.0], np.float32), std=np.array([0.5, 0.002], np.float32),
               q01=np.zeros(2, np.float32), q99=np.ones(2, np.float32))
    n = Normalizer(Stats.identity(3), st)
    assert n.state_std_floor == STATE_STD_FLOOR == 0.01
    z = n.norm_state(np.array([0.5, 1.004], np.float32))
    np.testing.assert_allclose(z, [1.0, 0.4], rtol=1e-4)  # 4 mm of jitter -> 0.4, not 2 standard deviations
    plain = Normalizer(Stats.identity(3), st, state_std_floor=0.0)
    np.testing.assert_allclose(plain.norm_state(np.array([0.5, 1.004], np.float32)), [1.0, 2.0], rtol=1e-4)
    # the floor travels with the checkpoint; a manifest's bare statistics get the default
    back = Normalizer.from_dict(plain.to_dict())
    assert back.state_std_floor == 0.0
    bare = plain.to_dict()
    del bare["state_std_floor"]
    assert Normalizer.from_dict(bare).state_std_floor == STATE_STD_FLOOR
    with pytest.raises(ValueError, match="state_std_floor"):
        Normalizer(Stats.identity(3), st, state_std_floor=-1.0)
