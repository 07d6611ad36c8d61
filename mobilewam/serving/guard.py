"""Safety guard around the policy: states the policy was never trained near are refused, and action chunks that
are non-finite or outside the range the checkpoint recorded are never sent as results.

Bounds come from the checkpoint's normalisation statistics (``mobilewam.normalize``): per dimension, the
training data's 1st and 99th percentiles q01, q99 (actions are normalised so that q01 -> -1, q99 -> +1). A value
is accepted within ``[q01 - margin * span, q99 + margin * span]``, span = q99 - q01:

* actions, ``action_margin`` (default 1.0): normalised [-3, 3], i.e. one whole training range beyond each
  percentile. A trained policy's chunk outside that is numerical failure, not behaviour; NaN / inf never pass.
* state, ``state_margin`` (default 2.0): a robot may drift further from the demonstrations than a policy may
  act, so the state gets twice that room; non-finite states are refused by the protocol already. Dimensions
  with (near) zero spread are not range-checked: the normaliser maps them to 0 whatever their value.

numpy only (the client reuses ``ActionBounds`` to check results against the bounds the server announces).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

DEFAULT_ACTION_MARGIN = 1.0
DEFAULT_STATE_MARGIN = 2.0
SPAN_EPS = 1e-6  # the normaliser's EPS: spans at or below it are constant dimensions


class GuardViolation(ValueError):
    """A state or action chunk outside its bounds; the message names the first offending value."""


@dataclass(frozen=True)
class ActionBounds:
    """Per-dimension inclusive [low, high] (float32 arrays of one length)."""

    low: np.ndarray
    high: np.ndarray

    def __post_init__(self):
        low, high = np.asarray(self.low, np.float64), np.asarray(self.high, np.float64)
        if low.ndim != 1 or low.shape != high.shape or not np.all(low <= high):
            raise ValueError(f"ActionBounds need 1-D low <= high of one length, got {low.shape} / {high.shape}")
        object.__setattr__(self, "low", low)
        object.__setattr__(self, "high", high)

    @classmethod
    def from_quantiles(cls, q01: Any, q99: Any, margin: float, check_constant: bool = True) -> "ActionBounds":
        """``[q01 - margin * span, q99 + margin * span]``; constant dimensions get a hair of room (or, with
        ``check_constant=False``, none of a check at all: +-inf)."""
        if not margin >= 0:
            raise ValueError(f"margin must be >= 0 (inf disables the range check), got {margin}")
        q01, q99 = np.asarray(q01, np.float64), np.asarray(q99, np.float64)
        span = q99 - q01
        room = np.where(span > SPAN_EPS, margin * span if np.isfinite(margin) else np.inf, 1e-5 * (1 + abs(q01)))
        low, high = q01 - room, q99 + room
        if not check_constant:
            low, high = np.where(span > SPAN_EPS, low, -np.inf), np.where(span > SPAN_EPS, high, np.inf)
        return cls(low, high)

    def to_wire(self) -> dict:
        return {"low": [float(v) for v in self.low], "high": [float(v) for v in self.high]}

    @classmethod
    def from_wire(cls, d: Any) -> "ActionBounds":
        if not isinstance(d, dict) or not isinstance(d.get("low"), list) or not isinstance(d.get("high"), list):
            raise ValueError("action bounds must be a map {low: [float], high: [float]}")
        return cls(np.asarray(d["low"], np.float64), np.asarray(d["high"], np.float64))

    def check(self, x: np.ndarray, what: str) -> None:
        """Raise GuardViolation unless ``x`` (..., d) is finite and inside the bounds."""
        x = np.asarray(x)
        if x.shape[-1:] != self.low.shape:
            raise GuardViolation(f"{what} has shape {list(x.shape)}, bounds are for {self.low.shape[0]} dims")
        bad = ~np.isfinite(x)
        if bad.any():
            idx = tuple(int(i) for i in np.argwhere(bad)[0])
            raise GuardViolation(f"{what} has {int(bad.sum())} non-finite values (first {list(idx)} = "
                                 f"{float(x[idx])})")
        out = (x < self.low) | (x > self.high)
        if out.any():
            idx = tuple(int(i) for i in np.argwhere(out)[0])
            d = idx[-1]
            raise GuardViolation(f"{what} has {int(out.sum())} values outside the checkpoint's bounds (first "
                                 f"{list(idx)} = {float(x[idx]):.4g}, allowed [{self.low[d]:.4g}, {self.high[d]:.4g}])")


@dataclass(frozen=True)
class PolicyGuard:
    """What the server checks around one policy: action chunk shape and bounds, state bounds."""

    actions: ActionBounds | None  # None: only finiteness (a policy without recorded statistics)
    state: ActionBounds | None
    horizon: int | None = None
    action_dim: int | None = None

    @classmethod
    def for_policy(cls, policy: Any, action_margin: float = DEFAULT_ACTION_MARGIN,
                   state_margin: float = DEFAULT_STATE_MARGIN) -> "PolicyGuard":
        """Bounds from ``policy.norm`` (a ``Normalizer``: the checkpoint's statistics) when it has one."""
        meta = getattr(policy, "metadata", {}) or {}
        norm = getattr(policy, "norm", None)
        acts = state = None
        if norm is not None:
            acts = ActionBounds.from_quantiles(norm.actions.q01, norm.actions.q99, action_margin)
            state = ActionBounds.from_quantiles(norm.state.q01, norm.state.q99, state_margin, check_constant=False)
        return cls(acts, state, meta.get("horizon"), meta.get("action_dim"))

    def check_state(self, state: np.ndarray) -> None:
        if self.state is not None:
            self.state.check(state, "obs.state")

    def check_actions(self, actions: np.ndarray) -> None:
        a = np.asarray(actions)
        if a.ndim != 2 or (self.horizon and a.shape[0] != self.horizon) or \
                (self.action_dim and a.shape[1] != self.action_dim):
            raise GuardViolation(f"policy returned actions of shape {list(a.shape)}, expected "
                                 f"[{self.horizon}, {self.action_dim}]")
        if self.actions is not None:
            self.actions.check(a, "actions")
        elif not np.all(np.isfinite(a)):
            raise GuardViolation(f"actions have {int((~np.isfinite(a)).sum())} non-finite values")
