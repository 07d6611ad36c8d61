"""MS-HAB event labelling and keep rules on crafted per-step event sequences (no simulator)."""
from __future__ import annotations

import numpy as np
import pytest

from pipeline.sim.labels import DEFAULT_KEEP, KeepRules, LabelConfig, label_episode, summarize


def seq(T: int, *on: tuple[int, int]) -> np.ndarray:
    """Boolean (T,) array that is True on the half-open step ranges ``on``."""
    x = np.zeros(T, bool)
    for a, b in on:
        x[a:b] = True
    return x


def base_infos(T: int, success: np.ndarray, force=None) -> dict:
    force = np.zeros(T) if force is None else np.asarray(force, float)
    return {"success": success, "robot_force": force, "robot_cumulative_force": np.cumsum(force)}


def pick(T, contact, grasp, success, force=None):
    return {**base_infos(T, success, force), "robot_target_pairwise_force": contact.astype(float) * 3.0,
            "is_grasped": grasp}


def test_pick_labels():
    T = 10
    # approach, touch, grasp, succeed, no drops: the only pick label kept by default
    lab, ev, verbose = label_episode("pick", pick(T, seq(T, (3, 10)), seq(T, (4, 10)), seq(T, (8, 10))))
    assert (lab, ev) == ("straightforward_success", ["contact", "grasped", "success"])
    assert verbose[0] == [3, "contact", None]
    # dropped and re-grasped before succeeding
    lab, ev, _ = label_episode("pick", pick(T, seq(T, (3, 10)), seq(T, (4, 5), (6, 10)), seq(T, (8, 10))))
    assert (lab, ev) == ("winding_success", ["contact", "grasped", "dropped", "grasped", "success"])
    # success, then the object falls out of the hand
    lab, ev, _ = label_episode("pick", pick(T, seq(T, (3, 8)), seq(T, (4, 8)), seq(T, (6, 8))))
    assert lab == "success_then_drop" and ev[-1] == "dropped"
    # never touched / touched only / grasped but too slow / dropped
    assert label_episode("pick", pick(T, seq(T), seq(T), seq(T)))[0] == "mobility_failure"
    assert label_episode("pick", pick(T, seq(T, (2, 10)), seq(T), seq(T)))[0] == "cant_grasp_failure"
    assert label_episode("pick", pick(T, seq(T, (2, 10)), seq(T, (3, 10)), seq(T)))[0] == "too_slow_failure"
    assert label_episode("pick", pick(T, seq(T, (2, 10)), seq(T, (3, 6)), seq(T)))[0] == "drop_failure"


def test_force_limit_and_collision_grouping():
    T = 10
    force = np.zeros(T)
    force[[1, 2, 9]] = [1000.0, 3000.0, 2000.0]  # cumulative 6000 >= 5000 (pick limit) at step 9
    infos = pick(T, seq(T, (3, 10)), seq(T, (4, 10)), seq(T, (7, 10)), force)
    lab, ev, verbose = label_episode("pick", infos)
    assert lab == "success_then_excessive_collisions"
    assert ev == ["contact", "grasped", "success", "exceeded_cumulative_force_limit"]
    collisions = [v for v in verbose if v[1] == "collision"]
    assert collisions == [[[1, 2], "collision", [1000.0, 3000.0]], [[9], "collision", [2000.0]]]
    # MS-HAB's rule order: an excess before a final success reads as a winding success, not a collision label
    early = pick(T, seq(T, (3, 10)), seq(T, (4, 10)), seq(T, (8, 10)), np.where(np.arange(T) == 5, 6000.0, 0.0))
    assert label_episode("pick", early)[:2] == ("winding_success", ["contact", "grasped",
                                                                      "exceeded_cumulative_force_limit", "success"])
    # the same forces under a higher configured limit: no excess, plain success
    cfg = LabelConfig(force_limit={"pick": 1e5, "place": 7500, "navigate": 5000, "open": 1e4, "close": 1e4})
    assert label_episode("pick", infos, cfg=cfg)[0] == "straightforward_success"
    no_success = pick(T, seq(T, (3, 10)), seq(T, (4, 10)), seq(T), force)
    assert label_episode("pick", no_success)[0] == "excessive_collision_failure"


