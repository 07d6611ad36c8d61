"""Synthetic ARX-Lift2-style teleop bags (ROS1 .bag, ROS2 sqlite3, ROS2 MCAP) with analytic ground truth.

``write_sample_bag(path, fmt)`` records the same deterministic session (for a seed) in any format:
  * ``/joint_states`` (JointState, 50 Hz) and ``/arm_cmd`` (custom ArmCommand, 50 Hz, the leader arm leading
    the follower by 0.1 s); ``/odom`` (Odometry, 30 Hz); ``/cmd_vel`` (Twist, 20 Hz, headerless);
  * head and wrist JPEG ``CompressedImage`` at 30 Hz whose content follows the motion (the head view pans with
    the integrated base yaw and zooms with the driven distance; the wrist view draws the arm joints);
  * ``/task/instruction`` (String) once; header stamps jittered, receive time = stamp + latency.
Motion is analytic (``Motion``); its parameters go to ``BAG.truth.json`` so alignment can be scored.

Faults (``faults=[...]``), each a bad input the converter must catch: truncate, missing_topic, corrupt_jpeg,
bitflip_jpeg, zero_stamp, swapped_stamps, gap, unknown_type, nan_joint, shape_mismatch, drop_frames.
"""
from __future__ import annotations

import json
import math
import os
import shutil
from dataclasses import asdict, dataclass

import cv2
import numpy as np

FORMATS = ("ros1", "ros2-sqlite3", "mcap")
FAULTS = ("truncate", "missing_topic", "corrupt_jpeg", "bitflip_jpeg", "zero_stamp", "swapped_stamps", "gap",
          "unknown_type", "nan_joint", "shape_mismatch", "drop_frames")
T0_NS = 1_700_000_000_000_000_000
JOINTS = ["joint1", "joint2", "joint3", "joint4", "joint5", "joint6", "gripper", "lift"]
HEAD, WRIST = "/camera_head/color/image_raw/compressed", "/camera_wrist/color/image_raw/compressed"
RATES = {"/joint_states": 50, "/arm_cmd": 50, "/odom": 30, "/cmd_vel": 20, HEAD: 30, WRIST: 30}
LEAD_S = 0.1  # the leader arm (action) leads the follower (state)


@dataclass
class Motion:
    """Analytic teleop session: joint q_i(t) = c_i + A_i sin(2 pi f_i t + p_i); base vx, wz likewise."""

    amp: list
    freq: list
    phase: list
    center: list
    base_amp: list
    base_freq: list
    base_phase: list

    @classmethod
    def random(cls, seed: int) -> "Motion":
        r = np.random.default_rng(seed)
        n = len(JOINTS)
        amp = r.uniform(0.2, 0.8, n)
        amp[6], amp[7] = 0.03, 0.08  # gripper [m], lift [m]
        center = np.zeros(n)
        center[6], center[7] = 0.04, 0.3
        return cls(amp.tolist(), r.uniform(0.1, 0.4, n).tolist(), r.uniform(0, 2 * math.pi, n).tolist(),
                   center.tolist(), [0.3, 0.4], r.uniform(0.1, 0.2, 2).tolist(), r.uniform(0, 2 * math.pi, 2).tolist())

    def joints(self, t) -> np.ndarray:  # (..., 8): joint1..6, gripper, lift
        t = np.asarray(t, np.float64)[..., None]
        w = 2 * np.pi * np.asarray(self.freq)
        return np.asarray(self.center) + np.asarray(self.amp) * np.sin(w * t + np.asarray(self.phase))

    def joint_vel(self, t) -> np.ndarray:
        t = np.asarray(t, np.float64)[..., None]
        w = 2 * np.pi * np.asarray(self.freq)
        return np.asarray(self.amp) * w * np.cos(w * t + np.asarray(self.phase))

    def base(self, t) -> np.ndarray:  # (..., 2): vx [m/s], wz [rad/s]
        t = np.asarray(t, np.float64)[..., None]
        return np.asarray(self.base_amp) * np.sin(2 * np.pi * np.asarray(self.base_freq) * t + self.base_phase)

    def base_integral(self, t) -> np.ndarray:  # (..., 2): driven distance, yaw
        t = np.asarray(t, np.float64)[..., None]
        w = 2 * np.pi * np.asarray(self.base_freq)
        p = np.asarray(self.base_phase)
        return np.asarray(self.base_amp) / w * (np.cos(p) - np.cos(w * t + p))

    def state(self, t) -> np.ndarray:
        """ARX profile state (d_s 10): joints at t, base twist at t."""
        return np.concatenate([self.joints(t), self.base(t)], -1)

    def action_joints(self, t) -> np.ndarray:
        """ARX profile action[0:8]: the leader arm = the follower LEAD_S later."""
        return self.joints(np.asarray(t) + LEAD_S)


