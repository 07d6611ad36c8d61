"""Two streaming passes over one bag (bounded memory, whatever its length).

Pass 1 (``scan``): every non-image stream deserialised and extracted to small arrays; camera topics give only
their header stamps (read straight from the serialised bytes: Header is the first field). Then ``align``.
Pass 2 (``frame_stream``): camera messages again in the same order; only the frames the timeline picked are
decoded (at reduced DCT scale where the camera's ``aspect`` policy keeps fewer pixels than the image has, or
the camera's ``jpeg_max_upscale`` allows the fit to upscale a reduced decode),
checked, fitted to (H, W/2) - in a small thread pool, a few steps ahead of the reading - and composited per
step in order, one step of lookahead for the temporal-outlier check. Memory: the pending frames of a few steps.
OpenCV runs single-threaded inside the pool (``cv_threads``): its own worker threads only spin against ours.
"""
from __future__ import annotations

import os
import struct
from collections import defaultdict, deque
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Iterator

import cv2
import numpy as np

from pipeline.bags.align import Aligned, EpisodeReject, Extractor, Stream, check_stream, stamp_ns
from pipeline.bags.profiles import Profile
from pipeline.bags.reader import BagReader
from mobilewam.frames import (FrameError, decode_compressed, decode_raw, decode_size, fit, fit_box, format_problem,
                              image_size, is_png, reduced_hw, thumbnail)

# decode threads per frame stream: cv2 releases the GIL in imdecode / resize, so they run beside the reading
DECODE_THREADS = max(1, min(2, os.cpu_count() or 1))


def _raw_stamp(raw: bytes, ros1: bool) -> int:
    """Header stamp of a message whose first field is std_msgs/Header, from its serialised bytes."""
    if ros1:  # uint32 seq, uint32 secs, uint32 nsecs
        _, sec, nsec = struct.unpack_from("<III", raw, 0)
    else:  # CDR: 4-byte encapsulation header (byte 1: 0 big / 1 little endian), int32 sec, uint32 nanosec
        fmt = "<iI" if raw[1] == 1 else ">iI"
        sec, nsec = struct.unpack_from(fmt, raw, 4)
    return sec * 1_000_000_000 + nsec


def camera_image(reader: BagReader, profile: Profile, cam: str, raw: bytes) -> dict:
    """Size of a camera's image, from one message (the header alone for compressed images)."""
    spec = profile.cameras[cam]
    msg = reader.deserialize(raw, spec.topic)
    if spec.type.endswith("CompressedImage"):
        data = msg.data.tobytes()
        problem = format_problem(msg.format)
        if problem:
            raise EpisodeReject(f"{reader.path}:{spec.topic} (camera {cam}): {problem}")
        try:
            h, w = image_size(data, msg.format)
        except FrameError as e:
            return {"source_hw": None, "aspect": spec.aspect, "note": f"size unknown: {e}"}
        return {"source_hw": [h, w], "aspect": spec.aspect, "jpeg": not is_png(data, msg.format),
                "jpeg_max_upscale": spec.jpeg_max_upscale}
    out = {"source_hw": [int(msg.height), int(msg.width)], "aspect": spec.aspect}
    if "16" in (msg.encoding or ""):  # 16-bit images keep their top 8 bits: say how much of the range they use
        v = np.frombuffer(msg.data.tobytes(), ">u2" if msg.is_bigendian else "<u2")
        out.update(encoding=msg.encoding, uint16_max_value=int(v.max()) if v.size else 0)
    return out


def fit_report(image: dict, half: tuple[int, int]) -> dict:
    """Where the ``aspect`` policy puts a camera's image in its (H, W/2) half of the composite, for the manifest:
    the source rows/columns kept, the target box, ``aspect_distortion`` (target aspect / kept aspect: 1.0
    keeps shapes; ``stretch`` of another aspect ratio gives something else) and, for JPEGs, ``decoded_hw``: the
    size libjpeg decodes to (a reduced DCT scale where the fit allows; see ``jpeg_max_upscale``)."""
    if not image.get("source_hw"):
        return dict(image)
    src = image["source_hw"]
    (y0, y1, x0, x1), (ty0, ty1, tx0, tx1) = fit_box(src, half, image["aspect"])
    out = {k: v for k, v in image.items() if k != "jpeg"}
    out.update({"slot_hw": list(half), "kept_source": [y0, y1, x0, x1], "placed": [ty0, ty1, tx0, tx1],
                "aspect_distortion": round(((ty1 - ty0) / (tx1 - tx0)) / ((y1 - y0) / (x1 - x0)), 4)})
    if image.get("jpeg"):
        dec = reduced_hw(src, decode_size(src, half, image["aspect"], image.get("jpeg_max_upscale", 1.0)))
        out["decoded_hw"] = list(dec)
    return out


