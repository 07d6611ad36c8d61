"""The procedural suite's proprioceptive state layouts: the contract shared by generation, evaluation and
checkpoints (a dataset's profile and a deployment checkpoint record the layout by name).

Pure Python (no ManiSkill import): evaluation, generation and checkpoint readers learn a layout without
building a simulator; ``pipeline.sim.envs`` fills the vectors.
"""
from __future__ import annotations

# Proprioceptive state layouts. "mshab18" is the paper appendix's d_s = 18 (goal position, grasp indicator,
# object pose, end-effector pose, all in the base frame). "proprio30" adds the 12 body joint positions
# (qpos[3:15]: torso, head, arm, fingers; the base joints are left out, the base-frame poses already locate
# the robot); "proprio42" adds their velocities as well (the paper's method section lists both).
# The default is proprio30 (MS-HAB's own policies read the joint positions too). Measured with
# benchmarks/bench_clone_ceiling.py (a state-only MLP cloned from 50 pick_bowl demos, 12 closed-loop episodes):
# mshab18 10 / 12, proprio30 8 / 12 (a tie at this sample size; held out, the joint positions cut the label
# error of the head / torso commands, which are joint deltas), proprio42 1 / 12: the joint velocities reveal
# the previous command and the clone learns to copy it (the "copycat" causal confusion of imitation learning).
_MSHAB18 = {"goal_pos_wrt_base": (0, 3), "is_grasped": (3, 4), "obj_pose_wrt_base": (4, 11),
            "tcp_pose_wrt_base": (11, 18)}
# "proprio30_target" (procedural suite only; `--state-layout` of gen-sim / quickstart): proprio30 with the goal of
# the open / close subtasks at the handle's *target* position (where it is when the fixture is fully open / shut)
# instead of its current one. MS-HAB's goal for those subtasks is the handle's current position, the same point as
# obj_pose_wrt_base, so nothing in its state says how far the fixture still has to move; pick / place goals are
# unchanged (README "Learning benchmark").
STATE_LAYOUTS: dict[str, dict[str, tuple[int, int]]] = {
    "mshab18": _MSHAB18,
    "proprio30": {**_MSHAB18, "body_qpos": (18, 30)},
    "proprio42": {**_MSHAB18, "body_qpos": (18, 30), "body_qvel": (30, 42)},
    "proprio30_target": {"target_pos_wrt_base": (0, 3), "is_grasped": (3, 4), "obj_pose_wrt_base": (4, 11),
                         "tcp_pose_wrt_base": (11, 18), "body_qpos": (18, 30)},
}
# the layouts a checkpoint that records none may have been trained on (their sizes are distinct)
_UNRECORDED = ("mshab18", "proprio30", "proprio42")
PROCEDURAL_ONLY = ("proprio30_target",)
DEFAULT_STATE_LAYOUT = "proprio30"
STATE_LAYOUT = STATE_LAYOUTS[DEFAULT_STATE_LAYOUT]


def state_dim(layout: str = DEFAULT_STATE_LAYOUT) -> int:
    return max(hi for _, hi in check_state_layout(layout).values())


def check_state_layout(layout: str) -> dict[str, tuple[int, int]]:
    if layout not in STATE_LAYOUTS:
        raise ValueError(f"unknown state layout {layout!r}; choose from {list(STATE_LAYOUTS)}")
    return STATE_LAYOUTS[layout]


def describe_state_layout(layout: str) -> str:
    return ", ".join(f"{k} {hi - lo}" for k, (lo, hi) in check_state_layout(layout).items()) + " (base frame)"


def layout_for(state_dim_: int, layout: str | None = None) -> str:
    """The layout a policy expects: its recorded name, or (older checkpoints) the one layout of that size."""
    if layout:
        check_state_layout(layout)
        if state_dim(layout) != state_dim_:
            raise ValueError(f"state layout {layout!r} has {state_dim(layout)} dims, the policy expects {state_dim_}")
        return layout
    match = [n for n in _UNRECORDED if state_dim(n) == state_dim_]
    if len(match) != 1:
        raise ValueError(f"no procedural state layout has {state_dim_} dims (layouts: "
                         f"{ {n: state_dim(n) for n in _UNRECORDED} })")
    return match[0]


STATE_DIM = state_dim(DEFAULT_STATE_LAYOUT)
