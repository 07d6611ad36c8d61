"""Robot profiles: shipped ones load; every kind of mistake is a ProfileError naming the file and field."""
import copy

import pytest
import yaml

from pipeline.bags.profiles import PROFILE_DIR, ProfileError, load_profile, parse_profile


def test_shipped_profiles_load():
    arx = load_profile("arx_lift2")
    assert (arx.action_dim, arx.state_dim, arx.control_rate_hz) == (10, 10, 15.0)
    assert "arx_lift2_msgs/msg/ArmCommand" in arx.typestore().types
    fetch = load_profile("fetch_mshab")
    assert (fetch.action_dim, fetch.state_dim) == (13, 18)
    assert fetch.cameras["head"].type == "sensor_msgs/msg/Image"


def raw(name="arx_lift2"):
    with open(f"{PROFILE_DIR}/{name}.yaml") as f:
        return yaml.safe_load(f)


@pytest.mark.parametrize("edit, match", [
    (lambda r: r.pop("cameras"), "missing required field 'cameras'"),
    (lambda r: r["cameras"].pop("wrist"), "need exactly 'head' and 'wrist'"),
    (lambda r: r.update(action_dim=11), "action components add up to 10 values, action_dim says 11"),
    (lambda r: r["state"][0].update(group="legs"), r"state\[0\].group: 'legs' is not in joint_groups"),
    (lambda r: r["action"][0].update(stream="nope"), r"action\[0\].stream: 'nope' is not one of the streams"),
    (lambda r: r["rules"].update(gap="ignore"), "rules.gap: must be one of"),
    (lambda r: r["streams"]["odom"].update(align="nearest"), "streams.odom.align: must be interp or hold"),
    (lambda r: r["custom_msgs"].update({"x/msg/Y": "msg/Missing.msg"}), "custom_msgs.x/msg/Y: .msg file"),
    (lambda r: r.update(colour="red"), "unknown top-level field"),
    (lambda r: r["state"].__setitem__(3, {"stream": "odom", "group": "arm"}),
     "'group' needs a sensor_msgs/msg/JointState stream"),
    (lambda r: r["cameras"]["head"].update(type="sensor_msgs/msg/PointCloud2"), "camera type must be one of"),
    (lambda r: r["cameras"]["head"].update(aspect="zoom"), r"cameras.head.aspect: must be one of"),
    (lambda r: r["streams"]["odom"].update(aspect="crop"), r"streams.odom: unknown field\(s\) \['aspect'\]"),
    (lambda r: r["action"][0].update(derive="next"), r"action\[0\].derive: must be one of"),
    (lambda r: r["action"][0].update(lead_steps=2), r"action\[0\].lead_steps: only with derive"),
    (lambda r: r["action"][0].update(derive="delta", lead_steps=0), r"lead_steps must be in \[1, 100\]"),
    (lambda r: r["state"][0].update(derive="delta"), r"state\[0\]: unknown field\(s\) \['derive'\] \(derive"),
])
def test_profile_errors_name_the_field(edit, match, tmp_path):
    r = copy.deepcopy(raw())
    edit(r)
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(r))
    (tmp_path / "msg").mkdir()  # relative .msg paths resolve beside the YAML
    (tmp_path / "msg" / "ArmCommand.msg").write_text(open(f"{PROFILE_DIR}/msg/ArmCommand.msg").read())
    with pytest.raises(ProfileError, match=match) as e:
        load_profile(str(path))
    assert str(path) in str(e.value)


def test_bad_yaml_and_unknown_name(tmp_path):
    p = tmp_path / "broken.yaml"
    p.write_text("name: [unclosed\n")
    with pytest.raises(ProfileError, match="broken.yaml: invalid YAML"):
        load_profile(str(p))
    with pytest.raises(ProfileError, match="not a shipped profile"):
        load_profile("spot")
    p.write_text("!!python/object/apply:os.system ['echo hi']\n")  # safe_load refuses code
    with pytest.raises(ProfileError, match="invalid YAML"):
        load_profile(str(p))


def test_bad_custom_msg_text(tmp_path):
    (tmp_path / "msg").mkdir()
    (tmp_path / "msg" / "ArmCommand.msg").write_text("float64[6 joint_pos\n")
    (tmp_path / "p.yaml").write_text(yaml.safe_dump(raw()))
    with pytest.raises(ProfileError, match="custom message arx_lift2_msgs/msg/ArmCommand does not parse"):
        parse_profile(raw(), str(tmp_path / "p.yaml"))