def check_topics(reader: BagReader, profile: Profile, where: str) -> None:
    have, mixed = reader.topics(), reader.mixed_topics()
    for topic, want in profile.topics().items():
        if topic in mixed:
            raise EpisodeReject(f"{where}: topic {topic} carries {len(mixed[topic])} message types "
                                f"({', '.join(mixed[topic])}: publishers of different types); the profile reads "
                                f"{want} from it, record the others on a topic of their own")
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
    first_raw: dict[str, bytes] = {}
    for topic, recv, raw in reader.messages(list(by_topic) + list(cam_topic)):
        if topic in cam_topic:
            if topic not in first_raw:
                first_raw[topic] = raw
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
    for topic, name in cam_topic.items():
        cams[name].image = camera_image(reader, profile, name, first_raw[topic])
    return streams, cams


def compressed_fields(raw: bytes, ros1: bool) -> tuple[bytes, str] | None:
    """(data, format) of a serialised ``sensor_msgs/CompressedImage`` read straight from its bytes (Header,
    string format, uint8[] data; ROS1 or little/big-endian CDR), or None when they do not add up (then the
    typestore's deserialiser decides)."""
    n = len(raw)
    if ros1:
        pos, fmt = 12, "<I"  # seq, stamp
    else:
        if n < 12:
            return None
        fmt, pos = ("<I" if raw[1] == 1 else ">I"), 4 + 8  # encapsulation, sec, nanosec

    def string_or_seq(pos: int) -> tuple[bytes, int] | None:
        if not ros1:
            pos += (-(pos - 4)) % 4  # CDR aligns a uint32 length to 4 from the payload start
        if pos + 4 > n:
            return None
        (length,) = struct.unpack_from(fmt, raw, pos)
        if pos + 4 + length > n:
            return None
        return raw[pos + 4:pos + 4 + length], pos + 4 + length

    got = string_or_seq(pos)  # header.frame_id
    got = got and string_or_seq(got[1])  # format
    if not got:
        return None
    form, pos = got
    got = string_or_seq(pos)  # data
    if not got:
        return None
    form = (form[:-1] if not ros1 and form.endswith(b"\x00") else form).decode(errors="replace")
    return got[0], form


def _job(reader: BagReader, profile: Profile, cam: str, raw: bytes, where: str) -> tuple:
    """Deserialise one camera message (in the reading thread: a bad message raises where it did before)."""
    spec = profile.cameras[cam]
    if spec.type.endswith("CompressedImage"):
        fields = compressed_fields(raw, reader._ros1)
        if fields is not None:
            return "compressed", fields, where
        msg = reader.deserialize(raw, spec.topic)
        return "compressed", (msg.data.tobytes(), msg.format), where
    msg = reader.deserialize(raw, spec.topic)
    return "raw", (msg.height, msg.width, msg.encoding, msg.step, msg.data.tobytes(), msg.is_bigendian), where


def _run_job(job: tuple, half: tuple[int, int], dst: np.ndarray | None, aspect: str = "stretch",
             max_upscale: float = 1.0) -> tuple:
    """Decode (with the corrupt-JPEG checks) + fit (into ``dst``, a composite's half, when given) +
    thumbnail -> (img (H, W/2, 3), thumb, problem)."""
    kind, args, where = job
    try:
        if kind == "compressed":
            img = decode_compressed(*args, where=where, out_hw=half, dst=dst, aspect=aspect, max_upscale=max_upscale)
        else:
            img = fit(decode_raw(*args, where=where), half, aspect, dst)
        return img, thumbnail(img), ""
    except FrameError as e:
        return None, None, str(e)


def _done(fn, *args) -> Future:
    """``fn(*args)`` run now, as a completed Future (its exception kept for later, like a pool's)."""
    f: Future = Future()
    try:
        f.set_result(fn(*args))
    except Exception as e:
        f.set_exception(e)
    return f


