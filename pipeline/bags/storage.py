"""ROS2 storage read directly (not through ``rosbags.highlevel.AnyReader``): MCAP files, bare or inside a ROS2
bag folder, and rosbag2 sqlite3 databases whose type definitions AnyReader cannot take.

MCAP (``McapSource``), the same code whatever the container, so a bag is salvaged or refused the same way:
  * records are read in file order (= receive order as recorders write them); each chunk is decompressed and
    its CRC (``uncompressed_crc``, when the writer set one) checked before any of its messages is used. A
    chunk that fails its CRC or cannot be decompressed is *not* used: it is reported in ``problems`` (index,
    byte offset, log-time span, why) and the bag's ``bad_data`` rule decides (reject the episode, or drop the
    chunk's messages and let the gap rule judge the hole). Unchunked files: the data-section CRC, checked at
    its end, is the only one;
  * the file structure itself broken (truncated, a record length running past the end): the records before
    the break are kept, ``salvaged`` is set with a note (``salvage=False``: ``StorageError`` instead).
sqlite3 (``SqliteSource``): ``messages`` ordered by receive time; an empty type definition (rosbag2 stores
encoding ``''`` and no text for a type it could not find) is skipped, so the profile's ``custom_msgs`` supply
it.
"""
from __future__ import annotations

import os
import sqlite3
import struct
from typing import Callable, Iterator

MSGDEF_SEP = "\n" + "=" * 80 + "\n"


class StorageError(RuntimeError):
    pass


def msgdef_blocks(name: str, text: str, where: str) -> list[tuple[str, str]]:
    """A ros2msg / ROS1 definition with '===' / 'MSG:' dependency blocks -> [(type name, .msg text)]; an empty
    definition gives nothing."""
    out = []
    for i, block in enumerate(text.split(MSGDEF_SEP)):
        tname = name
        if i:
            first, _, block = block.partition("\n")
            if not first.startswith("MSG: "):
                raise StorageError(f"{where}: malformed message definition of {name}")
            tname = first[5:].strip()
        if block.strip():
            out.append((tname, block))
    return out


class McapSource:
    """Messages of one or more MCAP files: ``topics`` (topic -> schema name), ``iter(topics)`` -> (topic, log
    time ns, data); ``on_schema(name, encoding, text)`` registers definitions as they appear."""

    def __init__(self, files: list[str], on_schema: Callable[[str, str, str], None], *, salvage: bool = True):
        self.files, self.on_schema, self.salvage = list(files), on_schema, salvage
        self.salvaged, self.note = False, ""
        self.problems: dict[tuple[int, int], dict] = {}  # (file, chunk) -> what is wrong with it
        self.chunks = {"checked": 0, "without_crc": 0}
        self.topics: dict[str, str] = {}  # topic -> its (first) type
        self.all_types: dict[str, set[str]] = {}  # topic -> every type it is recorded with (two publishers?)
        self._seen: set[tuple[int, int]] = set()  # chunks counted in ``chunks``
        for fi, path in enumerate(self.files):
            if not self._summary(path):  # no readable summary (truncated?): one scan for schemas and channels
                for _ in self._file(fi, path, set()):
                    pass

    def _summary(self, path: str) -> bool:
        from mcap.exceptions import McapError
        from mcap.reader import make_reader

        with open(path, "rb") as f:
            try:
                summary = make_reader(f).get_summary()
            except (McapError, struct.error, ValueError, EOFError):
                return False
        if summary is None:
            return False
        for s in summary.schemas.values():
            self.on_schema(s.name, s.encoding, s.data.decode(errors="replace"))
        for c in summary.channels.values():
            if c.schema_id in summary.schemas:
                self.topics.setdefault(c.topic, summary.schemas[c.schema_id].name)
                self.all_types.setdefault(c.topic, set()).add(summary.schemas[c.schema_id].name)
        return True

    def iter(self, topics: set[str] | None) -> Iterator[tuple[str, int, bytes]]:
        for fi, path in enumerate(self.files):
            yield from self._file(fi, path, topics)

    def _file(self, fi: int, path: str, topics: set[str] | None):
        from mcap.exceptions import McapError
        from mcap.records import Channel, Chunk, Message, Schema
        from mcap.stream_reader import CRCValidationError, StreamReader, breakup_chunk

        channels: dict[int, str] = {}
        schemas: dict[int, str] = {}
        where = os.path.basename(path)
        with open(path, "rb") as f:
            reader = StreamReader(f, emit_chunks=True, validate_crcs=True)
            ci = 0
            try:
                for rec in reader.records:
                    if isinstance(rec, Chunk):
                        ci += 1
                        first = (fi, ci) not in self._seen
                        self._seen.add((fi, ci))
                        if rec.uncompressed_crc == 0 and first:
                            self.chunks["without_crc"] += 1
                        try:
                            inner = breakup_chunk(rec, validate_crc=True)
                        except CRCValidationError as e:
                            self._problem(fi, ci - 1, rec, f"fails its CRC (stored {e.expected:#010x}, computed "
                                                           f"{e.actual:#010x}): its bytes changed after recording")
                            continue
                        except Exception as e:  # zstd / lz4 errors, a record cut inside the chunk
                            self._problem(fi, ci - 1, rec, f"cannot be decompressed or parsed "
                                                           f"({type(e).__name__}: {e})")
                            continue
                        if rec.uncompressed_crc and first:
                            self.chunks["checked"] += 1
                        records = inner
                    else:
                        records = (rec,)
                    for r in records:
                        if isinstance(r, Message):
                            topic = channels.get(r.channel_id)
                            if topic is not None and (topics is None or topic in topics):
                                yield topic, r.log_time, r.data
                        elif isinstance(r, Channel):
                            channels[r.id] = r.topic
                            if r.schema_id in schemas:
                                self.topics.setdefault(r.topic, schemas[r.schema_id])
                                self.all_types.setdefault(r.topic, set()).add(schemas[r.schema_id])
                        elif isinstance(r, Schema):
                            schemas[r.id] = r.name
                            self.on_schema(r.name, r.encoding, r.data.decode(errors="replace"))
            except CRCValidationError as e:  # the data-section CRC, read at its end: only new if no chunk failed
                if not any(k[0] == fi for k in self.problems):
                    self.problems.setdefault((fi, -1), {"file": where, "chunk": None, "reason": f"data section "
                                                        f"fails its CRC ({e.expected:#010x} vs {e.actual:#010x})"})
            except (McapError, EOFError, struct.error, ValueError) as e:
                if not self.salvage:
                    raise StorageError(f"{path}: MCAP structure broken ({type(e).__name__}: {e}); salvage "
                                       f"disabled") from None
                self.salvaged = True
                self.note = self.note or (f"MCAP {where} truncated or broken ({type(e).__name__}) after {ci} "
                                          f"chunk(s); the records before the break salvaged")

    def _problem(self, fi: int, ci: int, rec, reason: str) -> None:
        self.problems.setdefault((fi, ci), {
            "file": os.path.basename(self.files[fi]), "chunk": ci, "log_time_ns": [int(rec.message_start_time),
                                                                                    int(rec.message_end_time)],
            "reason": f"chunk {ci} {reason}"})


