"""Failure taxonomy from event labels, Table 1 Markdown, results.json schema, per-episode JSON files."""
import json
import os

import pytest

from jobs.sweep_report import validate_results
from pipeline.evaluate.eval_protocol import EvalProtocol
from pipeline.evaluate.report import table1, write_comparison, write_entry
from pipeline.evaluate.taxonomy import RECOVERY_WINDOW, episode_events, failure_category, taxonomy

REST = dict(ee_rest=True, robot_rest=True, is_static=True, cumulative_force_within_limit=True, fail=False)


def _steps(T, **segments):
    """T per-step infos (at rest, no force); segments: key -> (start, end) range where the key is True,
    or a callable t -> value."""
    infos = []
    for t in range(T):
        info = dict(REST, success=False, is_grasped=False, robot_target_pairwise_force=0.0, grip_closed=False,
                    robot_force=0.0, robot_cumulative_force=0.0, obj_at_goal=False, articulation_open=False,
                    articulation_closed=False, handle_active_joint_qpos=0.0, handle_active_joint_qmin=0.0,
                    handle_active_joint_qmax=0.35)
        for k, v in segments.items():
            info[k] = v(t) if callable(v) else (v[0] <= t < v[1])
        infos.append(info)
    return infos


def _category(infos, subtask):
    ev = episode_events(infos, subtask)
    return failure_category(ev, subtask), ev


def test_collision_wins_over_everything():
    infos = _steps(60, is_grasped=(10, 60), robot_target_pairwise_force=lambda t: 5.0 if t >= 8 else 0.0,
                   fail=(59, 60), cumulative_force_within_limit=lambda t: t < 59,
                   robot_cumulative_force=lambda t: 100.0 * t)
    cat, ev = _category(infos, "pick_bowl")
    assert cat == "collision" and ev["force_limit_step"] == 59 and ev["max_cumulative_force"] == 5900.0
    # MS-HAB's own label of the same episode (pipeline.sim.labels) rides along in the events
    assert ev["label"] == "excessive_collision_failure" and "exceeded_cumulative_force_limit" in ev["label_events"]


def test_premature_drop_needs_a_closed_gripper():
    # pick: grasped at 10, lost at 30 while the gripper is still commanded closed -> drop
    infos = _steps(80, is_grasped=(10, 30), grip_closed=(8, 80), robot_target_pairwise_force=lambda t: 3.0 * (8 <= t < 30))
    cat, ev = _category(infos, "pick_bowl")
    assert ev["drops"] == [30] and ev["first_grasp"] == 10 and ev["label"] == "drop_failure"
    assert cat == "premature_drop" and ev["premature_drops"] == [30]
    # a slip after success (rest pose reached with the object) is not premature
    infos = _steps(80, is_grasped=(10, 30), grip_closed=(8, 80), success=(25, 30))
    cat, ev = _category(infos, "pick_bowl")
    assert ev["drops"] == [30] and ev["premature_drops"] == [] and cat == "no_recovery"
    # place: the object leaves the closed gripper before it reached the goal -> premature drop
    infos = _steps(80, is_grasped=(0, 30), grip_closed=(0, 80), obj_at_goal=lambda t: False)
    cat, ev = _category(infos, "place_apple")
    assert cat == "premature_drop" and ev["drops"] == [30]
    # the same release with the gripper commanded open is a release off the goal (localisation), not a drop
    infos = _steps(40, is_grasped=(0, 30), grip_closed=(0, 29), obj_at_goal=lambda t: False)
    cat, ev = _category(infos, "place_apple")
    assert ev["drops"] == [] and cat == "localisation"  # released 10 steps before the end: no time to retry


def test_rest_pose_not_restored():
    # drawer opened (predicate holds at the end) but the arm never went back to rest
    infos = _steps(50, articulation_open=(30, 50), ee_rest=lambda t: False)
    cat, ev = _category(infos, "open_drawer")
    assert cat == "rest_pose" and ev["predicate_at_end"] and not ev["ee_rest_at_end"]


