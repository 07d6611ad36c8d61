"""Scripted privileged-state experts for the 7 procedural SetTable subtasks.

``scripted_expert(subtask)`` returns an object with ``reset(env)`` and ``act(env) -> (13,) float32`` (the
normalised ``pd_joint_delta_pos`` action for the current state). Each expert reads the true object and
fixture state from the env (privileged), drives the base to a work pose in front of the fixture (turn,
drive, turn, short straight approach) while already shaping the arm for the coming grasp, then moves the
arm through IK waypoints (``pipeline.sim.motion``), all grasps top-down:

* pick (apple on the fridge shelf, bowl on the counter): descend, grasp, lift, arm to rest.
* place (on the table): carry the object upright, lower it onto the goal, release, lift, arm to rest.
* open / close drawer: pinch the bar handle, then the base drives back / forward (whole-body pull / push).
* open fridge: pinch the bar, pull the door ajar along its arc (base backing off), reach round the free edge,
  then drive the base so the held arm pushes the door open from the inside; arm to rest.

Plans are generators: ``act`` advances the plan by one control step. A plan that cannot continue (IK
failure, a step budget exceeded) records ``failure`` and holds still, so the episode fails honestly.
"""
from __future__ import annotations

from typing import Callable, Iterator

import numpy as np
import sapien

from pipeline.sim import motion as M
from pipeline.sim.envs import REST_QPOS, SPECS

Plan = Iterator[np.ndarray]


class ExpertFailure(RuntimeError):
    pass