def place(T, grasp, at_goal, success):
    return {**base_infos(T, success), "is_grasped": grasp, "obj_at_goal": at_goal}


def test_place_labels():
    T = 12
    # held from the start, brought into the goal, released inside it, arm back: kept
    lab, ev, _ = label_episode("place", place(T, seq(T, (0, 6)), seq(T, (4, 12)), seq(T, (9, 12))))
    assert (lab, ev) == ("placed_in_goal_success", ["grasped", "obj_at_goal", "released_at_goal", "success"])
    # released above the goal, falls into it
    lab, ev, _ = label_episode("place", place(T, seq(T, (0, 4)), seq(T, (6, 12)), seq(T, (9, 12))))
    assert (lab, ev) == ("dropped_to_goal_success", ["grasped", "released_outside_goal", "obj_at_goal", "success"])
    # left the goal again before success
    lab = label_episode("place", place(T, seq(T, (0, 5)), seq(T, (3, 6), (7, 12)), seq(T, (9, 12))))[0]
    assert lab == "winding_success"
    # failures: never reached the goal / rolled out of the goal after release / never let go
    assert label_episode("place", place(T, seq(T, (0, 5)), seq(T), seq(T)))[0] == "didnt_reach_goal_failure"
    assert label_episode("place", place(T, seq(T, (0, 5)), seq(T, (3, 8)), seq(T)))[0] == "place_in_goal_failure"
    assert label_episode("place", place(T, seq(T, (0, 12)), seq(T, (3, 12)), seq(T)))[0] == "wont_let_go_failure"
    assert label_episode("place", place(T, seq(T), seq(T), seq(T)))[0] == "didnt_grasp_failure"


def joint(T, contact, flag_key, flag, q, success):
    return {**base_infos(T, success), "robot_target_pairwise_force": contact.astype(float), flag_key: flag,
            "handle_active_joint_qpos": np.asarray(q, float), "handle_active_joint_qmin": np.zeros(T),
            "handle_active_joint_qmax": np.ones(T)}


def test_open_and_close_labels():
    T = 10
    q_open = np.array([0, 0, 0, 0.05, 0.3, 0.6, 0.95, 0.95, 0.95, 0.95])
    lab, ev, _ = label_episode("open", joint(T, seq(T, (2, 7)), "articulation_open", q_open > 0.9, q_open,
                                             seq(T, (8, 10))))
    assert (lab, ev) == ("open_success", ["contact", "slightly_opened", "opened", "success"])
    q_back = np.array([0, 0, 0.3, 0.6, 0.95, 0.5, 0.05, 0.0, 0.0, 0.0])
    lab, ev, _ = label_episode("open", joint(T, seq(T, (1, 6)), "articulation_open", q_back > 0.9, q_back, seq(T)))
    assert lab == "closed_after_open_failure" and ev[-1] == "closed"
    q_none = np.zeros(T)
    assert label_episode("open", joint(T, seq(T), "articulation_open", q_none > 1, q_none, seq(T)))[0] == \
        "cant_reach_articulation_failure"
    q_close = np.array([0.9, 0.9, 0.9, 0.7, 0.4, 0.1, 0.005, 0.0, 0.0, 0.0])
    lab, ev, _ = label_episode("close", joint(T, seq(T, (2, 7)), "articulation_closed", q_close < 0.01, q_close,
                                              seq(T, (8, 10))))
    assert (lab, ev) == ("closed_success", ["contact", "slightly_closed", "closed", "success"])
    q_part = np.array([0.9, 0.9, 0.8, 0.6, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5])
    assert label_episode("close", joint(T, seq(T, (2, 6)), "articulation_closed", q_part < 0.01, q_part,
                                        seq(T)))[0] == "slightly_closed_failure"


