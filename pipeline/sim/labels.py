"""MS-HAB episode event labelling and per-subtask keep rules (same rules for both suites).

``label_episode(kind, infos, success, cfg)`` turns an episode's per-step infos (reset step excluded, as in
MS-HAB) into ``(label, events, events_verbose)``:

* ``events`` - the ordered event list the labels are read from. A step's transitions are scanned in MS-HAB's
  order; an event joins the list only if it is one of the subtask's main events and differs from the last
  entry (consecutive duplicates collapse). "collision" (robot force > 0) appears only in ``events_verbose``,
  grouped into runs of steps with their forces.
* ``label`` - e.g. pick: straightforward_success | winding_success | success_then_drop |
  success_then_excessive_collisions | excessive_collision_failure | mobility_failure | cant_grasp_failure |
  drop_failure | too_slow_failure (place / open / close / navigate have their own sets, see below).

Per-step info keys read (arrays or lists of length T): success, robot_force, robot_cumulative_force and
* pick: robot_target_pairwise_force, is_grasped;  place: is_grasped, obj_at_goal;
* navigate: is_grasped, navigated_close;  open / close: robot_target_pairwise_force, articulation_open /
  articulation_closed, handle_active_joint_qpos, handle_active_joint_qmin, handle_active_joint_qmax.

``KeepRules`` (default = MS-HAB's demo filter): pick keeps straightforward_success, place
placed_in_goal_success, navigate navigation_success, open open_success, close closed_success (the fridge's
close also success_then_excessive_collisions). ``summarize`` counts labels and kept / dropped per label.
"""
from __future__ import annotations

import copy
from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np

KINDS = ("pick", "place", "navigate", "open", "close")
FORCE_LIMITS = {"pick": 5000.0, "place": 7500.0, "navigate": 5000.0, "open": 10000.0, "close": 10000.0}
MAIN_EVENTS = {
    "pick": ("contact", "grasped", "dropped", "success", "exceeded_cumulative_force_limit"),
    "place": ("grasped", "obj_at_goal", "released_at_goal", "released_outside_goal", "obj_left_goal", "success",
              "exceeded_cumulative_force_limit"),
    "navigate": ("grasped", "dropped", "navigated_close", "success", "exceeded_cumulative_force_limit"),
    "open": ("contact", "opened", "slightly_opened", "closed", "success", "exceeded_cumulative_force_limit"),
    "close": ("contact", "closed", "slightly_closed", "opened", "success", "exceeded_cumulative_force_limit"),
}
DEFAULT_KEEP: dict[str, dict[str, list[str]]] = {
    "pick": {"default": ["straightforward_success"]},
    "place": {"default": ["placed_in_goal_success"]},
    "navigate": {"default": ["navigation_success"]},
    "open": {"default": ["open_success"]},
    "close": {"default": ["closed_success"], "fridge": ["closed_success", "success_then_excessive_collisions"]},
}
EXCEEDED = "exceeded_cumulative_force_limit"
# Every label ``label_episode`` can give, per kind (MS-HAB's names): keep rules naming anything else are refused
LABELS: dict[str, tuple[str, ...]] = {
    "pick": ("straightforward_success", "winding_success", "success_then_drop", "success_then_excessive_collisions",
             "excessive_collision_failure", "mobility_failure", "cant_grasp_failure", "drop_failure",
             "too_slow_failure"),
    "place": ("success_then_excessive_collisions", "dubious_success", "placed_in_goal_success",
              "dropped_to_goal_success", "winding_success", "excessive_collision_failure", "didnt_grasp_failure",
              "didnt_reach_goal_failure", "place_in_goal_failure", "drop_to_goal_failure", "wont_let_go_failure",
              "too_slow_failure"),
    "navigate": ("success_then_excessive_collisions", "success_then_dropped", "navigation_success",
                 "excessive_collision_failure", "dropped_failure", "navigation_failure"),
    "open": ("success_then_excessive_collisions", "dubious_success", "open_success", "excessive_collision_failure",
             "cant_reach_articulation_failure", "closed_after_open_failure", "slightly_open_failure",
             "too_slow_failure", "cant_open_failure"),
    "close": ("success_then_excessive_collisions", "dubious_success", "closed_success", "excessive_collision_failure",
              "cant_reach_articulation_failure", "open_after_closing_failure", "slightly_closed_failure",
              "too_slow_failure", "cant_close_failure"),
}


@dataclass
class LabelConfig:
    """Cumulative robot-force limits per subtask kind (MS-HAB's defaults)."""

    force_limit: dict[str, float] = field(default_factory=lambda: dict(FORCE_LIMITS))

    def __post_init__(self):
        missing = set(KINDS) - set(self.force_limit)
        if missing:
            raise ValueError(f"LabelConfig.force_limit lacks kinds {sorted(missing)}")


