"""Asset-free SetTable-like Fetch suite: 7 ManiSkill3 subtask environments built from primitives.

Public API (used by generation, benchmarks and evaluation):

* ``SUBTASKS`` - the 7 names: pick_apple, place_apple, open_fridge, pick_bowl, place_bowl, open_drawer,
  close_drawer. ``SPECS[name]`` gives kind (pick/place/open/close), target, instruction and env id.
* ``make_env(subtask, seed=None, obs_hw=(128, 128), max_steps=DEFAULT_MAX_STEPS, **kw)`` - a gymnasium env
  (``obs_mode="state_dict"``, ``control_mode="pd_joint_delta_pos"``: Fetch's 13-D normalised whole-body
  action: arm 7 [0:7], gripper [7] (+1 open, -1 closed), head pan/tilt + torso [8:11], base forward
  velocity / yaw rate [11:13]). Reset with ``env.reset(seed=s)``: same seed, same episode.
  ``robot_visual="lod"`` renders a Fetch with decimated visual meshes (``ROBOT_VISUALS``, ``pipeline.sim.robot_lod``).
* ``observe(env, render=True) -> (head_rgb, wrist_rgb, state)`` - the two 128x128 (``obs_hw``) cameras
  ``fetch_head`` / ``fetch_hand`` as (H, W, 3) uint8 and the proprioceptive state (``STATE_LAYOUTS``: the
  paper appendix's 18-D ``mshab18``; ``proprio30`` = that + the body joint positions, the default; ``proprio42``
  = that + their velocities).
  Cameras render only when asked, so experts can run without rendering.
* ``step_info(info) -> dict`` - the per-step scalars used for success metrics (``success``) and event
  labelling (see ``pipeline.sim.labels``): is_grasped, robot_target_pairwise_force, robot_force,
  robot_cumulative_force, obj_at_goal, articulation_open / _closed, handle_active_joint_qpos/qmin/qmax.

Success rules are MS-HAB's (``SuccessRules``): place within 0.15 m of the goal (sphere), open past 0.75
(fridge) / 0.9 (drawer) of the joint range, close below 0.01 of the range, end effector within 0.05 m of
its rest point (0.5, 0, 1.25) in the base frame, body joints near the rest keyframe, robot static, and the
cumulative robot contact force (all links but the fingers) under 5000 (pick) / 7500 (place) / 10000
(open, close). Exceeding the force limit fails (terminates) the episode, as in MS-HAB. Success is
re-evaluated every step (it can be lost); ``success_once`` / ``success_at_end`` are computed by the caller.

Determinism: every reset rebuilds the scene (``reconfiguration_freq=1``, ~0.5 s), so ``reset(seed=s)`` gives the
same episode whatever ran before in the process; rendering is deterministic too (lavapipe, CPU).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
import sapien
import torch

from mani_skill.agents.registration import register_agent
from mani_skill.agents.robots import Fetch
from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils import sapien_utils
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs import Pose

from mobilewam.frames import check_obs_hw
from pipeline.sim import scene as S
from pipeline.sim.robot_lod import lod_urdf
from pipeline.sim.layouts import DEFAULT_STATE_LAYOUT, check_state_layout

DEFAULT_MAX_STEPS = 200
CONTROL_MODE = "pd_joint_delta_pos"
BODY_JOINTS = slice(3, 15)  # Fetch qpos / qvel without the base x, y, yaw joints

SUBTASK_TYPE_IDS = {"pick": 0, "place": 1, "navigate": 2, "open": 3, "close": 4}
EE_REST_POS_WRT_BASE = (0.5, 0.0, 1.25)
REST_QPOS = np.array(Fetch.keyframes["rest"].qpos, dtype=np.float32)  # (15,) base x, y, yaw, body, fingers


# Fetch's visual meshes: "full" (ManiSkill's, the default) or "lod" (decimated to 20 % of their faces,
# pipeline.sim.robot_lod: the same physics, ~2x cheaper renders on the CPU renderer, edges about a pixel off)
ROBOT_VISUALS = ("full", "lod")


@register_agent()
class FetchLOD(Fetch):
    """Fetch with decimated visual meshes (``robot_visual="lod"``); the env sets ``urdf_path`` before loading."""

    uid = "fetch_lod"


@dataclass(frozen=True)
class SubtaskSpec:
    name: str
    kind: str  # pick | place | open | close
    target: str  # apple | bowl | fridge | kitchen_counter (MS-HAB object / articulation type)
    instruction: str
    env_id: str


SPECS: dict[str, SubtaskSpec] = {s.name: s for s in [
    SubtaskSpec("pick_apple", "pick", "apple", "pick the apple from the fridge", "MW-PickApple-v0"),
    SubtaskSpec("place_apple", "place", "apple", "place the apple on the table", "MW-PlaceApple-v0"),
    SubtaskSpec("open_fridge", "open", "fridge", "open the fridge door", "MW-OpenFridge-v0"),
    SubtaskSpec("pick_bowl", "pick", "bowl", "pick the bowl from the counter", "MW-PickBowl-v0"),
    SubtaskSpec("place_bowl", "place", "bowl", "place the bowl on the table", "MW-PlaceBowl-v0"),
    SubtaskSpec("open_drawer", "open", "kitchen_counter", "open the counter drawer", "MW-OpenDrawer-v0"),
    SubtaskSpec("close_drawer", "close", "kitchen_counter", "close the counter drawer", "MW-CloseDrawer-v0"),
]}
SUBTASKS: tuple[str, ...] = tuple(SPECS)


@dataclass
class SuccessRules:
    """MS-HAB subtask success thresholds (defaults = the benchmark's SetTable configs)."""

    ee_rest_thresh: float = 0.05
    robot_resting_qpos_tolerance: float = 0.2
    robot_resting_qpos_tolerance_grasping: float = 0.6
    obj_goal_thresh: float = 0.15
    open_thresh_frac: dict[str, float] = field(default_factory=lambda: {"fridge": 0.75, "kitchen_counter": 0.9})
    close_thresh_frac: float = 0.01
    force_limit: dict[str, float] = field(default_factory=lambda: {"pick": 5000.0, "place": 7500.0,
                                                                   "open": 10000.0, "close": 10000.0})
    static_body_vel: float = 0.2
    static_base_vel: float = 0.05

    def __post_init__(self):
        for name in ("ee_rest_thresh", "robot_resting_qpos_tolerance", "obj_goal_thresh", "close_thresh_frac"):
            if getattr(self, name) < 0:
                raise ValueError(f"SuccessRules.{name} must be >= 0")
        for k, v in self.open_thresh_frac.items():
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"SuccessRules.open_thresh_frac[{k!r}] must be in [0, 1], got {v}")


