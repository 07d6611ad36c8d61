"""Bags and profiles the project never wrote (written here with rosbags' writer directly, the profile from
docs/bags.md): a quarantined bag is tried again once fixed, a split ROS2 bag missing one of its files, profile
values of the wrong type, compressedDepth images, one topic carrying two message types, a stream that stops
halfway, 16-bit images. Each failed on the code before these fixes."""
import json
import os

import cv2
import numpy as np
import pytest
import yaml

from jobs.cli import main as cli_main
from pipeline.bags.inspection import format_table, inspect_bag
from pipeline.bags.sample import write_sample_bag
from pipeline.bags.sample_writer import BagOut

T0 = 1_700_000_000 * 10**9
JPEG, RAW = "sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/Image"


def mini_profile(tmp_path, cam_type=JPEG, edit=None) -> str:
    """A two-joint robot at 10 Hz: cameras /head and /wrist, JointState /joints; actions = the next state."""
    raw = {"name": "mini", "control_rate_hz": 10,
           "cameras": {"head": {"topic": "/head", "type": cam_type}, "wrist": {"topic": "/wrist", "type": cam_type}},
           "streams": {"arm": {"topic": "/joints", "type": "sensor_msgs/msg/JointState"}},
           "joint_groups": {"arm": ["j1", "j2"]},
           "action": [{"stream": "arm", "group": "arm", "derive": "target"}],
           "state": [{"stream": "arm", "group": "arm"}], "action_dim": 2, "state_dim": 2}
    if edit:
        edit(raw)
    path = tmp_path / "mini.yaml"
    path.write_text(yaml.safe_dump(raw))
    return str(path)


def mini_bag(path, seconds=3.0, *, cam_format="jpeg", raw16=None, arm_until=None, second_type=False) -> str:
    """30 Hz joints and cameras (32x32). ``cam_format``: the CompressedImage format string ("16UC1;
    compressedDepth png": a 12-byte header + PNG); ``raw16``: (lo, hi) - raw 16UC1 images with values in that
    range instead; ``arm_until``: the joints stop at that second; ``second_type``: /head also carries a raw
    Image from a second publisher."""
    bo = BagOut(str(path), "ros1", {})
    T = bo.ts.types
    bo.add("/joints", "sensor_msgs/msg/JointState")
    for cam in ("/head", "/wrist"):
        bo.add(cam, RAW if raw16 else JPEG)
    conn2 = bo.w.add_connection("/head", RAW, typestore=bo.ts) if second_type else None
    rng = np.random.default_rng(0)
    for i in range(int(seconds * 30)):
        t = T0 + i * 33_333_333
        if arm_until is None or i / 30 < arm_until:
            bo.write("/joints", t + 10**6, T["sensor_msgs/msg/JointState"](
                header=bo.header(t), name=["j1", "j2"], position=np.array([0.01 * i, -0.02 * i]),
                velocity=np.zeros(0), effort=np.zeros(0)))
        for cam in ("/head", "/wrist"):
            if raw16:
                img = rng.integers(raw16[0], raw16[1], (32, 32), dtype=np.uint16)
                msg = T[RAW](header=bo.header(t), height=32, width=32, encoding="16UC1", is_bigendian=0, step=64,
                             data=np.frombuffer(img.tobytes(), np.uint8))
            else:
                img = rng.integers(0, 255, (32, 32, 3), dtype=np.uint8)
                if "compresseddepth" in cam_format.lower():
                    data = bytes(12) + cv2.imencode(".png", img[:, :, 0].astype(np.uint16))[1].tobytes()
                else:
                    data = cv2.imencode(".jpg", img)[1].tobytes()
                msg = T[JPEG](header=bo.header(t), format=cam_format, data=np.frombuffer(data, np.uint8))
            bo.write(cam, t + 2 * 10**6, msg)
        if conn2 is not None and i == 5:
            img = T[RAW](header=bo.header(t), height=2, width=2, encoding="rgb8", is_bigendian=0, step=6,
                         data=np.zeros(12, np.uint8))
            bo.w.write(conn2, t + 3 * 10**6, bytes(bo.ts.serialize_ros1(img, RAW)))
    bo.close()
    return str(path)


