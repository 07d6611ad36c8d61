"""docs/bags.md's worked example: the rover profile and .msg file, taken from the guide's text, convert bags of a
robot unlike the ARX (no arm command topic, shuffled joint names, a custom gripper message, a raw rgb8 4:3 wrist
camera, a 16:9 JPEG front camera at 15 Hz, a headerless /cmd_vel arriving 40 ms late, 10 Hz control), written by
the sample generator in every format; the arrays match the generator's analytic motion."""
import os
import re

import numpy as np
import pytest

from pipeline.bags.convert import load_episodes
from pipeline.bags.parallel import ConvertSettings, convert_bags
from pipeline.bags.profiles import load_profile
from pipeline.bags.sample import load_truth, rover_arm, rover_gripper, write_sample_bag

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
EXT = {"ros1": ".bag", "ros2-sqlite3": "", "mcap": ".mcap", "ros2-mcap": ""}


def guide_files(dest) -> dict[str, str]:
    """Every fenced block of docs/bags.md that starts with '# file: NAME', written under ``dest``."""
    text = open(os.path.join(ROOT, "docs", "bags.md")).read()
    files = {}
    for name, body in re.findall(r"```(?:yaml|text)\n# file: (\S+)\n(.*?)```", text, re.S):
        path = os.path.join(str(dest), name)
        os.makedirs(os.path.dirname(path), exist_ok=True)
        with open(path, "w") as f:
            f.write(body)
        files[name] = path
    return files


@pytest.fixture(scope="module")
def rover(tmp_path_factory):
    root = tmp_path_factory.mktemp("rover")
    files = guide_files(root / "profile")
    assert set(files) == {"rover.yaml", "msg/GripperState.msg"}, files
    bags = {fmt: write_sample_bag(str(root / "bags" / f"rover_{fmt.replace('-', '_')}{EXT[fmt]}"), fmt,
                                  duration_s=2.5, seed=7, layout="rover", headerless_delay_s=0.04)
            for fmt in EXT}
    return load_profile(files["rover.yaml"]), bags, root


def test_guide_profile_converts_the_rover_in_every_format(rover):
    prof, bags, root = rover
    out = convert_bags(list(bags.values()), ConvertSettings(out_dir=str(root / "ds"), profile=prof.source,
                                                            image_hw=(32, 64)), progress=False)
    assert [r["status"] for r in out["results"]] == ["ok"] * 4, out["results"]
    assert out["manifest"]["action_dim"] == 10 and out["manifest"]["state_dim"] == 10
    rep = out["manifest"]["episodes"][0]["report"]
    assert rep["alignment"]["derived_actions"][0]["derive"] == "delta" and rep["alignment"]["trimmed_end_steps"] == 1
    cams = rep["alignment"]["cameras"]
    assert cams["head"]["image"]["source_hw"] == [240, 424] and cams["head"]["image"]["aspect"] == "letterbox"
    assert cams["wrist"]["image"]["source_hw"] == [240, 320] and cams["wrist"]["image"]["aspect"] == "crop"
    assert cams["head"]["image"]["aspect_distortion"] == pytest.approx(1.0, abs=0.03)  # shapes kept
    assert cams["head"]["image"]["decoded_hw"] == [30, 53]  # a JPEG: 1/8 DCT scale still covers its 18x32 box
    assert "decoded_hw" not in cams["wrist"]["image"]  # raw rgb8: nothing to decode at reduced scale


def test_rover_arrays_match_the_analytic_motion_and_are_format_independent(rover):
    prof, bags, _ = rover
    eps = {fmt: load_episodes(path, prof, (32, 64)) for fmt, path in bags.items()}
    (ref,) = eps["ros1"]
    for fmt in ("ros2-sqlite3", "mcap", "ros2-mcap"):
        (ep,) = eps[fmt]
        for name in ("actions", "state", "head_rgb", "wrist_rgb"):
            np.testing.assert_array_equal(getattr(ep, name), getattr(ref, name), err_msg=f"{fmt} {name}")
    truth = load_truth(bags["ros1"])
    assert truth["layout"] == "rover"
    tau = (ref.meta["step_ns"] - truth["t0_ns"]) / 1e9
    m, dt = truth["motion"], 1 / prof.control_rate_hz
    st, ac = ref.state.astype(np.float64), ref.actions.astype(np.float64)
    assert np.abs(st[:, :7] - rover_arm(m, tau)).max() < 2e-3  # joints by name, whatever their order
    assert np.abs(st[:, 7] - rover_gripper(m, tau)).max() < 2e-3
    # actions derived from the next measured state: the arm's change over one step, the gripper one step later
    np.testing.assert_allclose(ac[:-1, :7], st[1:, :7] - st[:-1, :7], atol=1e-5)
    assert np.abs(ac[:, :7] - (rover_arm(m, tau + dt) - rover_arm(m, tau))).max() < 2e-3
    assert np.abs(ac[:, 7] - rover_gripper(m, tau + dt)).max() < 2e-3
    # letterbox: a 424x240 front view in a 32x32 half leaves black bars above and below
    assert ref.head_rgb[:, :6].max() == 0 and ref.head_rgb[:, -6:].max() == 0 and ref.head_rgb[:, 12:20].mean() > 20
