"""One expert episode in a procedural env -> arrays, per-step infos, labels and a ``mobilewam.types.Episode``.

``run_episode(env, expert, subtask, seed, render=True)`` resets the env with ``seed`` (same seed, same
episode), then each step t: observe (head, wrist, state in the chosen layout) BEFORE applying action t, ask the expert,
step. It stops at termination (success, or the force-limit failure) or after ``max_steps``. The result
(``Rollout``) holds

* ``actions`` (T, 13) float32 (the expert's commands), ``executed`` (T, 13) what the env received when
  ``action_noise`` perturbed them (else None), ``state`` (T + 1, 18), ``head`` / ``wrist`` (T + 1, H, W, 3) uint8 (or None
  without rendering) - index T is the observation after the last action (ManiSkill's obs layout);
* ``infos`` - per-step scalars of steps 1..T (the reset excluded, as MS-HAB labels them);
* ``env_states`` - the env's state dict at steps 0..T (ManiSkill trajectory ``env_states``);
* ``label`` / ``events`` / ``events_verbose`` (``pipeline.sim.labels``), ``kept`` (keep rules),
  ``success_once``, ``success_at_end``, ``first_success_step`` and the expert's ``failure`` (or None).

``action_noise`` = sigma > 0 (DART, Laskey et al. 2017): every executed command is the expert's plus Gaussian noise
(sigma in the normalised [-1, 1] box, all dims but the gripper, seeded by the episode seed) while the expert's own
command is recorded as the label; the expert is closed-loop, so the demonstration shows it recovering from the
perturbations it meets, which is what a cloned policy needs when its own errors move it off the expert's states.

``settle_steps`` = k > 0: after the step that first succeeds the episode goes on for k more steps of the expert
holding still (its plan is done: arm servoed, base zero), so the data also shows what to do once the subtask is
done; the evaluator counts success at the END of its step limit, which a policy that never saw "hold still"
loses by drifting. The success check and the labels cover those steps too.

``Rollout.episode(episode_id)`` gives the training ``Episode`` (T steps: frames and state before each action).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mobilewam.types import Episode
from pipeline.sim import envs as E
from pipeline.sim import layouts as L
from pipeline.sim.labels import KeepRules, LabelConfig, label_episode

INFO_KEYS = ("success", "fail", "is_grasped", "ee_rest", "robot_rest", "is_static", "cumulative_force_within_limit",
             "robot_force", "robot_cumulative_force", "robot_target_pairwise_force", "subtask_type", "obj_at_goal",
             "articulation_open", "articulation_closed", "handle_active_joint_qpos", "handle_active_joint_qmin",
             "handle_active_joint_qmax")


GRIPPER_DIM = 7  # never perturbed: a noisy gripper command drops what it holds


def episode_id_for(subtask: str, seed: int) -> str:
    return f"{subtask}-s{int(seed):07d}"


@dataclass
class Rollout:
    subtask: str
    seed: int
    actions: np.ndarray  # (T, 13) float32
    state: np.ndarray  # (T + 1, 18) float32
    head: np.ndarray | None  # (T + 1, H, W, 3) uint8
    wrist: np.ndarray | None
    infos: dict[str, np.ndarray]  # key -> (T,)
    env_states: dict[str, Any]  # nested dict of (T + 1, ...) arrays
    label: str = ""
    events: list[str] = field(default_factory=list)
    events_verbose: list = field(default_factory=list)
    kept: bool = False
    failure: str | None = None
    seconds: float = 0.0
    executed: np.ndarray | None = None  # (T, 13) executed commands when action noise perturbed them

    @property
    def steps(self) -> int:
        return len(self.actions)

    @property
    def success(self) -> np.ndarray:
        return np.asarray(self.infos["success"], dtype=bool)

    @property
    def success_once(self) -> bool:
        return bool(self.success.any())

    @property
    def success_at_end(self) -> bool:
        return bool(self.success[-1]) if self.steps else False

    @property
    def first_success_step(self) -> int | None:
        idx = np.flatnonzero(self.success)
        return int(idx[0]) if len(idx) else None

    def summary(self) -> dict:
        return {"episode": episode_id_for(self.subtask, self.seed), "subtask": self.subtask, "seed": self.seed,
                "steps": self.steps, "label": self.label, "events": self.events, "kept": self.kept,
                "success_once": self.success_once, "success_at_end": self.success_at_end,
                "first_success_step": self.first_success_step, "failure": self.failure,
                "cumulative_force": float(self.infos["robot_cumulative_force"][-1]) if self.steps else 0.0,
                "seconds": round(self.seconds, 3)}

    def episode(self, episode_id: str | None = None) -> Episode:
        if self.head is None or self.wrist is None:
            raise ValueError(f"{self.subtask} seed {self.seed}: rendered without cameras; no Episode frames")
        T = self.steps
        return Episode(
            episode_id=episode_id or episode_id_for(self.subtask, self.seed),
            head_rgb=self.head[:T], wrist_rgb=self.wrist[:T], actions=self.actions, state=self.state[:T],
            instruction=E.SPECS[self.subtask].instruction, source="sim", robot="fetch",
            events={"label": self.label, "events": self.events, "kept": self.kept,
                    "success_once": self.success_once, "success_at_end": self.success_at_end},
            meta={"subtask": self.subtask, "seed": self.seed, "suite": "procedural"})


def _stack_states(states: list[dict]) -> dict:
    """List of (nested) state dicts of arrays -> one nested dict of stacked (N, ...) arrays."""
    return {k: _stack_states([s[k] for s in states]) if isinstance(v, dict) else np.stack([s[k] for s in states])
            for k, v in states[0].items()}


def _state_dict(env) -> dict:
    def conv(d):
        return {k: conv(v) if isinstance(v, dict) else v[0].cpu().numpy().astype(np.float32)
                for k, v in d.items()}
    return conv(env.unwrapped.get_state_dict())


def run_episode(env, expert, subtask: str, seed: int, *, render: bool = True, max_steps: int | None = None,
                keep_rules: KeepRules | None = None, label_cfg: LabelConfig | None = None,
                stop_on_success: bool = True, fresh_scene: bool = True, action_noise: float = 0.0,
                settle_steps: int = 0, state_layout: str = L.DEFAULT_STATE_LAYOUT) -> Rollout:
    """Roll out ``expert`` in ``env`` from ``env.reset(seed=seed)``; see the module docstring.

    ``fresh_scene`` rebuilds the physics scene at the reset (~0.5 s; the procedural envs already do at every
    reset): PhysX carries contact caches from one episode into the next, so without it a seed's episode could
    depend on what the env ran before.
    """
    t0 = time.perf_counter()
    spec = E.SPECS[subtask]
    if env.unwrapped.SUBTASK != subtask:
        raise ValueError(f"env is {env.unwrapped.SUBTASK!r}, asked to roll out {subtask!r}")
    max_steps = int(max_steps or env.spec.max_episode_steps or E.DEFAULT_MAX_STEPS)
    env.reset(seed=int(seed), options={"reconfigure": True} if fresh_scene else None)
    expert.reset(env)
    heads, wrists, states, actions, executed, env_states = [], [], [], [], [], [_state_dict(env)]
    rng = np.random.default_rng([int(seed), 0xDA27])  # DART noise: a stream of its own per episode
    infos: dict[str, list] = {}

    def observe() -> None:
        h, w, s = E.observe(env, render=render, layout=state_layout)
        states.append(s)
        if render:
            heads.append(h)
            wrists.append(w)

    observe()
    settle = -1  # > -1: recording the expert holding still after success, this many steps left
    for t in range(max_steps + settle_steps):
        if settle < 0 and t >= max_steps:
            break
        a = np.asarray(expert.act(env), dtype=np.float32)
        x = a
        if action_noise > 0 and settle < 0:  # no noise while holding still after success
            x = a + (action_noise * rng.standard_normal(a.shape)).astype(np.float32)
            x[GRIPPER_DIM] = a[GRIPPER_DIM]
            x = np.clip(x, -1.0, 1.0)
        _, _, terminated, truncated, info = env.step(x)
        actions.append(a)
        executed.append(x)
        step = E.step_info(info)
        for k in INFO_KEYS:
            if k in step:
                infos.setdefault(k, []).append(step[k])
        env_states.append(_state_dict(env))
        observe()
        if settle >= 0:  # after success the env keeps reporting terminated / truncated: hold for the rest
            settle -= 1
            if settle <= 0 or step.get("fail"):
                break
            continue
        if stop_on_success and bool(terminated) and settle_steps > 0 and step.get("success"):
            settle = settle_steps
            continue
        if (stop_on_success and bool(terminated)) or (not stop_on_success and step.get("fail")) or bool(truncated):
            break
    arr_infos = {k: np.asarray(v, dtype=bool if all(isinstance(x, bool) for x in v) else np.float32)
                 for k, v in infos.items()}
    r = Rollout(subtask, int(seed), np.stack(actions).astype(np.float32), np.stack(states).astype(np.float32),
                np.stack(heads) if render else None, np.stack(wrists) if render else None, arr_infos,
                _stack_states(env_states), failure=expert.failure,
                executed=np.stack(executed).astype(np.float32) if action_noise > 0 else None)
    r.label, r.events, r.events_verbose = label_episode(spec.kind, arr_infos, cfg=label_cfg)
    r.kept = (keep_rules or KeepRules()).keeps(spec.kind, r.label, spec.target)
    r.seconds = time.perf_counter() - t0
    return r