class ScriptedExpert:
    """Base class: action assembly and the motion primitives the plans are written in."""

    subtask = ""

    def __init__(self, restarts: int = 30):
        self.restarts = restarts
        self.failure: str | None = None
        self.phase = "start"
        self._plan: Plan | None = None

    # -------------------------------------------------------------- interface
    def reset(self, env) -> None:
        self.env = env
        self.u = env.unwrapped
        self.lay = self.u.layout
        self.ik = M.ArmIK(env)
        self.grip = 1.0
        self.q_hold = self.q().copy()
        self.failure = None
        self.phase = "start"
        self._plan = self.plan()

    def act(self, env) -> np.ndarray:
        if self._plan is None:
            raise RuntimeError("call reset(env) before act(env)")
        try:
            return next(self._plan).astype(np.float32)
        except StopIteration:
            self._plan = iter(())  # plan finished: hold
        except ExpertFailure as e:
            self.failure = f"{self.phase}: {e}"
            self._plan = iter(())
        return self.action()

    def plan(self) -> Plan:
        raise NotImplementedError

    # -------------------------------------------------------------- helpers
    def action(self, arm=None, base=None) -> np.ndarray:
        """Assemble the 13-D action. Joints not commanded are servoed to their hold targets: with delta
        control a zero delta lets a loaded joint sag a little every step."""
        a = np.zeros(13, dtype=np.float32)
        q = self.q()
        a[0:7] = M.arm_action(q, self.q_hold) if arm is None else arm
        a[7] = self.grip
        a[8:11] = M.body_action(q, REST_QPOS)
        if base is not None:
            a[11:13] = base
        return a

    def q(self) -> np.ndarray:
        return M.robot_qpos(self.env)

    def base(self) -> np.ndarray:
        return M.base_xyyaw(self.env)

    def heading(self) -> np.ndarray:
        yaw = self.base()[2]
        return np.array([np.cos(yaw), np.sin(yaw), 0.0])

    def down_pose(self, p, closing_yaw: float | None = None, tilt: float = 0.0) -> sapien.Pose:
        """Gripper pointing down at ``p``, fingers closing along world heading ``closing_yaw`` (default: the
        base's lateral axis, as at the rest pose). ``tilt`` (rad) leans the approach towards +closing axis,
        which moves the wrist away from a face the fingers reach towards."""
        yaw = self.base()[2] if closing_yaw is None else closing_yaw - np.pi / 2
        pose = M.yaw_pose(p[0], p[1], yaw, p[2]) * M.DOWN
        if tilt:
            pose = pose * sapien.Pose(q=[float(np.cos(tilt / 2)), 0.0, 0.0, float(np.sin(tilt / 2))])
        return pose

    @staticmethod
    def lean(pose: sapien.Pose, wrist_towards, angle: float) -> sapien.Pose:
        """Rotate ``pose`` about its closing axis by ``angle`` so the wrist moves towards ``wrist_towards``."""
        z_g = pose.to_transformation_matrix()[:3, 2]
        b = angle if float(np.dot(z_g, wrist_towards)) > 0 else -angle
        return pose * sapien.Pose(q=[float(np.cos(b / 2)), 0.0, float(np.sin(b / 2)), 0.0])

    def solve(self, pose: sapien.Pose, base_xyyaw=None, restarts: int | None = None) -> np.ndarray | None:
        """IK from the current joints, optionally as if the base stood at ``base_xyyaw``."""
        q0 = self.q()
        if base_xyyaw is not None:
            q0[M.BASE_QIDX] = base_xyyaw
        return self.ik.solve(pose, q0, restarts=self.restarts if restarts is None else restarts)

    def best_down(self, p, closing_yaw: float, base_xyyaw=None, tilt: float = 0.0) -> tuple[np.ndarray, float, float]:
        """Joint target, closing yaw and signed tilt of the cheaper of the two symmetric top-down grasps
        at ``p`` (a tilt always leans towards the ``closing_yaw`` heading)."""
        best = None
        q0 = self.q()
        for yaw, t in ((closing_yaw, tilt), (closing_yaw + np.pi, -tilt)):
            q = self.solve(self.down_pose(p, yaw, t), base_xyyaw)
            if q is not None and (best is None or self.ik.travel(q, q0) < best[0]):
                best = (self.ik.travel(q, q0), q, float(M.wrap(yaw)), t)
        if best is None:
            raise ExpertFailure(f"no top-down IK solution at {np.round(p, 3).tolist()}")
        return best[1], best[2], best[3]

    # -------------------------------------------------------------- primitives (generators)
    def navigate(self, xy, yaw: float, approach: float = 0.0, arm_q=None, shape_early: bool = True,
                 pos_tol: float = 0.04, budget: int = 110) -> Plan:
        """Drive to ``xy`` and turn to ``yaw``; with ``approach`` the last metres are a straight drive.

        Once the base heads for its goal (``shape_early``; else from the final turn on) the arm moves to
        ``arm_q``, shaping the grasp on the way. The
        base only needs to land near the work pose: arm targets are re-solved from the actual base pose.
        """
        self.phase = "navigate"
        goal = np.asarray(xy, dtype=np.float64)
        stage = goal - approach * np.array([np.cos(yaw), np.sin(yaw)])
        steps, shaping = 0, False

        def act(b):
            return self.action(arm=M.arm_action(self.q(), arm_q) if shaping else None, base=b)

        while True:
            b, dist = M.drive_action(self.env, stage)
            if dist < pos_tol:
                break
            shaping = shaping or (arm_q is not None and shape_early and b[0] > 0.2)
            steps += 1
            if steps > budget:
                raise ExpertFailure("base did not reach the staging pose")
            yield act(b)
        shaping = arm_q is not None
        while True:
            b, err = M.turn_action(self.env, yaw)
            if err < 0.015 and M.base_speed(self.env)[1] < 0.1:
                break
            steps += 1
            if steps > budget:
                raise ExpertFailure("base did not turn to the work heading")
            yield act(b)
        while approach > 0:
            b, along = M.straight_action(self.env, goal)
            if abs(along) < 0.01:
                break
            steps += 1
            if steps > budget:
                raise ExpertFailure("base did not finish the final approach")
            yield act(b)
        if arm_q is not None:
            self.q_hold = np.asarray(arm_q, dtype=np.float64).copy()

    def arm_to_q(self, q_target, speed: float = 1.0, tol: float = 0.01, budget: int = 70) -> Plan:
        self.q_hold = np.asarray(q_target, dtype=np.float64).copy()
        for _ in range(budget):
            q = self.q()
            if np.max(np.abs(q[M.ARM_QIDX] - q_target[M.ARM_QIDX])) < tol:
                return
            yield self.action(arm=M.arm_action(q, q_target, speed))
        raise ExpertFailure("arm did not reach its joint target")

    def arm_to_rest(self) -> Plan:
        self.phase = "rest"
        yield from self.arm_to_q(REST_QPOS.astype(np.float64), tol=0.02, budget=80)

    def cartesian(self, target: sapien.Pose, steps: int = 1, settle_tol: float | None = 0.004,
                  speed: float = 0.02) -> Plan:
        """Straight-line TCP motion to ``target`` (at least ``steps`` steps, at most ``speed`` m per step,
        which the speed-limited arm can follow), then converge on it within ``settle_tol``."""
        start = M.tcp_pose(self.env)
        steps = max(int(steps), int(np.ceil(np.linalg.norm(target.p - start.p) / speed)))
        q_ref = self.q()
        qa, qb = start.q, target.q
        if np.dot(qa, qb) < 0:
            qb = -qb
        for k in range(1, steps + 1):
            t = k / steps
            p = (1 - t) * start.p + t * target.p
            quat = (1 - t) * qa + t * qb
            quat /= np.linalg.norm(quat)
            q_ref[M.BASE_QIDX] = self.base()  # the base may still be settling
            q_t = self.ik.solve(sapien.Pose(p=p, q=quat), q_ref)
            if q_t is None:
                q_t = self.ik.solve(sapien.Pose(p=p, q=quat), q_ref, restarts=self.restarts)
            if q_t is None:
                raise ExpertFailure(f"cartesian path left the workspace at {p.round(3).tolist()}")
            q_ref = self.q_hold = q_t
            yield self.action(arm=M.arm_action(self.q(), q_t))
        for _ in range(10 if settle_tol is not None else 0):
            if np.linalg.norm(M.tcp_pose(self.env).p - target.p) < settle_tol:
                return
            yield self.action()

    def track(self, pose: sapien.Pose, what: str) -> np.ndarray:
        """One servo step towards ``pose`` (closed-loop tracking of a moving target)."""
        q_t = self.ik.solve(pose, self.q())
        if q_t is None:
            q_t = self.ik.solve(pose, self.q(), restarts=self.restarts)
        if q_t is None:
            raise ExpertFailure(f"IK failed: {what}")
        self.q_hold = q_t
        return self.action(arm=M.arm_action(self.q(), q_t))

    def gripper(self, value: float, steps: int = 5) -> Plan:
        self.grip = float(value)
        for _ in range(steps):
            yield self.action()

    def hold(self, steps: int) -> Plan:
        for _ in range(steps):
            yield self.action()

    def lift(self, dz: float, steps: int = 3) -> Plan:
        tcp = M.tcp_pose(self.env)
        yield from self.cartesian(sapien.Pose(p=tcp.p + [0, 0, dz], q=tcp.q), steps=steps, settle_tol=None)