@dataclass
class SpawnConfig:
    """Robot spawn: ``dist`` metres from the subtask's work point, within the fixture's approach cone."""

    dist: tuple[float, float] = (0.8, 1.25)
    yaw_noise: float = float(np.pi)  # heading uniform in +-yaw_noise around facing the work point
    free_x: tuple[float, float] = (-0.55, 1.15)
    free_y: tuple[float, float] = (-1.9, 1.9)
    clearance: float = 0.8  # from fixtures: the rest-pose arm reaches 0.69 m ahead of the base centre

    def __post_init__(self):
        if not 0 < self.dist[0] <= self.dist[1]:
            raise ValueError(f"SpawnConfig.dist must be 0 < lo <= hi, got {self.dist}")


def _yaw_quat(yaw: np.ndarray) -> np.ndarray:
    return np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], axis=-1)


class SetTableSubtaskEnv(BaseEnv):
    """One SetTable-like subtask in the procedural kitchen (subclasses set ``SUBTASK``)."""

    SUPPORTED_ROBOTS = ["fetch", "fetch_lod"]
    SUPPORTED_REWARD_MODES = ["sparse", "none"]
    SUBTASK = ""
    agent: Fetch

    def __init__(self, *args, robot_uids="fetch", obs_hw=(128, 128), layout: dict | None = None,
                 rules: dict | None = None, spawn: dict | None = None, place_hold_steps: int = 4,
                 robot_visual: str = "full", **kwargs):
        if self.SUBTASK not in SPECS:
            raise ValueError(f"{type(self).__name__}: unknown subtask {self.SUBTASK!r}")
        if robot_visual not in ROBOT_VISUALS:
            raise ValueError(f"robot_visual must be one of {ROBOT_VISUALS}, got {robot_visual!r}")
        self.robot_visual = robot_visual
        if robot_visual == "lod":
            FetchLOD.urdf_path = lod_urdf()  # built once per machine (cache), then reused
            robot_uids = FetchLOD.uid
        self.task_spec = SPECS[self.SUBTASK]
        self.layout = S.SceneLayout(**(layout or {}))
        self.rules = SuccessRules(**(rules or {}))
        self.spawn_cfg = SpawnConfig(**(spawn or {}))
        self.obs_hw = h, w = check_obs_hw(obs_hw)
        self.place_hold_steps = int(place_hold_steps)
        sensor_configs = dict(kwargs.pop("sensor_configs", None) or {})
        sensor_configs.setdefault("width", w)
        sensor_configs.setdefault("height", h)
        kwargs.setdefault("reward_mode", "sparse")
        # rebuild the scene at every reset: PhysX keeps contact caches across resets, so without this an
        # episode of a given seed could depend on the episodes run before it in the same env (measured)
        kwargs.setdefault("reconfiguration_freq", 1)
        super().__init__(*args, robot_uids=robot_uids, sensor_configs=sensor_configs, **kwargs)

    # ------------------------------------------------------------------ scene
    @property
    def _default_sensor_configs(self):
        return []  # the Fetch's own fetch_head / fetch_hand cameras

    @property
    def _default_human_render_camera_configs(self):
        pose = sapien_utils.look_at(eye=[-1.0, -2.2, 2.6], target=[1.0, 0.0, 0.6])
        return CameraConfig("render_camera", pose=pose, width=384, height=384, fov=1.2, near=0.01, far=20)

    def _load_agent(self, options: dict):
        super()._load_agent(options, sapien.Pose())

    def _load_scene(self, options: dict):
        lay = self.layout
        self.ground, self.walls = S.build_floor_and_walls(self.scene, lay)
        self.counter = S.build_counter(self.scene, lay)
        self.fridge = S.build_fridge(self.scene, lay)
        self.table = S.build_table(self.scene, lay)
        self.apple = S.build_apple(self.scene, lay)
        self.bowl = S.build_bowl(self.scene, lay)
        self.goal = S.build_goal_marker(self.scene, self.rules.obj_goal_thresh, "place_goal")
        self._hidden_objects.append(self.goal)
        self.obj = {"apple": self.apple, "bowl": self.bowl}.get(self.task_spec.target)
        self.art = {"fridge": self.fridge, "kitchen_counter": self.counter}.get(self.task_spec.target)
        if self.art is not None:
            link_name = "door" if self.task_spec.target == "fridge" else "drawer"
            self.handle_link = next(l for l in self.art.links if l.name.endswith(link_name))
            self.joint_idx = 0  # one active joint per fixture

    def _after_reconfigure(self, options):
        ignore = {self.agent.finger1_link.name, self.agent.finger2_link.name}
        self.force_link_names = [l.name for l in self.agent.robot.get_links() if l.name not in ignore]
        self.robot_cumulative_force = torch.zeros(self.num_envs, device=self.device)
        self.goal_pos = torch.zeros(self.num_envs, 3, device=self.device)
        self.ee_rest_pos_wrt_base = Pose.create_from_pq(p=torch.tensor(EE_REST_POS_WRT_BASE, device=self.device))
        self.resting_qpos = torch.tensor(REST_QPOS[3:-2], device=self.device)

    # ------------------------------------------------------------------ episode init
    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        lay, b = self.layout, len(env_idx)
        rngs = [self._batched_episode_rng[int(i)] for i in env_idx]
        with torch.device(self.device):
            # fixtures: drawer closed (open for close_drawer), door closed (fully open for pick_apple)
            drawer_q = [r.uniform(0.85, 1.0) * lay.drawer_range if self.SUBTASK == "close_drawer" else 0.0 for r in rngs]
            door_q = [lay.door_range if self.SUBTASK == "pick_apple" else 0.0 for _ in rngs]
            self.counter.set_qpos(torch.tensor(drawer_q, dtype=torch.float32).reshape(b, 1))
            self.counter.set_qvel(torch.zeros(b, 1))
            self.fridge.set_qpos(torch.tensor(door_q, dtype=torch.float32).reshape(b, 1))
            self.fridge.set_qvel(torch.zeros(b, 1))
            # objects on their fixtures
            apple_xyz, bowl_xyz = [], []
            for r in rngs:
                apple_xyz.append([lay.fridge_front_x + r.uniform(0.10, 0.17),
                                  lay.fridge_center_y + r.uniform(-0.12, 0.12), lay.shelf_z + lay.apple_radius + 1e-3])
                bowl_xyz.append([lay.counter_front_x + r.uniform(0.12, 0.2),
                                 lay.counter_center_y + r.uniform(-0.35, 0.35),
                                 lay.counter_height + lay.bowl_height / 2 + 1e-3])
            yaws = np.array([r.uniform(-np.pi, np.pi, size=2) for r in rngs], dtype=np.float32)
            self.apple.set_pose(Pose.create_from_pq(torch.tensor(apple_xyz), torch.tensor(_yaw_quat(yaws[:, 0]))))
            self.bowl.set_pose(Pose.create_from_pq(torch.tensor(bowl_xyz), torch.tensor(_yaw_quat(yaws[:, 1]))))
            # place goal on the table top (goal height = object centre when resting on the table)
            half_h = lay.apple_radius if self.task_spec.target == "apple" else lay.bowl_height / 2
            goal = [[lay.table_front_x - r.uniform(0.12, 0.22), lay.table_center_y + r.uniform(-0.4, 0.4),
                     lay.table_height + half_h] for r in rngs]
            self.goal_pos[env_idx] = torch.tensor(goal, dtype=torch.float32)
            if self.task_spec.kind == "place":
                self.goal.set_pose(Pose.create_from_pq(self.goal_pos[env_idx]))
            # robot: rest keyframe at a spawn pose away from the work point
            qpos = torch.tensor(REST_QPOS).repeat(b, 1)
            work = self._work_xy(np.array(apple_xyz), np.array(bowl_xyz), np.array(goal))
            qpos[:, :3] = torch.tensor(np.array([self._sample_spawn(r, w) for r, w in zip(rngs, work)]),
                                       dtype=torch.float32)
            if self.task_spec.kind == "place":
                qpos[:, -2:] = self._held_finger_q()
            self.agent.robot.set_pose(sapien.Pose())
            self.agent.robot.set_qpos(qpos)
            self.agent.robot.set_qvel(torch.zeros_like(qpos))
            if self.task_spec.kind == "place":
                # object starts in the closed gripper at the rest pose (as MS-HAB's place spawns), upright,
                # 3 mm towards the fingertips so that it clears the palm
                tcp = self.agent.tcp.pose
                approach = tcp.to_transformation_matrix()[env_idx, :3, 0]
                upright = torch.tensor(_yaw_quat(qpos[:, 2].numpy()), dtype=torch.float32)
                self.obj.set_pose(Pose.create_from_pq(tcp.p[env_idx] + 0.003 * approach, upright))
            self.robot_cumulative_force[env_idx] = 0

    def _held_finger_q(self) -> float:
        lay = self.layout
        r = lay.apple_radius if self.task_spec.target == "apple" else lay.bowl_radius
        return float(r)  # each finger's inner face sits ~q from the centre

    def _work_xy(self, apple, bowl, goal) -> np.ndarray:
        """(b, 3): nominal work pose (x, y, facing yaw) in front of the subtask's fixture."""
        lay, n = self.layout, len(apple)
        t = self.task_spec.target
        if self.task_spec.kind == "place":
            return np.stack([goal[:, 0] + 0.7, goal[:, 1], np.full(n, np.pi)], 1)
        if t == "apple":
            return np.stack([apple[:, 0] - 0.7, apple[:, 1], np.zeros(n)], 1)
        if t == "bowl":
            return np.stack([bowl[:, 0] - 0.7, bowl[:, 1], np.zeros(n)], 1)
        if t == "fridge":
            return np.tile([lay.fridge_front_x - 0.8, lay.fridge_center_y - 0.25, 0.0], (n, 1))
        return np.tile([lay.counter_front_x - 0.85, lay.counter_center_y, 0.0], (n, 1))

    def _sample_spawn(self, rng: np.random.RandomState, work: np.ndarray) -> list[float]:
        """Rejection-sample a spawn pose ``dist`` away from ``work`` inside the free floor area."""
        cfg = self.spawn_cfg
        t = self.task_spec.target if self.task_spec.kind != "place" else "table"
        # angle offsets (rad) from the fixture's outward normal; positive turns the spawn towards -y for
        # fixtures facing -x, keeping spawns off the fridge door's swing and inside the room
        # (the open door of pick_apple stands on the fridge's +y side: come from the front there)
        cone = {"table": (-0.8, 0.8), "fridge": (-0.25, 1.0), "apple": (-0.35, 0.25), "bowl": (-1.0, 0.25),
                "kitchen_counter": (-1.0, 0.25)}[t]
        outward = work[2] + np.pi  # pointing from the fixture back into the room
        for _ in range(200):
            d = rng.uniform(*cfg.dist)
            a = outward + rng.uniform(*cone)
            x, y = work[0] + d * np.cos(a), work[1] + d * np.sin(a)
            inside = cfg.free_x[0] <= x <= cfg.free_x[1] and cfg.free_y[0] <= y <= cfg.free_y[1]
            if inside and self._clearance(x, y) >= cfg.clearance:
                face = np.arctan2(work[1] - y, work[0] - x)
                yaw = face + rng.uniform(-cfg.yaw_noise, cfg.yaw_noise)
                return [x, y, float(np.arctan2(np.sin(yaw), np.cos(yaw)))]
        raise RuntimeError(f"{self.SUBTASK}: no free spawn pose found around {work.tolist()}")

    def _clearance(self, x: float, y: float) -> float:
        """Distance (m) from (x, y) to the nearest fixture footprint or open fridge door on the floor."""
        lay = self.layout
        boxes = [(lay.counter_front_x, lay.counter_front_x + lay.counter_depth,
                  lay.counter_center_y - lay.counter_width / 2, lay.counter_center_y + lay.counter_width / 2),
                 (lay.fridge_front_x, lay.fridge_front_x + lay.fridge_depth,
                  lay.fridge_center_y - lay.fridge_width / 2, lay.fridge_center_y + lay.fridge_width / 2),
                 (lay.table_front_x - lay.table_depth, lay.table_front_x,
                  lay.table_center_y - lay.table_width / 2, lay.table_center_y + lay.table_width / 2)]
        dists = [np.hypot(max(x0 - x, 0, x - x1), max(y0 - y, 0, y - y1)) for x0, x1, y0, y1 in boxes]
        door = lay.door_range if self.SUBTASK == "pick_apple" else 0.0
        hinge = lay.fridge_hinge_xy
        tip = hinge + lay.fridge_width * np.array([-np.sin(door), -np.cos(door)])
        seg = tip - hinge
        t = np.clip(np.dot([x, y] - hinge, seg) / np.dot(seg, seg), 0.0, 1.0)
        dists.append(float(np.linalg.norm(hinge + t * seg - [x, y])))
        return float(min(dists))

    def reset(self, seed=None, options=None):
        obs, info = super().reset(seed=seed, options=options)
        ready = getattr(self, "_orig_single_action_space", None) is not None  # False inside BaseEnv.__init__
        if self.task_spec.kind == "place" and self.place_hold_steps > 0 and ready:
            # let the closed gripper take hold of the object before the episode starts (not recorded)
            hold = torch.zeros(self.num_envs, 13, device=self.device)
            hold[:, 7] = -1.0
            for _ in range(self.place_hold_steps):
                self._step_action(hold)
            self._elapsed_steps[:] = 0
            self.robot_cumulative_force[:] = 0
            info = self.get_info()
            obs = self.get_obs(info)
            info["reconfigure"] = False
            self._last_obs = obs
        self.robot_cumulative_force[:] = 0
        return obs, info

    # ------------------------------------------------------------------ evaluation
    def handle_pos(self, q: torch.Tensor | None = None) -> torch.Tensor:
        """(N, 3) world position of the target fixture's handle bar centre, at joint values ``q`` (N,) (default:
        the current ones)."""
        lay = self.layout
        q = (self.art.qpos[:, self.joint_idx] if q is None else q).cpu().numpy()
        if self.task_spec.target == "fridge":
            pos = np.stack([lay.fridge_handle_at(a) for a in q])
        else:
            pos = np.tile(lay.drawer_handle_closed, (len(q), 1))
            pos[:, 0] -= q
        return torch.tensor(pos, dtype=torch.float32, device=self.device)

    def evaluate(self) -> dict[str, Any]:
        rules, kind = self.rules, self.task_spec.kind
        forces = self.agent.robot.get_net_contact_forces(self.force_link_names)  # (N, L, 3)
        robot_force = forces.norm(dim=-1).sum(dim=-1)
        self.robot_cumulative_force += robot_force
        base_pose = self.agent.base_link.pose
        ee_rest_world = base_pose * self.ee_rest_pos_wrt_base
        tcp = self.agent.tcp_pose.p
        ee_rest = torch.linalg.norm(tcp - ee_rest_world.p, dim=1) <= rules.ee_rest_thresh
        body_q = self.agent.robot.qpos[:, 3:-2]
        if kind == "pick":
            robot_rest = torch.all((body_q - self.resting_qpos).abs() < rules.robot_resting_qpos_tolerance_grasping, 1)
        else:
            robot_rest = torch.all((body_q[:, 1:] - self.resting_qpos[1:]).abs() < rules.robot_resting_qpos_tolerance,
                                   1) & ((body_q[:, 0] - self.resting_qpos[0]).abs() < 0.01)
        qvel = self.agent.robot.qvel
        is_static = torch.all(qvel[:, 3:-2].abs() <= rules.static_body_vel, 1) & torch.all(
            qvel[:, :3].abs() <= rules.static_base_vel, 1)
        force_ok = self.robot_cumulative_force < rules.force_limit[kind]
        target = self.obj if self.obj is not None else self.handle_link
        is_grasped = self.agent.is_grasping(target, max_angle=30)
        pair_force = (torch.linalg.norm(self.scene.get_pairwise_contact_forces(self.agent.finger1_link, target), dim=1)
                      + torch.linalg.norm(self.scene.get_pairwise_contact_forces(self.agent.finger2_link, target), dim=1))
        common = ee_rest & robot_rest & is_static & force_ok
        info = dict(is_grasped=is_grasped, ee_rest=ee_rest, robot_rest=robot_rest, is_static=is_static,
                    cumulative_force_within_limit=force_ok, robot_force=robot_force,
                    robot_cumulative_force=self.robot_cumulative_force.clone(),
                    robot_target_pairwise_force=pair_force,
                    subtask_type=torch.full((self.num_envs,), SUBTASK_TYPE_IDS[kind], device=self.device))
        if kind == "pick":
            success = is_grasped & common
        elif kind == "place":
            obj_at_goal = torch.linalg.norm(self.obj.pose.p - self.goal_pos, dim=1) <= rules.obj_goal_thresh
            info["obj_at_goal"] = obj_at_goal
            success = ~is_grasped & obj_at_goal & common
        else:
            q = self.art.qpos[:, self.joint_idx]
            lim = self.art.qlimits[:, self.joint_idx]  # (N, 2)
            qmin, qmax = lim[:, 0], lim[:, 1]
            info.update(handle_active_joint_qpos=q, handle_active_joint_qmin=qmin, handle_active_joint_qmax=qmax)
            if kind == "open":
                frac = rules.open_thresh_frac.get(self.task_spec.target, 0.9)
                opened = q > qmin + (qmax - qmin) * frac
                info["articulation_open"] = opened
                success = opened & common
            else:
                closed = q < qmin + (qmax - qmin) * rules.close_thresh_frac
                info["articulation_closed"] = closed
                success = closed & common
        info["success"] = success
        info["fail"] = ~force_ok
        self._last_info = info
        return info

    def _get_obs_extra(self, info: dict):
        base_inv = self.agent.base_link.pose.inv()
        tcp = (base_inv * self.agent.tcp.pose).raw_pose
        if self.obj is not None:
            obj = (base_inv * self.obj.pose).raw_pose
        else:
            obj = (base_inv * Pose.create_from_pq(self.handle_pos(), self.handle_link.pose.q)).raw_pose
        if self.task_spec.kind == "place":
            goal = (base_inv * Pose.create_from_pq(self.goal_pos)).p
        elif self.task_spec.kind in ("open", "close"):
            goal = (base_inv * Pose.create_from_pq(self.handle_pos())).p
        else:
            goal = torch.zeros(self.num_envs, 3, device=self.device)  # MS-HAB pick has no goal position
        return dict(goal_pos_wrt_base=goal, is_grasped=info["is_grasped"].float().reshape(-1, 1),
                    obj_pose_wrt_base=obj, tcp_pose_wrt_base=tcp)

    def target_pos_wrt_base(self) -> torch.Tensor:
        """(N, 3) the open / close subtasks' ``target_pos_wrt_base`` (layout ``proprio30_target``): the handle's
        position with the fixture fully open (upper joint limit) / shut (lower), in the base frame."""
        lim = self.art.qlimits[:, self.joint_idx]  # (N, 2)
        end = lim[:, 1] if self.task_spec.kind == "open" else lim[:, 0]
        return (self.agent.base_link.pose.inv() * Pose.create_from_pq(self.handle_pos(end))).p

    def compute_sparse_reward(self, obs: Any, action: torch.Tensor, info: dict):
        return info["success"].float()