@dataclass
class KeepRules:
    """Labels kept per subtask kind; ``{kind: {target or "default": [labels]}}``."""

    keep: dict[str, dict[str, list[str]]] = field(default_factory=lambda: copy.deepcopy(DEFAULT_KEEP))

    def __post_init__(self):
        for kind, by_target in self.keep.items():
            if kind not in KINDS:
                raise ValueError(f"KeepRules: unknown subtask kind {kind!r} (choose from {KINDS})")
            if "default" not in by_target:
                raise ValueError(f"KeepRules[{kind!r}] needs a 'default' entry")
            for target, labels in by_target.items():
                unknown = [lab for lab in labels if lab not in LABELS[kind]]
                if unknown:  # a misspelt label would silently drop every episode of that kind
                    import difflib

                    near = {u: difflib.get_close_matches(u, LABELS[kind], n=1) for u in unknown}
                    hint = "; ".join(f"{u!r}: did you mean {m[0]!r}?" for u, m in near.items() if m)
                    raise ValueError(f"KeepRules[{kind!r}][{target!r}]: unknown label(s) {unknown}"
                                     + (f" ({hint})" if hint else f"; {kind} labels are {list(LABELS[kind])}"))

    def labels_for(self, kind: str, target: str | None = None) -> list[str]:
        by_target = self.keep.get(kind) or {"default": []}
        return list(by_target.get(target, by_target["default"]) if target else by_target["default"])

    def keeps(self, kind: str, label: str, target: str | None = None) -> bool:
        return label in self.labels_for(kind, target)

    @classmethod
    def from_spec(cls, spec: str | Mapping | None) -> "KeepRules":
        """None -> defaults; a dict; or "kind=label1+label2,kind2=label" (overrides the kind's default)."""
        if spec is None or spec == "":
            return cls()
        if isinstance(spec, Mapping):
            return cls(keep={k: dict(v) for k, v in spec.items()})
        rules = copy.deepcopy(DEFAULT_KEEP)
        for part in str(spec).split(","):
            if "=" not in part:
                raise ValueError(f"keep rule {part!r}: expected kind=label[+label...]")
            kind, labels = part.split("=", 1)
            rules.setdefault(kind.strip(), {})["default"] = [x.strip() for x in labels.split("+") if x.strip()]
        return cls(keep=rules)


def _arr(infos: Mapping[str, Any], key: str, T: int, dtype=float) -> np.ndarray:
    if key not in infos:
        raise KeyError(f"episode infos lack {key!r} (needed for labelling); have {sorted(infos)}")
    a = np.asarray(infos[key], dtype=dtype).reshape(-1)
    if len(a) != T:
        raise ValueError(f"episode infos {key!r} has {len(a)} steps, success has {T}")
    return a


def _last(events: list[str], name: str) -> int:
    return len(events) - 1 - events[::-1].index(name) if name in events else -1


class _Tracker:
    """Collects events the MS-HAB way (main list deduplicated, collisions grouped in the verbose list)."""

    def __init__(self, kind: str, forces: np.ndarray):
        self.main, self.forces = MAIN_EVENTS[kind], forces
        self.events: list[str] = []
        self.verbose: list[list] = []

    def add(self, step: int, event: str) -> None:
        if event in self.main and (not self.events or self.events[-1] != event):
            self.events.append(event)
        if event == "collision":
            f = round(float(self.forces[step]), 2)
            if self.verbose and self.verbose[-1][1] == "collision":
                self.verbose[-1][0].append(step)
                self.verbose[-1][2].append(f)
            else:
                self.verbose.append([[step], "collision", [f]])
        else:
            self.verbose.append([step, event, None])


def _scan(kind: str, T: int, signals: list[tuple[np.ndarray, str | None, str | None, bool]],
          success: np.ndarray, force: np.ndarray, cum: np.ndarray, limit: float, tail=()) -> _Tracker:
    """Walk the steps; ``signals`` = (bool array, on-event, off-event, value before step 0) in scan order.
    Success / collision / force-limit checks follow the signals; ``tail`` signals are scanned after them."""
    tr = _Tracker(kind, force)
    prev_s = False
    for t in range(T):
        for arr, on, off, init in signals:
            before = init if t == 0 else bool(arr[t - 1])
            if on and not before and arr[t]:
                tr.add(t, on)
            if off and before and not arr[t]:
                tr.add(t, off(t) if callable(off) else off)
        if not prev_s and success[t]:
            tr.add(t, "success")
        if prev_s and not success[t]:
            tr.add(t, "lost_success")
        prev_s = bool(success[t])
        if force[t] > 0:
            tr.add(t, "collision")
        if cum[t] >= limit and EXCEEDED not in tr.events:
            tr.add(t, EXCEEDED)
        for arr, on, off, init in tail:
            before = init if t == 0 else bool(arr[t - 1])
            if on and not before and arr[t]:
                tr.add(t, on)
            if off and before and not arr[t]:
                tr.add(t, off)
    return tr