def convert(bag, profile, out, capsys, *extra):
    capsys.readouterr()
    rc = cli_main(["data", "convert-bags", bag, "--robot", profile, "--out", str(out), "--quiet", "--image-hw",
                   "32x64", *extra])
    return rc, capsys.readouterr().err


def manifest(out) -> dict:
    with open(os.path.join(out, "manifest.json")) as f:
        return json.load(f)


def test_a_quarantined_bag_is_tried_again_once_fixed(tmp_path, capsys):
    bag = mini_bag(tmp_path / "run1.bag")
    prof, out = mini_profile(tmp_path), tmp_path / "ds"
    rc, err = convert(bag, prof, out, capsys)
    assert rc == 1 and "no instruction" in err and manifest(out)["counts"]["episodes"] == 0
    (tmp_path / "run1.bag.instruction.txt").write_text("wave both joints")
    rc, err = convert(bag, prof, out, capsys)  # the same --out: resumes, and retries the quarantined bag
    m = manifest(out)
    assert rc == 0, err
    assert m["counts"]["episodes"] == 1 and m["skipped"] == []
    assert convert(bag, prof, out, capsys)[0] == 0  # and a third run finds it written


def test_a_split_ros2_bag_missing_a_listed_file_is_refused_naming_it(tmp_path, capsys):
    for fmt in ("ros2-mcap", "ros2-sqlite3"):
        bag = write_sample_bag(str(tmp_path / f"split_{fmt[5:]}"), fmt, duration_s=1.5)
        meta_path = os.path.join(bag, "metadata.yaml")
        meta = yaml.safe_load(open(meta_path))
        info = meta["rosbag2_bagfile_information"]
        ext = ".mcap" if "mcap" in fmt else ".db3"
        info["relative_file_paths"] = list(info["relative_file_paths"]) + [f"split_{fmt[5:]}_1{ext}"]
        with open(meta_path, "w") as f:
            yaml.safe_dump(meta, f)
        rc, err = convert(bag, "arx_lift2", tmp_path / f"ds_{fmt}", capsys)
        assert rc == 1, err
        assert f"metadata.yaml lists split_{fmt[5:]}_1{ext}, not in the folder" in err
        assert "cannot be salvaged" not in err


@pytest.mark.parametrize("edit, msg", [
    (lambda r: r.update(custom_msgs=["a.msg"]), "mini.yaml.custom_msgs: expected a mapping"),
    (lambda r: r.update(custom_msgs={"pkg/msg/T": 5}), "mini.yaml.custom_msgs: expected pkg/msg/Type"),
    (lambda r: r["state"][0].update(group=["arm"]), r"mini.yaml.state\[0\].group: expected a string"),
    (lambda r: r["state"].__setitem__(0, {"stream": "arm", "field": 5}), r"state\[0\].field: expected a string"),
    (lambda r: r.update(control_rate_hz=True), "mini.yaml.control_rate_hz: expected a number, got True"),
    (lambda r: r["action"][0].update(lead_steps=1.5), r"action\[0\].lead_steps: expected a whole number"),
    (lambda r: r["state"].__setitem__(0, {"stream": "arm", "field": "position", "size": 1.7}),
     r"state\[0\].size: expected a whole number"),
    (lambda r: r["state"].__setitem__(0, {"stream": "arm", "field": "header.seq", "value": "velocity"}),
     r"state\[0\].value: only for 'group' components"),
    (lambda r: r["state"][0].update(size=2), r"state\[0\].size: only for 'field' components"),
    (lambda r: r["joint_groups"].update(arm=["j1", "j1"]), r"joint_groups.arm: joint\(s\) \['j1'\] listed more"),
    (lambda r: r.update(rules={"max_stamp_skew_s": -5}), "max_stamp_skew_s > 0"),
    (lambda r: r.update(rules={"min_segment_s": -1}), "min_segment_s must be >= 0"),
    (lambda r: r.update(rules="reject"), "mini.yaml.rules: expected a mapping"),
    (lambda r: r["cameras"]["head"].pop("type"), "mini.yaml.cameras.head: missing required field 'type'"),
    (lambda r: r["cameras"]["head"].update(topic=7), "mini.yaml.cameras.head.topic: expected str, got int"),
    (lambda r: r["streams"]["arm"].update(max_gap_s="0.1s"), "streams.arm.max_gap_s: expected a number"),
])
def test_profile_values_of_the_wrong_type_are_one_line_errors(tmp_path, capsys, edit, msg):
    rc, err = convert(mini_bag(tmp_path / "b.bag", 1.0), mini_profile(tmp_path, edit=edit), tmp_path / "ds", capsys)
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and lines[0].startswith("error: "), lines
    assert __import__("re").search(msg, lines[0]), lines[0]
    assert not (tmp_path / "ds").exists()


