"""Time alignment of bag streams to the control-rate timeline, by header stamps.

Rules (the profile's ``streams`` / ``rules``; the user guide is ``docs/bags.md``):
  * stamps are int64 nanoseconds from ``header.stamp``; headerless messages (Twist) use the receive time and
    are flagged ``headerless`` in the report. Bad stamps - zero, further than ``max_stamp_skew_s`` from the
    receive time, or going backwards within a topic (swapped) - and NaN/inf values are ``bad_data``: reject
    the episode, or drop those messages (``bad_data: drop``);
  * timeline (grid): every 1/rate from the latest first stamp to the earliest last stamp of the
    *header-stamped* streams and cameras (their clock is the recording's); a headerless stream never sets the
    grid's phase (its receive time carries the network delay) - it only moves the start on by whole periods
    until it has data, and the end back to its last message;
  * actions derived from measured states (``derive: target | delta``, ``lead_steps`` N): the value at step
    t + N, or its change since t; the last N steps of the grid have no future and are cut off;
  * ``interp`` streams (joints): linear interpolation between the bracketing samples; a step whose
    bracketing samples are more than ``max_gap_s`` apart is a gap;
  * ``hold`` streams (odometry, commands): the latest sample at or before the step (an explicit check for
    "none yet"); older than ``max_age_s`` is a gap (stale);
  * cameras: the nearest frame by stamp within ``camera_max_offset`` control periods (default half a
    period), else the step has no frame (a gap);
  * gaps: ``reject`` the episode, ``split`` it into the valid runs (>= ``min_segment_s``; shorter ones are
    reported), or ``mask`` them (the writer drops windows touching them).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.bags.profiles import Component, Profile


class EpisodeReject(Exception):
    """The episode must be quarantined; ``str()`` is the reason recorded in the manifest."""


@dataclass
class Stream:
    """One topic after pass 1: stamps (N,) int64 ns (sorted), values (N, d) float64."""

    topic: str
    stamps: np.ndarray
    values: np.ndarray
    recv: np.ndarray
    headerless: bool = False
    dropped: int = 0  # messages dropped as bad data (bad_data: drop)
    image: dict | None = None  # cameras: the image size (``stream.camera_image``)


@dataclass
class Aligned:
    step_ns: np.ndarray  # (T,) int64
    actions: np.ndarray  # (T, d_a) float32
    state: np.ndarray  # (T, d_s) float32
    cam_index: dict[str, np.ndarray]  # camera -> (T,) ordinal of the chosen frame within its topic
    step_valid: np.ndarray  # (T,) bool
    segments: list[tuple[int, int]]  # [start, end) step ranges to write
    report: dict = field(default_factory=dict)


def stamp_ns(msg, recv_ns: int) -> tuple[int, bool]:
    """(stamp ns, headerless)."""
    h = getattr(msg, "header", None)
    if h is None:
        return int(recv_ns), True
    return int(h.stamp.sec) * 1_000_000_000 + int(h.stamp.nanosec), False


class Extractor:
    """Message -> float64 vector for the components of one stream (in component order)."""

    def __init__(self, profile: Profile, stream: str, where: str):
        self.profile, self.where = profile, where
        self.comps: list[Component] = [c for c in profile.action + profile.state if c.stream == stream]
        self._names_cache: dict[tuple, list[np.ndarray]] = {}
        self.size = sum(profile.component_size(c) for c in self.comps)

    def __call__(self, msg) -> np.ndarray:
        parts = []
        names = None
        values: dict[str, np.ndarray] = {}  # JointState field -> float64 array, converted once per message
        for c in self.comps:
            if c.group:
                if names is None:
                    names = tuple(msg.name)
                idx = self._names_cache.get((names, c.group))
                if idx is None:
                    missing = [j for j in self.profile.joint_groups[c.group] if j not in names]
                    if missing:
                        raise EpisodeReject(f"{self.where}: joints {missing} of group '{c.group}' not in the "
                                            f"message's names {list(names)} (profile mismatch)")
                    idx = np.array([names.index(j) for j in self.profile.joint_groups[c.group]])
                    self._names_cache[(names, c.group)] = idx
                arr = values.get(c.value)
                if arr is None:
                    arr = values[c.value] = np.asarray(getattr(msg, c.value), np.float64)
                if len(arr) != len(names):
                    raise EpisodeReject(f"{self.where}: JointState has {len(names)} names but {len(arr)} "
                                        f"{c.value} values")
                parts.append(arr[idx])
            else:
                v = msg
                for attr in c.field.split("."):
                    if not hasattr(v, attr):
                        raise EpisodeReject(f"{self.where}: message has no field '{c.field}' (profile mismatch)")
                    v = getattr(v, attr)
                arr = np.atleast_1d(np.asarray(v, np.float64))
                if arr.shape != (c.size,):
                    raise EpisodeReject(f"{self.where}: field '{c.field}' has shape {arr.shape}, profile says "
                                        f"{c.size} value(s)")
                parts.append(arr)
        return np.concatenate(parts)


def check_stream(topic: str, stamps: np.ndarray, recv: np.ndarray, values: np.ndarray | None, profile: Profile,
                 where: str) -> tuple[np.ndarray, list[str]]:
    """Validate stamps / values in receive order; returns (keep mask, problems). Rejects under bad_data=reject."""
    n = len(stamps)
    keep = np.ones(n, bool)
    problems = []
    zero = stamps <= 0
    skew = (np.abs(stamps - recv) > profile.rules.max_stamp_skew_s * 1e9) & ~zero
    back = np.zeros(n, bool)
    if n > 1:
        running = np.maximum.accumulate(np.where(zero | skew, np.iinfo(np.int64).min, stamps))
        back[1:] = stamps[1:] < running[:-1]
        back &= ~(zero | skew)
    for mask, what in ((zero, "zero header stamps"), (skew, "header stamps far from receive time"),
                       (back, "header stamps going backwards (swapped / out of order)")):
        if mask.any():
            problems.append(f"{int(mask.sum())} {what} on {topic} (first at message {int(np.argmax(mask))})")
            keep &= ~mask
    if values is not None:
        bad = ~np.isfinite(values).all(axis=1)
        if bad.any():
            problems.append(f"{int(bad.sum())} NaN/inf values on {topic} (first at message {int(np.argmax(bad))})")
            keep &= ~bad
    if problems and profile.rules.bad_data == "reject":
        raise EpisodeReject(f"{where}: " + "; ".join(problems))
    return keep, problems


def _interp(s: Stream, t: np.ndarray, max_gap_ns: int) -> tuple[np.ndarray, np.ndarray]:
    rel = (s.stamps - t[0]).astype(np.float64)
    tr = (t - t[0]).astype(np.float64)
    out = np.stack([np.interp(tr, rel, s.values[:, j]) for j in range(s.values.shape[1])], 1)
    nxt = np.searchsorted(s.stamps, t, side="left")
    prev = np.searchsorted(s.stamps, t, side="right") - 1
    exact = (nxt < len(s.stamps)) & (s.stamps[np.minimum(nxt, len(s.stamps) - 1)] == t)
    inside = (prev >= 0) & (nxt < len(s.stamps))
    span = np.where(inside, s.stamps[np.minimum(nxt, len(s.stamps) - 1)] - s.stamps[np.maximum(prev, 0)], 0)
    valid = exact | (inside & (span <= max_gap_ns))
    return out, valid


def _hold(s: Stream, t: np.ndarray, max_age_ns: int) -> tuple[np.ndarray, np.ndarray]:
    idx = np.searchsorted(s.stamps, t, side="right") - 1
    have = idx >= 0  # searchsorted(...) - 1 == -1: nothing received yet (must not wrap to the last sample)
    safe = np.maximum(idx, 0)
    age = t - s.stamps[safe]
    return s.values[safe], have & (age <= max_age_ns)


def _nearest(stamps: np.ndarray, t: np.ndarray, max_off_ns: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(ordinal into the *sorted* stamps, valid, |offset| ns)."""
    j = np.clip(np.searchsorted(stamps, t), 1, len(stamps) - 1) if len(stamps) > 1 else np.zeros(len(t), int)
    left, right = stamps[j - 1] if len(stamps) > 1 else stamps[j], stamps[j]
    pick = np.where(np.abs(t - left) <= np.abs(right - t), j - 1, j) if len(stamps) > 1 else j
    off = np.abs(stamps[pick] - t)
    return pick, off <= max_off_ns, off


