"""LeRobotDataset in: a fixture laid out as LeRobot v3.0 (and v2.1) writes it reads and converts correctly
(multi-episode video file, off-grid timestamps), the feature mapping is checked, and every bad input is a clear
error or a quarantined episode with nothing partial written."""
import glob
import json
import os
import re
import shutil
import sys

import numpy as np
import pytest
import yaml

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "fixtures"))
from lerobot_layout import CAMS, Ep, frame_code, rows, write_dataset  # noqa: E402
from pipeline.lerobot.convert import (LeRobotSettings, convert_lerobot, episode_frames, open_dataset,
                                      open_videos)
from pipeline.lerobot.format import EpisodeError, LeRobotFolder, LeRobotFormatError
from pipeline.lerobot.profile import MappingError, load_mapping, resolve
from pipeline.manifest import iter_samples, load_manifest, verify

HW = (32, 64)  # composite: two 32x32 halves = the fixture's camera size (no resize)
FPS = 10


def fixture_eps() -> list[Ep]:
    return [Ep(20, "pick up the cube"),
            Ep(14, "pick up the cube", jitter=0.013, gap_before=0.0037),  # same video file; off-grid times
            Ep(16, "open the drawer", data_file=1, video_file=1)]


@pytest.fixture(scope="module")
def v3(tmp_path_factory):
    return write_dataset(str(tmp_path_factory.mktemp("lr") / "v3"), fixture_eps(), fps=FPS)


def settings(out, **kw) -> LeRobotSettings:
    return LeRobotSettings(out_dir=str(out), image_hw=HW, **kw)


def copy(src: str, dst) -> str:
    shutil.copytree(src, str(dst))
    return str(dst)


def test_fixture_metadata_reads_as_written(v3):
    f = LeRobotFolder(v3)
    assert f.version == "v3.0" and f.fps == FPS and f.video_keys == list(CAMS)
    assert f.tasks == {0: "pick up the cube", 1: "open the drawer"}
    assert [e.length for e in f.episodes] == [20, 14, 16]
    e0, e1, e2 = f.episodes
    assert e0.videos[CAMS[0]].path == e1.videos[CAMS[0]].path == f"videos/{CAMS[0]}/chunk-000/file-000.mp4"
    assert e2.videos[CAMS[1]].path == f"videos/{CAMS[1]}/chunk-000/file-001.mp4"
    assert e2.data_path == "data/chunk-000/file-001.parquet" and (e2.from_index, e2.to_index) == (34, 50)
    start = e1.videos[CAMS[0]].from_timestamp
    assert start == pytest.approx(2.0037) and abs(start * FPS - round(start * FPS)) > 1e-3  # off the 1/fps grid


@pytest.mark.parametrize("version", ["v3.0", "v2.1"])
def test_every_row_gets_its_own_frame_and_values(tmp_path, version, v3):
    root = v3 if version == "v3.0" else write_dataset(str(tmp_path / "v21"), fixture_eps(), fps=FPS, version=version)
    folder, res = open_dataset(root)
    assert res.mapping.source == "info.json" and (res.mapping.head, res.mapping.wrist) == CAMS
    for ep in folder.episodes:
        r = folder.read_rows(ep, res.columns)
        state, action = rows(ep.index, ep.length)
        np.testing.assert_array_equal(res.take(r, "state"), state)
        np.testing.assert_array_equal(res.take(r, "action"), action)
        ts = r["timestamp"].astype(float)
        if ep.index == 1:  # odd rows 13 ms off the grid: a reader that rounds to k / fps would pick wrongly
            assert np.abs(ts * FPS - np.round(ts * FPS)).max() > 0.1
        frames = [f for f, _ in episode_frames(open_videos(folder, ep, res, 1e-4), ts, HW, 1e-4)]
        assert len(frames) == ep.length
        for k, img in enumerate(frames):
            assert frame_code(img[:, :32]) == (3 * ep.index, k), (ep.index, k)
            assert frame_code(img[:, 32:]) == (3 * ep.index + 1, k), (ep.index, k)


