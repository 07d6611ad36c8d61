"""Normalisation of actions and proprio with dataset statistics (stored in the manifest and the checkpoint).

Actions: quantile scaling, q01 -> -1 and q99 -> +1 (robust to outliers, keeps the flow-matching target near
the unit Gaussian's range). State: z-score with the std floored at ``state_std_floor`` (default 0.01, in the
state's own units: metres, radians, 0/1 flags). A joint that barely moves in the demonstrations (a head or
torso joint jittering by 2 mm) would otherwise be blown up to unit variance, and a policy latches onto that
simulator jitter: a state-only clone of the quickstart's pick_bowl demonstrations went from 2/12 closed-loop
successes (plain z-score) to 10/12 (floor 0.01). A dimension with (near) zero spread maps to 0 and back to its
mean (actions: its q01), so constant dimensions never divide by zero.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

EPS = 1e-6
STATE_STD_FLOOR = 0.01


@dataclass
class Stats:
    mean: np.ndarray
    std: np.ndarray
    q01: np.ndarray
    q99: np.ndarray

    @classmethod
    def from_dict(cls, d: dict) -> "Stats":
        try:
            arrs = {k: np.asarray(d[k], dtype=np.float32) for k in ("mean", "std", "q01", "q99")}
        except KeyError as e:
            raise ValueError(f"normalisation stats lack {e.args[0]!r} (need mean, std, q01, q99)") from None
        shapes = {a.shape for a in arrs.values()}
        if len(shapes) != 1 or len(next(iter(shapes))) != 1:
            raise ValueError(f"normalisation stats must be 1-D arrays of one length, got shapes {shapes}")
        for k, a in arrs.items():  # a NaN / null would silently zero its dimension in every sample
            if not np.isfinite(a).all():
                raise ValueError(f"normalisation stats {k!r} hold non-finite values (NaN / inf / null) at dims "
                                 f"{np.flatnonzero(~np.isfinite(a)).tolist()}")
        if (arrs["std"] < 0).any():
            raise ValueError(f"normalisation stats 'std' negative at dims {np.flatnonzero(arrs['std'] < 0).tolist()}")
        if (arrs["q99"] < arrs["q01"]).any():
            raise ValueError(f"normalisation stats 'q99' below 'q01' at dims "
                             f"{np.flatnonzero(arrs['q99'] < arrs['q01']).tolist()}")
        return cls(**arrs)

    @classmethod
    def identity(cls, dim: int) -> "Stats":
        return cls(np.zeros(dim, np.float32), np.ones(dim, np.float32), -np.ones(dim, np.float32),
                   np.ones(dim, np.float32))

    def to_dict(self) -> dict:
        return {k: getattr(self, k).tolist() for k in ("mean", "std", "q01", "q99")}

    @property
    def dim(self) -> int:
        return len(self.mean)


@dataclass
class Normalizer:
    actions: Stats
    state: Stats
    state_std_floor: float = STATE_STD_FLOOR

    def __post_init__(self):
        if not self.state_std_floor >= 0:
            raise ValueError(f"state_std_floor must be >= 0, got {self.state_std_floor}")

    @classmethod
    def from_dict(cls, d: dict) -> "Normalizer":
        """Dataset manifests hold only the statistics (the floor is the default); checkpoints record it."""
        return cls(Stats.from_dict(d["actions"]), Stats.from_dict(d["state"]),
                   float(d.get("state_std_floor", STATE_STD_FLOOR)))

    def to_dict(self) -> dict:
        return {"actions": self.actions.to_dict(), "state": self.state.to_dict(),
                "state_std_floor": self.state_std_floor}

    def norm_actions(self, a):
        s = self.actions
        span = s.q99 - s.q01
        safe = np.where(span > EPS, span, 1.0)
        return np.where(span > EPS, 2.0 * (a - s.q01) / safe - 1.0, 0.0).astype(np.float32)

    def unnorm_actions(self, a):
        s = self.actions
        span = s.q99 - s.q01
        return np.where(span > EPS, (a + 1.0) * 0.5 * span + s.q01, s.q01).astype(np.float32)

    def norm_state(self, x):
        s = self.state
        scale = np.maximum(s.std, self.state_std_floor)
        return np.where(s.std > EPS, (x - s.mean) / np.where(s.std > EPS, scale, 1.0), 0.0).astype(np.float32)