def _runs(valid: np.ndarray) -> list[tuple[int, int]]:
    runs, start = [], None
    for i, v in enumerate(valid):
        if v and start is None:
            start = i
        if not v and start is not None:
            runs.append((start, i))
            start = None
    if start is not None:
        runs.append((start, len(valid)))
    return runs


def stamp_stats(stamps: np.ndarray) -> dict:
    """Rate and holes of one topic from its sorted stamps: median rate, intervals over 1.5x the median
    (``stamp_gaps``) and the messages they are missing by that rate (``missing_estimate``), the largest
    interval."""
    if len(stamps) < 2:
        return {"rate_hz": None, "stamp_gaps": 0, "missing_estimate": 0, "max_interval_ms": None}
    dt = np.diff(stamps).astype(np.float64)
    med = float(np.median(dt))
    if med <= 0:
        return {"rate_hz": None, "stamp_gaps": 0, "missing_estimate": 0, "max_interval_ms": float(dt.max() / 1e6)}
    big = dt > 1.5 * med
    return {"rate_hz": round(1e9 / med, 3), "stamp_gaps": int(big.sum()),
            "missing_estimate": int(np.maximum(np.round(dt[big] / med) - 1, 0).sum()),
            "max_interval_ms": round(float(dt.max() / 1e6), 3)}


