"""``mobilewam data inspect``: the table a profile is written from (topics, types, rates, stamp sources, holes)."""
import json

from jobs.cli import main as cli_main
from pipeline.bags.inspection import inspect_bag
from pipeline.bags.sample import write_sample_bag


def test_inspect_table_names_types_rates_stamp_sources_and_holes(tmp_path, capsys):
    bag = write_sample_bag(str(tmp_path / "rover"), "ros2-mcap", duration_s=3.0, layout="rover",
                           headerless_delay_s=0.04, faults=["drop_frames"])
    assert cli_main(["data", "inspect", bag]) == 0
    out = capsys.readouterr().out
    rows = {line.split()[0]: line.split() for line in out.splitlines()[2:] if line.startswith("/")}
    assert set(rows) == {"/arm/joint_states", "/cmd_vel", "/front_cam/image/compressed", "/gripper/state",
                         "/wheel_odom", "/wrist_cam/image_raw"}
    assert rows["/cmd_vel"][4] == "receive" and rows["/arm/joint_states"][4] == "header"
    assert rows["/gripper/state"][1] == "rover_msgs/msg/GripperState"
    info = {r["topic"]: r for r in inspect_bag(bag)["topics"]}
    assert abs(info["/arm/joint_states"]["rate_hz"] - 100) < 2 and abs(info["/wrist_cam/image_raw"]["rate_hz"] - 20) < 1
    assert info["/front_cam/image/compressed"]["stamp_gaps"] == 3 and info["/wheel_odom"]["stamp_gaps"] == 0
    assert info["/front_cam/image/compressed"]["image"] == "424x240 jpeg"
    assert info["/wrist_cam/image_raw"]["image"] == "320x240 rgb8"
    assert "/cmd_vel: no header" in out and "MCAP chunk CRCs:" in out


def test_inspect_flags_undefined_types_and_takes_them_from_a_profile(tmp_path, capsys):
    bag = write_sample_bag(str(tmp_path / "s"), "ros2-sqlite3", duration_s=1.5, faults=["empty_msgdef"])
    assert cli_main(["data", "inspect", bag]) == 0
    out = capsys.readouterr().out
    assert "arx_lift2_msgs/msg/ArmCommand (no definition)" in out and "give its .msg in the profile's custom_msgs" in out
    assert cli_main(["data", "inspect", bag, "--robot", "arx_lift2", "--json"]) == 0
    arm = next(r for r in json.loads(capsys.readouterr().out)["topics"] if r["topic"] == "/arm_cmd")
    assert arm["defined"] and arm["stamp_source"] == "header" and arm["messages"] == 75
    assert cli_main(["data", "inspect", str(tmp_path / "missing.bag")]) == 2
    assert capsys.readouterr().err.startswith("error: ")
