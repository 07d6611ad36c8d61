"""Bags -> episodes -> shards: format identity (must hold 1), alignment error vs ground truth (2), and every
bad input quarantined with a clear reason, never a partial shard (3)."""
import os
import shutil

import numpy as np
import pytest
import yaml

from mobilewam.text import load_text_encoder
from mobilewam.vae import load_vae
from pipeline.bags.align import Stream, _hold, _interp, align
from pipeline.bags.convert import convert_bag, load_episodes
from pipeline.bags.parallel import ConvertSettings, convert_bags
from pipeline.bags.profiles import PROFILE_DIR, load_profile
from pipeline.bags.reader import BagError, BagReader
from pipeline.bags.sample import load_truth, write_sample_bag
from pipeline.manifest import iter_samples, load_manifest, verify
from pipeline.shards import DatasetWriter, WindowSpec

EXT = {"ros1": ".bag", "ros2-sqlite3": "", "mcap": ".mcap"}
SPEC = WindowSpec(n_future=1, action_chunks=1, horizon=4, image_hw=(32, 64))


@pytest.fixture(scope="module")
def clean_bags(tmp_path_factory):
    root = tmp_path_factory.mktemp("clean")
    return {fmt: write_sample_bag(str(root / fmt / f"run{EXT[fmt]}"), fmt, duration_s=2.5, seed=3)
            for fmt in EXT}


@pytest.fixture(scope="module")
def models():
    return load_vae("debug"), load_text_encoder("debug")


def settings(out, **kw):
    return ConvertSettings(out_dir=str(out), image_hw=(32, 64), **kw)


def test_same_recording_in_three_formats_gives_identical_arrays(clean_bags, tmp_path):
    eps = {fmt: load_episodes(path, "arx_lift2", (32, 64)) for fmt, path in clean_bags.items()}
    ref = eps["ros1"][0]
    T = ref.length
    assert 34 <= T <= 38 and ref.frame_valid.all()  # ~2.5 s at 15 Hz, minus the streams' start offsets
    assert ref.actions.shape == (T, 10) and ref.state.shape == (T, 10) and ref.head_rgb.shape == (T, 32, 32, 3)
    for fmt in ("ros2-sqlite3", "mcap"):
        (ep,) = eps[fmt]
        for name in ("actions", "state", "head_rgb", "wrist_rgb", "frame_valid"):
            np.testing.assert_array_equal(getattr(ep, name), getattr(ref, name), err_msg=f"{fmt} {name}")
        np.testing.assert_array_equal(ep.meta["step_ns"], ref.meta["step_ns"])
    # the images follow the motion: consecutive head frames differ
    assert np.abs(np.diff(ref.head_rgb.astype(int), axis=0)).mean() > 1
    # and the shards they give are byte-identical
    shards = {}
    for fmt, path in clean_bags.items():
        out = convert_bags([path], settings(tmp_path / fmt), progress=False)
        (sh,) = out["manifest"]["shards"]
        shards[fmt] = (tmp_path / fmt / "shards" / sh["name"]).read_bytes()
    assert shards["ros1"] == shards["ros2-sqlite3"] == shards["mcap"]


def test_alignment_error_against_ground_truth_is_bounded(clean_bags, tmp_path):
    out = convert_bags([clean_bags["mcap"]], settings(tmp_path), progress=False)
    err = out["manifest"]["episodes"][0]["report"]["alignment_error"]
    assert err["joints"]["max"] < 1e-3 and err["joint_targets"]["max"] < 1e-3  # rad, 50 Hz interpolation
    assert err["base"]["max"] < 0.02  # m/s or rad/s, 30 Hz odometry held
    assert err["base_command"]["max"] < 0.05  # headerless Twist held by receive time
    # by receive time instead of header stamps the joints would be >10x worse (latency 3-20 ms)
    prof = load_profile("arx_lift2")
    (ep,) = load_episodes(clean_bags["mcap"], prof, (32, 64))
    truth = load_truth(clean_bags["mcap"])
    with BagReader(clean_bags["mcap"], prof) as r:
        recv, pos = [], []
        for topic, ns, raw in r.messages(["/joint_states"]):
            recv.append(ns)
            pos.append(r.deserialize(raw, topic).position[0])
    tau = (ep.meta["step_ns"] - truth["t0_ns"]) / 1e9
    naive = np.interp(ep.meta["step_ns"], np.array(recv), np.array(pos))
    naive_err = np.abs(naive - truth["motion"].joints(tau)[:, 0]).max()
    assert naive_err > 10 * err["joints"]["max"]


