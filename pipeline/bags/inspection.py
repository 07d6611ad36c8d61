"""``mobilewam data inspect BAG``: what a bag holds, as a table - the first step of writing a robot profile.

Per topic: message type (and whether the bag defines it), count, median rate, stamp source (``header`` when
the type's first field is a ``std_msgs/Header``, else ``receive`` time), median receive delay behind the header
stamp, holes (intervals over 1.5x the median: how many, the messages they miss at that rate, the largest),
bad stamps (zero / going backwards) and, for images, size and encoding. One streaming pass over the raw
bytes (stamps read straight from the serialised header); nothing is decoded but the first image's header.
"""
from __future__ import annotations

import os

import numpy as np

from pipeline.bags.align import stamp_stats
from pipeline.bags.profiles import IMAGE_TYPES, Profile
from pipeline.bags.reader import BagReader
from pipeline.bags.stream import _raw_stamp
from mobilewam.frames import FrameError, image_size

HEADER = "std_msgs/msg/Header"


def _has_header(ts, msgtype: str) -> bool | None:
    """True / False, or None when the type has no definition (neither in the bag nor the profile)."""
    defs = ts.fielddefs.get(msgtype)
    if defs is None:
        return None
    fields = defs[1]
    return bool(fields) and fields[0][0] == "header" and fields[0][1][1] == HEADER


def inspect_bag(path: str, profile: Profile | None = None) -> dict:
    """The table's data as a dict (also what ``--json`` prints)."""
    with BagReader(path, profile) as r:
        topics, mixed = r.topics(), r.mixed_topics()
        hdr = {t: None if t in mixed else _has_header(r.ts, ty) for t, ty in topics.items()}
        recv: dict[str, list[int]] = {t: [] for t in topics}
        stamps: dict[str, list[int]] = {t: [] for t in topics if hdr[t]}
        first: dict[str, bytes] = {}
        for topic, ns, raw in r.messages(list(topics)):
            recv[topic].append(ns)
            if hdr[topic]:
                stamps[topic].append(_raw_stamp(raw, r._ros1))
            if topic not in first and topics[topic] in IMAGE_TYPES:
                first[topic] = raw
        rows = []
        for t in sorted(topics):
            rc = np.asarray(recv[t], np.int64)
            row = {"topic": t, "type": " + ".join(mixed.get(t, [topics[t]])),
                   "defined": t in mixed or hdr[t] is not None, "messages": int(len(rc)), "stamp_source": {True: "header", False: "receive", None: "?"}[hdr[t]]}
            if t in mixed:  # messages of several layouts: no stamp statistics, no image size
                row["mixed_types"] = mixed[t]
                rows.append(row)
                continue
            if hdr[t] and len(rc):
                st = np.asarray(stamps[t], np.int64)
                row["zero_stamps"] = int((st <= 0).sum())
                row["backwards_stamps"] = int((np.diff(st) < 0).sum()) if len(st) > 1 else 0
                good = st[st > 0]
                row["receive_delay_ms"] = round(float(np.median(rc[st > 0] - good)) / 1e6, 3) if len(good) else None
                row.update(stamp_stats(np.sort(good)))
            elif len(rc):
                row.update(stamp_stats(np.sort(rc)))
            if t in first:
                row["image"] = _image(r, t, first[t])
            rows.append(row)
        all_recv = [x for v in recv.values() for x in v]
        return {"bag": os.path.abspath(path), "format": r.format, "storage": r.storage, "salvaged": r.salvaged,
                "salvage_note": r.note, "damaged": r.problems,
                "duration_s": round((max(all_recv) - min(all_recv)) / 1e9, 3) if all_recv else 0.0, "topics": rows}


def _image(r: BagReader, topic: str, raw: bytes) -> str:
    try:
        msg = r.deserialize(raw, topic)
    except Exception as e:  # an image type the bag cannot deserialise: say so in the table, keep going
        return f"? ({type(e).__name__})"
    if hasattr(msg, "encoding"):
        return f"{msg.width}x{msg.height} {msg.encoding}"
    try:
        h, w = image_size(msg.data.tobytes(), msg.format)
    except FrameError:
        return f"? {msg.format}"
    return f"{w}x{h} {msg.format}"


def format_table(info: dict) -> str:
    """The human table: one line per topic, then notes on what needs attention."""
    cols = [("topic", "topic"), ("type", "type"), ("msgs", "messages"), ("rate Hz", "rate_hz"),
            ("stamps", "stamp_source"), ("delay ms", "receive_delay_ms"), ("holes", "stamp_gaps"),
            ("missing", "missing_estimate"), ("max gap ms", "max_interval_ms"), ("image", "image")]
    cells = [[h for h, _ in cols]]
    for row in info["topics"]:
        line = []
        for _, k in cols:
            v = row.get(k)
            if k == "type" and not row["defined"]:
                v = f"{v} (no definition)"
            line.append("-" if v is None else f"{v:g}" if isinstance(v, float) else str(v))
        cells.append(line)
    widths = [max(len(c[i]) for c in cells) for i in range(len(cols))]
    out = [f"{info['bag']}  ({info['format']}, {info['duration_s']:g} s"
           f"{', salvaged: ' + info['salvage_note'] if info['salvaged'] else ''})"]
    out += ["  ".join(c.ljust(w) for c, w in zip(line, widths)).rstrip() for line in cells]
    notes = []
    for row in info["topics"]:
        if row.get("mixed_types"):
            notes.append(f"{row['topic']}: recorded with {len(row['mixed_types'])} message types "
                         f"({', '.join(row['mixed_types'])}: publishers of different types); a profile cannot read "
                         f"it - record each type on a topic of its own")
            continue
        if row["stamp_source"] == "receive" and row["messages"] > 1:
            notes.append(f"{row['topic']}: no header - aligned by receive time (network delay included); it "
                         f"never sets the grid")
        if not row["defined"]:
            notes.append(f"{row['topic']}: the bag has no definition of {row['type']} - give its .msg in the "
                         f"profile's custom_msgs")
        if row.get("zero_stamps") or row.get("backwards_stamps"):
            notes.append(f"{row['topic']}: {row.get('zero_stamps', 0)} zero and {row.get('backwards_stamps', 0)} "
                         f"backwards header stamps (rules.bad_data)")
    for p in info["damaged"]:
        notes.append(f"damaged: {p['file']} {p['reason']}")
    chunks = info["storage"].get("chunks")
    if chunks:
        notes.append(f"MCAP chunk CRCs: {chunks['checked']} checked, {chunks['without_crc']} without a CRC")
    return "\n".join(out + [f"note: {n}" for n in notes])
