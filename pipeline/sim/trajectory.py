"""ManiSkill trajectory files (.h5 + .json) for generated episodes: per-episode staging files, merge, read.

Layout of one episode group ``traj_{i}`` (ManiSkill's ``RecordEpisode`` conventions, T actions):
  actions (T, 13) float32; terminated / truncated / success / fail (T,) bool; rewards (T,) float32;
  env_states/actors/<name> (T + 1, 13), env_states/articulations/<name> (T + 1, 13 + 2 dof);
  obs/sensor_data/fetch_head/rgb, obs/sensor_data/fetch_hand/rgb (T + 1, H, W, 3) uint8 (when rendered);
  obs/extra/state (T + 1, 18) float32 (the MS-HAB-style state, ``pipeline.sim.layouts.STATE_LAYOUT``);
  infos/<key> (T,) the per-step values the event labels are computed from.
The JSON holds ``env_info`` (env_id, env_kwargs, max_episode_steps: enough for ManiSkill's
``replay_trajectory`` once ``pipeline.sim.envs`` is imported), and per episode: episode_id, episode_seed,
reset_kwargs, control_mode, elapsed_steps, success, label, events, events_verbose, kept, and our id.

Generation writes one staging pair per episode (``stage/{episode}.h5`` then ``stage/{episode}.json``, each
atomically: the JSON is the commit record, written last) so workers never share a file and a killed run
loses at most the episode in flight; ``merge`` then builds ``{subtask}.h5`` / ``{subtask}.json`` in seed order.
"""
from __future__ import annotations

import json
import os
from typing import Any, Iterator

import h5py
import numpy as np

from mobilewam.runtime.files import atomic_path, atomic_write_json, jsonable

CONTROL_MODE = "pd_joint_delta_pos"


def _write_tree(group: h5py.Group, tree: dict, compress: bool) -> None:
    for k, v in tree.items():
        if isinstance(v, dict):
            _write_tree(group.create_group(k, track_order=True), v, compress)
        else:
            arr = np.asarray(v)
            big = compress and arr.ndim >= 3
            group.create_dataset(k, data=arr, compression="gzip" if big else None,
                                 compression_opts=4 if big else None)


def _read_tree(node) -> dict:
    return {k: _read_tree(v) if isinstance(v, h5py.Group) else v[()] for k, v in node.items()}


def write_staging(rollout, stage_dir: str, env_info: dict, *, episode_id: str, store_obs: bool = True) -> dict:
    """Write one rollout as ``stage_dir/{episode_id}.h5`` + ``.json`` (atomic, JSON last); returns the record."""
    os.makedirs(stage_dir, exist_ok=True)
    h5_path = os.path.join(stage_dir, f"{episode_id}.h5")
    T = rollout.steps
    succ = rollout.success
    fail = np.asarray(rollout.infos.get("fail", np.zeros(T, bool)), bool)
    tree: dict[str, Any] = {
        # what the env executed (so ManiSkill's replay reproduces the episode); the expert's labels beside them
        "actions": (rollout.actions if rollout.executed is None else rollout.executed).astype(np.float32),
        "terminated": succ | fail, "truncated": (np.arange(T) == T - 1) & ~(succ | fail),
        "success": succ, "fail": fail, "rewards": succ.astype(np.float32),
        "env_states": rollout.env_states,
        "infos": {k: np.asarray(v) for k, v in rollout.infos.items()},
        "obs": {"extra": {"state": rollout.state.astype(np.float32)}},
    }
    if rollout.executed is not None:
        tree["expert_actions"] = rollout.actions.astype(np.float32)
    if store_obs and rollout.head is not None:
        tree["obs"]["sensor_data"] = {"fetch_head": {"rgb": rollout.head}, "fetch_hand": {"rgb": rollout.wrist}}
    with atomic_path(h5_path) as tmp:
        with h5py.File(tmp, "w", track_order=True) as f:
            _write_tree(f.create_group("traj_0", track_order=True), tree, compress=True)
    record = jsonable({
        "mw_episode_id": episode_id, "episode_seed": rollout.seed, "reset_kwargs": {"seed": rollout.seed},
        "control_mode": CONTROL_MODE, "elapsed_steps": T, "success": rollout.success_once,
        "success_once": rollout.success_once, "success_at_end": rollout.success_at_end,
        "first_success_step": rollout.first_success_step, "label": rollout.label, "events": rollout.events,
        "events_verbose": rollout.events_verbose, "kept": rollout.kept, "expert_failure": rollout.failure,
        "subtask": rollout.subtask, "info": {"success": rollout.success_at_end, "fail": bool(fail[-1])},
        "has_obs": bool(store_obs and rollout.head is not None), "env_info": env_info,
        "seconds": round(rollout.seconds, 3),
    })
    atomic_write_json(os.path.join(stage_dir, f"{episode_id}.json"), record)
    return record


