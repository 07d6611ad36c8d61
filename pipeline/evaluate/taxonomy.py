"""Episode events from the per-step labels, and the paper's failure taxonomy (Sec. 4.6) counted per subtask.

``episode_events(infos, subtask)``: ``infos`` is the list of per-step scalars the env reports
(``pipeline.sim.envs.step_info``: success, is_grasped, robot_target_pairwise_force, fail,
cumulative_force_within_limit, ee_rest, robot_rest, is_static, obj_at_goal, articulation_open / _closed) plus
``grip_closed`` (the executed gripper command, added by the rollout loop). The events are step indices and
flags: first grasp, grasp losses (with the gripper still commanded closed = *drops*), target contact
segments, first / last step of the task predicate (the object-level goal: grasped / at goal and released /
joint past threshold) and of full success, the force-limit step, and the rest-pose flags at the end, plus
MS-HAB's episode label and event list from ``pipeline.sim.labels.label_episode`` (``label``, ``label_events``,
e.g. ``cant_grasp_failure``, ``["contact", "grasped", "dropped"]``).

``failure_category(events, subtask)`` - exactly one category per failed episode (``success_at_end`` False),
checked in this order:
  1. ``collision``        - the cumulative robot contact force exceeded the subtask's limit (the env fails it).
  2. ``premature_drop``   - pick / place: the object left a gripper that was still commanded closed, before
                            success and away from the goal (pick: before the arm was back at rest holding it;
                            place: outside the goal region).
  3. ``rest_pose``        - the task predicate holds at the end, but success does not: the arm / body is not
                            back at rest (or not static): "rest pose not restored".
  4. ``no_recovery``      - an attempt failed (the task predicate held and was lost, or a contact / grasp
                            attempt on the target ended) at least ``RECOVERY_WINDOW`` steps before the end, and
                            no later attempt succeeded: "no recovery after a failed attempt".
  5. ``localisation``     - otherwise: the grasp / release / handle pose never met the tolerance (no contact,
                            a grasp that missed, a release off the goal, or an attempt still under way at the end).
"""
from __future__ import annotations

from typing import Any, Sequence

FAILURE_CATEGORIES = ("localisation", "collision", "no_recovery", "rest_pose", "premature_drop")
CATEGORY_TITLES = {"localisation": "localisation miss", "collision": "collision", "no_recovery":
                   "no recovery after a failed attempt", "rest_pose": "rest pose not restored",
                   "premature_drop": "premature drop"}
RECOVERY_WINDOW = 20  # control steps (1 s at 20 Hz): time enough to try again
KINDS = ("pick", "place", "open", "close")


def subtask_kind(subtask: str) -> str:
    kind = subtask.split("_", 1)[0]
    if kind not in KINDS:
        raise ValueError(f"subtask {subtask!r}: name must start with one of {KINDS}")
    return kind


def _predicate(info: dict, kind: str) -> bool:
    if kind == "pick":
        return bool(info.get("is_grasped", False))
    if kind == "place":
        return bool(info.get("obj_at_goal", False)) and not bool(info.get("is_grasped", False))
    if kind == "open":
        return bool(info.get("articulation_open", False))
    return bool(info.get("articulation_closed", False))


def _segments(flags: Sequence[bool]) -> list[tuple[int, int]]:
    """[(start, end_exclusive)] of the True runs."""
    out, start = [], None
    for i, f in enumerate(flags):
        if f and start is None:
            start = i
        elif not f and start is not None:
            out.append((start, i))
            start = None
    if start is not None:
        out.append((start, len(flags)))
    return out


def _first(flags: Sequence[bool]) -> int | None:
    return next((i for i, f in enumerate(flags) if f), None)


