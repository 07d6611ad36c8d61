"""Procedural SetTable-like suite: every subtask builds, renders both cameras, and its expert succeeds.

Experts run without rendering (physics is unaffected by the cameras). Stated bound: each subtask succeeds on
at least 1 of its 2 test seeds and the suite on >= 12 of 14 episodes; the benchmark
(``benchmarks/bench_gensim.py``) measures the rates on more seeds.
"""
from __future__ import annotations

import numpy as np
import pytest

from pipeline.sim import envs as E
from pipeline.sim import layouts as L
from pipeline.sim.experts import scripted_expert
from pipeline.sim.expert_rollout import run_episode

SEEDS = (101, 102)
RESULTS: dict[str, list[bool]] = {}


@pytest.mark.slow
@pytest.mark.parametrize("subtask", E.SUBTASKS)
def test_subtask_builds_renders_and_expert_succeeds(subtask):
    env = E.make_env(subtask, seed=SEEDS[0])
    u = env.unwrapped
    assert env.action_space.shape == (13,) and u.control_mode == "pd_joint_delta_pos"
    head, wrist, state = E.observe(env)
    for img in (head, wrist):
        assert img.shape == (128, 128, 3) and img.dtype == np.uint8
        assert img.std() > 5.0, "camera image is (nearly) constant"
    assert not np.array_equal(head, wrist)
    assert state.shape == (L.STATE_DIM,) and np.all(np.isfinite(state))
    succ = []
    for seed in SEEDS:
        r = run_episode(env, scripted_expert(subtask), subtask, seed, render=False, max_steps=E.DEFAULT_MAX_STEPS)
        assert r.actions.shape == (r.steps, 13) and np.all(np.abs(r.actions) <= 1.0 + 1e-6)
        assert r.state.shape == (r.steps + 1, L.STATE_DIM)
        succ.append(r.success_once)
        if r.success_once:
            assert r.success_at_end and r.label  # episodes stop at success; a label is always given
    env.close()
    RESULTS[subtask] = succ
    assert sum(succ) >= 1, f"{subtask}: expert failed on both seeds {SEEDS}"


@pytest.mark.slow
def test_suite_success_rate_bound():
    if len(RESULTS) < len(E.SUBTASKS):
        pytest.fail("run together with test_subtask_builds_renders_and_expert_succeeds (all 7 subtasks)")
    total = sum(sum(v) for v in RESULTS.values())
    assert total >= 12, f"suite success {total}/14 below the stated bound: {RESULTS}"


def test_reset_is_seeded_and_spawn_is_away_from_the_work_pose():
    env = E.make_env("open_drawer")
    env.reset(seed=7)
    q1 = env.unwrapped.agent.robot.qpos.clone()
    env.reset(seed=8)
    env.reset(seed=7)
    assert np.array_equal(q1.numpy(), env.unwrapped.agent.robot.qpos.numpy())
    lay = env.unwrapped.layout
    work = np.array([lay.counter_front_x - 0.85, lay.counter_center_y])
    assert np.linalg.norm(q1[0, :2].numpy() - work) >= 0.8 - 1e-6  # the base has to drive
    env.close()


def test_bad_arguments_are_refused():
    with pytest.raises(KeyError, match="unknown subtask"):
        E.make_env("juggle")
    with pytest.raises(ValueError, match="obs_hw"):
        E.make_env("pick_bowl", obs_hw=(8, 8))
    with pytest.raises(ValueError, match="open_thresh_frac"):
        E.SuccessRules(open_thresh_frac={"fridge": 1.5})


