"""Two streaming passes over one bag (bounded memory, whatever its length).

Pass 1 (``scan``): every non-image stream deserialised and extracted to small arrays; camera topics give only
their header stamps (read straight from the serialised bytes: Header is the first field). Then ``align``.
Pass 2 (``frame_stream``): camera messages again in the same order; only the frames the timeline picked are
decoded (at reduced DCT scale where possible), checked, resized to (H, W/2) and composited per step, one
step of lookahead for the temporal-outlier check. Memory: the pending frames of a few steps.
"""
from __future__ import annotations

import struct
from collections import defaultdict
from typing import Iterator

import numpy as np

from pipeline.bags.align import Aligned, EpisodeReject, Extractor, Stream, check_stream, stamp_ns
from pipeline.bags.profiles import Profile
from pipeline.bags.reader import BagReader
from pipeline.frames import FrameError, decode_compressed, decode_raw, resize, thumbnail


def _raw_stamp(raw: bytes, ros1: bool) -> int:
    """Header stamp of a message whose first field is std_msgs/Header, from its serialised bytes."""
    if ros1:  # uint32 seq, uint32 secs, uint32 nsecs
        _, sec, nsec = struct.unpack_from("<III", raw, 0)
    else:  # CDR: 4-byte encapsulation header (byte 1: 0 big / 1 little endian), int32 sec, uint32 nanosec
        fmt = "<iI" if raw[1] == 1 else ">iI"
        sec, nsec = struct.unpack_from(fmt, raw, 4)
    return sec * 1_000_000_000 + nsec


def check_topics(reader: BagReader, profile: Profile, where: str) -> None:
    have = reader.topics()
    for topic, want in profile.topics().items():
        if topic not in have:
            raise EpisodeReject(f"{where}: topic {topic} ({want}) is not in the bag (it has {sorted(have)})")
        if have[topic] != want:
            raise EpisodeReject(f"{where}: topic {topic} carries message type {have[topic]}, the profile expects "
                                f"{want} (unknown or mismatched message type)")


def scan(reader: BagReader, profile: Profile, where: str) -> tuple[dict[str, Stream], dict[str, Stream]]:
    """Pass 1 -> (streams by profile stream name, cameras by name with values = (N, 1) ordinals)."""
    check_topics(reader, profile, where)
    by_topic = {s.topic: name for name, s in profile.streams.items()}
    cam_topic = {c.topic: name for name, c in profile.cameras.items()}
    extract = {name: Extractor(profile, name, f"{where}:{s.topic}") for name, s in profile.streams.items()}
    raw_vals: dict[str, list] = defaultdict(list)
    raw_st: dict[str, list] = defaultdict(list)
    raw_recv: dict[str, list] = defaultdict(list)
    headerless: dict[str, bool] = {}
    for topic, recv, raw in reader.messages(list(by_topic) + list(cam_topic)):
        if topic in cam_topic:
            raw_st[topic].append(_raw_stamp(raw, reader._ros1))
            raw_recv[topic].append(recv)
            continue
        msg = reader.deserialize(raw, topic)
        st, hl = stamp_ns(msg, recv)
        headerless[topic] = hl
        raw_st[topic].append(st)
        raw_recv[topic].append(recv)
        raw_vals[topic].append(extract[by_topic[topic]](msg))
    streams, cams = {}, {}
    for topic, name in list(by_topic.items()) + list(cam_topic.items()):
        if not raw_st[topic]:
            raise EpisodeReject(f"{where}: topic {topic} has no messages")
        st, rc = np.asarray(raw_st[topic], np.int64), np.asarray(raw_recv[topic], np.int64)
        is_cam = topic in cam_topic
        vals = np.arange(len(st), dtype=np.float64)[:, None] if is_cam else np.stack(raw_vals[topic])
        hl = headerless.get(topic, False)
        keep, _ = check_stream(topic, st, rc, None if is_cam else vals, profile, where)
        st, rc, vals = st[keep], rc[keep], vals[keep]
        if len(st) < 2:
            raise EpisodeReject(f"{where}: topic {topic} has fewer than 2 usable messages")
        order = np.argsort(st, kind="stable")
        s = Stream(topic, st[order], vals[order], rc[order], headerless=hl, dropped=int((~keep).sum()))
        (cams if is_cam else streams)[name] = s
    return streams, cams


