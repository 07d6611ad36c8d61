"""Synthetic teleop bags (ROS1 .bag, ROS2 sqlite3 / MCAP folders, bare ROS2 .mcap) with analytic ground truth.

``write_sample_bag(path, fmt, layout=...)`` records the same deterministic session (for a seed) in any format.
Two robots (``layout``):

* ``arx`` (the ARX Lift2 of ``profiles/arx_lift2.yaml``): ``/joint_states`` (JointState, 50 Hz) and ``/arm_cmd``
  (custom ArmCommand, 50 Hz, the leader arm leading the follower by 0.1 s); ``/odom`` (Odometry, 30 Hz);
  ``/cmd_vel`` (Twist, 20 Hz, headerless); head and wrist JPEG ``CompressedImage`` at 30 Hz;
  ``/task/instruction`` (String) once;
* ``rover`` (a robot unlike the ARX, for the guide's worked example ``docs/bags.md``): no arm command topic,
  ``/arm/joint_states`` at 100 Hz with the joints in a different order in every message (plus two wheel
  joints), a custom ``rover_msgs/msg/GripperState`` at 25 Hz, ``/wheel_odom`` at 50 Hz, ``/cmd_vel`` at 10 Hz
  (headerless), a 16:9 JPEG front camera at 15 Hz and a raw ``rgb8`` ``sensor_msgs/Image`` wrist camera
  (4:3) at 20 Hz; the instruction in a ``BAG.instruction.txt`` sidecar.

Image content follows the motion (the head view pans with the integrated base yaw and zooms with the driven
distance; the wrist view draws the arm joints). Header stamps are jittered, receive time = stamp + latency
(+ ``headerless_delay_s`` on headerless topics: a network delay). Motion is analytic (``Motion``); its
parameters go to ``BAG.truth.json``, marked as this generator's own (``load_truth`` reads nothing else).

Faults (``faults=[...]``), each a bad input the converter must catch or a limit the guide states: truncate,
missing_topic, corrupt_jpeg, bitflip_jpeg, zero_stamp, swapped_stamps, gap, unknown_type, nan_joint,
shape_mismatch, drop_frames, empty_msgdef (ROS2 formats: the custom type's definition stored empty, as rosbag2
does for a type it cannot find), silent_jpeg_flip (one byte of a stored head JPEG flipped on disk so that the
JPEG still decodes without any warning; MCAP chunks are then written uncompressed so the bytes lie verbatim).
"""
from __future__ import annotations

import json
import math
import os
import shutil
from dataclasses import asdict, dataclass, field

import cv2
import numpy as np

FORMATS = ("ros1", "ros2-sqlite3", "mcap", "ros2-mcap")
LAYOUTS = ("arx", "rover")
FAULTS = ("truncate", "missing_topic", "corrupt_jpeg", "bitflip_jpeg", "zero_stamp", "swapped_stamps", "gap",
          "unknown_type", "nan_joint", "shape_mismatch", "drop_frames", "empty_msgdef", "silent_jpeg_flip")
GENERATOR = "mobilewam.pipeline.bags.sample"  # the mark of this generator's truth files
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


def silent_flips(data: bytes, seed: int, count: int = 8) -> list[tuple[bytes, bytes]]:
    """Single-byte flips of a JPEG's entropy-coded data that decode without any warning and damage the image
    locally (some pixel off by > 40 grey levels, the mean by < 0.3: too little for the temporal-outlier check):
    ``count`` (needle, replacement) pairs of 48 bytes around the flip, to patch into the stored bag. JPEG has no
    checksum, so no decoder can tell these from a clean frame."""
    from mobilewam.frames import FrameError, decode_jpeg

    i = data.find(b"\xff\xda")
    start = i + 2 + int.from_bytes(data[i + 2:i + 4], "big")
    clean = decode_jpeg(data).astype(np.int16)
    r = np.random.default_rng(seed)
    out = []
    for _ in range(400):
        p = int(r.integers(start + 64, len(data) - 64))
        d = bytearray(data)
        d[p] ^= 1 << int(r.integers(8))
        if d[p] == 0xFF or data[p] == 0xFF or d[p - 1] == 0xFF:
            continue
        try:
            img = decode_jpeg(bytes(d))
        except FrameError:
            continue
        diff = np.abs(img.astype(np.int16) - clean)
        if diff.max() > 40 and diff.mean() < 0.3:
            out.append((bytes(data[p - 24:p + 24]), bytes(d[p - 24:p + 24])))
            if len(out) == count:
                break
    if not out:
        raise RuntimeError("no silent single-byte flip found")
    return out