def test_hold_and_interp_edge_cases():
    s = Stream("/x", np.array([100, 200, 600], np.int64), np.array([[1.0], [2.0], [6.0]]), np.zeros(3))
    t = np.array([50, 100, 150, 300, 650], np.int64)
    vals, ok = _hold(s, t, max_age_ns=150)
    assert ok.tolist() == [False, True, True, True, True] and vals[:, 0].tolist() == [1, 1, 1, 2, 6]
    assert not _hold(s, np.array([590]), 150)[1][0]  # 390 ns old: stale
    vals, ok = _interp(s, np.array([100, 150, 400, 600, 700], np.int64), max_gap_ns=150)
    assert ok.tolist() == [True, True, False, True, False]  # 200..600 is a 400 ns hole; 700 is past the end
    np.testing.assert_allclose(vals[:2, 0], [1.0, 1.5])


FAULT_EXPECT = {
    "missing_topic": "topic /odom (nav_msgs/msg/Odometry) is not in the bag",
    "corrupt_jpeg": "corrupt JPEG: not a JPEG",
    "bitflip_jpeg": "corrupt JPEG",
    "zero_stamp": "zero header stamps on /joint_states",
    "swapped_stamps": "header stamps going backwards",
    "gap": "gap(s) beyond the limits",
    "unknown_type": "carries message type arx_lift2_msgs/msg/ArmCommandV2",
    "nan_joint": "NaN/inf values on /joint_states",
    "shape_mismatch": "joints ['joint6'] of group 'arm' not in",
}


@pytest.fixture(scope="module")
def fault_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("faults")
    bags = [write_sample_bag(str(root / f"{f}.bag"), "ros1", duration_s=2.5, faults=[f]) for f in FAULT_EXPECT]
    bags += [write_sample_bag(str(root / f"trunc_{fmt.replace('-', '_')}{EXT[fmt]}"), fmt, duration_s=2.5,
                              faults=["truncate"]) for fmt in EXT]
    bags.append(write_sample_bag(str(root / "good.bag"), "ros1", duration_s=2.5, seed=5))
    out = root / "ds"
    res = convert_bags(bags, settings(out), progress=False)
    return out, res


def test_every_fault_is_quarantined_with_a_clear_reason(fault_run):
    out, res = fault_run
    by = {r["episode"]: r for r in res["results"]}
    for fault, text in FAULT_EXPECT.items():
        r = by[fault]
        assert r["status"] == "skipped", (fault, r)
        assert text in r["reason"] and f"{fault}.bag" in r["reason"], (fault, r["reason"])
    assert "database disk image is malformed" in by["trunc_ros2_sqlite3"]["reason"]
    skipped = {s["episode"]: s["reason"] for s in load_manifest(str(out))["skipped"]}
    assert set(skipped) == set(FAULT_EXPECT) | {"trunc_ros2_sqlite3"}


def test_truncated_ros1_and_mcap_are_salvaged_and_flagged(fault_run):
    out, res = fault_run
    m = load_manifest(str(out))
    eps = {e["episode"]: e for e in m["episodes"]}
    assert set(eps) == {"good", "trunc_ros1", "trunc_mcap"}
    for name in ("trunc_ros1", "trunc_mcap"):
        rep = eps[name]["report"]
        assert rep["salvaged"] and "salvaged" in rep["salvage_note"]
        assert 0 < eps[name]["steps"] < eps["good"]["steps"]


