"""Must hold 5: a Ray job on a local single-node cluster converts several bags in parallel (two actors),
giving the same shards as the in-process conversion; the jobs/ entry point runs on the same session."""
import glob
import os

import pytest

from pipeline.bags.parallel import ConvertSettings, convert_bags
from pipeline.bags.sample import write_sample_bag
from pipeline.manifest import load_manifest, verify

import ray  # noqa: E402


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    root = tmp_path_factory.mktemp("raybags")
    fmts = [("ros1", ".bag"), ("mcap", ".mcap"), ("ros2-sqlite3", ""), ("ros1", ".bag")]
    out = [write_sample_bag(str(root / f"rb{i}{ext}"), fmt, duration_s=2.0, seed=10 + i)
           for i, (fmt, ext) in enumerate(fmts)]
    out.append(write_sample_bag(str(root / "rbbad.bag"), "ros1", duration_s=2.0, faults=["nan_joint"]))
    return out


def shard_bytes(out) -> dict:
    return {os.path.basename(p): open(p, "rb").read() for p in sorted(glob.glob(f"{out}/shards/*.tar"))}


@pytest.mark.slow
def test_ray_actor_pool_converts_bags_in_parallel(ray_session, bags, tmp_path):
    s = dict(image_hw=(32, 64))
    res = convert_bags(bags, ConvertSettings(out_dir=str(tmp_path / "ray"), **s), workers=2, progress=False)
    pids = {r["worker_pid"] for r in res["results"]}
    assert len(pids) == 2 and os.getpid() not in pids  # two actor processes did the work
    status = {r["episode"]: r["status"] for r in res["results"]}
    assert status == {"rb0": "ok", "rb1": "ok", "rb2": "ok", "rb3": "ok", "rbbad": "skipped"}
    local = convert_bags(bags, ConvertSettings(out_dir=str(tmp_path / "local"), **s), progress=False)
    assert shard_bytes(tmp_path / "ray") == shard_bytes(tmp_path / "local")
    assert res["manifest"] == local["manifest"]
    assert verify(str(tmp_path / "ray"))["ok"]


@pytest.mark.slow
def test_job_entry_point_on_the_session(ray_session, bags, tmp_path, capsys):
    from jobs.convert_bags import main

    out = tmp_path / "job"
    assert main([*bags[:2], "--robot", "arx_lift2", "--out", str(out), "--image-hw", "32x64", "--workers", "1",
                 "--quiet"]) == 0
    assert str(out) in capsys.readouterr().out
    assert load_manifest(str(out))["counts"]["episodes"] == 2
    assert ray.is_initialized()  # the job left the caller's session running
