"""Motion primitives for the scripted Fetch experts: arm IK, joint servoing, base navigation.

Everything works on env 0 of a (CPU) ManiSkill env through privileged state. The action layout is Fetch's
``pd_joint_delta_pos`` (13-D, normalised): arm deltas [0:7] (1.0 = 0.1 rad), gripper [7] (+1 open, -1
closed), head pan / tilt / torso deltas [8:11], base forward velocity [11] (1.0 = 1 m/s) and yaw rate [12]
(1.0 = 3.14 rad/s). IK is sapien's Pinocchio CLIK on the robot's own articulation (base joints held fixed).
"""
from __future__ import annotations

import numpy as np
import sapien

ARM_QIDX = np.array([5, 7, 8, 9, 10, 11, 12])  # qpos indices of the 7 arm joints (action order)
BASE_QIDX = np.array([0, 1, 2])  # virtual base x, y, yaw
BODY_QIDX = np.array([4, 6, 3])  # head pan, head tilt, torso (action order [8:11])
ARM_DELTA = 0.1  # rad per unit arm action
# delta control re-targets from the current joint position every step, and the PD drive covers only ~39 % of a
# commanded delta within one 50 ms step (measured): commanding 2.5x the wanted motion makes servoing deadbeat,
# and the top joint speed is ~0.039 rad per step
ARM_GAIN = 2.5
BASE_VEL, BASE_YAW_RATE = 1.0, 3.14
DT = 0.05  # control period (20 Hz)
# rotation taking the gripper's approach axis (x) to world -z while keeping its closing axis (y): R_y(+90 deg)
DOWN = sapien.Pose(q=[float(np.cos(np.pi / 4)), 0.0, float(np.sin(np.pi / 4)), 0.0])


def wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def yaw_pose(x: float, y: float, yaw: float, z: float = 0.0) -> sapien.Pose:
    return sapien.Pose(p=[x, y, z], q=[float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2))])


def robot_qpos(env) -> np.ndarray:
    return env.unwrapped.agent.robot.qpos[0].cpu().numpy().astype(np.float64)


def tcp_pose(env) -> sapien.Pose:
    p = env.unwrapped.agent.tcp.pose
    return sapien.Pose(p=p.p[0].cpu().numpy(), q=p.q[0].cpu().numpy())


def base_xyyaw(env) -> np.ndarray:
    q = robot_qpos(env)
    return q[BASE_QIDX]


class ArmIK:
    """Damped least-squares IK for the Fetch arm (7 joints) at the gripper link (= MS-HAB's tcp)."""

    def __init__(self, env, seed: int = 0):
        robot = env.unwrapped.agent.robot
        art = robot._objs[0]
        self.model = art.create_pinocchio_model()
        names = [l.name for l in art.links]
        self.link = next(i for i, n in enumerate(names) if n.endswith("gripper_link"))
        lim = robot.get_qlimits()[0].cpu().numpy().astype(np.float64)
        self.lo, self.hi = lim[:, 0], lim[:, 1]
        self.mask = np.zeros(len(lim), dtype=bool)
        self.mask[ARM_QIDX] = True
        self.root_inv = sapien.Pose(p=robot.pose.p[0].cpu().numpy(), q=robot.pose.q[0].cpu().numpy()).inv()
        self.rng = np.random.RandomState(seed)

    def fk(self, q: np.ndarray) -> sapien.Pose:
        self.model.compute_forward_kinematics(np.asarray(q, dtype=np.float64))
        return self.root_inv.inv() * self.model.get_link_pose(self.link)

    def _solve_once(self, target_root: sapien.Pose, init: np.ndarray, iters: int):
        q, ok, _ = self.model.compute_inverse_kinematics(self.link, target_root, initial_qpos=init,
                                                         active_qmask=self.mask, max_iterations=iters)
        q = np.asarray(q, dtype=np.float64)
        q[ARM_QIDX] = init[ARM_QIDX] + wrap(q[ARM_QIDX] - init[ARM_QIDX])  # continuous joints: nearest turn
        finite = np.isfinite(self.lo)
        if np.any((q[finite] < self.lo[finite] - 1e-4) | (q[finite] > self.hi[finite] + 1e-4)):
            return None
        pose = self.fk(q)
        err_p = np.linalg.norm(pose.p - (self.root_inv.inv() * target_root).p)
        dq = np.abs((pose.inv() * (self.root_inv.inv() * target_root)).q[0])
        err_r = 2 * np.arccos(min(1.0, dq))
        return q if (err_p < 2e-3 and err_r < 2e-2) else None

    def _equivalents(self, q: np.ndarray, q_now: np.ndarray) -> list[np.ndarray]:
        """Same gripper pose, other joint branches: flipping a flex joint between two roll joints."""
        out = []
        for flips in ((), ((8, 9, 10),), ((10, 11, 12),), ((8, 9, 10), (10, 11, 12))):
            t = q.copy()
            for roll_a, flex, roll_b in flips:
                t[roll_a] += np.pi
                t[flex] = -t[flex]
                t[roll_b] += np.pi
            cont = ~np.isfinite(self.lo[ARM_QIDX])
            d = t[ARM_QIDX] - q_now[ARM_QIDX]
            t[ARM_QIDX] = q_now[ARM_QIDX] + np.where(cont, wrap(d), d)
            finite = np.isfinite(self.lo)
            if np.all((t[finite] >= self.lo[finite] - 1e-4) & (t[finite] <= self.hi[finite] + 1e-4)):
                out.append(t)
        return out

    @staticmethod
    def travel(q: np.ndarray, q_now: np.ndarray) -> float:
        """Motion cost: the slowest joint's travel (all joints move together) plus a little of the total."""
        d = np.abs(q[ARM_QIDX] - q_now[ARM_QIDX])
        return float(d.max() + 0.1 * d.sum())

    def solve(self, target: sapien.Pose, q_now: np.ndarray, restarts: int = 0, iters: int = 200):
        """Arm qpos (full 15-vector) reaching world pose ``target``; None if not found.

        Starts from ``q_now``; with ``restarts`` also from random arm configurations (and each solution's
        equivalent joint branches) and keeps the one with the least joint travel from ``q_now``.
        """
        target_root = self.root_inv * target
        q_now = np.asarray(q_now, dtype=np.float64)
        first = self._solve_once(target_root, q_now, iters)
        if restarts == 0:
            return first
        cands = [] if first is None else self._equivalents(first, q_now)
        lo = np.where(np.isfinite(self.lo), self.lo, -np.pi)[ARM_QIDX]
        hi = np.where(np.isfinite(self.hi), self.hi, np.pi)[ARM_QIDX]
        for _ in range(restarts):
            init = q_now.copy()
            init[ARM_QIDX] = self.rng.uniform(lo, hi)
            q = self._solve_once(target_root, init, iters)
            if q is not None:
                cands.extend(self._equivalents(q, q_now))
        target_world = self.root_inv.inv() * target_root
        cands = [q for q in cands if np.linalg.norm(self.fk(q).p - target_world.p) < 2e-3]
        if not cands:
            return None
        return min(cands, key=lambda q: self.travel(q, q_now))