# ------------------------------------------------------------------------------------------------- images
def _panorama(seed: int, hw: tuple[int, int]) -> np.ndarray:
    r = np.random.default_rng(seed + 7)
    h, w = hw[0], hw[1] * 4
    img = np.full((h, w, 3), 90, np.uint8)
    img[: h // 2] = (150, 180, 210)  # sky-ish wall
    for _ in range(60):
        x, y = int(r.integers(0, w)), int(r.integers(0, h))
        s = int(r.integers(h // 12, h // 4))
        color = tuple(int(c) for c in r.integers(0, 256, 3))
        cv2.rectangle(img, (x, y), (x + s, y + s // 2 + 3), color, -1)
    img = cv2.GaussianBlur(img, (5, 5), 1.5)
    # fine texture (carpet, wood grain, sensor noise) so JPEG sizes and decode costs resemble real cameras
    texture = r.normal(0, 14, (h, w, 1)) + r.normal(0, 6, (h, w, 3))
    return np.clip(img + texture, 0, 255).astype(np.uint8)


def head_image(pano: np.ndarray, motion: Motion, t: float, hw: tuple[int, int]) -> np.ndarray:
    dist, yaw = motion.base_integral(t)
    h, w = hw
    x = int((yaw / (2 * math.pi)) * pano.shape[1] * 2) % (pano.shape[1] - w)
    zoom = 1.15 + 0.15 * math.tanh(dist)  # in (1, 1.3): driving forward zooms in
    ch, cw = int(h / zoom), int(w / zoom)
    y0, x0 = (h - ch) // 2, x + (w - cw) // 2
    return cv2.resize(pano[y0:y0 + ch, x0:x0 + cw], (w, h), interpolation=cv2.INTER_LINEAR)


def wrist_image(motion: Motion, t: float, hw: tuple[int, int]) -> np.ndarray:
    q = motion.joints(t)
    h, w = hw
    img = np.empty((h, w, 3), np.uint8)
    img[:] = (int(80 + 1500 * q[6]), 100, int(120 + 300 * (q[7] - 0.3)))
    cx, cy = int(w / 2 + w / 3 * math.sin(q[0])), int(h / 2 + h / 3 * math.sin(q[1]))
    cv2.circle(img, (cx, cy), max(3, h // 8), (240, 200, 40), -1)
    a = q[2] + q[3]
    cv2.line(img, (w // 2, h - 1), (int(w / 2 + h / 2 * math.cos(a)), int(h - 1 - h / 2 * abs(math.sin(a)))),
             (20, 20, 20), max(2, h // 30))
    cv2.rectangle(img, (int(w * (0.5 + 0.3 * math.sin(q[4]))), 5), (int(w * (0.5 + 0.3 * math.sin(q[4]))) + 12, 25),
                  (255, 255, 255), -1)
    return cv2.add(img, _grain(hw))


_GRAIN: dict = {}


def _grain(hw: tuple[int, int]) -> np.ndarray:
    """A fixed fine texture for the wrist view (real surfaces are not flat colour)."""
    if hw not in _GRAIN:
        _GRAIN[hw] = np.random.default_rng(123).integers(0, 28, (*hw, 3), dtype=np.uint8)
    return _GRAIN[hw]


def encode_jpeg(img_rgb: np.ndarray, quality: int = 85) -> bytes:
    ok, buf = cv2.imencode(".jpg", img_rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("cv2.imencode failed")
    return bytes(buf)


def bitflip(data: bytes, n: int, seed: int) -> bytes:
    """Flip ``n`` bits inside the entropy-coded data (headers intact: cv2 still 'decodes' it)."""
    i = data.find(b"\xff\xda")
    start = i + 2 + int.from_bytes(data[i + 2:i + 4], "big")
    r = np.random.default_rng(seed)
    d = bytearray(data)
    for _ in range(n):
        d[int(r.integers(start, len(data) - 2))] ^= 1 << int(r.integers(8))
    return bytes(d)


# ------------------------------------------------------------------------------------------------ writers
class _Out:
    """One interface over rosbags' ROS1 and ROS2 sqlite3 writers and the mcap library's writer (ROS2 MCAP as
    ``ros2 bag record -s mcap`` writes it: ros2msg schemas, CDR, zstd chunks of 256 KiB)."""

    def __init__(self, path: str, fmt: str, custom_msgs: dict[str, str]):
        from rosbags.typesys import Stores, get_typestore, get_types_from_msg

        self.ros1, self.mcap = fmt == "ros1", fmt == "mcap"
        self.ts = get_typestore(Stores.ROS1_NOETIC if self.ros1 else Stores.ROS2_HUMBLE)
        for name, text in custom_msgs.items():
            self.ts.register(get_types_from_msg(text, name))
        if self.ros1:
            from rosbags.rosbag1 import Writer
            self.w = Writer(path)
            self.w.open()
        elif self.mcap:
            from mcap.writer import Writer
            self._f = open(path, "wb")
            self.w = Writer(self._f, chunk_size=256 * 1024)
            self.w.start(profile="ros2", library="mobilewam-sample")
        else:
            from rosbags.rosbag2 import StoragePlugin, Writer
            self.w = Writer(path, version=9, storage_plugin=StoragePlugin.SQLITE3)
            self.w.open()
        self.conns: dict[str, object] = {}

    def add(self, topic: str, msgtype: str) -> None:
        if self.mcap:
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

    def write(self, topic: str, recv_ns: int, msg) -> None:
        conn, msgtype = self.conns[topic]
        ser = self.ts.serialize_ros1 if self.ros1 else self.ts.serialize_cdr
        data = bytes(ser(msg, msgtype))
        if self.mcap:
            self.w.add_message(channel_id=conn, log_time=recv_ns, publish_time=recv_ns, data=data)
        else:
            self.w.write(conn, recv_ns, data)

    def close(self) -> None:
        if self.mcap:
            self.w.finish()
            self._f.close()
        else:
            self.w.close()


def _schedule(duration_s: float, r: np.random.Generator, faults: set[str]) -> list[tuple[int, int, str]]:
    """(receive ns, header stamp ns, topic), sorted by receive time."""
    events = []
    for topic, hz in RATES.items():
        if topic == "/odom" and "missing_topic" in faults:
            continue
        n = int(duration_s * hz)
        jitter = 0.0 if topic in ("/joint_states", "/arm_cmd") else 0.15 / hz
        for k in range(n):
            stamp = int((k / hz + r.uniform(-jitter, jitter) + 0.02) * 1e9)
            latency = int(r.uniform(0.003, 0.02) * 1e9)
            events.append((T0_NS + stamp + latency, T0_NS + stamp, topic))
    if "gap" in faults:  # everything but cmd_vel stops for 0.6 s mid-bag
        a, b = T0_NS + int(duration_s * 0.45e9), T0_NS + int((duration_s * 0.45 + 0.6) * 1e9)
        events = [e for e in events if not (a <= e[1] < b) or e[2] == "/cmd_vel"]
    if "drop_frames" in faults:  # three isolated head frames lost
        heads = [i for i, e in enumerate(events) if e[2] == HEAD]
        drop = {heads[len(heads) // 4], heads[len(heads) // 2], heads[3 * len(heads) // 4]}
        events = [e for i, e in enumerate(events) if i not in drop]
    events.sort()
    return events


def write_sample_bag(path: str, fmt: str = "ros1", *, duration_s: float = 3.0, seed: int = 0,
                     image_hw: tuple[int, int] = (240, 320), faults: list[str] | tuple = (),
                     instruction: str = "pick up the red cup and put it on the table", progress: bool = False) -> str:
    """Write one synthetic session; returns the bag path: ros1 -> a ``.bag`` file, ros2-sqlite3 -> a ROS2 bag
    folder (metadata.yaml + .db3), mcap -> a ``.mcap`` file."""
    from pipeline.bags.profiles import load_profile

    if fmt not in FORMATS:
        raise ValueError(f"format must be one of {FORMATS}, got {fmt!r}")
    bad = set(faults) - set(FAULTS)
    if bad:
        raise ValueError(f"unknown fault(s) {sorted(bad)}; choose from {FAULTS}")
    faults = set(faults)
    if os.path.exists(path):
        shutil.rmtree(path) if os.path.isdir(path) else os.remove(path)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    motion, r = Motion.random(seed), np.random.default_rng(seed + 1)
    custom = dict(load_profile("arx_lift2").custom_msgs)
    arm_type = "arx_lift2_msgs/msg/ArmCommand"
    if "unknown_type" in faults:
        arm_type = "arx_lift2_msgs/msg/ArmCommandV2"
        custom[arm_type] = custom["arx_lift2_msgs/msg/ArmCommand"]
    out = _Out(path, fmt, custom)
    types = {"/joint_states": "sensor_msgs/msg/JointState", "/arm_cmd": arm_type, "/odom": "nav_msgs/msg/Odometry",
             "/cmd_vel": "geometry_msgs/msg/Twist", HEAD: "sensor_msgs/msg/CompressedImage",
             WRIST: "sensor_msgs/msg/CompressedImage", "/task/instruction": "std_msgs/msg/String"}
    events = _schedule(duration_s, r, faults)
    for topic in sorted({e[2] for e in events} | {"/task/instruction"}):
        out.add(topic, types[topic])
    T = out.ts.types
    out.write("/task/instruction", T0_NS, T["std_msgs/msg/String"](data=instruction))
    pano = _panorama(seed, image_hw)
    counts: dict[str, int] = {}
    joint_msgs = [i for i, e in enumerate(events) if e[2] == "/joint_states"]
    special = {"zero_stamp": set(joint_msgs[10:13]), "nan_joint": {joint_msgs[len(joint_msgs) // 2]},
               "swapped": {joint_msgs[20]: events[joint_msgs[21]][1], joint_msgs[21]: events[joint_msgs[20]][1]}}
    it = events
    if progress:
        from tqdm import tqdm
        it = tqdm(events, desc=f"sample {os.path.basename(path)}", unit="msg")
    for i, (recv, stamp, topic) in enumerate(it):
        k = counts[topic] = counts.get(topic, -1) + 1
        t = (stamp - T0_NS) / 1e9
        if "swapped_stamps" in faults and i in special["swapped"]:
            stamp = special["swapped"][i]
        if "zero_stamp" in faults and i in special["zero_stamp"]:
            stamp = 0
        hdr = out.header(stamp)
        if topic == "/joint_states":
            pos, vel = motion.joints(t), motion.joint_vel(t)
            names = list(JOINTS)
            if "nan_joint" in faults and i in special["nan_joint"]:
                pos = pos.copy()
                pos[2] = np.nan
            if "shape_mismatch" in faults:
                names, pos, vel = names[:5] + names[6:], np.delete(pos, 5), np.delete(vel, 5)
            msg = T["sensor_msgs/msg/JointState"](header=hdr, name=names, position=pos, velocity=vel,
                                                  effort=np.zeros(len(names)))
        elif topic == "/arm_cmd":
            q = motion.action_joints(t)
            msg = T[arm_type](header=hdr, joint_pos=q[:6].copy(), gripper=float(q[6]), lift=float(q[7]))
        elif topic == "/odom":
            v = motion.base(t)
            d, yaw = motion.base_integral(t)
            V3, P = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Point"]
            pose = T["geometry_msgs/msg/PoseWithCovariance"](
                pose=T["geometry_msgs/msg/Pose"](position=P(x=float(d), y=0.0, z=0.0),
                                                 orientation=T["geometry_msgs/msg/Quaternion"](
                                                     x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))),
                covariance=np.zeros(36))
            twist = T["geometry_msgs/msg/TwistWithCovariance"](
                twist=T["geometry_msgs/msg/Twist"](linear=V3(x=float(v[0]), y=0.0, z=0.0),
                                                   angular=V3(x=0.0, y=0.0, z=float(v[1]))), covariance=np.zeros(36))
            msg = T["nav_msgs/msg/Odometry"](header=hdr, child_frame_id="base_link", pose=pose, twist=twist)
        elif topic == "/cmd_vel":
            v = motion.base((recv - T0_NS) / 1e9)  # the command in effect from its receive time on
            V3 = T["geometry_msgs/msg/Vector3"]
            msg = T["geometry_msgs/msg/Twist"](linear=V3(x=float(v[0]), y=0.0, z=0.0), angular=V3(x=0.0, y=0.0,
                                                                                              z=float(v[1])))
        else:
            img = head_image(pano, motion, t, image_hw) if topic == HEAD else wrist_image(motion, t, image_hw)
            data = encode_jpeg(img)
            if topic == HEAD and k == 40 and "corrupt_jpeg" in faults:
                data = bytes(np.random.default_rng(seed).integers(0, 256, len(data), dtype=np.uint8))
            if topic == HEAD and k in (41, 42) and "bitflip_jpeg" in faults:  # one of them is on the timeline
                data = bitflip(data, 32, seed)
            msg = T["sensor_msgs/msg/CompressedImage"](header=hdr, format="jpeg",
                                                       data=np.frombuffer(data, np.uint8))
        out.write(topic, recv, msg)
    out.close()
    if "truncate" in faults:
        _truncate(path, fmt)
    truth = {"motion": asdict(motion), "t0_ns": T0_NS, "lead_s": LEAD_S, "duration_s": duration_s,
             "faults": sorted(faults), "format": fmt, "seed": seed}
    with open(path.rstrip("/") + ".truth.json", "w") as f:
        json.dump(truth, f, indent=1)
    return path


def _truncate(path: str, fmt: str) -> None:
    if fmt in ("ros1", "mcap"):
        target = path
    else:
        target = next(os.path.join(path, f) for f in sorted(os.listdir(path)) if f.endswith(".db3"))
    size = os.path.getsize(target)
    with open(target, "r+b") as f:
        f.truncate(int(size * 0.6))


def load_truth(bag_path: str) -> dict | None:
    p = bag_path.rstrip("/") + ".truth.json"
    if not os.path.exists(p):
        return None
    with open(p) as f:
        d = json.load(f)
    d["motion"] = Motion(**d["motion"])
    return d