# ------------------------------------------------------------------------------------------------ layouts
ROVER_ARM = ["shoulder_yaw", "shoulder_pitch", "upper_arm_roll", "elbow_pitch", "forearm_roll", "wrist_pitch",
             "wrist_roll"]
ROVER_WHEELS = ["wheel_left", "wheel_right"]
ROVER_FRONT, ROVER_WRIST = "/front_cam/image/compressed", "/wrist_cam/image_raw"
ROVER_GRIPPER_TYPE = "rover_msgs/msg/GripperState"
ROVER_GRIPPER_MSG = """# rover_msgs/msg/GripperState: the measured state of the rover's parallel gripper.
std_msgs/Header header
float32 width     # finger opening [m]
float32 effort    # motor effort [N]
bool grasped
"""


@dataclass(frozen=True)
class Layout:
    """Which topics a sample robot records, at what rate, and which of them the faults hit."""

    name: str
    rates: dict  # topic -> Hz (dict order = schedule order: it fixes the random draws)
    types: dict  # topic -> message type
    joints_topic: str
    head: str  # the JPEG camera the JPEG faults hit
    odom: str  # the topic missing_topic leaves out
    custom_type: str  # unknown_type renames it, empty_msgdef blanks its definition
    custom_msg: str
    headerless: tuple = ("/cmd_vel",)
    tight: tuple = ()  # topics recorded without stamp jitter
    instruction_topic: str | None = "/task/instruction"
    extra_types: dict = field(default_factory=dict)


def _arx_layout() -> Layout:
    from pipeline.bags.profiles import load_profile

    text = load_profile("arx_lift2").custom_msgs["arx_lift2_msgs/msg/ArmCommand"]
    types = {"/joint_states": "sensor_msgs/msg/JointState", "/arm_cmd": "arx_lift2_msgs/msg/ArmCommand",
             "/odom": "nav_msgs/msg/Odometry", "/cmd_vel": "geometry_msgs/msg/Twist",
             HEAD: "sensor_msgs/msg/CompressedImage", WRIST: "sensor_msgs/msg/CompressedImage"}
    return Layout("arx", dict(RATES), types, "/joint_states", HEAD, "/odom", "arx_lift2_msgs/msg/ArmCommand",
                  text, tight=("/joint_states", "/arm_cmd"))


def _rover_layout() -> Layout:
    rates = {"/arm/joint_states": 100, "/gripper/state": 25, "/wheel_odom": 50, "/cmd_vel": 10, ROVER_FRONT: 15,
             ROVER_WRIST: 20}
    types = {"/arm/joint_states": "sensor_msgs/msg/JointState", "/gripper/state": ROVER_GRIPPER_TYPE,
             "/wheel_odom": "nav_msgs/msg/Odometry", "/cmd_vel": "geometry_msgs/msg/Twist",
             ROVER_FRONT: "sensor_msgs/msg/CompressedImage", ROVER_WRIST: "sensor_msgs/msg/Image"}
    return Layout("rover", rates, types, "/arm/joint_states", ROVER_FRONT, "/wheel_odom", ROVER_GRIPPER_TYPE,
                  ROVER_GRIPPER_MSG, instruction_topic=None)


def rover_arm(motion: Motion, t) -> np.ndarray:
    """(..., 7) rover arm joint angles [rad] (the motion's joints 0-5 and 7)."""
    return motion.joints(t)[..., [0, 1, 2, 3, 4, 5, 7]]


def rover_gripper(motion: Motion, t) -> np.ndarray:
    """(...,) rover gripper opening [m]."""
    return motion.joints(t)[..., 6]