def test_missing_info_names_the_key():
    with pytest.raises(KeyError, match="obj_at_goal"):
        label_episode("place", {**base_infos(3, seq(3)), "is_grasped": seq(3)})
    with pytest.raises(ValueError, match="unknown subtask kind"):
        label_episode("push", base_infos(3, seq(3)))


def test_keep_rules_default_and_configurable():
    rules = KeepRules()
    assert rules.keeps("pick", "straightforward_success") and not rules.keeps("pick", "winding_success")
    assert rules.keeps("place", "placed_in_goal_success") and not rules.keeps("place", "dropped_to_goal_success")
    assert rules.keeps("open", "open_success", "fridge")
    assert rules.keeps("close", "success_then_excessive_collisions", "fridge")
    assert not rules.keeps("close", "success_then_excessive_collisions", "kitchen_counter")
    custom = KeepRules.from_spec("pick=straightforward_success+winding_success")
    assert custom.keeps("pick", "winding_success") and custom.keeps("place", "placed_in_goal_success")
    assert DEFAULT_KEEP["pick"]["default"] == ["straightforward_success"]  # the defaults are not mutated
    with pytest.raises(ValueError, match="kind=label"):
        KeepRules.from_spec("pick:straightforward_success")
    with pytest.raises(ValueError, match="unknown subtask kind"):
        KeepRules(keep={"juggle": {"default": []}})


def test_summarize_counts_kept_and_dropped_per_label():
    recs = [{"subtask": "pick_bowl", "label": "straightforward_success", "kept": True, "success_once": True},
            {"subtask": "pick_bowl", "label": "winding_success", "kept": False, "success_once": True},
            {"subtask": "pick_bowl", "label": "straightforward_success", "kept": True, "success_once": True},
            {"subtask": "open_drawer", "label": "too_slow_failure", "kept": False, "success_once": False}]
    s = summarize(recs)
    assert s["episodes"] == 4 and s["kept"] == 2
    pb = s["per_subtask"]["pick_bowl"]
    assert pb["kept"] == 2 and pb["dropped"] == 1 and pb["keep_rate"] == pytest.approx(2 / 3, abs=1e-4)
    assert pb["labels"]["winding_success"] == {"count": 1, "kept": 0, "dropped": 1}
    assert s["per_subtask"]["open_drawer"]["success_once"] == 0


def test_every_label_the_labellers_give_is_in_the_vocabulary_keep_rules_check():
    """Random event sequences for every kind (2000 each): each label is in ``LABELS[kind]`` (what keep rules are
    validated against), and the vocabulary holds nothing the labellers never give for it."""
    from pipeline.sim.labels import KINDS, LABELS

    rng = np.random.default_rng(0)
    for kind in KINDS:
        seen = set()
        for _ in range(2000):
            T = int(rng.integers(2, 12))
            flips = lambda p: rng.random(T) < p  # noqa: E731
            force = rng.choice([0.0, 1.0, 4000.0], T)
            infos = {"success": flips(0.3), "robot_force": force, "robot_cumulative_force": np.cumsum(force),
                     "robot_target_pairwise_force": flips(0.5) * 3.0, "is_grasped": flips(0.5),
                     "navigated_close": flips(0.5), "obj_at_goal": flips(0.5), "articulation_open": flips(0.4),
                     "articulation_closed": flips(0.4), "handle_active_joint_qmin": np.zeros(T),
                     "handle_active_joint_qmax": np.ones(T), "handle_active_joint_qpos": rng.random(T)}
            lab, _, _ = label_episode(kind, infos)
            assert lab in LABELS[kind], (kind, lab)
            seen.add(lab)
        assert seen == set(LABELS[kind]), (kind, set(LABELS[kind]) - seen)


def test_keep_rules_refuse_a_misspelt_label():
    with pytest.raises(ValueError, match="did you mean 'straightforward_success'"):
        KeepRules.from_spec("pick=straightfoward_success")
    with pytest.raises(ValueError, match="unknown label"):
        KeepRules(keep={"close": {"default": ["closed_success"], "fridge": ["closed_sucess"]}})
