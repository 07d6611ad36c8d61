"""jobs/common.py: storage resolution, staging/upload, output reporting, argparse helpers (no Ray cluster)."""
from __future__ import annotations

import argparse
import importlib
import io
import json
import os
import uuid
from pathlib import Path

from fsspec.registry import known_implementations
import pytest

from jobs import common


def _mem_url(name: str = "") -> str:
    return f"memory://mobilewam-test-{uuid.uuid4().hex[:8]}/{name}".rstrip("/")


def test_resolve_storage_local_and_urls(tmp_path: Path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    fs, p = common.resolve_storage("rel/dir")
    assert "file" in fs.protocol and p == str(tmp_path / "rel/dir")
    fs, p = common.resolve_storage(f"file://{tmp_path}/x")
    assert "file" in fs.protocol and p == f"{tmp_path}/x"
    fs, p = common.resolve_storage("memory://bucket/a/b")
    assert fs.protocol == "memory" and p == "/bucket/a/b"


def test_resolve_storage_errors_name_the_url():
    with pytest.raises(ValueError, match=r"'nosuchproto://x'.*Protocol not known"):
        common.resolve_storage("nosuchproto://x")
    with pytest.raises(ValueError, match="empty"):
        common.resolve_storage("")
    # a protocol fsspec knows whose backend package is not installed here
    missing = next((proto for proto, impl in known_implementations.items()
                    if _backend_missing(impl["class"])), None)
    assert missing is not None, "every fsspec backend is installed?"
    with pytest.raises(ValueError, match=rf"'{missing}://b/x'.*not installed"):
        common.resolve_storage(f"{missing}://b/x")


def _backend_missing(class_path: str) -> bool:
    try:
        importlib.import_module(class_path.rsplit(".", 1)[0])
    except ImportError:
        return True
    return False


def test_local_staging_uploads_to_url_manifest_last():
    url = _mem_url("out")
    with common.local_staging(url) as d:
        Path(d, "shards").mkdir()
        Path(d, "shards", "000.tar").write_bytes(b"x" * 10)
        Path(d, "manifest.json").write_text("{}")
        staged = d
    fs, path = common.resolve_storage(url)
    assert sorted(fs.find(path)) == [f"{path}/manifest.json", f"{path}/shards/000.tar"]
    assert fs.cat_file(f"{path}/shards/000.tar") == b"x" * 10
    assert not os.path.exists(staged), "the staging directory is removed"
    assert common._upload_order(["manifest.json", "a/x.json", "b.tar", "results.json"]) == \
        ["a/x.json", "b.tar", "manifest.json", "results.json"]


def test_local_staging_uploads_nothing_on_error():
    url = _mem_url("failed")
    with pytest.raises(RuntimeError, match="boom"):
        with common.local_staging(url) as d:
            Path(d, "partial.bin").write_bytes(b"1")
            raise RuntimeError("boom")
    fs, path = common.resolve_storage(url)
    assert not fs.exists(f"{path}/partial.bin")


def test_local_staging_download_existing_and_local_paths(tmp_path: Path):
    url = _mem_url("resume")
    with common.local_staging(url) as d:
        Path(d, "done.txt").write_text("1")
    with common.local_staging(url, download_existing=True) as d:
        assert Path(d, "done.txt").read_text() == "1"
        Path(d, "more.txt").write_text("2")
    fs, path = common.resolve_storage(url)
    assert sorted(p.rsplit("/", 1)[1] for p in fs.find(path)) == ["done.txt", "more.txt"]
    with common.local_staging(tmp_path / "local") as d:  # local: the directory itself
        assert d == str(tmp_path / "local") and os.path.isdir(d)


def test_local_input_dir_file_and_missing(tmp_path: Path):
    url = _mem_url("in")
    fs, path = common.resolve_storage(url)
    fs.pipe_file(f"{path}/a/one.bin", b"1")
    fs.pipe_file(f"{path}/two.json", b"{}")
    with common.local_input(url) as d:
        assert Path(d, "a", "one.bin").read_bytes() == b"1" and Path(d, "two.json").exists()
    assert not os.path.exists(d)
    with common.local_input(f"{url}/two.json") as f:
        assert Path(f).name == "two.json" and Path(f).read_text() == "{}"
    with pytest.raises(FileNotFoundError, match="does not exist"):
        with common.local_input(_mem_url("nothing")):
            pass
    with pytest.raises(FileNotFoundError, match=str(tmp_path / "nope")):
        with common.local_input(tmp_path / "nope"):
            pass


def test_report_and_parse_outputs():
    buf = io.StringIO()
    out = common.report_outputs({"shards": "s3://b/x", "manifest": Path("/m/manifest.json")}, file=buf)
    assert out == {"shards": "s3://b/x", "manifest": "/m/manifest.json"}
    text = buf.getvalue()
    assert "  shards    s3://b/x" in text
    logs = "noise\n" + text + "(pid=1) MOBILEWAM_OUTPUTS " + json.dumps({"a": "1"}) + "\n"
    assert common.parse_outputs(logs) == {"a": "1"}  # the last report wins, prefixes are tolerated
    assert common.parse_outputs("nothing here") == {}


def test_join_url_is_local_storage_arg():
    assert common.join_url("s3://b/x/", "y", "/z.json") == "s3://b/x/y/z.json"
    assert common.join_url("/data", "a", "b") == "/data/a/b"
    assert common.is_local("/x") and common.is_local("file:///x") and not common.is_local("gs://b")
    assert common.storage_arg("s3://bucket/k") == "s3://bucket/k"  # no s3fs needed to parse
    with pytest.raises(argparse.ArgumentTypeError, match="unknown storage protocol"):
        common.storage_arg("nosuchproto://x")


def test_add_common_args_and_pool_validation():
    p = common.add_common_args(argparse.ArgumentParser())
    a = p.parse_args(["--ray-address", "auto", "--num-cpus", "2"])
    assert a.ray_address == "auto" and a.num_cpus == 2
    assert p.parse_args([]).ray_address is None
    with pytest.raises(ValueError, match="unknown worker pool"):
        common.pool_resources("tpu")


def test_write_json_atomic_leaves_no_temp(tmp_path: Path):
    common.write_json_atomic(tmp_path / "d" / "r.json", {"a": 1})
    assert json.loads((tmp_path / "d" / "r.json").read_text()) == {"a": 1}
    assert [p.name for p in (tmp_path / "d").iterdir()] == ["r.json"]


def test_connect_ray_refuses_a_job_api_address(monkeypatch):
    import ray

    monkeypatch.setenv("RAY_ADDRESS", "http://127.0.0.1:8265")
    if ray.is_initialized():
        pytest.skip("a Ray session of another test is still open in this process")
    with pytest.raises(ValueError, match="job API .*ray job submit"):
        common.connect_ray()
    assert not ray.is_initialized()
