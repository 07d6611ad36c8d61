"""Round trips: our demonstrations -> export-lerobot -> convert-lerobot give the same samples as converting the
demonstrations directly: actions, state, keys and meta exactly, frames within the H.264 loss (bound below).

Bound (measured on these 32x32 sim frames, libx264 CRF 18, yuv420p, the export's defaults): PSNR 32.2 dB, mean
absolute error 3.4 / 255 per channel; asserted: PSNR >= 30 dB and mean abs <= 5. Bag frames (the composited
32x32 halves of the sample bags' JPEGs, which carry a fine sensor-noise grain, the hardest content for a video
codec): 27.3 dB, 5.4 / 255; asserted: >= 25 dB, <= 7."""
import json
import os

import numpy as np
import pytest

from mobilewam.frames import composite
from pipeline.lerobot.convert import LeRobotSettings, convert_lerobot, open_dataset, open_videos, episode_frames
from pipeline.lerobot.export import BagFrames, ExportError, SimFrames, export_lerobot
from pipeline.lerobot.format import LeRobotFolder
from pipeline.manifest import iter_samples, load_manifest, verify

HW = (32, 64)
MIN_PSNR, MAX_MEAN_ABS = 30.0, 5.0
BAG_MIN_PSNR, BAG_MAX_MEAN_ABS = 25.0, 7.0


def _samples(d: str) -> dict:
    return {s["key"]: s for s in iter_samples(d)}


def _same_samples(direct: str, round_trip: str) -> None:
    a, b = _samples(direct), _samples(round_trip)
    assert a and sorted(a) == sorted(b)
    for k in a:
        np.testing.assert_array_equal(a[k]["actions"], b[k]["actions"], err_msg=k)
        np.testing.assert_array_equal(a[k]["state"], b[k]["state"], err_msg=k)
        np.testing.assert_array_equal(a[k]["action_mask"], b[k]["action_mask"], err_msg=k)
        assert a[k]["meta"] == b[k]["meta"]
    ma, mb = load_manifest(direct), load_manifest(round_trip)
    for key in ("robot", "source", "action_dim", "state_dim", "stats"):
        assert ma[key] == mb[key], key


def _frame_error(got: list[np.ndarray], ref: list[np.ndarray]) -> tuple[float, float]:
    assert len(got) == len(ref)
    err = np.stack(got).astype(np.float64) - np.stack(ref).astype(np.float64)
    return 10 * np.log10(255**2 / (err**2).mean()), np.abs(err).mean()


def _exported_frames(lr: str) -> dict[str, list[np.ndarray]]:
    folder, res = open_dataset(lr)
    ids = json.load(open(os.path.join(lr, "meta/mobilewam.json")))["episode_ids"]
    out = {}
    for ep in folder.episodes:
        ts = folder.read_rows(ep, res.columns)["timestamp"].astype(float)
        out[ids[str(ep.index)]] = [f for f, _ in episode_frames(open_videos(folder, ep, res, 1e-4), ts, HW, 1e-4)]
    return out


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    from pipeline.sim.generate import GenSettings, generate

    root = tmp_path_factory.mktemp("sim")
    s = GenSettings(out_dir=str(root / "demos"), subtasks=["pick_bowl"], episodes=2, seed=5, obs_hw=(32, 32),
                    image_hw=HW)
    rep = generate(s, progress=False)
    assert rep["dataset"]["episodes"] == 2 and not rep["errors"]
    export_lerobot(str(root / "demos"), str(root / "lr"), progress=False)
    return root


@pytest.mark.slow
def test_sim_round_trip_equals_direct_conversion(sim, tmp_path):
    info = LeRobotFolder(str(sim / "lr"))
    assert info.version == "v3.0" and info.fps == 20 and info.robot_type == "fetch"
    assert info.features["action"]["names"][-2:] == ["base_vx", "base_wz"]
    out = convert_lerobot(str(sim / "lr"), LeRobotSettings(out_dir=str(tmp_path / "rt"), image_hw=HW), progress=False)
    assert out["mapping"].mapping.source == "sidecar" and verify(str(tmp_path / "rt"))["ok"]
    _same_samples(str(sim / "demos"), str(tmp_path / "rt"))
    src = SimFrames(str(sim / "demos"))
    for eid, got in _exported_frames(str(sim / "lr")).items():
        ref = [composite(h, w, HW) for h, w in src.frames(eid, len(got))]
        psnr, mae = _frame_error(got, ref)
        assert psnr >= MIN_PSNR and mae <= MAX_MEAN_ABS, (eid, psnr, mae)
        assert _frame_error(got[1:], ref[:-1])[0] < psnr - 3  # and they are the right frames, not neighbours


@pytest.mark.slow
def test_export_is_atomic_and_refuses_to_overwrite(sim, tmp_path):
    with pytest.raises(ExportError, match="exists; pass --overwrite"):
        export_lerobot(str(sim / "demos"), str(sim / "lr"), progress=False)
    with pytest.raises(ValueError):  # the codec does not exist: nothing left behind
        export_lerobot(str(sim / "demos"), str(tmp_path / "bad"), codec="no-such-codec", progress=False)
    assert not os.listdir(tmp_path)


@pytest.mark.slow
def test_bag_round_trip_needs_the_bags(tmp_path):
    from pipeline.bags.parallel import ConvertSettings, convert_bags
    from pipeline.bags.sample import write_sample_bag

    bag = write_sample_bag(str(tmp_path / "bags" / "run.bag"), "ros1", duration_s=2.5, seed=3)
    convert_bags([bag], ConvertSettings(out_dir=str(tmp_path / "direct"), image_hw=HW), progress=False)
    with pytest.raises(ExportError, match="keeps no camera frames.*--bags"):
        export_lerobot(str(tmp_path / "direct"), str(tmp_path / "lr"), progress=False)
    export_lerobot(str(tmp_path / "direct"), str(tmp_path / "lr"), bags=str(tmp_path / "bags"), progress=False)
    lr = LeRobotFolder(str(tmp_path / "lr"))
    assert lr.fps == 15 and lr.features["observation.state"]["names"][:2] == ["joint1", "joint2"]
    out = convert_lerobot(str(tmp_path / "lr"), LeRobotSettings(out_dir=str(tmp_path / "rt"), image_hw=HW),
                          progress=False)
    assert out["mapping"].mapping.name == "arx_lift2"
    _same_samples(str(tmp_path / "direct"), str(tmp_path / "rt"))
    src = BagFrames(str(tmp_path / "bags"), load_manifest(str(tmp_path / "direct")))
    report = load_manifest(str(tmp_path / "direct"))["episodes"][0]["report"]
    for eid, got in _exported_frames(str(tmp_path / "lr")).items():
        ref = [np.concatenate(pair, axis=1) for pair in src.frames(eid, len(got), report)]
        psnr, mae = _frame_error(got, ref)
        assert psnr >= BAG_MIN_PSNR and mae <= BAG_MAX_MEAN_ABS, (eid, psnr, mae)
        assert _frame_error(got[1:], ref[:-1])[0] < psnr - 1.5  # slow motion at 15 Hz: neighbours are close
    # the shipped arx_lift2 LeRobot profile selects the same dimensions by name
    out2 = convert_lerobot(str(tmp_path / "lr"), LeRobotSettings(out_dir=str(tmp_path / "rt2"), image_hw=HW,
                                                                 robot="arx_lift2"), progress=False)
    assert out2["mapping"].mapping.source == "profile"
    _same_samples(str(tmp_path / "direct"), str(tmp_path / "rt2"))