class SqliteSource:
    """A rosbag2 sqlite3 folder read with the ``sqlite3`` module (only for what AnyReader refuses)."""

    def __init__(self, files: list[str], on_schema: Callable[[str, str, str], None]):
        self.cons = []
        self.topics: dict[str, str] = {}
        self.all_types: dict[str, set[str]] = {}
        self._ids: list[dict[int, str]] = []
        for path in files:
            try:
                con = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
                ids = {i: n for i, n, t in con.execute("SELECT id, name, type FROM topics")}
                for _, n, t in con.execute("SELECT id, name, type FROM topics"):
                    self.topics.setdefault(n, t)
                    self.all_types.setdefault(n, set()).add(t)
                tables = {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")}
                if "message_definitions" in tables:
                    for name, enc, text in con.execute("SELECT topic_type, encoding, encoded_message_definition "
                                                       "FROM message_definitions"):
                        on_schema(name, enc or "", text or "")
            except sqlite3.DatabaseError as e:
                raise StorageError(f"{path}: cannot read the sqlite3 database ({e}); a damaged sqlite3 database "
                                   f"cannot be salvaged") from None
            self.cons.append(con)
            self._ids.append(ids)

    def iter(self, topics: set[str]) -> Iterator[tuple[str, int, bytes]]:
        for con, ids in zip(self.cons, self._ids):
            want = [i for i, n in ids.items() if n in topics]
            if not want:
                continue
            q = (f"SELECT topic_id, timestamp, data FROM messages WHERE topic_id IN ({','.join('?' * len(want))}) "
                 f"ORDER BY timestamp, id")
            try:
                for tid, ns, data in con.execute(q, want):
                    yield ids[tid], int(ns), data
            except sqlite3.DatabaseError as e:
                raise StorageError(f"read failed ({e})") from None

    def close(self) -> None:
        for con in self.cons:
            con.close()
        self.cons = []


def _bagfile_information(folder: str) -> dict:
    import yaml

    try:
        with open(os.path.join(folder, "metadata.yaml")) as f:
            info = (yaml.safe_load(f) or {}).get("rosbag2_bagfile_information", {})
    except (OSError, yaml.YAMLError, AttributeError):
        return {}
    return info if isinstance(info, dict) else {}


def missing_storage_files(folder: str) -> list[str]:
    """Files that a ROS2 bag folder's metadata.yaml lists but the folder does not hold (a split bag copied
    incompletely: the time they covered is gone, whatever the storage)."""
    listed = _bagfile_information(folder).get("relative_file_paths") or []
    return [p for p in listed if isinstance(p, str) and not os.path.exists(os.path.join(folder, p))]


def ros2_storage_files(folder: str, ext: str) -> list[str]:
    """The storage files of a ROS2 bag folder in recording order (metadata.yaml's list, else by name)."""
    listed = [os.path.join(folder, p) for p in _bagfile_information(folder).get("relative_file_paths") or []
              if isinstance(p, str) and p.endswith(ext)]
    present = sorted(os.path.join(folder, p) for p in os.listdir(folder) if p.endswith(ext))
    return [p for p in listed if os.path.exists(p)] or present


def ros2_compression(folder: str) -> str:
    """rosbag2's own file/message compression ('' when none: MCAP then compresses its chunks itself)."""
    return str(_bagfile_information(folder).get("compression_format") or "")