def test_no_recovery_vs_localisation_by_time_left():
    T = 100
    # a contact attempt on the handle ended long before the end, nothing else happened: no recovery
    early = _steps(T, robot_target_pairwise_force=lambda t: 2.0 if 20 <= t < 30 else 0.0)
    assert _category(early, "close_drawer")[0] == "no_recovery"
    # an attempt still under way at the end (too little time to retry): localisation miss
    late = _steps(T, robot_target_pairwise_force=lambda t: 2.0 if t >= T - RECOVERY_WINDOW + 5 else 0.0)
    assert _category(late, "close_drawer")[0] == "localisation"
    # never touched the target at all: localisation miss
    assert _category(_steps(T), "pick_apple")[0] == "localisation"
    # success held and was lost (door swung back), with time left: no recovery
    lost = _steps(T, articulation_open=(40, 50), success=(45, 50))
    cat, ev = _category(lost, "open_fridge")
    assert cat == "no_recovery" and ev["first_success"] == 45 and ev["predicate_lost"] == [50]


def test_taxonomy_counts_per_subtask_and_refuses_unlabelled_failures():
    recs = [{"key": "a", "subtask": "pick_bowl", "success_at_end": False, "failure": "collision"},
            {"key": "b", "subtask": "pick_bowl", "success_at_end": False, "failure": "localisation"},
            {"key": "c", "subtask": "pick_bowl", "success_at_end": True, "failure": None},
            {"key": "d", "subtask": "open_drawer", "success_at_end": False, "failure": "rest_pose"}]
    tax = taxonomy(recs, ["pick_bowl", "open_drawer"])
    assert tax["subtasks"]["pick_bowl"] == {"episodes": 3, "failed": 2, "collision": 1, "localisation": 1,
                                            "no_recovery": 0, "rest_pose": 0, "premature_drop": 0}
    assert tax["total"]["failed"] == 3 and tax["total"]["rest_pose"] == 1
    with pytest.raises(ValueError, match="failure category"):
        taxonomy(recs + [{"key": "e", "subtask": "pick_bowl", "success_at_end": False, "failure": None}], ["pick_bowl"])


def _entry_records(protocol, succeed):
    recs = []
    for s in protocol.episode_specs():
        ok = succeed(s)
        recs.append({"key": s.key, "run": s.run, "subtask": s.subtask, "index": s.index, "seed": s.seed,
                     "success_once": ok, "success_at_end": ok, "length": 10, "events": {"kind": "pick"},
                     "failure": None if ok else "localisation", "policy_calls": 3, "wall_s": 0.1})
    return recs


def test_entry_files_table1_layout_and_results_schema(tmp_path):
    p = EvalProtocol(subtasks=("pick_apple", "open_drawer"), episodes=4, runs=3)
    rates = {"ours": lambda s: s.index < (2 if s.subtask == "pick_apple" else 4) - (s.run == 1),
             "other": lambda s: s.index < 1,
             "expert": lambda s: True}
    summaries = {}
    for name, fn in rates.items():
        summaries[name] = write_entry(str(tmp_path), name, p, _entry_records(p, fn), {"kind": name}, name)
        episodes = json.loads((tmp_path / name / "episodes.json").read_text())["episodes"]
        assert [e["key"] for e in episodes] == sorted(s.key for s in p.episode_specs())
        assert {"seed", "success_once", "success_at_end", "events", "length"} <= set(episodes[0])
        validate_results(json.loads((tmp_path / name / "results.json").read_text()), name)
    res = json.loads((tmp_path / "ours" / "results.json").read_text())
    assert res["subtasks"]["pick_apple"]["success_at_end"]["mean"] == pytest.approx((0.5 + 0.25 + 0.5) / 3)
    assert res["subtasks"]["open_drawer"]["episodes"] == 12
    md = table1(summaries, "success_at_end", references=["expert"])
    lines = md.strip().splitlines()
    assert lines[0] == "| Subtask | ours | other | expert (ref) |"
    assert [ln.split("|")[1].strip() for ln in lines[2:]] == ["Pick Apple", "Open Drawer", "**Mean**"]
    # ours beats other on every row (bold), other second (underline); the reference is never ranked
    assert "| **41.7±11.8** | <u>25.0±0.0</u> | 100.0±0.0 |" in lines[2]
    assert lines[4].endswith("| **66.7** | <u>25.0</u> | 100.0 |")  # (41.7 + 91.7) / 2
    paths = write_comparison(str(tmp_path), summaries, references=["expert"])
    assert os.path.exists(paths["table"]) and "success once" in open(paths["table"]).read()
    assert "localisation" in open(paths["taxonomy"]).read()
    assert set(json.loads(open(paths["comparison"]).read())["entries"]) == {"ours", "other", "expert"}