def test_convert_fixture_to_shards_and_resume(v3, tmp_path):
    out = convert_lerobot(v3, settings(tmp_path / "ds"), progress=False)
    m = out["manifest"]
    assert m["counts"] == {"episodes": 3, "samples": 5 + 4 + 4, "shards": 3, "skipped": 0}
    assert m["robot"] == "aloha" and m["source"] == "real" and m["action_dim"] == 6 and m["state_dim"] == 5
    assert verify(str(tmp_path / "ds"))["ok"]
    texts = json.load(open(tmp_path / "ds" / "instructions.json"))
    assert sorted(v["text"] for v in texts.values()) == ["open the drawer", "pick up the cube"]
    for s in iter_samples(str(tmp_path / "ds")):
        i, t = int(s["meta"]["episode"].split("_")[1]), s["meta"]["step"]
        state, action = rows(i, fixture_eps()[i].length)
        np.testing.assert_array_equal(s["state"], state[t])
        n = int(s["action_mask"].sum())
        np.testing.assert_array_equal(s["actions"][:n], action[t:t + n])
    again = convert_lerobot(v3, settings(tmp_path / "ds"), progress=False)
    assert {r["status"] for r in again["results"]} == {"exists"}


def test_profile_selects_named_dims_in_its_order(v3, tmp_path):
    prof = {"name": "aloha_arm", "cameras": {"head": CAMS[0], "wrist": CAMS[1]},
            "state": [{"key": "observation.state", "names": ["gripper", "waist"]}],
            "action": [{"key": "action", "names": ["base_vx"]}, {"key": "observation.state", "names": ["elbow"]}],
            "state_dim": 2, "action_dim": 2}
    path = tmp_path / "p.yaml"
    path.write_text(yaml.safe_dump(prof))
    folder = LeRobotFolder(v3)
    res = resolve(load_mapping(str(path)), folder)
    r = folder.read_rows(folder.episodes[0], res.columns)
    state, action = rows(0, 20)
    np.testing.assert_array_equal(res.take(r, "state"), state[:, [4, 0]])
    np.testing.assert_array_equal(res.take(r, "action"), np.stack([action[:, 5], state[:, 2]], 1))
    prof["state"][0]["names"] = ["gripper", "wrist_rotate"]
    path.write_text(yaml.safe_dump(prof))
    with pytest.raises(MappingError, match=r"\['wrist_rotate'\] are not among 'observation.state''s names"):
        resolve(load_mapping(str(path)), folder)
    prof["state"][0]["names"], prof["state_dim"] = ["gripper"], 2
    path.write_text(yaml.safe_dump(prof))
    with pytest.raises(MappingError, match="give 1 dims, the profile says state_dim 2"):
        resolve(load_mapping(str(path)), folder)


def test_ambiguous_cameras_need_a_profile(v3):
    from pipeline.lerobot.profile import from_dataset

    folder = LeRobotFolder(v3)
    assert (from_dataset(folder).head, from_dataset(folder).wrist) == CAMS
    folder.features["observation.images.cam_right_wrist"] = dict(folder.features[CAMS[1]])  # two wrist cameras
    with pytest.raises(MappingError, match="are not one head camera and one wrist camera by name.*pass --robot"):
        from_dataset(folder)
    del folder.features["action"]
    with pytest.raises(MappingError, match="no 'action' feature"):
        from_dataset(folder)


# ----------------------------------------------------------------------------------------------- bad input
def _quarantined(out_dir) -> dict:
    m = load_manifest(str(out_dir))
    shards = {os.path.basename(p) for p in glob.glob(str(out_dir / "shards" / "*"))}
    assert not [p for p in glob.glob(str(out_dir / "**" / ".*tmp*"), recursive=True)]  # no temp left behind
    for s in m["skipped"]:
        assert not [n for n in shards if n.startswith(s["episode"] + "-")]  # nothing partial of it
    return {s["episode"]: s["reason"] for s in m["skipped"]}