# ------------------------------------------------------------------------------------------------ session
def _schedule(L: Layout, duration_s: float, r: np.random.Generator, faults: set[str],
              headerless_delay_s: float) -> list[tuple[int, int, str]]:
    """(receive ns, header stamp ns, topic), sorted by receive time."""
    events = []
    for topic, hz in L.rates.items():
        if topic == L.odom and "missing_topic" in faults:
            continue
        n = int(duration_s * hz)
        jitter = 0.0 if topic in L.tight else 0.15 / hz
        delay = int(headerless_delay_s * 1e9) if topic in L.headerless else 0
        last = 0
        for k in range(n):
            stamp = int((k / hz + r.uniform(-jitter, jitter) + 0.02) * 1e9)
            latency = int(r.uniform(0.003, 0.02) * 1e9)
            last = max(T0_NS + stamp + latency + delay, last + 1000)  # one connection delivers in order
            events.append((last, T0_NS + stamp, topic))
    if "gap" in faults:  # everything but the headerless commands stops for 0.6 s mid-bag
        a, b = T0_NS + int(duration_s * 0.45e9), T0_NS + int((duration_s * 0.45 + 0.6) * 1e9)
        events = [e for e in events if not (a <= e[1] < b) or e[2] in L.headerless]
    if "drop_frames" in faults:  # three isolated head frames lost
        heads = [i for i, e in enumerate(events) if e[2] == L.head]
        drop = {heads[len(heads) // 4], heads[len(heads) // 2], heads[3 * len(heads) // 4]}
        events = [e for i, e in enumerate(events) if i not in drop]
    events.sort()
    return events


def _odometry(T, motion: Motion, t: float, hdr):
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
    return T["nav_msgs/msg/Odometry"](header=hdr, child_frame_id="base_link", pose=pose, twist=twist)


def write_sample_bag(path: str, fmt: str = "ros1", *, duration_s: float = 3.0, seed: int = 0,
                     image_hw: tuple[int, int] | None = None, faults: list[str] | tuple = (),
                     instruction: str = "pick up the red cup and put it on the table", progress: bool = False,
                     layout: str = "arx", headerless_delay_s: float = 0.0) -> str:
    """Write one synthetic session; returns the bag path: ros1 -> a ``.bag`` file, ros2-sqlite3 / ros2-mcap -> a
    ROS2 bag folder (metadata.yaml + .db3 / .mcap), mcap -> a bare ``.mcap`` file. ``image_hw``: the camera
    size (arx: both cameras, default 240x320; rover: the front camera, default 240x424, the wrist camera is 4:3
    of the same height)."""
    from pipeline.bags.sample_writer import BagOut, patch_bytes, truncate

    if fmt not in FORMATS:
        raise ValueError(f"format must be one of {FORMATS}, got {fmt!r}")
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
    bad = set(faults) - set(FAULTS)
    if bad:
        raise ValueError(f"unknown fault(s) {sorted(bad)}; choose from {FAULTS}")
    faults = set(faults)
    if "empty_msgdef" in faults and fmt == "ros1":
        raise ValueError("empty_msgdef is a ROS2 fault (rosbag2's empty type definition): use a ROS2 format")
    if headerless_delay_s < 0:
        raise ValueError("headerless_delay_s must be >= 0")
    L = _arx_layout() if layout == "arx" else _rover_layout()
    hw = tuple(image_hw) if image_hw else ((240, 320) if layout == "arx" else (240, 424))
    wrist_hw = hw if layout == "arx" else (hw[0], hw[0] * 4 // 3)
    if os.path.exists(path):
        shutil.rmtree(path) if os.path.isdir(path) else os.remove(path)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    motion, r = Motion.random(seed), np.random.default_rng(seed + 1)
    shuffle = np.random.default_rng(seed + 2)
    custom_type = L.custom_type + ("V2" if "unknown_type" in faults else "")
    types = dict(L.types)
    types.update({t: custom_type for t, v in L.types.items() if v == L.custom_type})
    if L.instruction_topic:
        types[L.instruction_topic] = "std_msgs/msg/String"
    empty = (custom_type,) if "empty_msgdef" in faults else ()
    out = BagOut(path, fmt, {custom_type: L.custom_msg}, empty_types=empty,
                 uncompressed="silent_jpeg_flip" in faults)
    events = _schedule(L, duration_s, r, faults, headerless_delay_s)
    for topic in sorted({e[2] for e in events} | ({L.instruction_topic} if L.instruction_topic else set())):
        out.add(topic, types[topic])
    T = out.ts.types
    if L.instruction_topic:
        out.write(L.instruction_topic, T0_NS, T["std_msgs/msg/String"](data=instruction))
    else:
        with open(path.rstrip("/") + ".instruction.txt", "w") as f:
            f.write(instruction + "\n")
    pano = _panorama(seed, hw)
    counts: dict[str, int] = {}
    joint_msgs = [i for i, e in enumerate(events) if e[2] == L.joints_topic]
    special = {"zero_stamp": set(joint_msgs[10:13]), "nan_joint": {joint_msgs[len(joint_msgs) // 2]},
               "swapped": {joint_msgs[20]: events[joint_msgs[21]][1], joint_msgs[21]: events[joint_msgs[20]][1]}}
    k_bad = int(round(L.rates[L.head] * 4 / 3))  # head frames ~1.33 s in carry the JPEG faults
    patches: list[list[tuple[bytes, bytes]]] = []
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
        if topic == L.joints_topic:
            if layout == "arx":
                names, pos, vel = list(JOINTS), motion.joints(t), motion.joint_vel(t)
            else:
                names = ROVER_ARM + ROVER_WHEELS
                pos = np.concatenate([rover_arm(motion, t), motion.base_integral(t) * [8.0, 3.0]])
                vel = np.concatenate([motion.joint_vel(t)[[0, 1, 2, 3, 4, 5, 7]], motion.base(t) * [8.0, 3.0]])
            if "nan_joint" in faults and i in special["nan_joint"]:
                pos = pos.copy()
                pos[2] = np.nan
            if "shape_mismatch" in faults:
                drop = 5 if layout == "arx" else ROVER_ARM.index("wrist_roll")
                names, pos, vel = names[:drop] + names[drop + 1:], np.delete(pos, drop), np.delete(vel, drop)
            if layout == "rover":  # the driver lists joints in no fixed order
                perm = shuffle.permutation(len(names))
                names, pos, vel = [names[j] for j in perm], pos[perm], vel[perm]
            msg = T["sensor_msgs/msg/JointState"](header=hdr, name=names, position=pos, velocity=vel,
                                                  effort=np.zeros(len(names)))
        elif topic == "/arm_cmd":
            q = motion.action_joints(t)
            msg = T[custom_type](header=hdr, joint_pos=q[:6].copy(), gripper=float(q[6]), lift=float(q[7]))
        elif topic == "/gripper/state":
            w = float(rover_gripper(motion, t))
            msg = T[custom_type](header=hdr, width=w, effort=float(20 * (0.07 - w)), grasped=w < 0.02)
        elif topic == L.odom:
            msg = _odometry(T, motion, t, hdr)
        elif topic == "/cmd_vel":
            v = motion.base((recv - T0_NS) / 1e9)  # the command in effect from its receive time on
            V3 = T["geometry_msgs/msg/Vector3"]
            msg = T["geometry_msgs/msg/Twist"](linear=V3(x=float(v[0]), y=0.0, z=0.0), angular=V3(x=0.0, y=0.0,
                                                                                              z=float(v[1])))
        elif topic == ROVER_WRIST:
            img = wrist_image(motion, t, wrist_hw)
            msg = T["sensor_msgs/msg/Image"](header=hdr, height=wrist_hw[0], width=wrist_hw[1], encoding="rgb8",
                                             is_bigendian=0, step=wrist_hw[1] * 3, data=img.reshape(-1))
        else:
            img = head_image(pano, motion, t, hw) if topic == L.head else wrist_image(motion, t, wrist_hw)
            data = encode_jpeg(img)
            if topic == L.head and k == k_bad and "corrupt_jpeg" in faults:
                data = bytes(np.random.default_rng(seed).integers(0, 256, len(data), dtype=np.uint8))
            if topic == L.head and k in (k_bad + 1, k_bad + 2) and "bitflip_jpeg" in faults:  # one is on the grid
                data = bitflip(data, 32, seed)
            if topic == L.head and k in (k_bad, k_bad + 1) and "silent_jpeg_flip" in faults:
                patches.append(silent_flips(data, seed + k))
            msg = T["sensor_msgs/msg/CompressedImage"](header=hdr, format="jpeg",
                                                       data=np.frombuffer(data, np.uint8))
        out.write(topic, recv, msg)
    out.close()
    for options in patches:  # on disk, after writing (a sqlite page boundary may split one: try the next)
        for needle, replacement in options:
            try:
                patch_bytes(path, fmt, needle, replacement)
                break
            except RuntimeError:
                continue
        else:
            raise RuntimeError(f"{path}: could not place the silent JPEG flip")
    if "truncate" in faults:
        truncate(path, fmt)
    truth = {"generator": GENERATOR, "layout": layout, "motion": asdict(motion), "t0_ns": T0_NS,
             "lead_s": LEAD_S if layout == "arx" else 0.0, "duration_s": duration_s, "faults": sorted(faults),
             "format": fmt, "seed": seed, "headerless_delay_s": headerless_delay_s}
    with open(path.rstrip("/") + ".truth.json", "w") as f:
        json.dump(truth, f, indent=1)
    return path


def load_truth(bag_path: str) -> dict | None:
    """The generator's ground truth beside ``bag_path`` (``BAG.truth.json``), or None: a file of that name that
    this generator did not write (not JSON, no ``generator`` mark, another layout's keys) is not truth."""
    p = bag_path.rstrip("/") + ".truth.json"
    if not os.path.isfile(p):
        return None
    try:
        with open(p) as f:
            d = json.load(f)
    except (OSError, ValueError):
        return None
    if not isinstance(d, dict) or d.get("generator") != GENERATOR or d.get("layout") not in LAYOUTS:
        return None
    try:
        d["motion"] = Motion(**d["motion"])
        int(d["t0_ns"])
    except (KeyError, TypeError, ValueError):
        return None
    return d
