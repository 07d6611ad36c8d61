"""One reader for ROS1 ``.bag``, ROS2 sqlite3 / mcap bag folders, and bare ROS2 ``.mcap`` files.

* ROS1 and ROS2 sqlite3 folders: ``rosbags.highlevel.AnyReader``; MCAP - bare ``.mcap`` files and the ``.mcap``
  files of ROS2 folders alike - ``pipeline.bags.storage.McapSource`` (the ``mcap`` library's record reader, chunk
  CRCs checked, no metadata.yaml needed), so damage is handled the same whatever the container; a sqlite3
  folder whose type definitions AnyReader refuses (rosbag2's empty definition) is read with ``sqlite3``
  directly. Messages are deserialised by one rosbags typestore.
* Messages stream one at a time (bounded memory); ``messages(topics)`` refuses an empty topic list (rosbags
  would yield ALL messages for ``connections=[]``).
* Custom types from the profile are registered after open, for types the bag does not define itself (or
  defines empty).
* Truncated bags: ROS1 is salvaged by a linear scan of its records, MCAP by reading records up to the break
  (complete chunks); ``reader.salvaged`` says so. A damaged sqlite3 database cannot be salvaged: ``BagError``.
  MCAP chunks failing their CRC are skipped and listed in ``reader.problems`` (the ``bad_data`` rule decides).
"""
from __future__ import annotations

import bz2
import os
import struct
from pathlib import Path
from typing import Iterator

