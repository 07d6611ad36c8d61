"""One reader for ROS1 ``.bag``, ROS2 sqlite3 / mcap bag folders, and bare ROS2 ``.mcap`` files.

* ROS1 and ROS2 folders: ``rosbags.highlevel.AnyReader``; bare ``.mcap`` files: the ``mcap`` library (no
  metadata.yaml needed, chunk-streaming), messages deserialised by the same rosbags typestore.
* Messages stream one at a time (bounded memory); ``messages(topics)`` refuses an empty topic list (rosbags
  would yield ALL messages for ``connections=[]``).
* Custom types from the profile are registered after open, for types the bag does not define itself.
* Truncated bags: ROS1 is salvaged by a linear scan of its records, MCAP by the non-seeking reader (complete
  chunks); ``reader.salvaged`` says so. A damaged sqlite3 database cannot be salvaged: ``BagError``.
"""
from __future__ import annotations

import bz2
import os
import struct
from pathlib import Path
from typing import Iterator

from pipeline.bags.profiles import Profile, ros2_type


class BagError(RuntimeError):
    """A bag that cannot be read as asked; the message names the file."""


def bag_format(path: str) -> str:
    p = Path(path)
    if p.is_dir():
        if not (p / "metadata.yaml").exists():
            raise BagError(f"{path}: a ROS2 bag folder needs metadata.yaml")
        return "ros2-mcap" if any(p.glob("*.mcap")) else "ros2-sqlite3"
    if not p.exists():
        raise BagError(f"{path}: no such bag")
    if p.suffix == ".bag":
        return "ros1"
    if p.suffix == ".mcap":
        return "mcap"
    if p.suffix == ".db3":
        raise BagError(f"{path}: pass the ROS2 bag folder (with metadata.yaml), not the .db3 file")
    raise BagError(f"{path}: unknown bag format (expected .bag, .mcap or a ROS2 bag folder)")


def _register_msgdefs(ts, defs: list[tuple[str, str]], where: str) -> None:
    """Register ROS msg definitions (possibly with '===' / 'MSG:' dependency blocks) not yet in ``ts``."""
    from rosbags.typesys import get_types_from_msg

    types: dict = {}
    for name, text in defs:
        blocks = [b for b in text.split("\n" + "=" * 80 + "\n")]
        for i, block in enumerate(blocks):
            tname = name
            if i:
                first, _, block = block.partition("\n")
                if not first.startswith("MSG: "):
                    raise BagError(f"{where}: malformed message definition of {name}")
                tname = first[5:].strip()
            tname = ros2_type(tname)
            if tname not in ts.types and tname not in types and block.strip():
                types.update(get_types_from_msg(block, tname))
    if types:
        ts.register(types)


_TYPESTORES: dict[str, object] = {}  # complete type definitions -> a typestore that has compiled them


def _shared_typestore(ts):
    """An earlier bag's typestore with exactly the same type definitions, else ``ts`` (kept for the next bag):
    rosbags compiles (de)serialisers per typestore on first use (~35 ms a bag). Only for stores that are final
    once open (the AnyReader path; the mcap and ROS1-salvage readers register schemas as they read)."""
    key = repr(sorted(ts.fielddefs.items()))
    have = _TYPESTORES.get(key)
    if have is not None:
        return have
    if len(_TYPESTORES) >= 16:
        _TYPESTORES.pop(next(iter(_TYPESTORES)))
    _TYPESTORES[key] = ts
    return ts


