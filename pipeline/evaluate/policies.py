"""Policies the evaluator can roll out, behind one small episode-level interface.

``EpisodePolicy`` (what the rollout loop calls):
  * ``begin(env, spec)``  - a new episode starts (the env is already reset).
  * ``chunk(env, obs, step) -> (k, d_a) float32`` - the actions to execute before re-observing; a learned
    policy returns its whole H = 4 chunk, the scripted expert one action (it is closed-loop on privileged
    state, so it re-plans every step).

Implementations:
  * ``RandomPolicy``       - uniform in the normalised action box [-1, 1]^d_a, seeded per episode (reference).
  * ``ExpertPolicy``       - the simulator's scripted expert for the subtask (privileged; reference).
  * ``ObservationPolicy``  - any ``mobilewam.policy.BasePolicy`` (the checkpoint policy, a remote policy actor):
    head/wrist RGB + proprio + instruction -> chunk, with noise seeded by ``protocol.policy_seed``.
``make_policy(spec, subtask, ...)`` turns a policy spec (``"random"``, ``"expert"`` or a checkpoint folder)
into one of these. Every policy is deterministic given the episode seed.
"""
from __future__ import annotations

import os
from typing import Any

import numpy as np

from mobilewam.policy import BasePolicy, PolicyOutput
from mobilewam.types import Observation
from pipeline.evaluate.eval_protocol import EpisodeSpec, policy_seed
from pipeline.sim.layouts import layout_for

REFERENCE_SPECS = ("random", "expert")


class EpisodePolicy:
    name: str = "policy"
    needs_images: bool = True  # False: the loop skips camera rendering (privileged / blind policies)
    extras: dict | None = None  # per-call data the last ``chunk`` produced (e.g. routing weights)

    def begin(self, env, spec: EpisodeSpec) -> None:
        pass

    def chunk(self, env, obs: Observation, step: int) -> np.ndarray:
        raise NotImplementedError


class RandomPolicy(EpisodePolicy):
    """Uniform random actions in [-1, 1]^d_a (the Fetch controllers' normalised range), H per chunk."""

    name = "random"
    needs_images = False

    def __init__(self, action_dim: int, horizon: int = 4):
        if action_dim < 1 or horizon < 1:
            raise ValueError(f"RandomPolicy needs action_dim >= 1 and horizon >= 1, got {action_dim}, {horizon}")
        self.action_dim, self.horizon = action_dim, horizon
        self._rng = np.random.default_rng(0)

    def begin(self, env, spec: EpisodeSpec) -> None:
        self._rng = np.random.default_rng([spec.seed, 0x5EED])

    def chunk(self, env, obs: Observation, step: int) -> np.ndarray:
        return self._rng.uniform(-1.0, 1.0, (self.horizon, self.action_dim)).astype(np.float32)


class ExpertPolicy(EpisodePolicy):
    """Wraps ``pipeline.sim.scripted_expert(subtask)``: ``reset(env)`` per episode, ``act(env)`` per step."""

    name = "expert"
    needs_images = False

    def __init__(self, subtask: str):
        from pipeline.evaluate.sim_adapter import scripted_expert

        self.subtask = subtask
        self.expert = scripted_expert(subtask)

    def begin(self, env, spec: EpisodeSpec) -> None:
        self.expert.reset(env.raw)

    def chunk(self, env, obs: Observation, step: int) -> np.ndarray:
        a = np.asarray(self.expert.act(env.raw), dtype=np.float32).reshape(1, -1)  # (1, d_a)
        return a


class ObservationPolicy(EpisodePolicy):
    """Adapter: a ``BasePolicy`` (observation -> ``PolicyOutput``) as an episode policy."""

    def __init__(self, policy: BasePolicy, name: str = "checkpoint"):
        self.policy, self.name = policy, name
        self._seed = 0
        self.last: PolicyOutput | None = None

    def begin(self, env, spec: EpisodeSpec) -> None:
        self._seed = spec.seed

    def chunk(self, env, obs: Observation, step: int) -> np.ndarray:
        self.last = self.policy.infer(obs, seed=policy_seed(self._seed, step))
        acts = np.asarray(self.last.actions, dtype=np.float32)
        if acts.ndim != 2 or acts.shape[0] < 1:
            raise ValueError(f"policy {self.name} returned actions of shape {acts.shape}, expected (H, d_a)")
        return acts


def load_checkpoint_policy(path: str, device: str = "cpu") -> BasePolicy:
    from mobilewam.policy import MobileWAMPolicy

    if not os.path.isdir(path):
        raise FileNotFoundError(f"checkpoint {path!r}: no such folder (give a deployment checkpoint folder, "
                                f"or 'random' / 'expert')")
    return MobileWAMPolicy.from_checkpoint(path, device=device)


def make_policy(spec: str, subtask: str, action_dim: int, horizon: int = 4, loaded: BasePolicy | None = None,
                name: str | None = None) -> EpisodePolicy:
    """Policy spec -> episode policy. ``loaded`` reuses an already-loaded checkpoint policy (or a remote one)."""
    if spec == "random":
        return RandomPolicy(action_dim, horizon)
    if spec == "expert":
        return ExpertPolicy(subtask)
    if loaded is None:
        loaded = load_checkpoint_policy(spec)
    return ObservationPolicy(loaded, name=name or os.path.basename(os.path.normpath(spec)))


def policy_metadata(spec: str) -> dict[str, Any]:
    """What a report records about a policy spec (kind, path, checkpoint config extras)."""
    if spec in REFERENCE_SPECS:
        return {"kind": spec}
    from mobilewam.deploy_checkpoint import load_deploy_meta

    meta = load_deploy_meta(spec)
    return {"kind": "checkpoint", "path": os.path.abspath(spec), "preset": meta["model"].get("name"),
            "extra": meta.get("extra", {})}


def state_layout_for(spec: str) -> str | None:
    """The state layout a policy spec expects: a checkpoint's recorded dataset profile, or (older checkpoints) the
    one procedural layout of its state size; None for the reference policies (they read the env directly)."""
    if spec in REFERENCE_SPECS:
        return None
    from mobilewam.deploy_checkpoint import load_deploy_meta

    meta = load_deploy_meta(spec)
    try:
        return layout_for(int(meta["model"]["action"]["state_dim"]), (meta.get("profile") or {}).get("state_layout"))
    except ValueError as e:
        raise ValueError(f"{spec}: {e}") from None