def frame_stream(reader: BagReader, profile: Profile, al: Aligned, image_hw: tuple[int, int], where: str,
                 temporal_check: bool = True,
                 threads: int | None = None) -> Iterator[tuple[int, np.ndarray, bool, str]]:
    """Pass 2 -> (step, composite (H, W, 3) uint8, usable, problem) for every step in order.

    Frames decode in a pool of ``threads`` (default ``DECODE_THREADS``; 0: in this thread) while this thread
    reads on. The output - every step, and the point where an error surfaces - is the same as decoding each
    frame as it is read and yielding a step as soon as its frames and the next step's are decoded (the
    "in-order rule"): a step is finished only once the in-order rule would have yielded it, and only after every
    frame read before that moment has decoded without an exception (FrameErrors are problems, not exceptions)."""
    H, W = image_hw
    half, W2 = (H, W // 2), W // 2
    T = len(al.step_ns)
    cams = list(profile.cameras)
    width = len(cams) * W2
    topic2cam = {profile.cameras[c].topic: c for c in cams}
    need = {c: defaultdict(list) for c in cams}
    for c in cams:
        for s, k in enumerate(al.cam_index[c]):
            need[c][int(k)].append(s)
    last_use = {c: {k: v[-1] for k, v in need[c].items()} for c in cams}
    store: dict[str, dict[int, Future]] = {c: {} for c in cams}  # frame ordinal -> (img, thumb, problem)
    prev_thumb: dict[str, np.ndarray | None] = {c: None for c in cams}
    counters = {c: 0 for c in cams}
    comps: dict[int, np.ndarray] = {}  # step -> its composite (H, width, 3), from when its first frame is read
    threads = DECODE_THREADS if threads is None else max(0, int(threads))
    lookahead = 2 * threads + 2 if threads else 0  # steps read ahead of the one finished: work for the pool
    pending: deque[tuple[int, Future]] = deque()  # (steps the in-order rule had yielded when read, decode)
    nxt = 0  # steps yielded
    nxt_inorder = 0  # steps the in-order rule would have yielded by now

    def ready(s: int) -> bool:
        return all(int(al.cam_index[c][s]) in store[c] and (s + 1 >= T or int(al.cam_index[c][s + 1]) in store[c])
                   for c in cams)

    def settle(s: int) -> None:
        """Raise the first exception of a frame read before the in-order rule would have yielded step ``s``."""
        while pending and pending[0][0] <= s:
            pending.popleft()[1].result()

    def composite(s: int) -> np.ndarray:
        comp = comps.get(s)
        if comp is None:
            comp = comps[s] = np.empty((H, width, 3), np.uint8)
        return comp

    def finish(s: int):
        settle(s)
        comp, problems = composite(s), []
        del comps[s]
        for ci, c in enumerate(cams):
            k = int(al.cam_index[c][s])
            img, thumb, err = store[c][k].result()
            if err:
                problems.append(err)
            elif temporal_check and prev_thumb[c] is not None and s + 1 < T:
                nk = int(al.cam_index[c][s + 1])
                nthumb = store[c][nk].result()[1]
                if nthumb is not None and nk != k:  # mean |difference| of the 16x16 thumbnails (cv2: ~10x numpy)
                    d_prev = cv2.norm(thumb, prev_thumb[c], cv2.NORM_L1) / thumb.size
                    d_next = cv2.norm(thumb, nthumb, cv2.NORM_L1) / thumb.size
                    d_skip = cv2.norm(nthumb, prev_thumb[c], cv2.NORM_L1) / thumb.size
                    if min(d_prev, d_next) > 2.0 * d_skip + 6.0:
                        problems.append(f"{where}:{profile.cameras[c].topic} frame {k}: temporal outlier "
                                        f"(differs {min(d_prev, d_next):.0f} grey levels from both neighbours, "
                                        f"they differ {d_skip:.0f}): likely a corrupt JPEG that decodes")
            if not err:
                prev_thumb[c] = thumb
            if img is None:
                comp[:, ci * W2:(ci + 1) * W2] = 0
            elif len(need[c][k]) > 1:  # a frame of several steps was decoded into a buffer of its own
                comp[:, ci * W2:(ci + 1) * W2] = img
            if last_use[c][k] == s:
                del store[c][k]
        return s, comp, bool(al.step_valid[s]) and not problems, "; ".join(problems)

    pool = ThreadPoolExecutor(threads, thread_name_prefix="frame-decode") if threads else None
    topics = [profile.cameras[c].topic for c in cams]
    failed: Exception | None = None
    try:
        messages = reader.messages(topics)
        while True:
            try:  # reading / deserialising: an error here surfaces after the steps the in-order rule had yielded
                topic, _, raw = next(messages)
                c = topic2cam[topic]
                k = counters[c]
                counters[c] += 1
                if k not in need[c]:
                    continue
                job = _job(reader, profile, c, raw, f"{where}:{topic} frame {k}")
            except StopIteration:
                break
            except Exception as e:
                failed = e
                break
            uses = need[c][k]  # a frame of one step is resized straight into that step's composite
            ci = cams.index(c)
            dst = composite(uses[0])[:, ci * W2:(ci + 1) * W2] if len(uses) == 1 else None
            spec = profile.cameras[c]
            args = (job, half, dst, spec.aspect, spec.jpeg_max_upscale)
            fut = pool.submit(_run_job, *args) if pool else _done(_run_job, *args)
            store[c][k] = fut
            pending.append((nxt_inorder, fut))
            while nxt_inorder < T and ready(nxt_inorder):
                nxt_inorder += 1
            while nxt_inorder - nxt > lookahead:
                yield finish(nxt)
                nxt += 1
        while nxt < nxt_inorder:
            yield finish(nxt)
            nxt += 1
        if failed is not None:
            settle(T)
            raise failed
        for c in cams:  # frames pass 1 saw but pass 2 did not (should not happen): report, never invent
            for k in need[c]:
                if k not in store[c] and any(s >= nxt for s in need[c][k]):
                    msg = f"{where}:{profile.cameras[c].topic} frame {k} missing in pass 2"
                    store[c][k] = _done(lambda m=msg: (None, None, m))
        while nxt < T:
            yield finish(nxt)
            nxt += 1
        settle(T)
    finally:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
