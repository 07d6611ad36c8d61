"""convert-lerobot over a Ray actor pool (two actors on a local single-node cluster) gives the same shards as
the in-process conversion; the ``jobs.convert_lerobot`` entry point runs on the same session."""
import glob
import json
import os
import sys

import pytest

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "fixtures"))
from lerobot_layout import Ep, write_dataset  # noqa: E402
from pipeline.lerobot.convert import LeRobotSettings, convert_lerobot  # noqa: E402
from pipeline.manifest import load_manifest, verify  # noqa: E402

import ray  # noqa: E402


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    eps = [Ep(20), Ep(16, "open the drawer"), Ep(18, video_file=1), Ep(4), Ep(14, data_file=1, video_file=1)]
    return write_dataset(str(tmp_path_factory.mktemp("lr") / "ds"), eps)


def shard_bytes(out) -> dict:
    return {os.path.basename(p): open(p, "rb").read() for p in sorted(glob.glob(f"{out}/shards/*.tar"))}


@pytest.mark.slow
def test_ray_actor_pool_converts_episodes_in_parallel(ray_session, dataset, tmp_path):
    s = dict(image_hw=(32, 64))
    res = convert_lerobot(dataset, LeRobotSettings(out_dir=str(tmp_path / "ray"), **s), workers=2, progress=False)
    pids = {r["worker_pid"] for r in res["results"]}
    assert len(pids) == 2 and os.getpid() not in pids  # two actor processes did the work
    assert [r["status"] for r in res["results"]] == ["ok", "ok", "ok", "skipped", "ok"]  # ep 3: 4 frames
    local = convert_lerobot(dataset, LeRobotSettings(out_dir=str(tmp_path / "local"), **s), progress=False)
    assert shard_bytes(tmp_path / "ray") == shard_bytes(tmp_path / "local")
    assert res["manifest"] == local["manifest"]
    assert verify(str(tmp_path / "ray"))["ok"]


@pytest.mark.slow
def test_job_entry_point_on_the_session(ray_session, dataset, tmp_path, capsys):
    from jobs.convert_lerobot import main

    out = tmp_path / "job"
    report = tmp_path / "outputs.json"
    assert main([dataset, "--out", str(out), "--image-hw", "32x64", "--workers", "2", "--quiet",
                 "--report", str(report)]) == 0
    assert str(out) in capsys.readouterr().out
    assert json.load(open(report)) == {"shards": str(out), "manifest": str(out / "manifest.json")}
    m = load_manifest(str(out))
    assert m["counts"]["episodes"] == 4 and m["skipped"][0]["episode"] == "episode_000003"
    assert ray.is_initialized()  # the job left the caller's session running
    assert main([str(tmp_path / "nowhere"), "--out", str(tmp_path / "x"), "--quiet"]) == 2
    assert not (tmp_path / "x").exists()