def staged_record(stage_dir: str, episode_id: str) -> dict | None:
    """The committed staging record of ``episode_id`` (None if absent or its .h5 is missing)."""
    path = os.path.join(stage_dir, f"{episode_id}.json")
    if not os.path.exists(path) or not os.path.exists(os.path.join(stage_dir, f"{episode_id}.h5")):
        return None
    with open(path) as f:
        try:
            return json.load(f)
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}: corrupt staging record ({e}); delete it to regenerate the episode") from e


def read_staged(stage_dir: str, episode_id: str) -> dict:
    """The staged episode's arrays (``traj_0`` tree) plus its record under ``"record"``."""
    rec = staged_record(stage_dir, episode_id)
    if rec is None:
        raise FileNotFoundError(f"{stage_dir}: no committed staging files for episode {episode_id}")
    with h5py.File(os.path.join(stage_dir, f"{episode_id}.h5"), "r") as f:
        tree = _read_tree(f["traj_0"])
    tree["record"] = rec
    return tree


def merge(stage_dir: str, episode_ids: list[str], out_h5: str, env_info: dict, *, source_desc: str = "") -> dict:
    """Build one ManiSkill ``out_h5`` + ``.json`` from staged episodes, ``traj_{i}`` in the given order."""
    out_json = os.path.splitext(out_h5)[0] + ".json"
    episodes = []
    with atomic_path(out_h5) as tmp:
        with h5py.File(tmp, "w", track_order=True) as out:
            for i, eid in enumerate(episode_ids):
                rec = staged_record(stage_dir, eid)
                if rec is None:
                    raise FileNotFoundError(f"{stage_dir}: episode {eid} was never staged")
                with h5py.File(os.path.join(stage_dir, f"{eid}.h5"), "r") as src:
                    src.copy(src["traj_0"], out, name=f"traj_{i}")
                ep = {k: v for k, v in rec.items() if k not in ("env_info", "seconds")}
                episodes.append({"episode_id": i, **ep})
    doc = {"env_info": env_info, "source_type": "scripted_expert",
           "source_desc": source_desc or "mobilewam procedural SetTable-like suite, scripted privileged experts",
           "episodes": episodes}
    atomic_write_json(out_json, doc)
    return doc


def load_json(path: str) -> dict:
    with open(path) as f:
        try:
            doc = json.load(f)
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}: not a valid trajectory JSON ({e})") from e
    for key in ("env_info", "episodes"):
        if key not in doc:
            raise ValueError(f"{path}: trajectory JSON lacks {key!r} (not a ManiSkill trajectory file)")
    return doc


def iter_trajectories(h5_path: str, json_path: str | None = None) -> Iterator[tuple[dict, dict]]:
    """Yield ``(episode record, traj tree)`` for every episode of a ManiSkill .h5 / .json pair."""
    json_path = json_path or os.path.splitext(h5_path)[0] + ".json"
    doc = load_json(json_path)
    with h5py.File(h5_path, "r") as f:
        for ep in doc["episodes"]:
            name = f"traj_{ep['episode_id']}"
            if name not in f:
                raise ValueError(f"{h5_path}: {name} listed in {json_path} is missing")
            yield ep, _read_tree(f[name])