def test_compressed_depth_is_refused_as_not_a_view_and_inspect_invents_no_size(tmp_path, capsys):
    bag = mini_bag(tmp_path / "depth.bag", cam_format="16UC1; compressedDepth png")
    rc, err = convert(bag, mini_profile(tmp_path), tmp_path / "ds", capsys, "--instruction", "x")
    assert rc == 1 and "/head (camera head): unsupported CompressedImage format '16UC1; compressedDepth png': " \
                       "compressedDepth" in err, err
    head = next(r for r in inspect_bag(bag)["topics"] if r["topic"] == "/head")
    assert head["image"] == "? 16UC1; compressedDepth png"


def test_a_topic_with_two_message_types_is_named_not_misread(tmp_path, capsys):
    bag = mini_bag(tmp_path / "mixed.bag", second_type=True)
    rc, err = convert(bag, mini_profile(tmp_path), tmp_path / "ds", capsys, "--instruction", "x")
    assert rc == 1 and f"topic /head carries 2 message types ({JPEG}, {RAW}" in err, err
    info = inspect_bag(bag)
    head = next(r for r in info["topics"] if r["topic"] == "/head")
    assert head["mixed_types"] == [JPEG, RAW] and "receive_delay_ms" not in head
    assert "/head: recorded with 2 message types" in format_table(info)


def test_a_stream_that_stops_halfway_is_noted(tmp_path, capsys):
    bag = mini_bag(tmp_path / "half.bag", 4.0, arm_until=1.5)
    rc, err = convert(bag, mini_profile(tmp_path), tmp_path / "ds", capsys, "--instruction", "x")
    assert rc == 0, err
    grid = manifest(tmp_path / "ds")["episodes"][0]["report"]["alignment"]["grid"]
    assert grid["end_set_by"] == "arm" and grid["timeline_s"] < 1.5 < 3.9 < grid["recorded_s"]
    assert "note: half.bag: the timeline keeps 1.4" in err and "ends with arm's last" in err
    rc, err = convert(mini_bag(tmp_path / "full.bag", 4.0), mini_profile(tmp_path), tmp_path / "ds2", capsys,
                      "--instruction", "x")
    assert rc == 0 and "timeline keeps" not in err  # a whole recording: no note


def test_16_bit_images_using_little_of_the_range_are_noted(tmp_path, capsys):
    prof = mini_profile(tmp_path, cam_type=RAW)
    rc, err = convert(mini_bag(tmp_path / "d.bag", raw16=(500, 4500)), prof, tmp_path / "ds", capsys,
                      "--instruction", "x")
    assert rc == 0, err
    assert "head images are 16-bit (16UC1) with values up to 44" in err and "nearly black (grey <= 17)" in err
    rc, err = convert(mini_bag(tmp_path / "ir.bag", raw16=(0, 65535)), prof, tmp_path / "ds2", capsys,
                      "--instruction", "x")
    assert rc == 0 and "16-bit" not in err  # full-range 16-bit (an IR camera): as documented, no note


def test_another_recording_of_the_same_name_is_not_taken_as_converted(tmp_path, capsys):
    prof, out = mini_profile(tmp_path), tmp_path / "ds"
    assert convert(mini_bag(tmp_path / "run.bag", 3.0), prof, out, capsys, "--instruction", "x")[0] == 0
    (tmp_path / "day2").mkdir()
    rc, err = convert(mini_bag(tmp_path / "day2" / "run.bag", 4.0), prof, out, capsys, "--instruction", "x")
    assert rc == 1 and "already holds run from another recording of this name" in err, err
    assert manifest(out)["counts"]["episodes"] == 1
    assert convert(str(tmp_path / "run.bag"), prof, out, capsys, "--instruction", "x")[0] == 0  # the same one: done