def test_state_layouts_hold_the_body_joints_and_name_bad_input():
    env = E.make_env("pick_bowl")
    env.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(3):  # move, so the joint velocities are live
        env.step(rng.uniform(-1, 1, 13).astype(np.float32))
    short, default, full = E.get_state(env, "mshab18"), E.get_state(env), E.get_state(env, "proprio42")
    assert L.DEFAULT_STATE_LAYOUT == "proprio30" and L.STATE_DIM == 30
    assert (short.shape, default.shape, full.shape) == ((18,), (30,), (42,))
    np.testing.assert_array_equal(default[:18], short)  # the layouts extend the paper appendix's 18-D state
    np.testing.assert_array_equal(full[:30], default)
    robot = env.unwrapped.agent.robot
    lo, hi = L.STATE_LAYOUTS["proprio42"]["body_qpos"]
    np.testing.assert_allclose(full[lo:hi], robot.get_qpos()[0, 3:15].numpy(), atol=1e-6)
    lo, hi = L.STATE_LAYOUTS["proprio42"]["body_qvel"]
    np.testing.assert_allclose(full[lo:hi], robot.get_qvel()[0, 3:15].numpy(), atol=1e-6)
    assert np.abs(full[lo:hi]).max() > 1e-3
    _, _, s = E.observe(env, render=False, layout="mshab18")
    np.testing.assert_array_equal(s, short)
    assert [L.layout_for(d) for d in (18, 30, 42)] == ["mshab18", "proprio30", "proprio42"]
    assert L.layout_for(42, "proprio42") == "proprio42"
    with pytest.raises(ValueError, match="has 18 dims, the policy expects 42"):
        L.layout_for(42, "mshab18")
    with pytest.raises(ValueError, match="no procedural state layout has 7 dims"):
        L.layout_for(7)
    with pytest.raises(ValueError, match="unknown state layout 'qpos'"):
        E.get_state(env, "qpos")
    env.close()


def test_mshab_observation_uses_the_same_layouts():
    import torch

    from pipeline.sim import mshab

    img = torch.zeros(1, 8, 8, 3, dtype=torch.uint8)
    obs = {"sensor_data": {"fetch_head": {"rgb": img}, "fetch_hand": {"rgb": img}},
           "extra": {"goal_pos_wrt_base": torch.zeros(1, 3), "is_grasped": torch.ones(1),
                     "obj_pose_wrt_base": torch.zeros(1, 7), "tcp_pose_wrt_base": torch.zeros(1, 7)},
           "agent": {"qpos": torch.arange(15.0)[None], "qvel": -torch.arange(15.0)[None]}}
    states = {lay: mshab.observe(None, obs, lay)[2] for lay in L.STATE_LAYOUTS if lay not in L.PROCEDURAL_ONLY}
    assert {k: v.shape for k, v in states.items()} == {k: (L.state_dim(k),) for k in L.STATE_LAYOUTS
                                                          if k not in L.PROCEDURAL_ONLY}
    with pytest.raises(ValueError, match="'proprio30_target' is defined for the procedural suite only"):
        mshab.observe(None, obs, "proprio30_target")
    np.testing.assert_array_equal(states["proprio42"][18:30], np.arange(3.0, 15.0))  # body joints, no base joints
    np.testing.assert_array_equal(states["proprio42"][30:42], -np.arange(3.0, 15.0))
    np.testing.assert_array_equal(states["proprio30"], states["proprio42"][:30])
    with pytest.raises(ValueError, match="unknown state layout 'x'"):
        mshab.observe(None, obs, "x")


def test_target_layout_puts_the_open_close_goal_where_the_handle_must_go():
    # proprio30_target differs from proprio30 only in the open / close goal: the handle with the fixture shut /
    # fully open, so target - handle shrinks to zero as the expert finishes (in proprio30 it is always zero).
    env = E.make_env("place_bowl", seed=101)
    np.testing.assert_array_equal(E.get_state(env, "proprio30_target"), E.get_state(env, "proprio30"))
    env.close()
    for subtask in ("close_drawer", "open_drawer"):
        env = E.make_env(subtask, seed=101)
        cur, tgt = E.get_state(env, "proprio30"), E.get_state(env, "proprio30_target")
        assert list(np.nonzero(cur != tgt)[0]) == [0, 1]  # x, y of the goal (the handle moves horizontally)
        np.testing.assert_array_equal(cur[:3], cur[4:7])  # MS-HAB's goal: the handle's current position
        assert np.linalg.norm(tgt[:3] - tgt[4:7]) > 0.1
        r = run_episode(env, scripted_expert(subtask), subtask, 101, render=False, max_steps=E.DEFAULT_MAX_STEPS,
                        state_layout="proprio30_target")
        assert r.success_at_end and r.state.shape == (r.steps + 1, 30)
        assert np.linalg.norm(r.state[-1, :3] - r.state[-1, 4:7]) < 0.01  # shut / fully open: handle at target
        env.close()
    assert L.layout_for(30) == "proprio30"  # checkpoints that record no layout are never read as the new one
    with pytest.raises(ValueError, match="procedural suite only"):
        from pipeline.sim.generate import GenSettings

        GenSettings(out_dir="x", suite="mshab", state_layout="proprio30_target")