# ---------------------------------------------------------------------- pick / place
class PickExpert(ScriptedExpert):
    reach = 0.62  # base-to-object distance at the work pose

    def plan(self) -> Plan:
        obj = self.u.obj.pose.p[0].cpu().numpy()
        if self.subtask == "pick_apple":
            # stay clear of the open door on the fridge's +y side, reach sideways if needed
            y = min(obj[1], self.lay.fridge_center_y - 0.06)
            work, grasp_dz, approach = np.array([obj[0] - self.reach, y]), 0.005, 0.25
        else:
            work, grasp_dz, approach = np.array([obj[0] - self.reach, obj[1]]), 0.01, 0.2
        q_pre, yaw, _ = self.best_down(obj + [0, 0, 0.1], np.pi / 2, base_xyyaw=[work[0], work[1], 0.0])
        # in the fridge the shaped arm could meet the open door on the way: shape it from the final turn on
        yield from self.navigate(work, 0.0, approach=approach, arm_q=q_pre,
                                 shape_early=self.subtask != "pick_apple")
        self.phase = "pregrasp"
        obj = self.u.obj.pose.p[0].cpu().numpy()
        q_t = self.solve(self.down_pose(obj + [0, 0, 0.1], yaw), restarts=0)
        if q_t is None:
            raise ExpertFailure("no IK solution above the object from the work pose")
        yield from self.arm_to_q(q_t, tol=0.02)
        self.phase = "descend"
        yield from self.cartesian(self.down_pose(obj + [0, 0, grasp_dz], yaw), steps=5)
        self.phase = "grasp"
        yield from self.gripper(-1.0, steps=5)
        self.phase = "lift"
        yield from self.lift(0.05)
        yield from self.arm_to_rest()
        yield from self.hold(30)