def arm_action(q_now: np.ndarray, q_target: np.ndarray, speed: float = 1.0) -> np.ndarray:
    """(7,) normalised arm deltas servoing towards ``q_target`` (at most ``speed`` x full action per joint)."""
    d = ARM_GAIN * (np.asarray(q_target)[ARM_QIDX] - np.asarray(q_now)[ARM_QIDX]) / ARM_DELTA
    m = np.max(np.abs(d))
    if m > speed:
        d = d * (speed / m)  # keep the direction: all joints arrive together
    return np.clip(d, -1.0, 1.0)


def body_action(q_now: np.ndarray, q_target: np.ndarray) -> np.ndarray:
    """(3,) head pan / tilt / torso deltas servoing to ``q_target`` (holds them against sagging)."""
    return np.clip(ARM_GAIN * (np.asarray(q_target)[BODY_QIDX] - np.asarray(q_now)[BODY_QIDX]) / ARM_DELTA, -1.0, 1.0)


def drive_action(env, goal_xy, v_max: float = 1.0) -> tuple[np.ndarray, float]:
    """(2,) base [forward, yaw] action towards ``goal_xy`` and the remaining distance.

    Turns in place when the goal is off to the side, drives with heading correction, and reverses (rather
    than turning round) when a nearby goal is behind. Gains are low enough that the velocity-driven base
    (it lags the command by a few steps) does not overshoot.
    """
    x, y, yaw = base_xyyaw(env)
    dx, dy = goal_xy[0] - x, goal_xy[1] - y
    dist = float(np.hypot(dx, dy))
    err = float(wrap(np.arctan2(dy, dx) - yaw))
    if dist < 0.3 and abs(err) > np.pi / 2:
        along = dx * np.cos(yaw) + dy * np.sin(yaw)
        v = np.clip(2.5 * along, -0.3, 0.0)
        w = np.clip(4.0 * float(wrap(err - np.pi)), -1.0, 1.0)
        return np.array([v / BASE_VEL, w / BASE_YAW_RATE]), dist
    w = np.clip(6.0 * err, -BASE_YAW_RATE, BASE_YAW_RATE)
    if abs(err) > 0.5 and dist > 0.1:
        return np.array([0.0, w / BASE_YAW_RATE]), dist
    v = np.clip(3.0 * dist, 0.0, v_max) * max(0.0, np.cos(err)) ** 2
    return np.array([v / BASE_VEL, w / BASE_YAW_RATE]), dist


def turn_action(env, goal_yaw: float) -> tuple[np.ndarray, float]:
    """(2,) base action turning in place to ``goal_yaw`` and the remaining |yaw error|."""
    err = float(wrap(goal_yaw - base_xyyaw(env)[2]))
    w = np.clip(6.0 * err, -BASE_YAW_RATE, BASE_YAW_RATE)
    return np.array([0.0, w / BASE_YAW_RATE]), abs(err)


def straight_action(env, goal_xy) -> tuple[np.ndarray, float]:
    """(2,) base action moving along the current heading only; and the signed remaining distance."""
    x, y, yaw = base_xyyaw(env)
    along = (goal_xy[0] - x) * np.cos(yaw) + (goal_xy[1] - y) * np.sin(yaw)
    return np.array([np.clip(4.0 * along, -0.6, 0.6) / BASE_VEL, 0.0]), float(along)


def base_speed(env) -> tuple[float, float]:
    """(|linear velocity|, |yaw rate|) of the base."""
    v = env.unwrapped.agent.robot.qvel[0, :3].cpu().numpy()
    return float(np.hypot(v[0], v[1])), float(abs(v[2]))
