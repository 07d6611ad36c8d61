"""The sample generator's bag writer: one interface over ROS1 ``.bag``, ROS2 sqlite3 folders, bare ROS2 ``.mcap``
files and ROS2 MCAP folders, plus the storage-level faults that only make sense once a bag is on disk.

* ROS1 and ROS2 sqlite3: ``rosbags``' writers (ROS1 chunks uncompressed, as ``rosbag record`` writes them);
* MCAP (bare file or inside a ROS2 folder): the ``mcap`` library's writer, as ``ros2 bag record -s mcap`` writes
  it (ros2msg schemas, CDR, zstd chunks of 256 KiB, chunk CRCs); the folder gets a rosbag2 v9 ``metadata.yaml``;
* ``empty_types``: types whose definition is stored empty, as rosbag2 stores a type it could not find (encoding
  ``''``, no text), for the reader's fallback to the profile's ``custom_msgs``;
* ``patch_bytes``: replace bytes of a message payload where they lie in the finished file (disk or transfer
  corruption; needs uncompressed storage, which ``uncompressed=True`` gives for MCAP).
"""
from __future__ import annotations

import os
import sqlite3

import yaml


class BagOut:
    """``add(topic, type)``, ``write(topic, recv_ns, msg)``, ``close()``; ``ts`` is the typestore to build
    messages with (ROS1 or ROS2 Humble, plus the custom types given)."""

    def __init__(self, path: str, fmt: str, custom_msgs: dict[str, str], *, empty_types: tuple = (),
                 uncompressed: bool = False):
        from rosbags.typesys import Stores, get_typestore, get_types_from_msg

        self.path, self.fmt, self.empty_types = path, fmt, set(empty_types)
        self.ros1, self.mcap = fmt == "ros1", fmt in ("mcap", "ros2-mcap")
        self.ts = get_typestore(Stores.ROS1_NOETIC if self.ros1 else Stores.ROS2_HUMBLE)
        for name, text in custom_msgs.items():
            self.ts.register(get_types_from_msg(text, name))
        self.conns: dict[str, tuple] = {}
        self.counts: dict[str, int] = {}
        self.t_min, self.t_max = None, None
        if self.ros1:
            from rosbags.rosbag1 import Writer
            self.w = Writer(path)
            self.w.open()
        elif self.mcap:
            from mcap.writer import CompressionType, Writer
            if fmt == "ros2-mcap":
                os.makedirs(path)
                self.file = os.path.join(path, f"{os.path.basename(path.rstrip('/'))}_0.mcap")
            else:
                self.file = path
            self._f = open(self.file, "wb")
            self.w = Writer(self._f, chunk_size=256 * 1024,
                            compression=CompressionType.NONE if uncompressed else CompressionType.ZSTD)
            self.w.start(profile="ros2", library="mobilewam-sample")
        else:
            from rosbags.rosbag2 import StoragePlugin, Writer
            self.w = Writer(path, version=9, storage_plugin=StoragePlugin.SQLITE3)
            self.w.open()

    def add(self, topic: str, msgtype: str) -> None:
        self.counts[topic] = 0
        if self.mcap:
            if msgtype in self.empty_types:
                sid = self.w.register_schema(name=msgtype, encoding="", data=b"")
            else:
                text, _ = self.ts.generate_msgdef(msgtype, ros_version=2)
                sid = self.w.register_schema(name=msgtype, encoding="ros2msg", data=text.encode())
            self.conns[topic] = (self.w.register_channel(topic=topic, message_encoding="cdr", schema_id=sid),
                                 msgtype)
            return
        self.conns[topic] = (self.w.add_connection(topic, msgtype, typestore=self.ts), msgtype)

    def header(self, stamp_ns: int, frame: str = "base"):
        T = self.ts.types
        stamp = T["builtin_interfaces/msg/Time"](sec=int(stamp_ns // 10**9), nanosec=int(stamp_ns % 10**9))
        if self.ros1:
            return T["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id=frame)
        return T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame)

    def serialize(self, topic: str, msg) -> bytes:
        msgtype = self.conns[topic][1]
        return bytes((self.ts.serialize_ros1 if self.ros1 else self.ts.serialize_cdr)(msg, msgtype))

    def write(self, topic: str, recv_ns: int, msg) -> None:
        self.write_raw(topic, recv_ns, self.serialize(topic, msg))

    def write_raw(self, topic: str, recv_ns: int, data: bytes) -> None:
        conn, _ = self.conns[topic]
        self.counts[topic] += 1
        self.t_min = recv_ns if self.t_min is None else min(self.t_min, recv_ns)
        self.t_max = recv_ns if self.t_max is None else max(self.t_max, recv_ns)
        if self.mcap:
            self.w.add_message(channel_id=conn, log_time=recv_ns, publish_time=recv_ns, data=data)
        else:
            self.w.write(conn, recv_ns, data)

    def close(self) -> None:
        if self.mcap:
            self.w.finish()
            self._f.close()
            if self.fmt == "ros2-mcap":
                self._write_metadata()
        else:
            self.w.close()
            if self.fmt == "ros2-sqlite3" and self.empty_types:
                self._blank_sqlite_definitions()

    def _write_metadata(self) -> None:
        """rosbag2 v9 ``metadata.yaml`` for the MCAP folder (what ``ros2 bag record -s mcap`` writes)."""
        t0, t1 = self.t_min or 0, self.t_max or 0
        topics = []
        for topic, (_, msgtype) in sorted(self.conns.items()):
            digest = "" if msgtype in self.empty_types else self.ts.hash_rihs01(msgtype)
            topics.append({"message_count": self.counts[topic], "topic_metadata": {
                "name": topic, "offered_qos_profiles": [], "serialization_format": "cdr", "type": msgtype,
                "type_description_hash": digest}})
        name = os.path.basename(self.file)
        info = {"version": 9, "storage_identifier": "mcap", "duration": {"nanoseconds": t1 - t0},
                "starting_time": {"nanoseconds_since_epoch": t0}, "message_count": sum(self.counts.values()),
                "topics_with_message_count": topics, "compression_format": "", "compression_mode": "",
                "relative_file_paths": [name], "files": [{
                    "path": name, "starting_time": {"nanoseconds_since_epoch": t0},
                    "duration": {"nanoseconds": t1 - t0}, "message_count": sum(self.counts.values())}],
                "custom_data": None, "ros_distro": "humble"}
        with open(os.path.join(self.path, "metadata.yaml"), "w") as f:
            yaml.safe_dump({"rosbag2_bagfile_information": info}, f, sort_keys=False)

    def _blank_sqlite_definitions(self) -> None:
        db = storage_files(self.path, self.fmt)[0]
        con = sqlite3.connect(db)
        try:
            for t in self.empty_types:
                con.execute("UPDATE message_definitions SET encoding = '', encoded_message_definition = '', "
                            "type_description_hash = '' WHERE topic_type = ?", (t,))
            con.commit()
        finally:
            con.close()
        meta = os.path.join(self.path, "metadata.yaml")
        with open(meta) as f:
            info = yaml.safe_load(f)
        for t in info["rosbag2_bagfile_information"]["topics_with_message_count"]:
            if t["topic_metadata"]["type"] in self.empty_types:
                t["topic_metadata"]["type_description_hash"] = ""
        with open(meta, "w") as f:
            yaml.safe_dump(info, f, sort_keys=False)


def storage_files(path: str, fmt: str) -> list[str]:
    """The files holding the messages: the bag itself, or the .db3 / .mcap files inside a ROS2 folder."""
    if fmt in ("ros1", "mcap"):
        return [path]
    ext = ".db3" if fmt == "ros2-sqlite3" else ".mcap"
    return [os.path.join(path, f) for f in sorted(os.listdir(path)) if f.endswith(ext)]


def patch_bytes(path: str, fmt: str, needle: bytes, replacement: bytes) -> None:
    """Replace the first occurrence of ``needle`` in the bag's storage files (the bytes of a stored payload; a
    camera that saw the same view twice stored the same bytes twice: the earlier frame is hit)."""
    assert len(needle) == len(replacement)
    for f in storage_files(path, fmt):
        with open(f, "r+b") as fh:
            data = fh.read()
            i = data.find(needle)
            if i < 0:
                continue
            fh.seek(i)
            fh.write(replacement)
            return
    raise RuntimeError(f"{path}: the bytes to patch are not stored verbatim (compressed storage?)")


def truncate(path: str, fmt: str, keep: float = 0.6) -> None:
    """Cut the (first) storage file to ``keep`` of its size, as a crash or a full disk leaves it."""
    target = storage_files(path, fmt)[0]
    size = os.path.getsize(target)
    with open(target, "r+b") as f:
        f.truncate(int(size * keep))
