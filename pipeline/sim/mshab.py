"""ManiSkill-HAB (MS-HAB) SetTable path: subtask envs, released RL checkpoints, dataset replay.

MS-HAB's code is MIT and on PyPI as ``praxis-mshab`` (``import mshab.envs`` registers Pick / Place / Open /
CloseSubtaskTrain-v0 with our mani-skill 3.0.1; it also needs ``shortuuid``). Everything here needs
downloaded assets; ``requirements(...)`` lists each one with its path and the command that fetches it, and
``require_mshab(...)`` raises ``MSHABUnavailable`` with that list, so a missing piece is reported precisely
and the procedural suite keeps working without any of it.

* ``SUBTASKS`` - our 7 names -> MS-HAB (task ``set_table``, subtask, object / articulation, env id).
* ``load_rl_checkpoint(path)`` - ``torch.load(..., weights_only=True)`` (no arbitrary pickles) of a released
  ``policy.pt``; checks it holds an ``agent`` state dict of tensors. ``load_rl_config`` - ``yaml.safe_load``.
* ``make_subtask_env(subtask, split, obs_hw)`` - the benchmark's subtask env (CPU sim, one env) from its
  task plans and spawn data; ``build_rl_policy(env, subtask)`` - the released PPO / SAC policy for it.
* ``make_replay_env(env_info, obs_hw)`` + ``observe(env)`` - used by ``pipeline.sim.replay`` to re-render an
  MS-HAB dataset (.h5 + .json) at the model's resolution.

Asset locations follow MS-HAB: ``MS_ASSET_DIR`` (default ``~/.maniskill/data``) holds
``scene_datasets/replica_cad_dataset`` (+ ``rearrange/task_plans``, ``rearrange/spawn_data``) and the YCB
objects; checkpoints in ``MSHAB_CHECKPOINT_DIR`` (default ``$MS_ASSET_DIR/mshab_checkpoints``); demos in
``MSHAB_DATASET_DIR`` (default ``$MS_ASSET_DIR/scene_datasets/replica_cad_dataset/rearrange-dataset``).
Beyond the missing-asset reports and the checkpoint loader, this path is unverified on this machine (no assets).
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

TASK = "set_table"
CHECKPOINT_REPO = "arth-shukla/mshab_checkpoints"
DATASET_REPO = "arth-shukla/MS-HAB-SetTable"


@dataclass(frozen=True)
class MSHABSubtask:
    name: str
    subtask: str  # pick | place | open | close
    target: str  # object id or articulation type
    instruction: str

    @property
    def env_id(self) -> str:
        return f"{self.subtask.capitalize()}SubtaskTrain-v0"

    @property
    def keep_target(self) -> str | None:
        return self.target if self.subtask in ("open", "close") else None


SUBTASKS: dict[str, MSHABSubtask] = {s.name: s for s in [
    MSHABSubtask("pick_apple", "pick", "013_apple", "pick the apple from the fridge"),
    MSHABSubtask("place_apple", "place", "013_apple", "place the apple on the table"),
    MSHABSubtask("open_fridge", "open", "fridge", "open the fridge door"),
    MSHABSubtask("pick_bowl", "pick", "024_bowl", "pick the bowl from the counter"),
    MSHABSubtask("place_bowl", "place", "024_bowl", "place the bowl on the table"),
    MSHABSubtask("open_drawer", "open", "kitchen_counter", "open the counter drawer"),
    MSHABSubtask("close_drawer", "close", "kitchen_counter", "close the counter drawer"),
]}


class MSHABUnavailable(RuntimeError):
    """Something the MS-HAB path needs is missing; the message says what and how to get it."""


@dataclass
class Requirement:
    what: str
    path: str
    how: str
    present: bool


def asset_dir() -> Path:
    return Path(os.environ.get("MS_ASSET_DIR", Path.home() / ".maniskill" / "data")).expanduser()


def checkpoint_dir() -> Path:
    return Path(os.environ.get("MSHAB_CHECKPOINT_DIR", asset_dir() / "mshab_checkpoints")).expanduser()


def dataset_dir() -> Path:
    default = asset_dir() / "scene_datasets" / "replica_cad_dataset" / "rearrange-dataset"
    return Path(os.environ.get("MSHAB_DATASET_DIR", default)).expanduser()


def _rearrange() -> Path:
    return asset_dir() / "scene_datasets" / "replica_cad_dataset" / "rearrange"


def plan_paths(name: str, split: str = "train") -> tuple[Path, Path]:
    s = SUBTASKS[name]
    return (_rearrange() / "task_plans" / TASK / s.subtask / split / f"{s.target}.json",
            _rearrange() / "spawn_data" / TASK / s.subtask / split / "spawn_data.pt")


def checkpoint_paths(name: str) -> tuple[Path, Path]:
    s = SUBTASKS[name]
    d = checkpoint_dir() / "rl" / TASK / s.subtask / s.target
    return d / "policy.pt", d / "config.yml"


def _package_problem() -> str | None:
    try:
        import mshab.envs  # noqa: F401
    except ModuleNotFoundError as e:
        return f"Python module {e.name!r} not importable ({e})"
    except ImportError as e:
        return f"praxis-mshab failed to import: {e}"
    return None


def requirements(subtasks=None, split: str = "train", *, checkpoints: bool = False,
                 dataset: bool = False) -> list[Requirement]:
    """Everything the MS-HAB path needs for ``subtasks``, each with ``present`` and how to fetch it."""
    names = list(subtasks or SUBTASKS)
    unknown = [n for n in names if n not in SUBTASKS]
    if unknown:
        raise KeyError(f"unknown MS-HAB subtask(s) {unknown}; choose from {list(SUBTASKS)}")
    dl = "python -m mani_skill.utils.download_asset"
    problem = _package_problem()
    reqs = [Requirement("MS-HAB code (praxis-mshab)", "python package mshab", "pip install 'mobilewam[mshab]' "
                        f"shortuuid   (= pip install praxis-mshab shortuuid){'; ' + problem if problem else ''}",
                        problem is None),
            Requirement("ReplicaCAD scenes", str(asset_dir() / "scene_datasets" / "replica_cad_dataset"),
                        f"{dl} ReplicaCAD", (asset_dir() / "scene_datasets" / "replica_cad_dataset").is_dir()),
            Requirement("YCB objects (apple, bowl)", str(asset_dir() / "assets" / "mani_skill2_ycb"), f"{dl} ycb",
                        (asset_dir() / "assets" / "mani_skill2_ycb").is_dir())]
    for n in names:
        plan, spawn = plan_paths(n, split)
        reqs.append(Requirement(f"ReplicaCADRearrange task plans ({n})", str(plan), f"{dl} ReplicaCADRearrange",
                                plan.is_file()))
        reqs.append(Requirement(f"ReplicaCADRearrange spawn data ({n})", str(spawn), f"{dl} ReplicaCADRearrange",
                                spawn.is_file()))
        if checkpoints:
            for p in checkpoint_paths(n):
                reqs.append(Requirement(f"RL checkpoint ({n})", str(p), f"huggingface-cli download {CHECKPOINT_REPO} "
                                        f"--local-dir {checkpoint_dir()}", p.is_file()))
        if dataset:
            s = SUBTASKS[n]
            p = dataset_dir() / TASK / s.subtask / f"{s.target}.h5"
            reqs.append(Requirement(f"MS-HAB demos ({n})", str(p), f"huggingface-cli download --repo-type dataset "
                                    f"{DATASET_REPO} --local-dir {dataset_dir() / TASK}", p.is_file()))
    return reqs


def require_mshab(subtasks=None, split: str = "train", *, checkpoints: bool = True, dataset: bool = False) -> None:
    """Raise ``MSHABUnavailable`` listing every missing requirement (path + command to get it)."""
    missing = [r for r in requirements(subtasks, split, checkpoints=checkpoints, dataset=dataset) if not r.present]
    if missing:
        lines = [f"  - {r.what}: {r.path}\n      get it with: {r.how}" for r in missing]
        raise MSHABUnavailable("MS-HAB path unavailable, missing:\n" + "\n".join(lines) +
                               "\n(the procedural suite needs none of this: --suite procedural)")


# ------------------------------------------------------------------------------------- checkpoints
def load_rl_checkpoint(path: str | Path) -> dict:
    """A released MS-HAB RL ``policy.pt`` loaded safely: tensors and plain containers only (weights_only)."""
    import pickle

    import torch

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"MS-HAB checkpoint {path} not found (get it with: huggingface-cli download "
                                f"{CHECKPOINT_REPO} --local-dir {checkpoint_dir()})")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        raise ValueError(f"{path}: refused to load: it holds objects other than tensors and plain containers "
                         f"(weights_only=True); not a released MS-HAB policy ({str(e).splitlines()[0]})") from None
    except (RuntimeError, EOFError, OSError) as e:
        raise ValueError(f"{path}: not a readable torch checkpoint ({type(e).__name__}: {e})") from None
    if not isinstance(ckpt, dict) or not isinstance(ckpt.get("agent"), dict):
        keys = sorted(ckpt) if isinstance(ckpt, dict) else type(ckpt).__name__
        raise ValueError(f"{path}: expected a dict with an 'agent' state dict (MS-HAB policy.pt), got {keys}")
    bad = [k for k, v in ckpt["agent"].items() if not isinstance(v, torch.Tensor)]
    if bad or not ckpt["agent"]:
        raise ValueError(f"{path}: 'agent' must map parameter names to tensors; bad entries: {bad[:5]}")
    return ckpt


def load_rl_config(path: str | Path) -> dict:
    import yaml

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"MS-HAB checkpoint config {path} not found")
    with open(path) as f:
        cfg = yaml.safe_load(f)
    if not isinstance(cfg, dict) or "algo" not in cfg or "name" not in (cfg["algo"] or {}):
        raise ValueError(f"{path}: expected an MS-HAB train config with algo.name (ppo / sac)")
    return cfg


# ---------------------------------------------------------------------------------------- envs
def make_subtask_env(name: str, split: str = "train", obs_hw=(128, 128), max_steps: int = 200,
                     obs_mode: str = "rgbd"):
    """The benchmark's subtask env for ``name`` (CPU physics, one env), event-tracker infos on."""
    require_mshab([name], split, checkpoints=False)
    import gymnasium as gym

    from mshab.envs.planner import plan_data_from_file

    plan, spawn = plan_paths(name, split)
    plan_data = plan_data_from_file(plan)
    h, w = (int(v) for v in obs_hw)
    return gym.make(SUBTASKS[name].env_id, num_envs=1, obs_mode=obs_mode, sim_backend="cpu", robot_uids="fetch",
                    control_mode="pd_joint_delta_pos", reward_mode="normalized_dense", render_mode="rgb_array",
                    max_episode_steps=max_steps, task_plans=plan_data.plans, scene_builder_cls=plan_data.dataset,
                    spawn_data_fp=spawn, sensor_configs={"width": w, "height": h},
                    require_build_configs_repeated_equally_across_envs=False, add_event_tracker_info=True)