class PlaceExpert(ScriptedExpert):
    reach = 0.62

    def plan(self) -> Plan:
        self.grip = -1.0  # the episode starts with the object held
        goal = self.u.goal_pos[0].cpu().numpy()
        # keep the grasp as spawned: the tcp orientation and tcp-object offset, both in the base frame
        tcp0, obj0 = M.tcp_pose(self.env), self.u.obj.pose.p[0].cpu().numpy()
        x, y, yaw = self.base()
        base0 = M.yaw_pose(x, y, yaw)
        tcp_in_base = base0.inv() * tcp0
        offset_base = base0.inv().to_transformation_matrix()[:3, :3] @ (tcp0.p - obj0)
        work, work_yaw = np.array([goal[0] + self.reach, goal[1]]), np.pi

        def grasp_pose(obj_pos, base_xyyaw):
            b = M.yaw_pose(*base_xyyaw)
            rot = b.to_transformation_matrix()[:3, :3]
            return sapien.Pose(p=obj_pos + rot @ offset_base, q=(b * tcp_in_base).q)

        nominal = [work[0], work[1], work_yaw]
        q_pre = self.solve(grasp_pose(goal + [0, 0, 0.1], nominal), base_xyyaw=nominal)
        if q_pre is None:
            raise ExpertFailure("no IK solution above the place goal")
        yield from self.navigate(work, work_yaw, approach=0.2, arm_q=q_pre)
        self.phase = "preplace"
        yield from self.cartesian(grasp_pose(goal + [0, 0, 0.1], self.base()), steps=2, settle_tol=0.01)
        self.phase = "lower"
        yield from self.cartesian(grasp_pose(goal + [0, 0, 0.004], self.base()), steps=6)
        self.phase = "release"
        yield from self.gripper(1.0, steps=4)
        self.phase = "retreat"
        yield from self.lift(0.08)
        yield from self.arm_to_rest()
        yield from self.hold(30)


# ---------------------------------------------------------------------- drawer
class DrawerExpert(ScriptedExpert):
    """Top-down pinch of the bar handle (fingers close along the drawer axis), then a whole-body pull /
    push: the arm holds its grasp and the base drives along the drawer axis."""

    stand = 0.62  # base distance behind the handle (top-down reach) at the grasp

    def plan(self) -> Plan:
        lay = self.lay
        opening = self.subtask == "open_drawer"
        grasp_at = self.u.handle_pos()[0].cpu().numpy() + [-0.004, 0, 0]
        work = np.array([grasp_at[0] - self.stand, grasp_at[1]])
        q_pre, yaw, _ = self.best_down(grasp_at + [0, 0, 0.1], 0.0, base_xyyaw=[work[0], work[1], 0.0])
        yield from self.navigate(work, 0.0, approach=0.2, arm_q=q_pre)
        self.phase = "pregrasp"
        yield from self.cartesian(self.down_pose(grasp_at + [0, 0, 0.1], yaw), steps=2, settle_tol=0.01)
        self.phase = "descend"
        yield from self.cartesian(self.down_pose(grasp_at, yaw), steps=5)
        self.phase = "grasp"
        yield from self.gripper(-1.0, steps=5)
        self.phase = "pull" if opening else "push"
        yaw0 = self.base()[2]
        for _ in range(60):
            q_d = float(self.u.art.qpos[0, 0])
            if (opening and q_d > lay.drawer_range * 0.95) or (not opening and q_d < 0.002):
                break
            err = (lay.drawer_range * 0.97 - q_d) if opening else (-0.02 - q_d)
            v = float(np.clip(-4.0 * err, -0.4, 0.4))
            w = float(np.clip(6.0 * M.wrap(yaw0 - self.base()[2]), -1.0, 1.0))
            yield self.action(base=np.array([v / M.BASE_VEL, w / M.BASE_YAW_RATE]))
        else:
            raise ExpertFailure("drawer did not reach its goal")
        self.phase = "release"
        yield from self.gripper(1.0, steps=4)
        yield from self.lift(0.07)
        yield from self.arm_to_rest()
        yield from self.hold(30)


