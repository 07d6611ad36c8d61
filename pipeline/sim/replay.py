"""Replay recorded trajectories (.h5 + .json, ManiSkill format) to re-render observations at a new size.

``replay(h5_path, obs_hw=(H, W))`` rebuilds the recording's env from its ``env_info`` (``env_id``,
``env_kwargs``) with the cameras at ``obs_hw``, resets each episode with its ``reset_kwargs`` (procedural
episodes on a freshly built scene, as generated), replays the recorded actions (CPU physics: action replay is
exact) and yields one ``mobilewam.types.Episode`` per episode with the re-rendered head / wrist frames
(observation before each action) and the state in the recording's layout (``env_info['state_layout']``;
recordings that name none are the older 18-D ``mshab18``), or ``state_layout`` when given. ``check=True``
compares the replayed success signal with the recorded one and raises on divergence (a changed env or library version).

Procedural env ids (``MW-*``) need nothing else; MS-HAB env ids go through ``pipeline.sim.mshab`` (praxis-mshab
plus the ReplicaCAD assets; a clear error says what is missing).
"""
from __future__ import annotations

from typing import Iterator

import numpy as np

from mobilewam.types import Episode
from pipeline.sim.trajectory import iter_trajectories, load_json


def _procedural_env(env_info: dict, obs_hw):
    import gymnasium as gym

    import pipeline.sim.envs  # noqa: F401  (registers the MW-* env ids)

    kwargs = dict(env_info.get("env_kwargs") or {})
    kwargs["obs_hw"] = tuple(obs_hw)
    kwargs.pop("render_mode", None)
    return gym.make(env_info["env_id"], render_mode="rgb_array",
                    max_episode_steps=env_info.get("max_episode_steps"), **kwargs)


def replay(h5_path: str, obs_hw=(128, 128), *, json_path: str | None = None, check: bool = True,
           limit: int | None = None, state_layout: str | None = None) -> Iterator[Episode]:
    """Yield re-rendered ``Episode`` objects for the episodes of ``h5_path``; see the module docstring."""
    import os

    json_path = json_path or os.path.splitext(h5_path)[0] + ".json"
    doc = load_json(json_path)
    env_info = doc["env_info"]
    if env_info is None or "env_id" not in env_info:
        raise ValueError(f"{json_path}: env_info has no env_id; cannot rebuild the environment to replay")
    env_id = env_info["env_id"]
    layout = state_layout or env_info.get("state_layout") or "mshab18"
    if env_id.startswith("MW-"):
        from pipeline.sim import envs as E

        env, procedural = _procedural_env(env_info, obs_hw), True
        subtask = env.unwrapped.SUBTASK
        instruction = E.SPECS[subtask].instruction
    else:
        from pipeline.sim import mshab

        env, subtask = mshab.make_replay_env(env_info, obs_hw)
        procedural, instruction = False, mshab.SUBTASKS[subtask].instruction
    for n, (ep, traj) in enumerate(iter_trajectories(h5_path, json_path)):
        if limit is not None and n >= limit:
            break
        yield _replay_one(env, ep, traj, subtask, instruction, procedural, check, h5_path, layout)
    env.close()


def _replay_one(env, ep: dict, traj: dict, subtask: str, instruction: str, procedural: bool, check: bool,
                where: str, layout: str) -> Episode:
    from pipeline.sim import envs as E

    reset_kwargs = dict(ep.get("reset_kwargs") or {})
    if "seed" not in reset_kwargs and "episode_seed" in ep:
        reset_kwargs["seed"] = ep["episode_seed"]
    if procedural:
        reset_kwargs["options"] = {**(reset_kwargs.get("options") or {}), "reconfigure": True}
    obs, _ = env.reset(**reset_kwargs)
    actions = np.asarray(traj["actions"], dtype=np.float32)
    heads, wrists, states, success = [], [], [], []
    for a in actions:
        h, w, s = E.observe(env, layout=layout) if procedural else _mshab_observe(env, obs, layout)
        heads.append(h)
        wrists.append(w)
        states.append(s)
        obs, _, _, _, info = env.step(a)
        success.append(bool(np.asarray(info["success"]).reshape(-1)[0]))
    if check and "success" in traj:
        rec = np.asarray(traj["success"], dtype=bool).reshape(-1)
        if rec.shape != (len(success),) or not np.array_equal(rec, np.asarray(success)):
            raise ValueError(f"{where}: episode {ep.get('episode_id')} replays differently from the recording "
                             f"(success signal differs); the env or library changed since it was recorded")
    eid = str(ep.get("mw_episode_id") or f"{subtask}-replay{int(ep.get('episode_id', 0)):07d}").replace(".", "_")
    labels = np.asarray(traj["expert_actions"], dtype=np.float32) if "expert_actions" in traj else actions  # DART
    return Episode(episode_id=eid, head_rgb=np.stack(heads), wrist_rgb=np.stack(wrists), actions=labels,
                   state=np.stack(states), instruction=instruction, source="sim", robot="fetch",
                   events={k: ep[k] for k in ("label", "events", "kept") if k in ep},
                   meta={"subtask": subtask, "replayed_from": where, "episode_id": ep.get("episode_id")})


def _mshab_observe(env, obs, layout):
    from pipeline.sim import mshab

    return mshab.observe(env, obs, layout)
