"""In-process generation: ManiSkill trajectory files, replay, resume + same seed -> same episode, MS-HAB guards."""
from __future__ import annotations

import json
import os
import pickle

import h5py
import numpy as np
import pytest
import torch

from pipeline.sim import mshab
from pipeline.sim.generate import GenSettings, generate
from pipeline.sim.replay import replay
from pipeline.sim.trajectory import iter_trajectories, staged_record

SUB = "pick_bowl"


def settings(out: str, **kw) -> GenSettings:
    base = dict(out_dir=out, subtasks=[SUB], episodes=1, seed=5, obs_hw=(16, 16), shards=False)
    return GenSettings(**{**base, **kw})


@pytest.fixture(scope="module")
def run_a(tmp_path_factory):
    """One generation (no Ray, no shards) shared by the tests below."""
    out = str(tmp_path_factory.mktemp("run_a"))
    return out, generate(settings(out), progress=False)


def _arrays(out: str) -> dict:
    (ep, tr), = iter_trajectories(os.path.join(out, "trajectories", f"{SUB}.h5"))
    return {"label": ep["label"], "events": ep["events"], "actions": tr["actions"], "success": tr["success"],
            "state": tr["obs"]["extra"]["state"], "head": tr["obs"]["sensor_data"]["fetch_head"]["rgb"],
            "wrist": tr["obs"]["sensor_data"]["fetch_hand"]["rgb"]}


@pytest.mark.slow
def test_trajectory_file_is_maniskill_format(run_a):
    a = run_a[0]
    doc = json.load(open(os.path.join(a, "trajectories", f"{SUB}.json")))
    assert doc["env_info"]["env_id"] == "MW-PickBowl-v0" and doc["env_info"]["env_kwargs"]["obs_hw"] == [16, 16]
    ep = doc["episodes"][0]
    assert ep["episode_id"] == 0 and ep["episode_seed"] == 5 and ep["reset_kwargs"] == {"seed": 5}
    assert ep["control_mode"] == "pd_joint_delta_pos" and ep["label"] and isinstance(ep["events"], list)
    with h5py.File(os.path.join(a, "trajectories", f"{SUB}.h5"), "r") as f:
        T = f["traj_0/actions"].shape[0]
        assert ep["elapsed_steps"] == T
        assert f["traj_0/obs/sensor_data/fetch_head/rgb"].shape == (T + 1, 16, 16, 3)
        assert f["traj_0/env_states/articulations/fetch"].shape[0] == T + 1
        assert f["traj_0/infos/robot_cumulative_force"].shape == (T,)
    labels = json.load(open(os.path.join(a, "labels.json")))
    assert labels["summary"]["per_subtask"][SUB]["episodes"] == 1 and not run_a[1]["errors"]


@pytest.mark.slow
def test_replay_rerenders_at_another_resolution(run_a):
    path = os.path.join(run_a[0], "trajectories", f"{SUB}.h5")
    (ep_rec, tr), = iter_trajectories(path)
    ep, = list(replay(path, obs_hw=(24, 32)))
    T = len(tr["actions"])
    assert ep.head_rgb.shape == (T, 24, 32, 3) and ep.wrist_rgb.shape == (T, 24, 32, 3)
    assert np.array_equal(ep.actions, tr["actions"])
    np.testing.assert_array_equal(ep.state, tr["obs"]["extra"]["state"][:T])  # action replay is exact
    assert ep.instruction == "pick the bowl from the counter" and ep.events["label"] == ep_rec["label"]


@pytest.mark.slow
def test_resume_and_same_seed_same_episode(run_a):
    """A finished run resumes to a no-op; an episode lost before its commit record is redone by a fresh
    worker (new env, new scene) and comes out identical: actions, state, both cameras, labels."""
    a = run_a[0]
    before = _arrays(a)
    again = generate(settings(a), progress=False)
    assert again["timing"]["episodes_run"] == 0
    stage = settings(a).stage_dir
    with open(os.path.join(stage, f"{SUB}-s0000005.h5.tmp.999"), "wb") as f:  # debris of a killed writer
        f.write(b"partial")
    os.remove(os.path.join(stage, f"{SUB}-s0000005.json"))  # as if killed before the commit record
    assert staged_record(stage, f"{SUB}-s0000005") is None
    redo = generate(settings(a), progress=False)
    assert redo["timing"]["episodes_run"] == 1 and redo["summary"] == run_a[1]["summary"]
    after = _arrays(a)
    assert (after["label"], after["events"]) == (before["label"], before["events"])
    for key in ("actions", "success", "state", "head", "wrist"):
        assert np.array_equal(after[key], before[key]), key
    doc = json.load(open(os.path.join(a, "trajectories", f"{SUB}.json")))
    assert [e["mw_episode_id"] for e in doc["episodes"]] == [f"{SUB}-s0000005"]  # exactly once


def test_mshab_missing_assets_are_named(tmp_path, monkeypatch):
    monkeypatch.setenv("MS_ASSET_DIR", str(tmp_path))
    reqs = mshab.requirements(["open_fridge"], checkpoints=True)
    missing = {r.what for r in reqs if not r.present}
    assert "ReplicaCAD scenes" in missing and "RL checkpoint (open_fridge)" in missing
    with pytest.raises(mshab.MSHABUnavailable) as e:
        mshab.require_mshab(["open_fridge"], checkpoints=True)
    msg = str(e.value)
    assert "download_asset ReplicaCAD" in msg and "task_plans/set_table/open/train/fridge.json" in msg
    assert "huggingface-cli download arth-shukla/mshab_checkpoints" in msg
    with pytest.raises(mshab.MSHABUnavailable):
        generate(GenSettings(out_dir=str(tmp_path / "o"), suite="mshab", subtasks=["open_fridge"]), progress=False)