def _decode(reader: BagReader, profile: Profile, cam: str, raw: bytes, half: tuple[int, int], where: str):
    spec = profile.cameras[cam]
    msg = reader.deserialize(raw, spec.topic)
    if spec.type.endswith("CompressedImage"):
        return decode_compressed(msg.data.tobytes(), msg.format, where=where, out_hw=half)
    else:
        img = decode_raw(msg.height, msg.width, msg.encoding, msg.step, msg.data.tobytes(), msg.is_bigendian,
                         where=where)
    return resize(img, half)


def frame_stream(reader: BagReader, profile: Profile, al: Aligned, image_hw: tuple[int, int], where: str,
                 temporal_check: bool = True) -> Iterator[tuple[int, np.ndarray, bool, str]]:
    """Pass 2 -> (step, composite (H, W, 3) uint8, usable, problem) for every step in order."""
    H, W = image_hw
    half = (H, W // 2)
    T = len(al.step_ns)
    cams = list(profile.cameras)
    topic2cam = {profile.cameras[c].topic: c for c in cams}
    need = {c: defaultdict(list) for c in cams}
    for c in cams:
        for s, k in enumerate(al.cam_index[c]):
            need[c][int(k)].append(s)
    last_use = {c: {k: v[-1] for k, v in need[c].items()} for c in cams}
    store: dict[str, dict[int, tuple]] = {c: {} for c in cams}
    prev_thumb: dict[str, np.ndarray | None] = {c: None for c in cams}
    counters = {c: 0 for c in cams}
    blank = np.zeros((H, W, 3), np.uint8)
    nxt = 0

    def ready(s: int) -> bool:
        return all(int(al.cam_index[c][s]) in store[c] and (s + 1 >= T or int(al.cam_index[c][s + 1]) in store[c])
                   for c in cams)

    def finish(s: int):
        halves, problems = [], []
        for c in cams:
            k = int(al.cam_index[c][s])
            img, thumb, err = store[c][k]
            if err:
                problems.append(err)
            elif temporal_check and prev_thumb[c] is not None and s + 1 < T:
                nk = int(al.cam_index[c][s + 1])
                nthumb = store[c][nk][1]
                if nthumb is not None and nk != k:
                    d_prev = np.abs(thumb - prev_thumb[c]).mean()
                    d_next = np.abs(thumb - nthumb).mean()
                    d_skip = np.abs(nthumb - prev_thumb[c]).mean()
                    if min(d_prev, d_next) > 2.0 * d_skip + 6.0:
                        problems.append(f"{where}:{profile.cameras[c].topic} frame {k}: temporal outlier "
                                        f"(differs {min(d_prev, d_next):.0f} grey levels from both neighbours, "
                                        f"they differ {d_skip:.0f}): likely a corrupt JPEG that decodes")
            if not err:
                prev_thumb[c] = thumb
            halves.append(img if img is not None else blank[:, : W // 2])
            if last_use[c][k] == s:
                del store[c][k]
        comp = np.concatenate(halves, axis=1)
        return s, comp, bool(al.step_valid[s]) and not problems, "; ".join(problems)

    topics = [profile.cameras[c].topic for c in cams]
    for topic, _, raw in reader.messages(topics):
        c = topic2cam[topic]
        k = counters[c]
        counters[c] += 1
        if k not in need[c]:
            continue
        fwhere = f"{where}:{topic} frame {k}"
        try:
            img = _decode(reader, profile, c, raw, half, fwhere)
            store[c][k] = (img, thumbnail(img), "")
        except FrameError as e:
            store[c][k] = (None, None, str(e))
        while nxt < T and ready(nxt):
            yield finish(nxt)
            nxt += 1
    for c in cams:  # frames pass 1 saw but pass 2 did not (should not happen): report, never invent
        for k in need[c]:
            if k not in store[c] and any(s >= nxt for s in need[c][k]):
                store[c][k] = (None, None, f"{where}:{profile.cameras[c].topic} frame {k} missing in pass 2")
    while nxt < T:
        yield finish(nxt)
        nxt += 1
