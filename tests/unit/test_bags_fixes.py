"""Issue 20's faults, one test each: actions derived from measured states (2), the grid anchored on header-stamped
streams (3), only the generator's own truth files (4), rosbag2's empty type definitions (5), MCAP salvage the same
in a folder (6), MCAP chunk CRCs and masked frames in the manifest (7), one-line errors, exit codes, messages and
report fields (8)."""
import json
import os
import shutil

import numpy as np
import pytest
import yaml

from jobs.cli import main as cli_main
from mobilewam.text import load_text_encoder
from mobilewam.vae import load_vae
from pipeline.bags.convert import convert_bag, load_episodes, plan_bag
from pipeline.bags.parallel import ConvertSettings, convert_bags
from pipeline.bags.profiles import PROFILE_DIR, load_profile
from pipeline.bags.reader import BagReader
from pipeline.bags.sample import load_truth, write_sample_bag
from pipeline.manifest import load_manifest
from pipeline.shards import DatasetWriter, WindowSpec

SPEC = WindowSpec(n_future=1, action_chunks=1, horizon=4, image_hw=(32, 64))


def arx_profile(tmp_path, name="arx_custom", edit=None, **rules) -> str:
    """The shipped ARX profile with rule changes / an edit of the raw YAML, written beside its .msg."""
    with open(f"{PROFILE_DIR}/arx_lift2.yaml") as f:
        raw = yaml.safe_load(f)
    raw["rules"].update(rules)
    if edit:
        edit(raw)
    shutil.copytree(f"{PROFILE_DIR}/msg", tmp_path / "msg", dirs_exist_ok=True)
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(raw))
    return str(path)


def plan(bag, prof):
    with BagReader(bag, prof) as r:
        return plan_bag(r, prof, "x")


def settings(out, **kw):
    return ConvertSettings(out_dir=str(out), image_hw=(32, 64), **kw)


# ---------------------------------------------------------------------------------------- 2: derived actions
def test_actions_derived_from_future_measured_states(tmp_path):
    """No command topic needed: the arm action as the next step's joint positions (target) or their change
    (delta, as MS-HAB's pd_joint_delta_pos), checked against the analytic motion."""
    bag = write_sample_bag(str(tmp_path / "s.bag"), "ros1", duration_s=2.5, seed=2)

    def derived(kind):
        def edit(raw):
            raw["action"][:3] = [{"stream": "joints", "group": g, "derive": kind, "lead_steps": 2}
                                 for g in ("arm", "gripper", "torso")]
            raw["streams"].pop("arm_cmd")
            raw.pop("custom_msgs")
        return load_profile(arx_profile(tmp_path, f"arx_{kind}", edit))

    truth = load_truth(bag)
    m = truth["motion"]
    for kind in ("target", "delta"):
        prof = derived(kind)
        al = plan(bag, prof).aligned
        tau = (al.step_ns - truth["t0_ns"]) / 1e9
        ahead = m.joints(tau + 2 / 15)
        want = ahead if kind == "target" else ahead - m.joints(tau)
        assert np.abs(al.actions[:, :8] - want).max() < 2e-3, kind
        assert al.report["trimmed_end_steps"] == 2
        np.testing.assert_allclose(al.actions[:, 8:], plan(bag, load_profile("arx_lift2")).aligned.actions[
            :len(al.actions), 8:])  # the base command is still read from /cmd_vel
    # a derived action needs its stream valid lead_steps later too: the steps just before a gap are masked
    gappy = write_sample_bag(str(tmp_path / "gap.bag"), "ros1", duration_s=4.0, seed=2, faults=["gap"])

    def masked(kind):
        def edit(raw):
            raw["rules"]["gap"] = "mask"
            raw["action"][:3] = [{"stream": "joints", "group": g, **({"derive": kind, "lead_steps": 2} if kind
                                                                     else {})} for g in ("arm", "gripper", "torso")]
            raw["streams"].pop("arm_cmd")
            raw.pop("custom_msgs")
        return plan(gappy, load_profile(arx_profile(tmp_path, f"gap_{kind}", edit))).aligned.step_valid

    plain, ahead = masked(None), masked("delta")
    assert len(ahead) == len(plain) - 2 and not plain.all()
    np.testing.assert_array_equal(ahead, plain[:-2] & plain[2:])