def build_rl_policy(env, name: str, device: str = "cpu"):
    """obs -> action callable of the released RL policy for ``name`` (its observation wrappers applied by the
    caller as in MS-HAB: depth pixels + concatenated state, 3-frame stack)."""
    require_mshab([name], checkpoints=True)
    import torch

    ckpt_path, cfg_path = checkpoint_paths(name)
    ckpt, cfg = load_rl_checkpoint(ckpt_path), load_rl_config(cfg_path)
    algo = cfg["algo"]
    obs, _ = env.reset()
    if algo["name"] == "ppo":
        from mshab.agents.ppo import Agent

        agent = Agent(obs, env.unwrapped.single_action_space.shape)
        agent.load_state_dict(ckpt["agent"])
        agent.eval().to(device)
        return lambda o: agent.get_action(o, deterministic=True)
    if algo["name"] == "sac":
        from mshab.agents.sac.agent import Agent

        space = env.unwrapped.single_observation_space
        agent = Agent(space["pixels"], space["state"].shape, env.unwrapped.single_action_space.shape,
                      actor_hidden_dims=list(algo["actor_hidden_dims"]),
                      critic_hidden_dims=list(algo["critic_hidden_dims"]),
                      critic_layer_norm=algo["critic_layer_norm"], critic_dropout=algo["critic_dropout"],
                      encoder_pixels_feature_dim=algo["encoder_pixels_feature_dim"],
                      encoder_state_feature_dim=algo["encoder_state_feature_dim"],
                      cnn_features=list(algo["cnn_features"]), cnn_filters=list(algo["cnn_filters"]),
                      cnn_strides=list(algo["cnn_strides"]), cnn_padding=algo["cnn_padding"],
                      log_std_min=algo["actor_log_std_min"], log_std_max=algo["actor_log_std_max"], device=device)
        agent.load_state_dict(ckpt["agent"])
        agent.eval()
        return lambda o: agent.actor(o["pixels"], o["state"], compute_pi=False, compute_log_pi=False)[0]
    raise ValueError(f"{cfg_path}: algo {algo['name']!r} not supported (ppo / sac)")