def test_no_partial_shard_and_dataset_verifies(fault_run):
    out, _ = fault_run
    m = load_manifest(str(out))
    assert sorted(os.listdir(out / "shards")) == sorted(s["name"] for s in m["shards"])  # no temp leftovers
    assert {s["episode"] for s in m["shards"]} == {"good", "trunc_ros1", "trunc_mcap"}
    rep = verify(str(out))
    assert rep["ok"], rep["errors"]
    assert rep["samples"] == m["counts"]["samples"] == sum(1 for _ in iter_samples(str(out)))


def test_salvage_disabled_quarantines_truncated_bags(tmp_path):
    bag = write_sample_bag(str(tmp_path / "cut.bag"), "ros1", duration_s=2.0, faults=["truncate"])
    with pytest.raises(BagError, match="cut.bag: cannot open ros1 bag .*salvage disabled"):
        BagReader(bag, salvage=False).open()
    res = convert_bags([bag], settings(tmp_path / "ds", salvage=False), progress=False)
    assert res["results"][0]["status"] == "skipped" and "salvage disabled" in res["results"][0]["reason"]


def profile_with(tmp_path, **rules) -> str:
    with open(f"{PROFILE_DIR}/arx_lift2.yaml") as f:
        raw = yaml.safe_load(f)
    raw["rules"].update(rules)
    shutil.copytree(f"{PROFILE_DIR}/msg", tmp_path / "msg", dirs_exist_ok=True)
    path = tmp_path / "arx_custom.yaml"
    path.write_text(yaml.safe_dump(raw))
    return str(path)


def test_gap_rules_split_and_mask(tmp_path, models):
    bag = write_sample_bag(str(tmp_path / "gappy.bag"), "ros1", duration_s=4.0, faults=["gap"])
    split = load_profile(profile_with(tmp_path, gap="split", min_segment_s=0.5))
    w = DatasetWriter(str(tmp_path / "split"), SPEC, *models, robot="arx_lift2", source="real")
    res = convert_bag(bag, split, w)
    assert [r["episode"] for r in res if "status" in r] == ["gappy_s0", "gappy_s1"]
    assert all(r["status"] == "ok" for r in res if "status" in r)
    mask = load_profile(profile_with(tmp_path, gap="mask"))
    w = DatasetWriter(str(tmp_path / "mask"), SPEC, *models, robot="arx_lift2", source="real")
    (r,) = convert_bag(bag, mask, w)
    assert r["status"] == "ok" and w.record("gappy")["windows_dropped"] >= 2


def test_corrupt_frame_mask_rule_drops_only_touching_windows(tmp_path, models):
    bag = write_sample_bag(str(tmp_path / "glitch.bag"), "ros1", duration_s=2.5, faults=["corrupt_jpeg"])
    prof = load_profile(profile_with(tmp_path, corrupt_frame="mask"))
    w = DatasetWriter(str(tmp_path / "ds"), SPEC, *models, robot="arx_lift2", source="real")
    (r,) = convert_bag(bag, prof, w)
    rec = w.record("glitch")
    assert r["status"] == "ok" and 1 <= rec["windows_dropped"] <= 2 and rec["samples"] >= 7


def test_compressed_images_read_from_raw_bytes_equal_the_deserialiser(clean_bags):
    from pipeline.bags.stream import compressed_fields

    for fmt, path in clean_bags.items():
        with BagReader(path) as r:
            topics = [t for t, ty in r.topics().items() if ty.endswith("CompressedImage")]
            n = 0
            for topic, _, raw in r.messages(topics):
                msg = r.deserialize(raw, topic)
                assert compressed_fields(bytes(raw), r._ros1) == (msg.data.tobytes(), msg.format), fmt
                n += 1
            assert n == 150, fmt
            assert compressed_fields(bytes(raw)[:40], r._ros1) is None  # a cut message: the deserialiser decides