def grid(profile: Profile, streams: dict[str, Stream], cams: dict[str, Stream], where: str) -> tuple[int, int, dict]:
    """(start ns, end ns, report): the grid spans the header-stamped streams (and cameras); headerless streams
    only delay the start by whole periods (phase unchanged) and pull the end in."""
    period = profile.period_ns
    stamped = {n: s for n, s in streams.items() if not s.headerless}
    stamped.update({f"camera {n}": s for n, s in cams.items()})
    anchor = max(stamped, key=lambda n: stamped[n].stamps[0])
    end_by = min(stamped, key=lambda n: stamped[n].stamps[-1])
    start, end = int(stamped[anchor].stamps[0]), int(stamped[end_by].stamps[-1])
    shifted = {}
    for name, s in streams.items():
        if not s.headerless:
            continue
        first = int(s.stamps[0])
        if first > start:
            k = -(-(first - start) // period)
            start += k * period
            shifted[name] = int(k)
        if int(s.stamps[-1]) < end:
            end, end_by = int(s.stamps[-1]), name
    if end <= start:
        raise EpisodeReject(f"{where}: the streams do not overlap in time")
    every = list(streams.values()) + list(cams.values())
    recorded = (max(int(s.stamps[-1]) for s in every) - min(int(s.stamps[0]) for s in every)) / 1e9
    # what the timeline keeps of the recording, and which streams bound it (a stream that stops early ends it)
    return start, end, {"anchor": anchor, "end_set_by": end_by, "headerless_start_delay_steps": shifted,
                        "recorded_s": round(recorded, 3), "timeline_s": round((end - start) / 1e9, 3)}


def align(profile: Profile, streams: dict[str, Stream], cams: dict[str, Stream], where: str) -> Aligned:
    """Put every stream on the control timeline; apply the gap rule. ``cams[name].values`` = ordinals (N, 1)."""
    period = profile.period_ns
    start, end, grid_report = grid(profile, streams, cams, where)
    lead = profile.action_lead_steps
    T_full = int((end - start) // period) + 1
    T = T_full - lead
    if T < 1:
        raise EpisodeReject(f"{where}: too short for actions derived {lead} step(s) ahead")
    t_full = start + np.arange(T_full, dtype=np.int64) * period
    t = t_full[:T]
    cols, oks, valid = {}, {}, np.ones(T, bool)
    report = {"streams": {}, "cameras": {}}
    for name, s in streams.items():
        spec = profile.streams[name]
        if spec.align == "interp":
            vals, ok = _interp(s, t_full, int(spec.max_gap_s * 1e9))
        else:
            vals, ok = _hold(s, t_full, int(spec.max_age_s * 1e9))
        cols[name], oks[name] = vals, ok
        report["streams"][name] = {"topic": s.topic, "messages": int(len(s.stamps)), "headerless": s.headerless,
                                   "stamp_source": "receive time" if s.headerless else "header",
                                   "bad_data_dropped": s.dropped, "align": spec.align, **stamp_stats(s.stamps)}
    for c in profile.action:  # a derived action also needs its stream valid lead_steps later
        if c.derive:
            valid &= oks[c.stream][c.lead_steps:c.lead_steps + T]
    for name in streams:
        ok = oks[name][:T]
        valid &= ok
        report["streams"][name]["gap_steps"] = int((~ok).sum())
    cam_index = {}
    for name, s in cams.items():
        pick, ok, off = _nearest(s.stamps, t, profile.rules.camera_max_offset * period)
        cam_index[name] = s.values[pick, 0].astype(np.int64)
        valid &= ok
        st = stamp_stats(s.stamps)
        report["cameras"][name] = {"topic": s.topic, "frames": int(len(s.stamps)), "bad_data_dropped": s.dropped,
                                   "rate_hz": st["rate_hz"], "missing_frames": st["missing_estimate"],
                                   "missing_steps": int((~ok).sum()), "max_offset_ms": float(off[ok].max() / 1e6)
                                   if ok.any() else None, "image": s.image}
    actions = _assemble(profile, profile.action, cols, T)
    state = _assemble(profile, profile.state, cols, T)
    report.update({"steps": T, "start_ns": int(start), "rate_hz": profile.control_rate_hz, "grid": grid_report,
                   "gap_steps": int((~valid).sum()), "rule": profile.rules.gap})
    if lead:
        report["derived_actions"] = [{"component": i, "stream": c.stream, "derive": c.derive,
                                      "lead_steps": c.lead_steps} for i, c in enumerate(profile.action) if c.derive]
        report["trimmed_end_steps"] = lead
    segments = [(0, T)]
    if not valid.all():
        runs = _runs(~valid)
        desc = ", ".join(f"{(b - a) / profile.control_rate_hz:.2f} s at t={(t[a] - start) / 1e9:.2f} s"
                         for a, b in runs[:3])
        bad = [k for k, v in {**report["streams"], **report["cameras"]}.items()
               if v.get("gap_steps", v.get("missing_steps", 0))]
        if profile.rules.gap == "reject":
            raise EpisodeReject(f"{where}: {len(runs)} gap(s) beyond the limits ({desc}; in {sorted(bad)})")
        report["gaps"] = [{"steps": [int(a), int(b)], "seconds": round((b - a) / profile.control_rate_hz, 3)}
                          for a, b in runs]
        if profile.rules.gap == "split":
            min_len = int(np.ceil(profile.rules.min_segment_s * profile.control_rate_hz))
            good = _runs(valid)
            segments = [r for r in good if r[1] - r[0] >= min_len]
            report["short_segments"] = [list(r) for r in good if r[1] - r[0] < min_len]
            if not segments:
                raise EpisodeReject(f"{where}: gaps ({desc}) leave no piece of >= {profile.rules.min_segment_s} s")
    return Aligned(t, actions, state, cam_index, valid, segments, report)


def _assemble(profile: Profile, comps: list[Component], cols: dict[str, np.ndarray], T: int) -> np.ndarray:
    """(T, d) float32 from the streams' grid columns (each (T + lead, d_stream)); derived components read
    ``lead_steps`` ahead (target) or the change over them (delta)."""
    parts = []
    for c in comps:
        # a stream's vector lays out its components in action-then-state order (see Extractor)
        order = [x for x in profile.action + profile.state if x.stream == c.stream]
        o = sum(profile.component_size(x) for x in order[: order.index(c)])
        col = cols[c.stream][:, o:o + profile.component_size(c)]
        if c.derive == "target":
            parts.append(col[c.lead_steps:c.lead_steps + T])
        elif c.derive == "delta":
            parts.append(col[c.lead_steps:c.lead_steps + T] - col[:T])
        else:
            parts.append(col[:T])
    return np.concatenate(parts, 1).astype(np.float32)


def alignment_error(aligned: Aligned, truth: dict, seg: tuple[int, int] | None = None) -> dict | None:
    """Max / mean abs error of the ARX sample layout against the generator's analytic motion (None for a truth
    of another layout, or arrays not in the ARX profile's layout)."""
    if truth.get("layout", "arx") != "arx" or aligned.state.shape[1] != 10 or aligned.actions.shape[1] != 10:
        return None
    motion = truth["motion"]
    a, b = seg or (0, len(aligned.step_ns))
    tau = (aligned.step_ns[a:b] - truth["t0_ns"]) / 1e9
    st, ac = aligned.state[a:b].astype(np.float64), aligned.actions[a:b].astype(np.float64)
    errs = {"joints": np.abs(st[:, :8] - motion.joints(tau)), "base": np.abs(st[:, 8:10] - motion.base(tau)),
            "joint_targets": np.abs(ac[:, :8] - motion.action_joints(tau)),
            "base_command": np.abs(ac[:, 8:10] - motion.base(tau))}
    return {k: {"max": float(v.max()), "mean": float(v.mean())} for k, v in errs.items()}