def test_missing_video_file_quarantines_its_episode(v3, tmp_path):
    root = copy(v3, tmp_path / "lr")
    os.remove(os.path.join(root, f"videos/{CAMS[1]}/chunk-000/file-001.mp4"))
    out = convert_lerobot(root, settings(tmp_path / "ds"), progress=False)
    assert out["manifest"]["counts"]["episodes"] == 2
    reason = _quarantined(tmp_path / "ds")["episode_000002"]
    assert "file-001.mp4: video file missing" in reason
    shutil.copy(os.path.join(v3, f"videos/{CAMS[1]}/chunk-000/file-001.mp4"),
                os.path.join(root, f"videos/{CAMS[1]}/chunk-000/file-001.mp4"))  # the user restores the file
    again = convert_lerobot(root, settings(tmp_path / "ds"), progress=False)  # a re-run retries the quarantined one
    assert again["manifest"]["counts"]["episodes"] == 3 and again["manifest"]["skipped"] == []


def test_truncated_parquet_quarantines_its_episodes(v3, tmp_path):
    root = copy(v3, tmp_path / "lr")
    path = os.path.join(root, "data/chunk-000/file-001.parquet")
    data = open(path, "rb").read()
    open(path, "wb").write(data[: len(data) // 2])
    out = convert_lerobot(root, settings(tmp_path / "ds"), progress=False)
    assert out["manifest"]["counts"]["episodes"] == 2
    assert "file-001.parquet: unreadable parquet" in _quarantined(tmp_path / "ds")["episode_000002"]


def test_truncated_episode_table_is_one_clear_error_before_writing(v3, tmp_path):
    root = copy(v3, tmp_path / "lr")
    path = os.path.join(root, "meta/episodes/chunk-000/file-000.parquet")
    open(path, "wb").write(open(path, "rb").read()[:100])
    with pytest.raises(LeRobotFormatError, match="file-000.parquet: unreadable parquet"):
        convert_lerobot(root, settings(tmp_path / "ds"), progress=False)
    assert not (tmp_path / "ds").exists()


def test_feature_in_info_json_but_absent_from_the_data(v3, tmp_path):
    import pyarrow.parquet as pq

    root = copy(v3, tmp_path / "lr")
    for path in glob.glob(os.path.join(root, "data/*/*.parquet")):
        t = pq.read_table(path)
        pq.write_table(t.drop(["observation.state"]), path)
    out = convert_lerobot(root, settings(tmp_path / "ds"), progress=False)
    reasons = _quarantined(tmp_path / "ds")
    assert out["manifest"]["counts"]["episodes"] == 0 and len(reasons) == 3
    assert all("feature 'observation.state' is in info.json but not in the data file" in r for r in reasons.values())
    from jobs.convert_lerobot import cmd_convert, register  # nothing converted -> non-zero exit
    import argparse

    p = argparse.ArgumentParser()
    register(p.add_subparsers())
    args = p.parse_args(["convert-lerobot", root, "--out", str(tmp_path / "ds2"), "--image-hw", "32x64", "--quiet"])
    assert cmd_convert(args) == 1


def test_fps_mismatch_between_info_json_and_video(v3, tmp_path):
    root = copy(v3, tmp_path / "lr")
    info = json.load(open(os.path.join(root, "meta/info.json")))
    info["fps"] = 15
    json.dump(info, open(os.path.join(root, "meta/info.json"), "w"))
    out = convert_lerobot(root, settings(tmp_path / "ds"), progress=False)
    reasons = _quarantined(tmp_path / "ds")
    assert out["manifest"]["counts"]["episodes"] == 0
    assert len(reasons) == 3 and all(re.search(r"file-00\d.mp4: video runs at (9.989|10.000) fps, info.json says 15", r)
                                     for r in reasons.values()), reasons


def test_episode_shorter_than_one_window_is_quarantined(tmp_path):
    root = write_dataset(str(tmp_path / "lr"), [Ep(20), Ep(5)], fps=FPS)
    out = convert_lerobot(root, settings(tmp_path / "ds"), progress=False)
    assert out["manifest"]["counts"]["episodes"] == 1
    reason = _quarantined(tmp_path / "ds")["episode_000001"]
    assert "5 frames, shorter than one training window (13 steps" in reason


def test_rows_and_video_that_disagree_in_time(v3, tmp_path):
    """Timestamps the video does not have (beyond tolerance) are caught, not silently rounded."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    root = copy(v3, tmp_path / "lr")
    path = os.path.join(root, "data/chunk-000/file-001.parquet")
    t = pq.read_table(path)
    ts = t.column("timestamp").to_numpy().copy()
    ts[3:] += 0.02  # frames 3.. shifted 20 ms: still a plausible step, but no frame there
    pq.write_table(t.set_column(t.schema.get_field_index("timestamp"), "timestamp", pa.array(ts)), path)
    convert_lerobot(root, settings(tmp_path / "ds"), progress=False)
    assert "no frame within 0.0001 s of t=" in _quarantined(tmp_path / "ds")["episode_000002"]
    folder, res = open_dataset(root)
    with pytest.raises(EpisodeError, match="16 rows, the episode metadata says length 15"):
        ep = folder.episodes[2]
        ep.length = 15
        folder.read_rows(ep, res.columns)


def test_a_dropped_frame_in_the_rows_is_a_gap(v3, tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    root = copy(v3, tmp_path / "lr")
    path = os.path.join(root, "data/chunk-000/file-001.parquet")
    t = pq.read_table(path)
    ts = t.column("timestamp").to_numpy().copy()
    ts[5:] += 0.1  # row 5 comes two periods after row 4
    pq.write_table(t.set_column(t.schema.get_field_index("timestamp"), "timestamp", pa.array(ts)), path)
    convert_lerobot(root, settings(tmp_path / "ds"), progress=False)
    reason = _quarantined(tmp_path / "ds")["episode_000002"]
    assert "row timestamps jump by 0.2000 s at frame 5 (fps 10): a gap" in reason


# ------------------------------------------------------------------ layouts and mistakes of other labs' datasets
def _edit_info(root: str, edit) -> None:
    path = os.path.join(root, "meta/info.json")
    info = json.load(open(path))
    edit(info)
    json.dump(info, open(path, "w"))


def test_channel_first_video_shapes_and_nested_names_are_read(v3, tmp_path):
    """LeRobot also writes video features as [3, H, W] with names [channels, height, width], and some
    conversion scripts nest a feature's names as [[...]]: both are the same dataset."""
    root = copy(v3, tmp_path / "lr")

    def edit(info):
        for k in CAMS:
            info["features"][k].update(shape=[3, 32, 32], names=["channels", "height", "width"])
        st = info["features"]["observation.state"]
        st["names"] = [st["names"]]
    _edit_info(root, edit)
    prof = {"name": "arm", "cameras": {"head": CAMS[0], "wrist": CAMS[1]},
            "state": [{"key": "observation.state", "names": ["gripper", "waist"]}], "action": ["action"],
            "state_dim": 2, "action_dim": 6}
    (tmp_path / "p.yaml").write_text(yaml.safe_dump(prof))
    out = convert_lerobot(root, settings(tmp_path / "ds", robot=str(tmp_path / "p.yaml")), progress=False)
    assert out["manifest"]["counts"]["episodes"] == 3, [r.get("reason") for r in out["results"]]
    s = next(iter_samples(str(tmp_path / "ds")))
    state, _ = rows(int(s["meta"]["episode"].split("_")[1]), 20)
    np.testing.assert_array_equal(s["state"], state[s["meta"]["step"], [4, 0]])


def test_another_source_into_the_same_out_is_refused_and_a_changed_episode_too(v3, tmp_path, capsys):
    from jobs.cli import main as cli

    convert_lerobot(v3, settings(tmp_path / "ds"), progress=False)
    other = copy(v3, tmp_path / "other")  # same features, same episode names: would silently "exist"
    rc = cli(["data", "convert-lerobot", other, "--out", str(tmp_path / "ds"), "--image-hw", "32x64", "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and err[-1].endswith("would mix their episodes (named alike); use another --out or --overwrite")
    assert f"holds a conversion of {os.path.realpath(v3)}" in err[-1]
    rerec = tmp_path / "rerec"  # re-recorded at one path: episode 0 now 18 rows
    write_dataset(str(rerec), fixture_eps(), fps=FPS)
    convert_lerobot(str(rerec), settings(tmp_path / "ds2"), progress=False)
    shutil.rmtree(rerec)
    write_dataset(str(rerec), [Ep(18, "pick up the cube")] + fixture_eps()[1:], fps=FPS)
    with pytest.raises(ValueError, match="episode 0 changed since .* converted it as episode_000000 .*length 20 -> "
                                         "18.*re-convert with --overwrite"):
        convert_lerobot(str(rerec), settings(tmp_path / "ds2"), progress=False)


def test_bad_settings_ambiguous_names_and_unconvertible_cameras_are_one_line_errors(v3, tmp_path, capsys):
    from jobs.cli import main as cli

    for flag, val, msg in (("--tolerance-s", "2", "tolerance_s (--tolerance-s) must be in (0, 1) s, got 2.0"),
                           ("--tolerance-s", "0", "got 0.0"), ("--min-steps", "-3", "min_steps (--min-steps)")):
        rc = cli(["data", "convert-lerobot", v3, "--out", str(tmp_path / "ds"), flag, val, "--quiet"])
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2 and len(err) == 1 and msg in err[0], err
    assert not (tmp_path / "ds").exists()
    root = copy(v3, tmp_path / "dup")
    _edit_info(root, lambda info: info["features"]["action"].update(names=["a", "a", "b", "c", "d", "e"]))
    prof = {"name": "x", "cameras": {"head": CAMS[0], "wrist": CAMS[1]}, "state": ["observation.state"],
            "action": [{"key": "action", "names": ["a"]}], "state_dim": 5, "action_dim": 1}
    (tmp_path / "p.yaml").write_text(yaml.safe_dump(prof))
    with pytest.raises(MappingError, match=r"dimension name\(s\) \['a'\] appear more than once"):
        resolve(load_mapping(str(tmp_path / "p.yaml")), LeRobotFolder(root))
    for name, edit, msg in (
            ("images", lambda i: [i["features"][k].update(dtype="image") for k in CAMS],
             r"no video feature and image features \[.*\] \(frames stored as images, not videos\); conversion needs "
             r"two cameras stored as videos"),
            ("one", lambda i: i["features"][CAMS[1]].update(dtype="image"),
             r"video features \['observation.images.cam_high'\] and image features")):
        root = copy(v3, tmp_path / name)
        _edit_info(root, edit)
        with pytest.raises(MappingError, match=msg):
            open_dataset(root)


def test_non_finite_rows_are_quarantined_naming_file_row_and_dimension(tmp_path):
    import pyarrow.parquet as pq

    root = write_dataset(str(tmp_path / "lr"), fixture_eps(), fps=FPS)
    path = os.path.join(root, "data/chunk-000/file-000.parquet")
    t = pq.read_table(path).to_pandas()
    t.at[t.index[(t["episode_index"] == 1).to_numpy()][3], "observation.state"][2] = np.nan
    pq.write_table(__import__("pyarrow").Table.from_pandas(t, preserve_index=False), path)
    convert_lerobot(root, settings(tmp_path / "ds"), progress=False)
    reason = _quarantined(tmp_path / "ds")["episode_000001"]
    assert f"{path}: episode 1 row 3: state dimension 'elbow' is nan" in reason, reason


def test_export_of_a_lerobot_conversion_says_where_its_frames_are(v3, tmp_path):
    from pipeline.lerobot.export import ExportError, export_lerobot

    convert_lerobot(v3, settings(tmp_path / "ds"), progress=False)
    with pytest.raises(ExportError, match=r"converted from a LeRobotDataset \(.*v3\b.*, v3.0\): that dataset is "
                                          r"already the LeRobot form"):
        export_lerobot(str(tmp_path / "ds"), str(tmp_path / "out"), progress=False)
