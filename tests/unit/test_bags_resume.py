"""Must hold 4: killing the conversion mid-way and re-running gives the shards of one clean run, nothing lost
or duplicated; ``mobilewam data verify`` catches a tampered shard."""
import glob
import os
import signal
import subprocess
import sys
import time

import pytest

from jobs.cli import main as cli_main
from pipeline.bags.parallel import ConvertSettings, convert_bags
from pipeline.bags.sample import write_sample_bag
from pipeline.manifest import iter_samples, load_manifest

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    root = tmp_path_factory.mktemp("bags")
    return [write_sample_bag(str(root / f"demo{i}.bag"), "ros1", duration_s=2.0, seed=i) for i in range(4)]


def shard_bytes(out) -> dict:
    return {os.path.basename(p): open(p, "rb").read() for p in sorted(glob.glob(f"{out}/shards/*.tar"))}


@pytest.mark.slow
def test_kill_and_resume_equals_clean_run(bags, tmp_path):
    clean = tmp_path / "clean"
    s = dict(image_hw=(32, 64), maxcount=3)
    convert_bags(bags, ConvertSettings(out_dir=str(clean), **s), progress=False)

    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "jobs.cli", "data", "convert-bags", *bags, "--robot", "arx_lift2", "--out",
           str(out), "--image-hw", "32x64", "--maxcount", "3", "--quiet"]
    env = dict(os.environ, PYTHONPATH=ROOT)
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None:
        if glob.glob(f"{out}/episodes/*.json"):  # the first episode is committed: kill mid-way
            break
        time.sleep(0.02)
    assert proc.poll() is None, f"conversion ended before it could be killed: {proc.stderr.read().decode()[-2000:]}"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = glob.glob(f"{out}/episodes/*.json")
    assert 1 <= len(done) < len(bags) and not os.path.exists(out / "manifest.json")

    res = convert_bags(bags, ConvertSettings(out_dir=str(out), **s), progress=False)
    assert sum(r["status"] == "exists" for r in res["results"]) == len(done)  # finished ones were skipped
    assert not glob.glob(f"{out}/**/.*tmp*", recursive=True)
    assert load_manifest(str(out)) == load_manifest(str(clean))
    assert shard_bytes(out) == shard_bytes(clean)
    keys = [x["key"] for x in iter_samples(str(out))]
    assert len(keys) == len(set(keys)) == load_manifest(str(clean))["counts"]["samples"]


def test_rerun_is_idempotent_overwrite_rebuilds_and_verify_catches_tampering(bags, tmp_path, capsys):
    out = tmp_path / "ds"
    s = ConvertSettings(out_dir=str(out), image_hw=(32, 64), maxcount=3)
    first = convert_bags(bags[:2], s, progress=False)
    before = shard_bytes(out)
    again = convert_bags(bags[:2], s, progress=False)
    assert all(r["status"] == "exists" for r in again["results"]) and shard_bytes(out) == before
    assert again["manifest"] == first["manifest"]
    rebuilt = convert_bags(bags[:1], s, progress=False, overwrite=True)
    assert [e["episode"] for e in rebuilt["manifest"]["episodes"]] == ["demo0"]

    assert cli_main(["data", "verify", str(out)]) == 0
    victim = sorted(glob.glob(f"{out}/shards/*.tar"))[0]
    data = bytearray(open(victim, "rb").read())
    data[len(data) // 2] ^= 0x01
    open(victim, "wb").write(bytes(data))
    capsys.readouterr()
    assert cli_main(["data", "verify", str(out)]) == 1
    assert f"MISMATCH shard {os.path.basename(victim)}: checksum" in capsys.readouterr().err