from pipeline.bags.profiles import Profile, ros2_type
from pipeline.bags.storage import (McapSource, SqliteSource, StorageError, missing_storage_files, msgdef_blocks,
                                   ros2_compression, ros2_storage_files)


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
    """Register ROS msg definitions (possibly with '===' / 'MSG:' dependency blocks) not yet in ``ts``; empty
    definitions are skipped (the profile's ``custom_msgs`` may supply them)."""
    from rosbags.typesys import get_types_from_msg

    types: dict = {}
    for name, text in defs:
        try:
            blocks = msgdef_blocks(name, text, where)
        except StorageError as e:
            raise BagError(str(e)) from None
        for tname, block in blocks:
            tname = ros2_type(tname)
            if tname not in ts.types and tname not in types:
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
    """``with BagReader(path, profile) as r: r.topics(); for topic, recv_ns, raw in r.messages([...])``.

    ``problems``: damaged parts the reader skipped (MCAP chunks failing their CRC), for the ``bad_data`` rule;
    ``storage``: which reader read it (``anyreader``, ``mcap``, ``sqlite3``, ``ros1-scan``) and what it checked."""

    def __init__(self, path: str, profile: Profile | None = None, *, salvage: bool = True):
        self.path, self.profile, self.salvage = str(path), profile, salvage
        self.format = bag_format(self.path)
        self.salvaged = False
        self.note = ""
        self._any = None
        self._src = None
        self._ros1 = False
        self._all_types: dict[str, set[str]] = {}
        self.storage: dict = {}

    # -------------------------------------------------------------------------------------------- open
    def __enter__(self) -> "BagReader":
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def problems(self) -> list[dict]:
        return list(self._src.problems.values()) if isinstance(self._src, McapSource) else []

    def open(self) -> None:
        from rosbags.highlevel import AnyReader, AnyReaderError
        from rosbags.typesys import Stores, get_typestore

        self._custom = self.profile.custom_types() if self.profile else {}
        if self.format.startswith("ros2-"):
            gone = missing_storage_files(self.path)
            if gone:
                raise BagError(f"{self.path}: metadata.yaml lists {', '.join(gone)}, not in the folder (a split bag "
                               f"copied incompletely?): the time it covered would be missing")
        if self.format == "mcap" or (self.format == "ros2-mcap" and not ros2_compression(self.path)):
            files = [self.path] if self.format == "mcap" else ros2_storage_files(self.path, ".mcap")
            self._open_direct("mcap", files)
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
        except KeyError as e:  # rosbags on an empty type definition (encoding ''): read the database directly
            self._any = None
            if self.format != "ros2-sqlite3":
                raise BagError(f"{self.path}: cannot open {self.format} bag (type definitions: KeyError {e})") \
                    from None
            self._open_direct("sqlite3", ros2_storage_files(self.path, ".db3"))
            return
        self.ts = self._any.typestore
        self._ros1 = self.format == "ros1"
        missing = {k: v for k, v in self._custom.items() if k not in self.ts.types}
        if missing:
            self.ts.register(missing)
        self.ts = _shared_typestore(self.ts)
        self.storage = {"reader": "anyreader"}
        self._topics = {}
        for c in self._any.connections:
            self._topics.setdefault(c.topic, ros2_type(c.msgtype))
            self._all_types.setdefault(c.topic, set()).add(ros2_type(c.msgtype))

    def _open_direct(self, kind: str, files: list[str]) -> None:
        """MCAP (bare or in a folder) or a sqlite3 folder without AnyReader: the bag's definitions first, then the
        profile's ``custom_msgs`` for the types the bag leaves undefined (or stores empty)."""
        from rosbags.typesys import Stores, get_typestore

        self.ts = get_typestore(Stores.ROS2_HUMBLE)
        defs: list[tuple[str, str]] = []
        empty: list[str] = []

        def on_schema(name: str, encoding: str, text: str) -> None:
            if not text.strip():
                empty.append(ros2_type(name))
            elif encoding in ("ros2msg", "ros1msg", ""):
                defs.append((name, text))
                _register_msgdefs(self.ts, [(name, text)], self.path)
            else:
                raise BagError(f"{self.path}: type {name} is defined as {encoding!r}, only ros2msg is read")

        try:
            if kind == "mcap":
                self._src = McapSource(files, on_schema, salvage=self.salvage)
                self.salvaged, self.note = self._src.salvaged, self._src.note
            else:
                self._src = SqliteSource(files, on_schema)
        except StorageError as e:
            raise BagError(f"{self.path}: {e}") from None
        missing = {k: v for k, v in self._custom.items() if k not in self.ts.types}
        if missing:
            self.ts.register(missing)
        self._topics = {t: ros2_type(n) for t, n in self._src.topics.items()}
        self._all_types = {t: {ros2_type(n) for n in v} for t, v in self._src.all_types.items()}
        self.storage = {"reader": kind, "empty_definitions": sorted(set(empty))}
        if kind == "mcap":
            self.storage["chunks"] = self._src.chunks

    def close(self) -> None:
        if self._any is not None:
            self._any.close()
            self._any = None
        if isinstance(self._src, SqliteSource):
            self._src.close()
        self._src = None

    # ------------------------------------------------------------------------------------------ access
    def topics(self) -> dict[str, str]:
        """topic -> ROS2-style type name (the first type recorded on it; see ``mixed_topics``)."""
        return dict(self._topics)

    def mixed_topics(self) -> dict[str, list[str]]:
        """Topics recorded with more than one message type (two publishers of different types) -> the types."""
        return {t: sorted(v) for t, v in self._all_types.items() if len(v) > 1}

    def messages(self, topics: list[str]) -> Iterator[tuple[str, int, bytes]]:
        """(topic, receive ns, raw bytes) for the given topics, in the bag's receive-time order."""
        topics = [t for t in topics if t in self._topics]
        if not topics:
            raise BagError(f"{self.path}: none of the requested topics are in the bag")
        if self._src is not None:
            try:
                yield from self._src.iter(set(topics))
            except StorageError as e:
                raise BagError(f"{self.path}: {e}") from None
            if isinstance(self._src, McapSource):
                self.salvaged, self.note = self._src.salvaged, self._src.note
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
            self._all_types.setdefault(topic, set()).add(ros2_type(mtype))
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
