"""One closed-loop episode: observe -> policy chunk -> execute every action of it -> re-observe.

``run_episode(env, policy, spec)`` returns an ``EpisodeResult`` (a plain, JSON-ready record): seed, success
(``success_once``: the success predicate held at some step; ``success_at_end``: it holds at the last step),
the event labels of the episode (``pipeline.sim.labels``), its failure category (``report.failure_category``),
length in control steps, policy calls and wall time. With ``trace=True`` it also keeps per-step kinematics
(base speed, arm TCP speed in the base frame) and the policy's per-call extras (routing weights), and with
``video=True`` the head / wrist / third-person frames.

The episode ends at the protocol's step limit or when the env fails it (force limit); success is not terminal.
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from pipeline.evaluate.eval_protocol import EpisodeSpec


@dataclass
class EpisodeResult:
    key: str
    run: int
    subtask: str
    index: int
    seed: int
    success_once: bool
    success_at_end: bool
    length: int  # control steps executed
    events: dict[str, Any]  # event labels (pipeline.sim.labels) + the step indices they refer to
    failure: str | None  # failure category of a failed episode (None when success_at_end)
    policy_calls: int
    wall_s: float
    worker: str = ""
    policy: str = ""
    attempt: int = 0  # how many times this episode was started (1 = first try; >1 after a dead worker)

    def to_dict(self) -> dict:
        return asdict(self)

    def outcome(self) -> tuple:
        """What must be identical between a disturbed and an undisturbed run of a deterministic policy."""
        return (self.key, self.seed, self.success_once, self.success_at_end, self.length, self.failure,
                _freeze(self.events))


def _freeze(x):
    if isinstance(x, dict):
        return tuple(sorted((k, _freeze(v)) for k, v in x.items()))
    if isinstance(x, (list, tuple)):
        return tuple(_freeze(v) for v in x)
    return x


@dataclass
class EpisodeTrace:
    """Optional per-step data of one episode (analysis and videos)."""

    base_speed: list[float] = field(default_factory=list)  # m per control step, per step
    tcp_speed: list[float] = field(default_factory=list)  # m per control step (TCP in the base frame)
    call_steps: list[int] = field(default_factory=list)  # control step at which each policy call happened
    call_extras: list[dict] = field(default_factory=list)  # policy-provided per-call data (router weights)
    frames: dict[str, list[np.ndarray]] = field(default_factory=dict)  # head / wrist / third views


def run_episode(env, policy, spec: EpisodeSpec, *, trace: bool = False, video: bool = False,
                worker: str = "", attempt: int = 1) -> tuple[EpisodeResult, EpisodeTrace | None]:
    from pipeline.evaluate.sim_adapter import GRIPPER_DIM
    from pipeline.evaluate.taxonomy import episode_events, failure_category

    t0 = time.perf_counter()
    env.reset(spec.seed)
    policy.begin(env, spec)
    needs_images = getattr(policy, "needs_images", True) or video
    infos: list[dict] = []
    tr = EpisodeTrace() if (trace or video) else None
    kin = env.kinematics() if tr is not None else None
    step, calls, failed = 0, 0, False
    while step < spec.max_steps and not failed:
        obs = env.observe(images=needs_images)
        chunk = np.asarray(policy.chunk(env, obs, step), dtype=np.float32)  # (k, d_a)
        calls += 1
        if tr is not None:
            tr.call_steps.append(step)
            tr.call_extras.append(dict(getattr(policy, "extras", None) or {}))
        for j, a in enumerate(chunk):
            if video:
                _grab(env, obs if j == 0 else env.observe(images=True), tr)
            failed = env.step(a)
            infos.append({**env.info, "grip_closed": bool(a[GRIPPER_DIM] < 0)})
            step += 1
            if tr is not None:
                kin = _speeds(env, kin, tr)
            if failed or step >= spec.max_steps:
                break
    if not infos:
        raise RuntimeError(f"episode {spec.key}: no step was executed (max_steps={spec.max_steps})")
    success = [bool(i.get("success", False)) for i in infos]
    events = episode_events(infos, spec.subtask)
    res = EpisodeResult(key=spec.key, run=spec.run, subtask=spec.subtask, index=spec.index, seed=spec.seed,
                        success_once=any(success), success_at_end=success[-1], length=step, events=events,
                        failure=None, policy_calls=calls, wall_s=time.perf_counter() - t0, worker=worker,
                        policy=getattr(policy, "name", ""), attempt=attempt)
    res.failure = None if res.success_at_end else failure_category(events, spec.subtask)
    return res, tr


def _speeds(env, prev, tr: EpisodeTrace):
    xy, yaw, tcp = env.kinematics()
    pxy, _, ptcp = prev
    tr.base_speed.append(float(np.linalg.norm(xy - pxy)))
    tr.tcp_speed.append(float(np.linalg.norm(tcp - ptcp)))
    return xy, yaw, tcp


def _grab(env, obs, tr: EpisodeTrace) -> None:
    """One video frame per control step: head / wrist and the third-person camera."""
    for name, img in (("head", obs.head_rgb), ("wrist", obs.wrist_rgb), ("third", env.third_person())):
        tr.frames.setdefault(name, []).append(img)
