"""Generation as a local-Ray job on 2 workers: a worker SIGKILLed mid-episode (from the test, by the pid the Ray
state API gives) is replaced, every episode ends up exactly once (trajectories, shards, manifest), the kept set equals an in-process reference, and the training
loader reads the shards."""
from __future__ import annotations

import json
import os
import time

import numpy as np
import pytest

from faults import ActorKiller
from pipeline.manifest import load_manifest, verify
from pipeline.sim import envs as E
from pipeline.sim import layouts as L
from pipeline.sim.experts import scripted_expert
from pipeline.sim.generate import GenSettings, generate
from pipeline.sim.expert_rollout import episode_id_for, run_episode
from pipeline.sim.trajectory import iter_trajectories

SUB = "pick_bowl"
SEEDS = (0, 1, 2, 3)  # 4 episodes on 2 workers: both are busy when the first one finishes (the kill)


@pytest.mark.slow
def test_two_worker_generation_with_a_killed_worker(ray_session, tmp_path):
    out = str(tmp_path / "sim")
    s = GenSettings(out_dir=out, subtasks=[SUB], episodes=len(SEEDS), seed=SEEDS[0], obs_hw=(32, 32),
                    image_hw=(64, 128))
    stage = s.stage_dir
    killer = ActorKiller("SimWorker", lambda: os.path.isdir(stage) and any(
        f.endswith(".json") for f in os.listdir(stage)))
    killer.start()
    report = generate(s, workers=2, use_ray=True, progress=False)
    killer.stop()
    killer.join()
    assert killer.killed is not None, "the worker was not killed"
    assert report["retries"] >= 1 and not report["errors"] and not report["missing"], report

    # every episode exactly once in the merged trajectory file, seed order
    doc = json.load(open(os.path.join(out, "trajectories", f"{SUB}.json")))
    ids = [e["mw_episode_id"] for e in doc["episodes"]]
    assert ids == [episode_id_for(SUB, k) for k in SEEDS]

    # same episodes as an in-process reference run (no rendering: physics does not depend on the cameras)
    env = E.make_env(SUB)
    ref = {episode_id_for(SUB, k): run_episode(env, scripted_expert(SUB), SUB, k, render=False) for k in SEEDS}
    env.close()
    h5 = os.path.join(out, "trajectories", f"{SUB}.h5")
    for ep, traj in iter_trajectories(h5):
        r = ref[ep["mw_episode_id"]]
        assert np.array_equal(traj["actions"], r.actions), ep["mw_episode_id"]
        assert (ep["label"], ep["kept"]) == (r.label, r.kept)
    kept = sorted(i for i, r in ref.items() if r.kept)
    assert kept, "the reference run kept no episode: nothing to shard"

    # shards: valid, one record per kept episode, dropped ones listed as skipped with their reason
    v = verify(out)
    assert v["ok"], v["errors"]
    m = load_manifest(out)
    assert sorted(e["episode"] for e in m["episodes"]) == kept
    assert sorted(r["episode"] for r in m["skipped"]) == sorted(set(ref) - set(kept))
    assert all("label" in r["reason"] for r in m["skipped"])
    assert m["action_dim"] == 13 and m["state_dim"] == L.STATE_DIM and m["source"] == "sim"

    # the training loader reads them with the debug model preset
    from mobilewam.config import get_preset
    from training.data import make_loader, open_dataset, resolve_model_config, to_batch

    info = open_dataset(out)
    cfg = resolve_model_config(get_preset("debug"), info)
    batch = to_batch(next(iter(make_loader(info, cfg, micro_batch=2, rank=0, world_size=1, start_sample=0,
                                           seed=0))))
    assert tuple(batch.latents.shape) == (2, 48, 1 + cfg.n_future, *cfg.latent_hw)
    assert tuple(batch.actions.shape) == (2, cfg.action_tokens, 13) and tuple(batch.state.shape) == (2, L.STATE_DIM)
    assert np.isfinite(batch.actions.numpy()).all()

    # resuming the finished run does nothing and changes nothing
    again = generate(s, workers=2, use_ray=True, progress=False)
    assert again["timing"]["episodes_run"] == 0 and verify(out)["ok"]


@pytest.mark.slow
def test_more_workers_than_the_cluster_holds_start_as_they_fit(ray_session, tmp_path):
    """3 workers on a 2-CPU Ray (1 CPU each): the ones that fit take every episode; the third never starts and
    the run still ends (it waited for all three warm-ups, forever). Whether the second one finishes its warm-up
    before the first has run the short episodes is a race: one or two start, never three."""
    s = GenSettings(out_dir=str(tmp_path / "sim"), subtasks=[SUB], episodes=3, seed=0, obs_hw=(16, 16),
                    max_steps=10, shards=False)
    report = generate(s, workers=3, use_ray=True, progress=False)
    assert 1 <= report["timing"]["workers_started"] <= 2 and report["timing"]["episodes_run"] == 3
    assert not report["errors"] and not report["missing"]


def test_sim_workers_ask_a_gpu_share_only_to_encode_with_a_real_vae(ray_session, tmp_path):
    """A debug-VAE or --no-shards run never asks for a GPU (it used to take one per worker wherever the cluster
    had any, so 64 workers waited for 64 GPUs); a real-VAE run asks gpus / workers each, at most 1."""
    from pipeline.sim.generate import _ray_actor_cls

    def opts(**kw):
        return _ray_actor_cls(32, GenSettings(out_dir=str(tmp_path), **kw), 512)._default_options

    assert opts()["num_gpus"] == 0 and opts(vae="/models/wan", shards=False)["num_gpus"] == 0
    assert opts(vae="/models/wan")["num_gpus"] == 32 / 512
    assert _ray_actor_cls(8, GenSettings(out_dir=str(tmp_path), vae="/models/wan"), 2)._default_options[
        "num_gpus"] == 1.0


@pytest.mark.slow
def test_a_replacement_worker_that_dies_while_warming_up_is_replaced_in_turn(ray_session, tmp_path):
    """One worker, killed after its first episode; its replacement killed again during its warm-up (a node lost
    twice): a third worker finishes the run (the second death escaped as a traceback, retries left or not)."""
    s = GenSettings(out_dir=str(tmp_path / "sim"), subtasks=[SUB], episodes=2, seed=0, obs_hw=(16, 16),
                    max_steps=10, shards=False)
    stage = s.stage_dir
    first = ActorKiller("SimWorker", lambda: os.path.isdir(stage) and any(
        f.endswith(".json") for f in os.listdir(stage)))
    second = ActorKiller("SimWorker", lambda: first.killed is not None and time.monotonic() > first.killed["t"] + 3.0)
    first.start()
    second.start()
    report = generate(s, workers=1, use_ray=True, progress=False)
    for k in (first, second):
        k.stop()
        k.join()
    assert first.killed is not None and second.killed is not None
    assert not report["errors"] and not report["missing"] and report["summary"]["episodes"] == 2, report
