"""Normalisation of actions and proprio with dataset statistics (stored in the manifest and the checkpoint).

Actions: quantile scaling, q01 -> -1 and q99 -> +1 (robust to outliers, keeps the flow-matching target near
the unit Gaussian's range). State: z-score. A dimension with (near) zero spread maps to 0 and back to its mean
(actions: its q01), so constant dimensions never divide by zero.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

EPS = 1e-6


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

    @classmethod
    def from_dict(cls, d: dict) -> "Normalizer":
        return cls(Stats.from_dict(d["actions"]), Stats.from_dict(d["state"]))

    def to_dict(self) -> dict:
        return {"actions": self.actions.to_dict(), "state": self.state.to_dict()}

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
        return np.where(s.std > EPS, (x - s.mean) / np.where(s.std > EPS, s.std, 1.0), 0.0).astype(np.float32)
