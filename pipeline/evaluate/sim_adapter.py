"""The evaluator's view of a simulator: one small adapter over ``pipeline.sim`` (procedural suite) or MS-HAB.

``EvalEnv`` is all the rollout loop touches:
  * ``reset(seed)``; ``step(action) -> failed`` (True when the env failed the episode, e.g. the cumulative
    force limit; success is never terminal: ``success_at_end`` needs the predicate at the last step);
  * ``observe(images=True) -> Observation`` (head / wrist RGB, state in ``state_layout``, instruction);
  * ``state_layout`` - which proprioceptive layout ``observe`` builds (``pipeline.sim.layouts.STATE_LAYOUTS``); set
    it to the policy's (``pipeline.evaluate.policies.state_layout_for``) before rolling that policy out;
  * ``info`` - the last step's scalars (``pipeline.sim.envs.step_info``): success, is_grasped, forces ...;
  * ``kinematics() -> (base_xy (2,), base_yaw, tcp_pos_wrt_base (3,))`` for the routing analysis' speeds;
  * ``third_person()`` - the env's human render camera (rollout videos);
  * ``raw`` - the gymnasium env (what the scripted expert acts on).
Import of the simulator is lazy, so protocol / report code runs without ManiSkill.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from mobilewam.types import Observation
from pipeline.evaluate.eval_protocol import SEED_ORDER

SUITES = ("procedural", "mshab")
GRIPPER_DIM = 7  # Fetch pd_joint_delta_pos: gripper command (+1 open, -1 closed)


def _sim():
    from pipeline.sim import envs as sim_envs

    return sim_envs


def subtasks(suite: str) -> tuple[str, ...]:
    if suite == "procedural":
        return tuple(_sim().SUBTASKS)
    if suite == "mshab":
        return MSHAB_SUBTASKS
    raise ValueError(f"unknown suite {suite!r}; choose from {SUITES}")


def check_suite(suite: str, names) -> None:
    """Refuse (before any actor starts) a suite that cannot run here or subtasks it does not have."""
    known = subtasks(suite)
    unknown = [n for n in names if n not in known]
    if unknown:
        raise ValueError(f"unknown subtasks {unknown} for suite {suite!r}; choose from {list(known)}")
    if suite == "mshab":
        raise ValueError(MSHAB_MISSING)


def scripted_expert(subtask: str):
    from pipeline.sim import experts

    return experts.scripted_expert(subtask)


# MS-HAB SetTable subtask combinations (env id, object / articulation) of the paper's Table 1.
MSHAB_SUBTASKS = SEED_ORDER  # MS-HAB's SetTable subtasks are the paper's Table 1 rows, in its order
MSHAB_MISSING = ("suite 'mshab' needs the MS-HAB package and the ReplicaCAD / YCB assets, which cannot be "
                 "downloaded here, and pipeline.sim exposes no MS-HAB env adapter yet (pipeline/evaluate/README.md)")


class EvalEnv:
    def __init__(self, suite: str, subtask: str, max_steps: int, obs_hw: tuple[int, int] = (128, 128),
                 state_layout: str | None = None, robot_visual: str = "full"):
        if suite not in SUITES:
            raise ValueError(f"unknown suite {suite!r}; choose from {SUITES}")
        self.suite, self.subtask, self.max_steps = suite, subtask, int(max_steps)
        if suite == "mshab":
            raise ValueError(MSHAB_MISSING)
        sim = _sim()
        if subtask not in sim.SPECS:
            raise ValueError(f"unknown subtask {subtask!r} for suite {suite!r}; choose from {list(sim.SUBTASKS)}")
        # the gym time limit sits above the protocol's (the rollout loop enforces the protocol's own limit)
        self.raw = sim.make_env(subtask, seed=None, obs_hw=obs_hw, max_steps=self.max_steps + 8,
                                robot_visual=robot_visual)
        self.instruction: str = sim.SPECS[subtask].instruction
        self.action_dim = int(self.raw.action_space.shape[-1])
        self.info: dict[str, Any] = {}
        self.state_layout = state_layout or sim.DEFAULT_STATE_LAYOUT
        sim.check_state_layout(self.state_layout)

    def reset(self, seed: int) -> None:
        _, info = self.raw.reset(seed=int(seed))
        self.info = _sim().step_info(info)

    def step(self, action: np.ndarray) -> bool:
        a = np.asarray(action, dtype=np.float32).reshape(-1)
        if a.shape != (self.action_dim,):
            raise ValueError(f"{self.subtask}: action has shape {a.shape}, the env takes ({self.action_dim},)")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{self.subtask}: action contains NaN or inf: {a}")
        _, _, _, _, info = self.raw.step(np.clip(a, -1.0, 1.0))
        self.info = _sim().step_info(info)
        return bool(self.info.get("fail", False))

    def observe(self, images: bool = True) -> Observation:
        head, wrist, state = _sim().observe(self.raw, render=images, layout=self.state_layout)
        if head is None:  # privileged policies do not look at pixels: skip rendering (~50 ms per step)
            head = wrist = np.zeros((1, 1, 3), np.uint8)
        return Observation(head, wrist, state, self.instruction)

    def kinematics(self) -> tuple[np.ndarray, float, np.ndarray]:
        """(base xy (2,), base yaw, tcp position in the base frame (3,)) of env 0."""
        u = self.raw.unwrapped
        q = u.agent.robot.qpos[0].cpu().numpy().astype(np.float64)  # base x, y, yaw are qpos[0:3]
        base_inv = u.agent.base_link.pose.inv()
        tcp = (base_inv * u.agent.tcp.pose).p[0].cpu().numpy().astype(np.float64)
        return q[:2].copy(), float(q[2]), tcp

    def third_person(self) -> np.ndarray:
        img = self.raw.render()
        img = img[0] if getattr(img, "ndim", 0) == 4 else img
        img = img.cpu().numpy() if hasattr(img, "cpu") else np.asarray(img)
        return np.ascontiguousarray(img[..., :3]).astype(np.uint8)

    def close(self) -> None:
        self.raw.close()