_CLASSES: dict[str, type] = {}
for _name, _spec in SPECS.items():
    _cls = type(f"SetTable_{_name}", (SetTableSubtaskEnv,), {"SUBTASK": _name, "__module__": __name__})
    _CLASSES[_name] = register_env(_spec.env_id, max_episode_steps=DEFAULT_MAX_STEPS)(_cls)


# ---------------------------------------------------------------------- public helpers
def make_env(subtask: str, seed: int | None = None, obs_hw=(128, 128), max_steps: int = DEFAULT_MAX_STEPS,
             **env_kwargs) -> gym.Env:
    """Build (and, with ``seed``, reset) one CPU env of ``subtask``; see the module docstring."""
    if subtask not in SPECS:
        raise KeyError(f"unknown subtask {subtask!r}; choose from {list(SUBTASKS)}")
    env_kwargs.setdefault("obs_mode", "state_dict")
    env_kwargs.setdefault("control_mode", CONTROL_MODE)
    env_kwargs.setdefault("render_mode", "rgb_array")
    env = gym.make(SPECS[subtask].env_id, obs_hw=tuple(obs_hw), max_episode_steps=int(max_steps), **env_kwargs)
    if seed is not None:
        env.reset(seed=int(seed))
    return env


def env_kwargs_json(env: gym.Env) -> dict:
    """JSON-serialisable kwargs that rebuild ``env`` with ``gym.make(env_id, **kwargs)`` (for replay)."""
    u: SetTableSubtaskEnv = env.unwrapped
    return dict(obs_mode=u.obs_mode, control_mode=u.control_mode, obs_hw=list(u.obs_hw),
                layout=asdict(u.layout), rules=asdict(u.rules), spawn=asdict(u.spawn_cfg),
                place_hold_steps=u.place_hold_steps, render_mode=u.render_mode, robot_visual=u.robot_visual)


