"""Flow-matching sampler and configuration presets."""
import math

import pytest
import torch

from mobilewam.config import ABLATIONS, ModelConfig, apply_ablation, get_preset, tap_layers_for
from mobilewam.model.flow import euler_sample, interpolate, schedule, shift_tau


def test_euler_reproduces_a_gaussian_through_its_exact_velocity_field():
    """Data x ~ N(mu, s^2): v(x, tau) = E[eps - x0 | x_tau = x] in closed form. The deployed sampler (20
    uniform Euler steps) from N(0, 1) must land on N(mu, s^2): mean within 0.02, std within 8% (Euler's
    known shrinkage at 20 steps), and the error must vanish with more steps (std within 1.5% at 400)."""
    mu, s = torch.tensor([2.0, -1.0, 0.5]), torch.tensor([0.5, 1.0, 0.8])

    def v(x, tau):
        t = tau[:, None]
        a, b = 1 - t, t
        var = a**2 * s**2 + b**2
        e_x0 = mu + a * s**2 / var * (x - a * mu)
        e_eps = b / var * (x - a * mu)
        return e_eps - e_x0

    noise = torch.randn(40000, 3, generator=torch.Generator().manual_seed(0))
    x = euler_sample(v, noise, steps=20, shift=get_preset("debug").sample_shift)
    assert torch.allclose(x.mean(0), mu, atol=0.02)
    assert torch.allclose(x.std(0), s, rtol=0.08)
    x = euler_sample(v, noise, steps=400, shift=1.0)
    assert torch.allclose(x.std(0), s, rtol=0.015)


def test_interpolant_and_schedule():
    x, eps = torch.ones(2, 3), torch.zeros(2, 3)
    assert torch.allclose(interpolate(x, eps, torch.tensor([0.0, 1.0])), torch.tensor([[1.0] * 3, [0.0] * 3]))
    taus = schedule(20, 5.0)
    assert taus[0] == 1 and taus[-1] == 0 and bool((taus[1:] < taus[:-1]).all())
    assert math.isclose(float(shift_tau(torch.tensor(0.5), 5.0)), 5 * 0.5 / (1 + 4 * 0.5), rel_tol=1e-6)


def test_tap_rule_is_the_papers_and_generalises():
    cfg = get_preset("wan2.2-ti2v-5b")
    assert tap_layers_for(cfg.cof, 30) == (4, 12, 20, 30)
    assert tap_layers_for(cfg.cof, 4) == (1, 2, 3, 4)
    assert tap_layers_for(cfg.cof, 8) == (1, 3, 5, 8)
    c = apply_ablation(cfg, "taps_first_last").cof
    assert tap_layers_for(c, 30) == (1, 30)
    assert tap_layers_for(apply_ablation(cfg, "taps_all").cof, 30) == tuple(range(1, 31))
    assert tap_layers_for(apply_ablation(cfg, "taps_middle4").cof, 30) == (14, 15, 16, 17)


def test_presets_and_ablations_validate():
    for name in ("debug", "small", "wan2.2-ti2v-5b"):
        cfg = get_preset(name)
        assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    full = get_preset("wan2.2-ti2v-5b")
    assert (full.world.dim, full.world.ffn_dim, full.world.num_layers) == (3072, 14336, 30)
    assert (full.action.dim, full.action.ffn_dim, full.action.horizon, full.action.action_dim) == (1024, 4096, 4, 13)
    for name in ABLATIONS:
        apply_ablation(get_preset("debug"), name)
    assert apply_ablation(get_preset("debug"), "k4").cof.weights == (0.4, 0.2, 0.1, 0.05)


@pytest.mark.parametrize("bad, match", [
    ({"cof.style": "lstm"}, "CoF style"),
    ({"n_future": 1}, "n_future"),
    ({"latent_hw": (5, 8)}, "divisible"),
    ({"action.experts_layout": "three"}, "experts_layout"),
    ({"cond_dropout": 1.5}, "cond_dropout"),
])
def test_bad_configs_are_refused(bad, match):
    with pytest.raises(ValueError, match=match):
        get_preset("debug", **bad)
    with pytest.raises(KeyError):
        get_preset("debug", **{"world.no_such_field": 1})


@pytest.mark.parametrize("item, match", [
    ("model.action.horizon=abc", "model.action.horizon: expected a whole number, got 'abc'"),
    ("model.video_loss=False", r"model.video_loss: expected true or false, got 'False' \(JSON: true / false\)"),
    ("model.action.moe=off", "model.action.moe: expected true or false"),
    ("compile=maybe", "compile: expected true or false"),
    ("optim.lr=abc", "optim.lr: expected a number"),
    ("model.latent_hw=5", "model.latent_hw: expected a list, got 5"),
    ("model.latent_hw=[4, \"x\"]", r"model.latent_hw\[1\]: expected a whole number"),
])
def test_set_values_of_the_wrong_kind_are_refused_naming_the_key(item, match):
    """``--set`` values parse as JSON; one of the wrong kind for its field is refused (a string 'False' for a
    bool used to be taken as true, a string for an int crashed in validation with a TypeError)."""
    from mobilewam.settings import override
    from training.config import TRAIN_PRESETS

    with pytest.raises(ValueError, match=match):
        override(TRAIN_PRESETS.get("debug"), [item])
    assert override(TRAIN_PRESETS.get("debug"), ["model.video_loss=false", "optim.lr=1"]).model.video_loss is False