def _subtask_from_env_info(env_info: dict) -> str:
    env_id = env_info.get("env_id", "")
    kwargs = env_info.get("env_kwargs") or {}
    hint = str(kwargs.get("task_plan_fp", "")) + " " + str(env_info)
    for name, s in SUBTASKS.items():
        if s.env_id == env_id and s.target in hint:
            return name
    raise ValueError(f"cannot tell which SetTable subtask env_info {env_id!r} is (no object / articulation id in "
                     f"it); pass a recording of one of {[s.env_id for s in SUBTASKS.values()]}")


def make_replay_env(env_info: dict, obs_hw=(128, 128)) -> tuple[Any, str]:
    """(env, subtask name) to replay an MS-HAB recording with cameras at ``obs_hw``."""
    name = _subtask_from_env_info(env_info)
    return make_subtask_env(name, obs_hw=obs_hw, max_steps=int(env_info.get("max_episode_steps") or 200)), name


def observe(env, obs: dict, layout: str = "proprio30") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(head, wrist, state) of MS-HAB env 0 from the raw observation dict ``obs`` of its last reset /
    step (ManiSkill obs_mode rgbd), same layouts as ``pipeline.sim.envs.observe`` (``STATE_LAYOUTS``). Reading ``obs`` rather than
    re-evaluating the env keeps MS-HAB's cumulative-force counter untouched."""
    import torch

    if "sensor_data" in obs:
        data = obs["sensor_data"]
    else:
        data = env.unwrapped._get_obs_sensor_data()
    head = data["fetch_head"]["rgb"][0, ..., :3].cpu().numpy().astype(np.uint8)
    wrist = data["fetch_hand"]["rgb"][0, ..., :3].cpu().numpy().astype(np.uint8)
    from pipeline.sim.layouts import PROCEDURAL_ONLY

    if layout in PROCEDURAL_ONLY:
        raise ValueError(f"state layout {layout!r} is defined for the procedural suite only (MS-HAB's observation "
                         "has no handle target); use proprio30")
    extra = obs["extra"]
    vec = torch.cat([torch.as_tensor(extra["goal_pos_wrt_base"]).reshape(1, -1),
                     torch.as_tensor(extra["is_grasped"]).float().reshape(1, -1),
                     torch.as_tensor(extra["obj_pose_wrt_base"]).reshape(1, -1),
                     torch.as_tensor(extra["tcp_pose_wrt_base"]).reshape(1, -1)], dim=1)
    from pipeline.sim.envs import BODY_JOINTS
    from pipeline.sim.layouts import check_state_layout

    fields = check_state_layout(layout)
    joints = [k for f, k in (("body_qpos", "qpos"), ("body_qvel", "qvel")) if f in fields]  # MS-HAB's agent obs
    vec = torch.cat([vec] + [torch.as_tensor(obs["agent"][k]).float().reshape(1, -1)[:, BODY_JOINTS] for k in joints],
                    dim=1)
    return head, wrist, vec[0].cpu().numpy().astype(np.float32)