# ------------------------------------------------------------------------------------------------ 3: grid
def test_grid_phase_is_not_moved_by_a_headerless_receive_delay(tmp_path):
    prof = load_profile("arx_lift2")
    on_time = plan(write_sample_bag(str(tmp_path / "a.bag"), "ros1", duration_s=2.5, seed=1), prof).aligned
    late = plan(write_sample_bag(str(tmp_path / "b.bag"), "ros1", duration_s=2.5, seed=1,
                                 headerless_delay_s=0.04), prof).aligned
    period = prof.period_ns
    shift = int(late.step_ns[0] - on_time.step_ns[0])
    assert shift >= 0 and shift % period == 0, shift / 1e6  # whole periods later at most, same phase
    k = shift // period
    n = min(len(late.step_ns), len(on_time.step_ns) - k)
    np.testing.assert_array_equal(late.step_ns[:n], on_time.step_ns[k:k + n])
    np.testing.assert_array_equal(late.state[:n], on_time.state[k:k + n])  # images and states pair as before
    for cam in ("head", "wrist"):
        np.testing.assert_array_equal(late.cam_index[cam][:n], on_time.cam_index[cam][k:k + n])
        assert late.report["cameras"][cam]["max_offset_ms"] < 20
    assert late.report["streams"]["cmd_vel"]["stamp_source"] == "receive time"


# ------------------------------------------------------------------------------------------------ 4: truth
def test_only_the_generators_own_truth_files_are_truth(tmp_path):
    bag = write_sample_bag(str(tmp_path / "sess"), "ros2-sqlite3", duration_s=2.0, seed=1)
    assert load_truth(bag) is not None
    res = convert_bags([bag], settings(tmp_path / "ds1"), progress=False)
    assert "alignment_error" in res["manifest"]["episodes"][0]["report"]
    real = json.load(open(str(tmp_path / "sess.truth.json")))
    lookalike = {k: v for k, v in real.items() if k != "generator"}  # right keys, not this generator's mark
    for stray in ({"calibration": {"fx": 600}}, "not json {", {"generator": "someone else", "motion": {}}, lookalike):
        with open(str(tmp_path / "sess.truth.json"), "w") as f:
            f.write(stray if isinstance(stray, str) else json.dumps(stray))
        assert load_truth(bag) is None
        res = convert_bags([bag], settings(tmp_path / f"ds_{len(str(stray))}"), progress=False)
        (r,) = res["results"]
        assert r["status"] == "ok", r
        assert "alignment_error" not in res["manifest"]["episodes"][0]["report"]


# ------------------------------------------------------------------------------------- 5: empty definitions
def test_empty_type_definition_falls_back_to_the_profiles_custom_msgs(tmp_path):
    prof = load_profile("arx_lift2")
    clean = load_episodes(write_sample_bag(str(tmp_path / "clean"), "ros2-sqlite3", duration_s=2.0, seed=4),
                          prof, (32, 64))[0]
    for fmt, name in (("ros2-sqlite3", "empty_db"), ("ros2-mcap", "empty_folder"), ("mcap", "empty.mcap")):
        bag = write_sample_bag(str(tmp_path / name), fmt, duration_s=2.0, seed=4, faults=["empty_msgdef"])
        with BagReader(bag, prof) as r:
            assert r.storage["empty_definitions"] == ["arx_lift2_msgs/msg/ArmCommand"]
        (ep,) = load_episodes(bag, prof, (32, 64))
        for k in ("actions", "state", "head_rgb", "wrist_rgb"):
            np.testing.assert_array_equal(getattr(ep, k), getattr(clean, k), err_msg=f"{fmt} {k}")
    # without the definition anywhere: quarantined, the type named
    bare = load_profile(arx_profile(tmp_path, "no_msgs", lambda raw: raw.pop("custom_msgs")))
    w = DatasetWriter(str(tmp_path / "ds"), SPEC, load_vae("debug"), load_text_encoder("debug"), robot="arx_lift2",
                      source="real")
    (r,) = convert_bag(str(tmp_path / "empty_db"), bare, w)
    assert r["status"] == "skipped" and "unknown message type arx_lift2_msgs/msg/ArmCommand" in r["reason"], r