class BagReader:
    """``with BagReader(path, profile) as r: r.topics(); for topic, recv_ns, raw in r.messages([...])``."""

    def __init__(self, path: str, profile: Profile | None = None, *, salvage: bool = True):
        self.path, self.profile, self.salvage = str(path), profile, salvage
        self.format = bag_format(self.path)
        self.salvaged = False
        self.note = ""
        self._any = None
        self._ros1 = False

    # -------------------------------------------------------------------------------------------- open
    def __enter__(self) -> "BagReader":
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def open(self) -> None:
        from rosbags.highlevel import AnyReader, AnyReaderError
        from rosbags.typesys import Stores, get_typestore

        self._custom = self.profile.custom_types() if self.profile else {}
        if self.format == "mcap":
            self._open_mcap()
            return
        try:
            self._any = AnyReader([Path(self.path)], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
            self._any.open()
        except AnyReaderError as e:
            self._any = None
            if self.format == "ros1" and self.salvage:
                self._open_ros1_scan(str(e))
                return
            raise BagError(f"{self.path}: cannot open {self.format} bag ({e}); "
                           f"{'a damaged sqlite3 database cannot be salvaged' if 'sqlite' in self.format else ''}"
                           f"{'salvage disabled' if not self.salvage else ''}".rstrip("; ")) from None
        self.ts = self._any.typestore
        self._ros1 = self.format == "ros1"
        missing = {k: v for k, v in self._custom.items() if k not in self.ts.types}
        if missing:
            self.ts.register(missing)
        self.ts = _shared_typestore(self.ts)
        self._topics = {}
        for c in self._any.connections:
            self._topics.setdefault(c.topic, ros2_type(c.msgtype))

    def _open_mcap(self) -> None:
        from mcap.exceptions import McapError
        from mcap.reader import make_reader
        from rosbags.typesys import Stores, get_typestore

        self.ts = get_typestore(Stores.ROS2_HUMBLE)
        self.ts.register({k: v for k, v in self._custom.items() if k not in self.ts.types})
        self._f = open(self.path, "rb")
        try:
            summary = make_reader(self._f).get_summary()
        except (McapError, struct.error, ValueError, EOFError) as e:
            summary, err = None, e
        else:
            err = None
        if summary is None:
            if not self.salvage:
                raise BagError(f"{self.path}: MCAP has no valid summary/footer (truncated?): {err}; salvage disabled")
            self.salvaged, self.note = True, f"MCAP truncated ({type(err).__name__ if err else 'no summary'}); " \
                                              f"complete chunks salvaged"
            self._topics = {}
            for _, channel, schema in self._mcap_iter(None, records_only=True):
                self._topics[channel.topic] = schema
            return
        defs = [(s.name, s.data.decode()) for s in summary.schemas.values()]
        _register_msgdefs(self.ts, defs, self.path)
        self._topics = {c.topic: ros2_type(summary.schemas[c.schema_id].name) for c in summary.channels.values()}

    def close(self) -> None:
        if self._any is not None:
            self._any.close()
            self._any = None
        if getattr(self, "_f", None) is not None:
            self._f.close()
            self._f = None

    # ------------------------------------------------------------------------------------------ access
    def topics(self) -> dict[str, str]:
        """topic -> ROS2-style type name."""
        return dict(self._topics)

    def messages(self, topics: list[str]) -> Iterator[tuple[str, int, bytes]]:
        """(topic, receive ns, raw bytes) for the given topics, in the bag's receive-time order."""
        topics = [t for t in topics if t in self._topics]
        if not topics:
            raise BagError(f"{self.path}: none of the requested topics are in the bag")
        if self.format == "mcap":
            yield from ((t, ns, raw) for t, ns, raw in self._mcap_iter(set(topics)))
        elif self._any is not None:
            conns = [c for c in self._any.connections if c.topic in topics]
            try:
                for c, ns, raw in self._any.messages(connections=conns):
                    yield c.topic, ns, raw
            except Exception as e:  # sqlite/rosbags errors surface mid-iteration on damaged bags
                raise BagError(f"{self.path}: read failed after open ({type(e).__name__}: {e})") from e
        else:
            yield from self._ros1_scan(set(topics))

    def deserialize(self, raw: bytes, topic: str):
        msgtype = self._topics[topic]
        try:
            if self._ros1:
                return self.ts.deserialize_ros1(raw, msgtype)
            return self.ts.deserialize_cdr(raw, msgtype)
        except KeyError:
            raise BagError(f"{self.path}: unknown message type {msgtype} on {topic} (no definition in the bag or "
                           f"the profile's custom_msgs)") from None
        except Exception as e:
            raise BagError(f"{self.path}: cannot deserialize {msgtype} on {topic}: {type(e).__name__}: {e}") from e

    # ---------------------------------------------------------------------------------------------- mcap
    def _mcap_iter(self, topics: set[str] | None, records_only: bool = False):
        from mcap.exceptions import McapError
        from mcap.reader import NonSeekingReader

        self._f.seek(0)
        seen_schemas: set[int] = set()
        try:
            reader = NonSeekingReader(self._f, validate_crcs=True)
            for schema, channel, message in reader.iter_messages(log_time_order=False):
                if schema is not None and schema.id not in seen_schemas:
                    seen_schemas.add(schema.id)
                    _register_msgdefs(self.ts, [(schema.name, schema.data.decode())], self.path)
                if records_only:
                    yield None, channel, ros2_type(schema.name)
                elif topics is None or channel.topic in topics:
                    yield channel.topic, message.log_time, message.data
        except (McapError, EOFError, struct.error) as e:
            if not self.salvage:
                raise BagError(f"{self.path}: MCAP damaged ({type(e).__name__}: {e})") from e
            self.salvaged = True
            self.note = self.note or f"MCAP truncated ({type(e).__name__}); complete chunks salvaged"

    # ------------------------------------------------------------------------------------ ROS1 salvage
    def _open_ros1_scan(self, why: str) -> None:
        from rosbags.typesys import Stores, get_typestore

        self.ts = get_typestore(Stores.ROS1_NOETIC)
        self.ts.register({k: v for k, v in self._custom.items() if k not in self.ts.types})
        self._ros1, self.salvaged = True, True
        self.note = f"ROS1 index unreadable ({why}); records salvaged by a linear scan"
        self._conns: dict[int, str] = {}
        self._topics = {}
        for _ in self._ros1_scan(set(), connections_only=True):
            pass

    def _ros1_scan(self, topics: set[str], connections_only: bool = False):
        """Linear scan of ROS1 v2.0 records (chunks: none / bz2 / lz4), stopping cleanly at the cut."""
        with open(self.path, "rb") as f:
            if f.readline() != b"#ROSBAG V2.0\n":
                raise BagError(f"{self.path}: not a ROS1 v2.0 bag")
            while True:
                rec = _read_record(f)
                if rec is None:
                    return
                header, data, complete = rec
                op = header.get("op", b"\x00")[0]
                if not complete:  # the cut: keep the whole records of an uncompressed chunk
                    if op == 0x05 and header.get("compression", b"none") == b"none":
                        yield from self._ros1_records(data, topics, connections_only)
                    return
                if op == 0x05:  # chunk
                    comp = header.get("compression", b"none").decode()
                    try:
                        if comp == "bz2":
                            data = bz2.decompress(data)
                        elif comp == "lz4":
                            import lz4.frame
                            data = lz4.frame.decompress(data)
                    except (OSError, ValueError, RuntimeError, EOFError):
                        return  # a cut inside the last compressed chunk
                    yield from self._ros1_records(data, topics, connections_only)
                elif op in (0x07, 0x02):
                    yield from self._ros1_handle(op, header, data, topics, connections_only)

    def _ros1_records(self, buf: bytes, topics, connections_only):
        import io

        bio = io.BytesIO(buf)
        while True:
            rec = _read_record(bio)
            if rec is None or not rec[2]:
                return
            header, data, _ = rec
            op = header.get("op", b"\x00")[0]
            yield from self._ros1_handle(op, header, data, topics, connections_only)

    def _ros1_handle(self, op, header, data, topics, connections_only):
        if op == 0x07:
            conn = struct.unpack("<I", header["conn"])[0]
            topic = header["topic"].decode()
            fields = _fields(data)
            mtype = fields["type"].decode()
            _register_msgdefs(self.ts, [(mtype, fields.get("message_definition", b"").decode())], self.path)
            self._conns[conn] = topic
            self._topics.setdefault(topic, ros2_type(mtype))
        elif op == 0x02 and not connections_only:
            topic = self._conns.get(struct.unpack("<I", header["conn"])[0])
            if topic in topics:
                secs, nsecs = struct.unpack("<II", header["time"])
                yield topic, secs * 10**9 + nsecs, data


def _fields(buf: bytes) -> dict[str, bytes]:
    out, pos = {}, 0
    while pos + 4 <= len(buf):
        (n,) = struct.unpack_from("<I", buf, pos)
        pos += 4
        if pos + n > len(buf):
            break
        name, _, value = buf[pos:pos + n].partition(b"=")
        out[name.decode()] = value
        pos += n
    return out


def _read_record(f):
    """One ROS1 record (header fields, data, complete) or None at a clean end / a cut inside the header."""
    raw = f.read(4)
    if len(raw) < 4:
        return None
    (hlen,) = struct.unpack("<I", raw)
    header = f.read(hlen)
    raw = f.read(4)
    if len(header) < hlen or len(raw) < 4:
        return None
    (dlen,) = struct.unpack("<I", raw)
    data = f.read(dlen)
    return _fields(header), data, len(data) == dlen


def instruction_from_bag(reader: BagReader, topic: str | None) -> str | None:
    if not topic or topic not in reader.topics():
        return None
    for t, _, raw in reader.messages([topic]):
        return str(reader.deserialize(raw, t).data)
    return None


def sidecar_instruction(path: str) -> str | None:
    p = str(path).rstrip("/") + ".instruction.txt"
    if os.path.exists(p):
        with open(p) as f:
            return f.read().strip() or None
    return None