class _Evil:
    def __reduce__(self):
        return (os.system, ("echo pwned",))


def test_rl_checkpoint_loading_is_safe(tmp_path):
    good = tmp_path / "policy.pt"
    torch.save({"agent": {"actor.weight": torch.zeros(2, 3)}, "step": 7}, good)
    ckpt = mshab.load_rl_checkpoint(good)
    assert ckpt["agent"]["actor.weight"].shape == (2, 3)
    evil = tmp_path / "evil.pt"
    with open(evil, "wb") as f:
        pickle.dump({"agent": _Evil()}, f)
    with pytest.raises(ValueError, match="refused to load"):
        mshab.load_rl_checkpoint(evil)
    no_agent = tmp_path / "other.pt"
    torch.save({"model": {"w": torch.zeros(1)}}, no_agent)
    with pytest.raises(ValueError, match="'agent'"):
        mshab.load_rl_checkpoint(no_agent)
    with pytest.raises(FileNotFoundError, match="huggingface-cli"):
        mshab.load_rl_checkpoint(tmp_path / "absent.pt")


def test_cli_and_job_parse_into_settings(tmp_path):
    from jobs.gen_sim import build_parser as job_parser
    from jobs.cli import build_parser
    from jobs.gen_sim import settings_from_args

    args = build_parser().parse_args(["data", "gen-sim", "--subtask", "pick_bowl,open_drawer", "--episodes", "3",
                                      "--workers", "2", "--out", str(tmp_path), "--obs-hw", "64x96"])
    s = settings_from_args(args)
    assert s.subtasks == ["pick_bowl", "open_drawer"] and s.episodes == 3 and s.obs_hw == (64, 96)
    assert args.workers == 2 and callable(args.func)
    job = settings_from_args(job_parser().parse_args(["--output", str(tmp_path)]))  # the RayJob's entrypoint
    assert len(job.subtasks) == 7 and job.episodes == 1000
    with pytest.raises(ValueError, match="unknown subtask"):
        settings_from_args(build_parser().parse_args(["data", "gen-sim", "--subtask", "juggle", "--out", "x"]))


@pytest.mark.slow
def test_dart_noise_and_settle_steps_record_expert_labels_and_replay(tmp_path):
    out = str(tmp_path / "dart")
    rep = generate(settings(out, action_noise=0.05, settle_steps=4), progress=False)
    assert not rep["errors"]
    (ep, tr), = iter_trajectories(os.path.join(out, "trajectories", f"{SUB}.h5"))
    executed, labels = tr["actions"], tr["expert_actions"]
    assert executed.shape == labels.shape and np.abs(executed - labels)[:-4, [0, 1, 11, 12]].mean() > 0.02
    assert np.array_equal(executed[:, 7], labels[:, 7])  # the gripper is never perturbed
    assert np.abs(executed).max() <= 1.0
    # the closed-loop expert recovers from the perturbations: the episode still succeeds and is kept
    assert ep["success_once"] and ep["kept"]
    # settle steps: after the first success, 4 more steps of the expert holding still (no noise), success held
    assert tr["success"][-5:].all() and not tr["success"][:-5].any()
    assert np.array_equal(executed[-4:], labels[-4:]) and np.abs(labels[-4:, 11:]).max() == 0.0
    # the recorded (executed) actions replay to the same episode; the replayed Episode carries the expert labels
    eps = list(replay(os.path.join(out, "trajectories", f"{SUB}.h5"), obs_hw=(16, 16)))
    assert np.array_equal(eps[0].actions, labels)
    # same seed, same noise
    out2 = str(tmp_path / "dart2")
    generate(settings(out2, action_noise=0.05, settle_steps=4), progress=False)
    (_, tr2), = iter_trajectories(os.path.join(out2, "trajectories", f"{SUB}.h5"))
    assert np.array_equal(tr2["actions"], executed) and np.array_equal(tr2["expert_actions"], labels)
    with pytest.raises(ValueError, match="action_noise"):
        settings(out, action_noise=1.5)
    with pytest.raises(ValueError, match="settle_steps"):
        settings(out, settle_steps=-1)


def test_resume_under_other_generation_settings_is_refused(run_a):
    """The staged episodes were made with max_steps 200, 16x16 cameras and no noise: a re-run asking for others
    would reuse them as they are (and label them with the new settings); it is refused, naming each."""
    a = run_a[0]
    with pytest.raises(ValueError, match=r"other settings \(obs_hw \[16, 16\] -> \[32, 32\]; max_steps 200 -> "
                                         r"60; action_noise 0.0 -> 0.2\)"):
        generate(settings(a, obs_hw=(32, 32), max_steps=60, action_noise=0.2), progress=False)
    assert json.load(open(os.path.join(a, "generation.json")))["max_steps"] == 200  # untouched


@pytest.mark.slow
def test_a_rerun_with_other_episodes_keeps_labels_and_trajectories_with_the_folder(run_a, tmp_path):
    """Episodes an earlier run staged stay listed (the dataset's manifest keeps them): the 5 of run_a and the 6
    of this run both appear in trajectories and labels, while only this run's tasks can be missing."""
    import shutil

    out = str(tmp_path / "b")
    shutil.copytree(run_a[0], out)
    rep = generate(settings(out, seed=6), progress=False)
    assert rep["timing"]["episodes_run"] == 1 and not rep["missing"]
    assert [e["episode"] for e in rep["episodes"]] == [f"{SUB}-s0000005", f"{SUB}-s0000006"]
    doc = json.load(open(os.path.join(out, "trajectories", f"{SUB}.json")))
    assert [e["mw_episode_id"] for e in doc["episodes"]] == [f"{SUB}-s0000005", f"{SUB}-s0000006"]
    assert rep["summary"]["episodes"] == 2