# -------------------------------------------------------------------------------------------- 6: salvage
def test_truncated_mcap_is_salvaged_the_same_bare_or_in_a_ros2_folder(tmp_path):
    prof = load_profile("arx_lift2")
    bare = write_sample_bag(str(tmp_path / "cut.mcap"), "mcap", duration_s=2.5, seed=6, faults=["truncate"])
    folder = write_sample_bag(str(tmp_path / "cut"), "ros2-mcap", duration_s=2.5, seed=6, faults=["truncate"])
    eps = {}
    for bag in (bare, folder):
        with BagReader(bag, prof) as r:
            p = plan_bag(r, prof, "x")
            assert r.salvaged and "salvaged" in r.note
            assert 10 < p.aligned.report["steps"] < 36
        eps[bag] = load_episodes(bag, prof, (32, 64))[0]
    for k in ("actions", "state", "head_rgb", "wrist_rgb"):
        np.testing.assert_array_equal(getattr(eps[bare], k), getattr(eps[folder], k), err_msg=k)


# -------------------------------------------------------------------------------- 7: CRCs, masked frames
def test_mcap_chunk_crc_catches_a_jpeg_flip_no_decoder_can(tmp_path):
    bags = {fmt: write_sample_bag(str(tmp_path / f"flip_{fmt.replace('-', '_')}{ext}"), fmt, duration_s=2.5,
                                  seed=3, faults=["silent_jpeg_flip"])
            for fmt, ext in (("ros1", ".bag"), ("mcap", ".mcap"), ("ros2-mcap", ""))}
    res = {r["episode"]: r for r in convert_bags(list(bags.values()), settings(tmp_path / "ds"),
                                                 progress=False)["results"]}
    for ep in ("flip_mcap", "flip_ros2_mcap"):
        assert res[ep]["status"] == "skipped" and "fails its CRC" in res[ep]["reason"], res[ep]
        assert "damaged storage" in res[ep]["reason"]
    # ROS1 stores no checksum: the flipped frame decodes cleanly and is used - the limit docs/bags.md states
    assert res["flip_ros1"]["status"] == "ok"
    m = load_manifest(str(tmp_path / "ds"))
    assert m["episodes"][0]["report"]["integrity"]["payload_checksums"] == "none"
    # bad_data: drop skips the damaged chunk, records it, and the gap rule judges the hole it leaves
    prof = arx_profile(tmp_path, bad_data="drop", gap="mask")
    out = convert_bags([bags["mcap"]], settings(tmp_path / "ds2", profile=prof), progress=False)
    (r,) = out["results"]
    assert r["status"] == "ok", r
    integ = out["manifest"]["episodes"][0]["report"]["integrity"]
    assert integ["payload_checksums"] == "mcap chunk CRC" and integ["chunks_checked"] >= 5
    assert len(integ["damaged"]) == 1 and "fails its CRC" in integ["damaged"][0]["reason"]
    assert out["manifest"]["episodes"][0]["windows_dropped"] >= 1


def test_every_masked_frame_is_in_the_manifest_with_its_reason(tmp_path):
    bag = write_sample_bag(str(tmp_path / "glitch.bag"), "ros1", duration_s=2.5, faults=["corrupt_jpeg"])
    out = convert_bags([bag], settings(tmp_path / "ds", profile=arx_profile(tmp_path, corrupt_frame="mask")),
                       progress=False)
    ep = out["manifest"]["episodes"][0]
    masked = ep["report"]["masked_frames"]
    assert len(masked) >= 1 and ep["windows_dropped"] >= 1
    for m in masked:
        assert "/camera_head/color/image_raw/compressed frame 40" in m["reason"] and "corrupt JPEG" in m["reason"]
        assert 0 <= m["step"] < ep["steps"]


