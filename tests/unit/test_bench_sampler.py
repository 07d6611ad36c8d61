"""``benchmarks/bench_sampler.py --leak``: the noise-leak diagnostic measures what it says, on heads whose leak is
known in closed form."""
import importlib.util
import pathlib
from types import SimpleNamespace

import pytest
import torch

ROOT = pathlib.Path(__file__).resolve().parents[2]


def _bench():
    spec = importlib.util.spec_from_file_location("bench_sampler", ROOT / "benchmarks" / "bench_sampler.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


class _Head:
    """A velocity head that reproduces only ``gain`` of the input noise: v_hat = gain * eps - a + bias, with eps
    recovered exactly from x_tau and the true chunk a. Its clean estimate x_tau - tau v_hat = a + tau (1 - gain)
    eps - tau bias: leak tau (1 - gain), fit |tau bias|."""

    def __init__(self, a: torch.Tensor, gain: float, bias: float):
        self.a, self.gain, self.bias = a, gain, bias

    def text_cache(self, text):
        return None

    def prefill(self, cur, tcache, state):
        return None

    def action_velocity(self, cache, x, tau):
        t = tau[:, None, None]
        eps = (x - (1 - t) * self.a) / t
        return self.gain * eps - self.a + self.bias


@pytest.mark.parametrize("gain,bias", [(1.0, 0.0), (0.7, 0.0), (0.7, 0.1)])
def test_noise_leak_is_tau_times_the_uncopied_noise_and_fit_the_rest(gain, bias):
    bench = _bench()
    a = torch.randn(512, 4, 13, generator=torch.Generator().manual_seed(0))
    mask = torch.ones(512, 4)
    mask[::3, 2:] = 0  # padded tokens are left out
    batch = SimpleNamespace(actions=a, action_mask=mask, latents=torch.zeros(512, 1, 1), text=None, state=None)
    out = bench.noise_leak(_Head(a, gain, bias), batch, [1.0, 0.5, 0.2])
    for tau in (1.0, 0.5, 0.2):
        r = out[f"tau={tau:g}"]
        assert r["leak"] == pytest.approx(tau * (1 - gain), abs=0.01)
        assert r["fit"] == pytest.approx(tau * bias, abs=0.01)  # the constant offset, not the leaked noise
        assert r["err"] >= r["fit"] - 1e-6