def label_episode(kind: str, infos: Mapping[str, Any], success: Sequence[bool] | None = None,
                  cfg: LabelConfig | None = None) -> tuple[str, list[str], list[list]]:
    """``(label, events, events_verbose)`` for one episode (infos of steps 1..T, not the reset)."""
    if kind not in KINDS:
        raise ValueError(f"unknown subtask kind {kind!r}; choose from {KINDS}")
    cfg = cfg or LabelConfig()
    succ = np.asarray(infos["success"] if success is None else success, dtype=bool).reshape(-1)
    T = len(succ)
    force = _arr(infos, "robot_force", T)
    cum = _arr(infos, "robot_cumulative_force", T)
    limit = cfg.force_limit[kind]
    return _LABELLERS[kind](infos, succ, force, cum, limit, T)


def _pick(infos, succ, force, cum, limit, T):
    grasped = _arr(infos, "is_grasped", T, bool)
    contact = _arr(infos, "robot_target_pairwise_force", T) > 0
    tr = _scan("pick", T, [(contact, "contact", "lost_contact", False), (grasped, "grasped", "dropped", False)],
               succ, force, cum, limit)
    ev = tr.events
    if succ.any():
        if len(ev) == 3:
            label = "straightforward_success"
        elif len(ev) > 3 and ev[-1] == "success":
            label = "winding_success"
        elif len(ev) > 3 and EXCEEDED not in ev:
            label = "success_then_drop"
        else:
            label = "success_then_excessive_collisions"
    elif EXCEEDED in ev:
        label = "excessive_collision_failure"
    elif not ev:
        label = "mobility_failure"
    elif len(ev) == 1:
        label = "cant_grasp_failure"
    elif "dropped" in ev and ev[-1] != "grasped":
        label = "drop_failure"
    else:
        label = "too_slow_failure"
    return label, ev, tr.verbose


def _place(infos, succ, force, cum, limit, T):
    grasped = _arr(infos, "is_grasped", T, bool)
    at_goal = _arr(infos, "obj_at_goal", T, bool)
    release = lambda t: "released_at_goal" if at_goal[t] else "released_outside_goal"  # noqa: E731
    tr = _scan("place", T, [(grasped, "grasped", None, False), (at_goal, "obj_at_goal", None, False),
                            (grasped, None, release, False), (at_goal, None, "obj_left_goal", False)],
               succ, force, cum, limit)
    ev = tr.events
    L = lambda name: _last(ev, name)  # noqa: E731
    if succ.any():
        if EXCEEDED in ev:
            label = "success_then_excessive_collisions"
        elif L("obj_at_goal") < L("obj_left_goal"):
            label = "dubious_success"
        elif len(ev) <= 4 and ("released_at_goal" in ev or at_goal[0]):
            label = "placed_in_goal_success"
        elif len(ev) <= 4 and ("released_outside_goal" in ev or not at_goal[0]):
            label = "dropped_to_goal_success"
        else:
            label = "winding_success"
    elif EXCEEDED in ev:
        label = "excessive_collision_failure"
    elif not ev:
        label = "didnt_grasp_failure"
    elif "obj_at_goal" not in ev:
        label = "didnt_reach_goal_failure"
    elif (((len(ev) <= 2 and at_goal[0]) or (L("released_at_goal") > L("released_outside_goal")
                                            and L("released_at_goal") > L("grasped")))
          and L("obj_left_goal") > L("obj_at_goal")):
        label = "place_in_goal_failure"
    elif (((len(ev) <= 2 and not at_goal[0]) or (L("released_outside_goal") > L("released_at_goal")
                                                and L("released_outside_goal") > L("grasped")))
          and L("obj_left_goal") > L("obj_at_goal")):
        label = "drop_to_goal_failure"
    elif L("grasped") > L("released_at_goal") and L("grasped") > L("released_outside_goal"):
        label = "wont_let_go_failure"
    else:
        label = "too_slow_failure"
    return label, ev, tr.verbose