# ---------------------------------------------------------------------------- 8: errors, exit, messages
def test_profile_errors_are_one_line_and_exit_2(tmp_path, capsys):
    bag = write_sample_bag(str(tmp_path / "b.bag"), "ros1", duration_s=1.5)
    bad = arx_profile(tmp_path, "bad", lambda raw: raw["rules"].update(gap="ignore"))
    capsys.readouterr()
    rc = cli_main(["data", "convert-bags", bag, "--robot", bad, "--out", str(tmp_path / "ds"), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1, err
    assert err[0].startswith("error: ") and "bad.yaml.rules.gap: must be one of" in err[0]
    assert cli_main(["data", "convert-bags", str(tmp_path / "nope.bag"), "--robot", "arx_lift2", "--out",
                     str(tmp_path / "ds"), "--quiet"]) == 2
    assert capsys.readouterr().err.strip().startswith("error: ")


def test_nothing_converted_exits_nonzero_and_reasons_are_plain(tmp_path, capsys):
    bags = [write_sample_bag(str(tmp_path / "m.bag"), "ros1", duration_s=1.5, faults=["missing_topic"]),
            write_sample_bag(str(tmp_path / "i.bag"), "ros1", duration_s=1.5)]
    no_topic = arx_profile(tmp_path, "no_instr", lambda raw: raw.pop("instruction_topic"))
    rc = cli_main(["data", "convert-bags", *bags, "--robot", no_topic, "--out", str(tmp_path / "ds"), "--quiet",
                   "--image-hw", "32x64"])
    err = capsys.readouterr().err
    assert rc == 1 and "nothing converted" in err
    assert "no instruction (no instruction_topic in the profile" in err and "None" not in err
    assert "topic /odom (nav_msgs/msg/Odometry) is not in the bag" in err
    # one bag good: exit 0
    assert cli_main(["data", "convert-bags", bags[1], "--robot", "arx_lift2", "--out", str(tmp_path / "ds2"),
                     "--quiet", "--image-hw", "32x64"]) == 0


def test_missing_frames_are_counted_apart_from_bad_data_drops(tmp_path):
    bag = write_sample_bag(str(tmp_path / "d.bag"), "ros1", duration_s=3.0, faults=["drop_frames"])
    cams = plan(bag, load_profile(arx_profile(tmp_path, gap="mask"))).aligned.report["cameras"]
    assert cams["head"]["missing_frames"] == 3 and cams["head"]["bad_data_dropped"] == 0
    assert cams["wrist"]["missing_frames"] == 0 and "dropped" not in cams["head"]


def test_aspect_policy_is_configurable_recorded_and_stretch_is_noted(tmp_path, capsys):
    bag = write_sample_bag(str(tmp_path / "wide.bag"), "ros1", duration_s=2.0, image_hw=(120, 212))
    imgs = {}
    for aspect in ("stretch", "letterbox", "crop"):
        prof = arx_profile(tmp_path, aspect, lambda raw: raw["cameras"]["head"].update(aspect=aspect))
        rc = cli_main(["data", "convert-bags", bag, "--robot", prof, "--out", str(tmp_path / aspect), "--quiet",
                       "--image-hw", "32x64"])
        err = capsys.readouterr().err
        assert rc == 0
        img = load_manifest(str(tmp_path / aspect))["episodes"][0]["report"]["alignment"]["cameras"]["head"]["image"]
        assert img["aspect"] == aspect and img["source_hw"] == [120, 212] and img["slot_hw"] == [32, 32]
        imgs[aspect] = img
        assert ("head images 212x120 are stretched into 32x32" in err) == (aspect == "stretch"), err
    assert imgs["stretch"]["aspect_distortion"] == pytest.approx(212 / 120, abs=1e-3)
    assert imgs["letterbox"]["placed"] == [7, 25, 0, 32] and imgs["crop"]["kept_source"] == [0, 120, 46, 166]
    for aspect in ("letterbox", "crop"):
        assert imgs[aspect]["aspect_distortion"] == pytest.approx(1.0, abs=0.06)