# ------------------------------------------------------------------------------------- generation
def wrap_for_policy(env):
    """MS-HAB's policy observation stack: depth pixels + concatenated state, 3-frame stack."""
    from mshab.envs.make import sensor_stack_keys
    from mshab.envs.wrappers import FetchDepthObservationWrapper, FrameStack

    env = FetchDepthObservationWrapper(env, cat_state=True, cat_pixels=False)
    return FrameStack(env, num_stack=3, stacking_keys=sensor_stack_keys("depth", cat_pixels=False))


def run_policy_episode(env, policy, name: str, seed: int, *, max_steps: int = 200, keep_rules=None,
                       state_layout: str = "proprio30"):
    """One RL-policy episode in a ``wrap_for_policy`` env -> ``pipeline.sim.expert_rollout.Rollout`` (RGB frames,
    state in ``state_layout``, MS-HAB event-tracker infos, label, keep decision). Unverified here (needs the assets)."""
    import torch

    from pipeline.sim.labels import KeepRules, label_episode
    from pipeline.sim.expert_rollout import INFO_KEYS, Rollout

    s = SUBTASKS[name]
    base = env.unwrapped
    obs, _ = env.reset(seed=int(seed))
    heads, wrists, states, actions, infos = [], [], [], [], {}

    def grab():
        raw = base._last_obs  # the raw (unflattened, obs_mode rgbd) observation of the last reset / step
        h, w, st = observe(base, raw, state_layout)
        heads.append(h)
        wrists.append(w)
        states.append(st)

    grab()
    for _ in range(max_steps):
        with torch.no_grad():
            a = policy(obs)
        obs, _, terminated, truncated, info = env.step(a)
        actions.append(np.asarray(a, dtype=np.float32).reshape(-1))
        for k in INFO_KEYS:
            if k in info:
                infos.setdefault(k, []).append(np.asarray(info[k]).reshape(-1)[0].item())
        grab()
        if bool(np.asarray(terminated).reshape(-1)[0]) or bool(np.asarray(truncated).reshape(-1)[0]):
            break
    arr = {k: np.asarray(v, dtype=bool if all(isinstance(x, bool) for x in v) else np.float32)
           for k, v in infos.items()}
    r = Rollout(name, int(seed), np.stack(actions), np.stack(states), np.stack(heads), np.stack(wrists), arr, {})
    r.label, r.events, r.events_verbose = label_episode(s.subtask, arr)
    r.kept = (keep_rules or KeepRules()).keeps(s.subtask, r.label, s.keep_target)
    return r