# ---------------------------------------------------------------------- fridge door
class FridgeExpert(ScriptedExpert):
    """Pull the door ajar by its bar, reach round the free edge, then push it open from the inside: the arm
    holds and the base moves the gripper round the hinge (whole-body)."""

    pull_to = 0.4  # rad, enough of a gap for the gripper behind the free edge
    sweep_to = 0.84  # fraction of the door range to push the door to (success needs > 0.75)

    tilt = 0.45  # rad: lean the gripper into the door so the wrist clears the door face above the bar

    def plan(self) -> Plan:
        lay = self.lay
        work = np.array([lay.fridge_front_x - 0.82, lay.fridge_center_y - 0.3])
        h = lay.fridge_handle_at(0.0) + [-0.01, 0, 0]
        q_pre, yaw0, tilt = self.best_down(h + [0, 0, 0.1], 0.0, base_xyyaw=[work[0], work[1], 0.0], tilt=self.tilt)
        yield from self.navigate(work, 0.0, approach=0.2, arm_q=q_pre)
        self.phase = "pregrasp"
        yield from self.cartesian(self.down_pose(h + [0, 0, 0.1], yaw0, tilt), steps=2, settle_tol=0.01)
        self.phase = "descend"
        yield from self.cartesian(self.down_pose(h, yaw0, tilt), steps=5, settle_tol=0.008)
        self.phase = "grasp"
        yield from self.gripper(-1.0, steps=5)
        self.phase = "pull"  # whole body: the base backs off while the arm follows the handle's arc
        yaw_b = self.base()[2]
        for _ in range(40):
            ang = self.door_angle()
            if ang >= self.pull_to:
                break
            a_t = min(self.pull_to + 0.03, ang + 0.1)
            p = lay.fridge_handle_at(a_t) - self._door_in(a_t) * 0.01
            w = float(np.clip(6.0 * M.wrap(yaw_b - self.base()[2]), -1.0, 1.0))
            a = self.track(self.down_pose(p, yaw0 - a_t, tilt), f"door pull at {a_t:.2f} rad")
            a[11:13] = [-0.35 / M.BASE_VEL, w / M.BASE_YAW_RATE]
            yield a
        else:
            raise ExpertFailure("door pull did not reach its angle")
        self.phase = "release"
        yield from self.gripper(1.0, steps=4)
        ang = self.door_angle()
        yaw_g = yaw0 - ang
        tcp = M.tcp_pose(self.env)
        yield from self.cartesian(sapien.Pose(p=tcp.p + [0, 0, 0.08], q=tcp.q), steps=3, settle_tol=None)
        self.phase = "round_edge"  # well clear of the face, past the free edge, inside, back to the edge
        self.grip = -1.0
        z, w = lay.fridge_handle_z + 0.08, lay.fridge_width
        edge_dir = np.array([-np.sin(ang), -np.cos(ang), 0.0])  # hinge -> free edge
        yield from self.cartesian(self.down_pose(self._door_point(ang, w + 0.1, -0.06, z), yaw_g, tilt),
                                  settle_tol=None, speed=0.03)
        # inside the door: lean the wrist out past the free edge so the arm clears it while pushing
        for r, off, tol in ((w + 0.1, 0.1, 0.02), (w - 0.06, 0.06, 0.02)):
            pose = self.lean(self.down_pose(self._door_point(ang, r, off, z), yaw_g), edge_dir, self.tilt)
            yield from self.cartesian(pose, settle_tol=tol, speed=0.03)
        self.phase = "sweep"  # whole body: the arm holds, the base drives the gripper round the hinge
        hinge = np.asarray(lay.fridge_hinge_xy)
        goal = lay.door_range * self.sweep_to
        r_push = float(np.linalg.norm(M.tcp_pose(self.env).p[:2] - hinge))
        for _ in range(50):
            ang = self.door_angle()
            if ang >= goal:
                break
            x, y, yaw = self.base()
            g = M.tcp_pose(self.env).p[:2]
            ahead = ang + 0.25  # a point on the door's arc ahead of the door: pressing towards it opens it
            target = hinge + r_push * np.array([-np.sin(ahead), -np.cos(ahead)])
            v_g = 4.0 * (target - g)
            v_g *= min(1.0, 0.6 / max(float(np.linalg.norm(v_g)), 1e-6))  # m/s, capped
            c, sn = np.cos(yaw), np.sin(yaw)
            a, b = c * (g[0] - x) + sn * (g[1] - y), -sn * (g[0] - x) + c * (g[1] - y)  # gripper in base frame
            vx, vy = c * v_g[0] + sn * v_g[1], -sn * v_g[0] + c * v_g[1]
            w = float(np.clip(vy / a, -1.5, 1.5))  # a point at (a, b) moves with (v - w b, w a)
            v = float(np.clip(vx + w * b, -0.5, 0.5))
            yield self.action(base=np.array([v / M.BASE_VEL, w / M.BASE_YAW_RATE]))
        else:
            raise ExpertFailure("door sweep did not reach the opening goal")
        self.phase = "backoff"
        tcp = M.tcp_pose(self.env)
        yield from self.cartesian(sapien.Pose(p=tcp.p - 0.1 * self.heading(), q=tcp.q), steps=3, settle_tol=None)
        yield from self.arm_to_rest()
        yield from self.hold(30)

    def door_angle(self) -> float:
        return float(self.u.art.qpos[0, 0])

    def _door_in(self, ang: float) -> np.ndarray:
        """Unit vector from the door's outer face into the fridge (world) at opening ``ang``."""
        return np.array([np.cos(ang), -np.sin(ang), 0.0])

    def _door_point(self, ang: float, r: float, off: float, z: float) -> np.ndarray:
        """Point at ``r`` from the hinge along the door, ``off`` beyond the inner face (< 0: outside)."""
        hx, hy = self.lay.fridge_hinge_xy
        d = np.array([-np.sin(ang), -np.cos(ang)])  # hinge -> free edge
        off = off + self.lay.door_thickness if off > 0 else off
        xy = np.array([hx, hy]) + r * d + off * self._door_in(ang)[:2]
        return np.array([xy[0], xy[1], z])


_EXPERTS: dict[str, Callable[..., ScriptedExpert]] = {
    "pick_apple": PickExpert, "pick_bowl": PickExpert, "place_apple": PlaceExpert, "place_bowl": PlaceExpert,
    "open_drawer": DrawerExpert, "close_drawer": DrawerExpert, "open_fridge": FridgeExpert,
}


def scripted_expert(subtask: str, **kwargs) -> ScriptedExpert:
    """The scripted expert for ``subtask`` (call ``reset(env)`` after each ``env.reset``)."""
    if subtask not in SPECS:
        raise KeyError(f"unknown subtask {subtask!r}; choose from {list(SPECS)}")
    expert = _EXPERTS[subtask](**kwargs)
    expert.subtask = subtask
    return expert