def _navigate(infos, succ, force, cum, limit, T):
    grasped = _arr(infos, "is_grasped", T, bool)
    close = _arr(infos, "navigated_close", T, bool)
    tr = _scan("navigate", T, [(close, "navigated_close", "lost_navigated_close", False),
                               (grasped, "grasped", "dropped", False)], succ, force, cum, limit)
    ev = tr.events
    if succ.any():
        label = ("success_then_excessive_collisions" if EXCEEDED in ev
                 else "success_then_dropped" if "dropped" in ev else "navigation_success")
    else:
        label = ("excessive_collision_failure" if EXCEEDED in ev
                 else "dropped_failure" if "dropped" in ev else "navigation_failure")
    return label, ev, tr.verbose


def _joint(infos, T):
    q = _arr(infos, "handle_active_joint_qpos", T)
    qmax = float(np.mean(_arr(infos, "handle_active_joint_qmax", T)))
    qmin = float(np.mean(_arr(infos, "handle_active_joint_qmin", T)))
    return q, qmin, qmax


def _open(infos, succ, force, cum, limit, T):
    opened = _arr(infos, "articulation_open", T, bool)
    contact = _arr(infos, "robot_target_pairwise_force", T) > 0
    q, qmin, qmax = _joint(infos, T)
    slightly = q > (qmax - qmin) * 0.1 + qmin
    tr = _scan("open", T, [(contact, "contact", "lost_contact", False), (opened, "opened", None, False)],
               succ, force, cum, limit, tail=[(slightly, "slightly_opened", None, False),
                                               (~slightly, "closed", None, True)])
    ev = tr.events
    L = lambda name: _last(ev, name)  # noqa: E731
    if succ.any():
        label = ("success_then_excessive_collisions" if EXCEEDED in ev
                 else "dubious_success" if L("closed") > L("opened") else "open_success")
    elif EXCEEDED in ev:
        label = "excessive_collision_failure"
    elif "contact" not in ev:
        label = "cant_reach_articulation_failure"
    elif "closed" in ev and L("closed") > L("opened") and L("closed") > L("slightly_opened"):
        label = "closed_after_open_failure"
    elif L("slightly_opened") > L("opened"):
        label = "slightly_open_failure"
    elif "opened" in ev:
        label = "too_slow_failure"
    else:
        label = "cant_open_failure"
    return label, ev, tr.verbose


def _close(infos, succ, force, cum, limit, T):
    closed = _arr(infos, "articulation_closed", T, bool)
    contact = _arr(infos, "robot_target_pairwise_force", T) > 0
    q, qmin, qmax = _joint(infos, T)
    slightly = q < q[0] - (qmax - qmin) * 0.05
    tr = _scan("close", T, [(contact, "contact", "lost_contact", False), (closed, "closed", None, False)],
               succ, force, cum, limit, tail=[(slightly, "slightly_closed", None, False),
                                               (~slightly, "opened", None, True)])
    ev = tr.events
    L = lambda name: _last(ev, name)  # noqa: E731
    if succ.any():
        label = ("success_then_excessive_collisions" if EXCEEDED in ev
                 else "dubious_success" if L("opened") > L("closed") else "closed_success")
    elif EXCEEDED in ev:
        label = "excessive_collision_failure"
    elif "contact" not in ev:
        label = "cant_reach_articulation_failure"
    elif "opened" in ev and L("opened") > L("closed") and L("opened") > L("slightly_closed"):
        label = "open_after_closing_failure"
    elif L("slightly_closed") > L("closed") and L("slightly_closed") > L("opened"):
        label = "slightly_closed_failure"
    elif "closed" in ev:
        label = "too_slow_failure"
    else:
        label = "cant_close_failure"
    return label, ev, tr.verbose


_LABELLERS = {"pick": _pick, "place": _place, "navigate": _navigate, "open": _open, "close": _close}


def summarize(records: Sequence[Mapping[str, Any]]) -> dict:
    """Counts over episode records with keys ``subtask``, ``label``, ``kept`` (and ``success_once``)."""
    out: dict[str, Any] = {"episodes": len(records), "kept": sum(bool(r["kept"]) for r in records),
                           "per_subtask": {}}
    by: dict[str, list] = {}
    for r in records:
        by.setdefault(r["subtask"], []).append(r)
    for sub, rs in sorted(by.items()):
        labels = Counter(r["label"] for r in rs)
        kept = Counter(r["label"] for r in rs if r["kept"])
        out["per_subtask"][sub] = {
            "episodes": len(rs), "kept": sum(kept.values()), "dropped": len(rs) - sum(kept.values()),
            "keep_rate": round(sum(kept.values()) / len(rs), 4),
            "success_once": sum(bool(r.get("success_once")) for r in rs),
            "labels": {lab: {"count": n, "kept": kept.get(lab, 0), "dropped": n - kept.get(lab, 0)}
                       for lab, n in sorted(labels.items())},
        }
    return out
