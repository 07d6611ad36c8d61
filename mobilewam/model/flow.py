"""Flow matching: x_tau = (1 - tau) x + tau eps, target v = eps - x; Euler sampling from tau = 1 to 0."""
from __future__ import annotations

from typing import Callable

import torch


def shift_tau(u: torch.Tensor, shift: float) -> torch.Tensor:
    """Skew uniform u in [0, 1] towards the noisy end: shift * u / (1 + (shift - 1) * u) (SD3 / Wan shift)."""
    return shift * u / (1 + (shift - 1) * u)


def interpolate(x: torch.Tensor, eps: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
    tau = tau.reshape(tau.shape + (1,) * (x.ndim - tau.ndim)).to(x.dtype)
    return (1 - tau) * x + tau * eps


def schedule(steps: int, shift: float, device=None) -> torch.Tensor:
    """steps + 1 noise levels from 1 down to 0, shifted like the training distribution."""
    return shift_tau(torch.linspace(1.0, 0.0, steps + 1, device=device), shift)


def euler_sample(velocity: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], x: torch.Tensor,
                 steps: int, shift: float) -> torch.Tensor:
    """Integrate dx/dtau = v(x, tau) from tau = 1 (x = noise) to tau = 0. `velocity(x, tau)` with tau (B,)."""
    taus = schedule(steps, shift, x.device)
    for i in range(steps):
        t = taus[i].expand(x.shape[0])
        x = x + (taus[i + 1] - taus[i]).to(x.dtype) * velocity(x, t)
    return x


def per_sample_normal(shape: tuple[int, ...], seeds: list[int] | None, generator: torch.Generator | None,
                      device=None, uniform: bool = False) -> torch.Tensor:
    """(B, *shape[1:]) normal (or uniform) draws; with per-sample `seeds` each row is reproducible on its own,
    so a batch split across data-parallel ranks draws exactly the noise one process would."""
    draw = torch.rand if uniform else torch.randn
    if seeds is None:
        return draw(shape, generator=generator).to(device)
    rows = [draw(shape[1:], generator=torch.Generator().manual_seed(int(s))) for s in seeds]
    return torch.stack(rows).to(device)