def get_state(env: gym.Env, layout: str = DEFAULT_STATE_LAYOUT) -> np.ndarray:
    """(state_dim(layout),) float32 proprioceptive state of env 0 (``STATE_LAYOUTS[layout]``)."""
    fields = check_state_layout(layout)
    u: SetTableSubtaskEnv = env.unwrapped
    vals = dict(u._get_obs_extra(u._last_info))  # the info of the last reset/step (no re-evaluation)
    robot = u.agent.robot
    if "target_pos_wrt_base" in fields:  # pick / place: MS-HAB's goal, already computed
        articulated = u.task_spec.kind in ("open", "close")
        vals["target_pos_wrt_base"] = u.target_pos_wrt_base() if articulated else vals["goal_pos_wrt_base"]
    if "body_qpos" in fields:
        vals["body_qpos"] = robot.get_qpos()[:, BODY_JOINTS]
    if "body_qvel" in fields:
        vals["body_qvel"] = robot.get_qvel()[:, BODY_JOINTS]
    order = sorted(fields, key=lambda f: fields[f][0])  # the layout's slots in order
    vec = torch.cat([vals[f].float().reshape(vals[f].shape[0], -1) for f in order], dim=1)
    return vec[0].cpu().numpy().astype(np.float32)


def render_cameras(env: gym.Env) -> tuple[np.ndarray, np.ndarray]:
    """Render ``fetch_head`` and ``fetch_hand`` of env 0 -> two (H, W, 3) uint8 arrays (colour only: fetching
    the depth texture as well would double the cost)."""
    u = env.unwrapped
    for obj in u._hidden_objects:
        obj.hide_visual()
    u.scene.update_render(update_sensors=True, update_human_render_cameras=False)
    cams = [u.scene.sensors[name] for name in ("fetch_head", "fetch_hand")]
    for cam in cams:  # submit both renders before reading either back
        cam.capture()
    out = [cam.get_obs(rgb=True, depth=False, position=False, segmentation=False)["rgb"] for cam in cams]
    return tuple(np.ascontiguousarray(o[0, ..., :3].cpu().numpy()).astype(np.uint8) for o in out)


def observe(env: gym.Env, render: bool = True, layout: str = DEFAULT_STATE_LAYOUT
            ) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray]:
    """(head_rgb, wrist_rgb, state) of env 0; images are None when ``render`` is False."""
    state = get_state(env, layout)
    if not render:
        return None, None, state
    head, wrist = render_cameras(env)
    return head, wrist, state


def step_info(info: dict) -> dict[str, float | bool]:
    """Env 0's info as plain Python scalars (the per-step record used for labels and metrics)."""
    out: dict[str, float | bool] = {}
    for k, v in info.items():
        if isinstance(v, torch.Tensor):
            v = v.reshape(-1)[0].item() if v.numel() else None
        if isinstance(v, (bool, int, float, np.bool_, np.floating, np.integer)):
            out[k] = v.item() if hasattr(v, "item") else v
    return out