def episode_events(infos: Sequence[dict], subtask: str) -> dict[str, Any]:
    if not infos:
        raise ValueError(f"{subtask}: an episode with no steps has no events")
    kind = subtask_kind(subtask)
    T = len(infos)
    success = [bool(i.get("success", False)) for i in infos]
    pred = [_predicate(i, kind) for i in infos]
    grasp = [bool(i.get("is_grasped", False)) for i in infos]
    contact = [float(i.get("robot_target_pairwise_force", 0.0)) > 0.0 for i in infos]
    closed = [bool(i.get("grip_closed", True)) for i in infos]
    lost = [t for t in range(1, T) if grasp[t - 1] and not grasp[t]]
    fail_step = _first([bool(i.get("fail", False)) or not bool(i.get("cumulative_force_within_limit", True))
                        for i in infos])
    last = infos[-1]
    ev: dict[str, Any] = {
        "kind": kind,
        "steps": T,
        "first_success": _first(success),
        "first_predicate": _first(pred),
        "predicate_at_end": pred[-1],
        "predicate_lost": [e for _, e in _segments(pred) if e < T],  # steps where the predicate stopped holding
        "first_grasp": _first(grasp),
        "grasp_lost": lost,
        "drops": [t for t in lost if closed[t] and closed[t - 1]] if kind in ("pick", "place") else [],
        "premature_drops": [],
        "contact_segments": [list(s) for s in _segments(contact)],
        "force_limit_step": fail_step,
        "max_cumulative_force": max(float(i.get("robot_cumulative_force", 0.0)) for i in infos),
        "ee_rest_at_end": bool(last.get("ee_rest", False)),
        "robot_rest_at_end": bool(last.get("robot_rest", False)),
        "static_at_end": bool(last.get("is_static", False)),
    }
    first_success = ev["first_success"]
    ev["premature_drops"] = [d for d in ev["drops"] if not pred[d] and (first_success is None or d < first_success)]
    sim = _sim_label(infos, subtask)
    if sim is not None:
        ev["label"], ev["label_events"] = sim["label"], sim["events"]
    return ev


def _sim_label(infos: Sequence[dict], subtask: str):
    """MS-HAB's episode label and event list from ``pipeline.sim.labels.label_episode`` (None without it)."""
    try:
        from pipeline.sim.labels import label_episode
    except ImportError:  # the labeller ships with the simulation extra; the evaluator's own events still exist
        return None
    keys = set(infos[0]).intersection(*infos[1:])
    columns = {k: [i[k] for i in infos] for k in keys}
    label, events, _ = label_episode(subtask_kind(subtask), columns)
    return {"label": label, "events": list(events)}


def failure_category(events: dict[str, Any], subtask: str) -> str:
    """One of ``FAILURE_CATEGORIES`` for a failed episode (see the module docstring for the rules)."""
    T = events["steps"]
    if events["force_limit_step"] is not None:
        return "collision"
    if events["premature_drops"]:
        return "premature_drop"
    if events["predicate_at_end"]:
        return "rest_pose"
    ended = [e for e in events["predicate_lost"]] + [s[1] for s in events["contact_segments"] if s[1] < T]
    ended += [t for t in events["grasp_lost"]]
    if any(T - e >= RECOVERY_WINDOW for e in ended):
        return "no_recovery"
    return "localisation"


def taxonomy(records: Sequence[dict], subtasks: Sequence[str]) -> dict[str, Any]:
    """Failed episodes (success_at_end False) counted per subtask and category, plus totals."""
    per = {st: {"episodes": 0, "failed": 0, **{c: 0 for c in FAILURE_CATEGORIES}} for st in subtasks}
    for r in records:
        cell = per.setdefault(r["subtask"], {"episodes": 0, "failed": 0, **{c: 0 for c in FAILURE_CATEGORIES}})
        cell["episodes"] += 1
        if not r["success_at_end"]:
            cat = r.get("failure")
            if cat not in FAILURE_CATEGORIES:
                raise ValueError(f"episode {r.get('key')}: failed but its failure category is {cat!r}")
            cell["failed"] += 1
            cell[cat] += 1
    total = {k: sum(c[k] for c in per.values()) for k in ("episodes", "failed", *FAILURE_CATEGORIES)}
    return {"categories": list(FAILURE_CATEGORIES), "titles": CATEGORY_TITLES, "subtasks": per, "total": total}
