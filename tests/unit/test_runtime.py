"""mobilewam.runtime (storage resolution, staging/upload, atomic writes, the Ray connection policy) and the edges'
shared pieces in jobs/common.py (argparse helpers, the outputs report), no Ray cluster."""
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
from mobilewam.runtime import cluster, files, storage


def _mem_url(name: str = "") -> str:
    return f"memory://mobilewam-test-{uuid.uuid4().hex[:8]}/{name}".rstrip("/")


def test_resolve_storage_local_and_urls(tmp_path: Path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    fs, p = storage.resolve_storage("rel/dir")
    assert "file" in fs.protocol and p == str(tmp_path / "rel/dir")
    fs, p = storage.resolve_storage(f"file://{tmp_path}/x")
    assert "file" in fs.protocol and p == f"{tmp_path}/x"
    fs, p = storage.resolve_storage("memory://bucket/a/b")
    assert fs.protocol == "memory" and p == "/bucket/a/b"


def test_resolve_storage_errors_name_the_url():
    with pytest.raises(ValueError, match=r"'nosuchproto://x'.*Protocol not known"):
        storage.resolve_storage("nosuchproto://x")
    with pytest.raises(ValueError, match="empty"):
        storage.resolve_storage("")
    # a protocol fsspec knows whose backend package is not installed here
    missing = next((proto for proto, impl in known_implementations.items()
                    if _backend_missing(impl["class"])), None)
    assert missing is not None, "every fsspec backend is installed?"
    with pytest.raises(ValueError, match=rf"'{missing}://b/x'.*not installed"):
        storage.resolve_storage(f"{missing}://b/x")


def _backend_missing(class_path: str) -> bool:
    try:
        importlib.import_module(class_path.rsplit(".", 1)[0])
    except ImportError:
        return True
    return False


def test_local_staging_uploads_to_url_manifest_last():
    url = _mem_url("out")
    with storage.local_staging(url) as d:
        Path(d, "shards").mkdir()
        Path(d, "shards", "000.tar").write_bytes(b"x" * 10)
        Path(d, "manifest.json").write_text("{}")
        staged = d
    fs, path = storage.resolve_storage(url)
    assert sorted(fs.find(path)) == [f"{path}/manifest.json", f"{path}/shards/000.tar"]
    assert fs.cat_file(f"{path}/shards/000.tar") == b"x" * 10
    assert not os.path.exists(staged), "the staging directory is removed"
    assert storage._upload_order(["manifest.json", "a/x.json", "b.tar", "results.json"]) == \
        ["a/x.json", "b.tar", "manifest.json", "results.json"]


def test_local_staging_uploads_nothing_on_error():
    url = _mem_url("failed")
    with pytest.raises(RuntimeError, match="boom"):
        with storage.local_staging(url) as d:
            Path(d, "partial.bin").write_bytes(b"1")
            raise RuntimeError("boom")
    fs, path = storage.resolve_storage(url)
    assert not fs.exists(f"{path}/partial.bin")


def test_local_staging_download_existing_and_local_paths(tmp_path: Path):
    url = _mem_url("resume")
    with storage.local_staging(url) as d:
        Path(d, "done.txt").write_text("1")
    with storage.local_staging(url, download_existing=True) as d:
        assert Path(d, "done.txt").read_text() == "1"
        Path(d, "more.txt").write_text("2")
    fs, path = storage.resolve_storage(url)
    assert sorted(p.rsplit("/", 1)[1] for p in fs.find(path)) == ["done.txt", "more.txt"]
    with storage.local_staging(tmp_path / "local") as d:  # local: the directory itself
        assert d == str(tmp_path / "local") and os.path.isdir(d)


def test_local_input_dir_file_and_missing(tmp_path: Path):
    url = _mem_url("in")
    fs, path = storage.resolve_storage(url)
    fs.pipe_file(f"{path}/a/one.bin", b"1")
    fs.pipe_file(f"{path}/two.json", b"{}")
    with storage.local_input(url) as d:
        assert Path(d, "a", "one.bin").read_bytes() == b"1" and Path(d, "two.json").exists()
    assert not os.path.exists(d)
    with storage.local_input(f"{url}/two.json") as f:
        assert Path(f).name == "two.json" and Path(f).read_text() == "{}"
    with pytest.raises(FileNotFoundError, match="does not exist"):
        with storage.local_input(_mem_url("nothing")):
            pass
    with pytest.raises(FileNotFoundError, match=str(tmp_path / "nope")):
        with storage.local_input(tmp_path / "nope"):
            pass


def test_report_outputs_prints_and_writes_the_report(tmp_path: Path):
    buf = io.StringIO()
    url = _mem_url("reports/train.outputs.json")
    out = common.report_outputs({"shards": "s3://b/x", "manifest": Path("/m/manifest.json")}, file=buf, report=url)
    assert out == {"shards": "s3://b/x", "manifest": "/m/manifest.json"}
    assert "  shards    s3://b/x" in buf.getvalue()
    assert storage.read_json(url) == out  # the typed result a launcher reads (never the log)
    local = tmp_path / "r" / "eval.outputs.json"
    common.report_outputs({"results": "/x/results.json"}, file=io.StringIO(), report=str(local))
    assert json.loads(local.read_text()) == {"results": "/x/results.json"}
    assert sorted(p.name for p in local.parent.iterdir()) == ["eval.outputs.json"]


def test_join_url_is_local_storage_arg():
    assert storage.join_url("s3://b/x/", "y", "/z.json") == "s3://b/x/y/z.json"
    assert storage.join_url("/data", "a", "b") == "/data/a/b"
    assert storage.is_local("/x") and storage.is_local("file:///x") and not storage.is_local("gs://b")
    assert common.storage_arg("s3://bucket/k") == "s3://bucket/k"  # no s3fs needed to parse
    with pytest.raises(argparse.ArgumentTypeError, match="unknown storage protocol"):
        common.storage_arg("nosuchproto://x")


def test_add_common_args_and_pool_validation():
    p = common.add_common_args(argparse.ArgumentParser())
    a = p.parse_args(["--ray-address", "auto", "--num-cpus", "2", "--report", "memory://b/r.json"])
    assert a.ray_address == "auto" and a.num_cpus == 2 and a.report == "memory://b/r.json"
    assert p.parse_args([]).ray_address is None and p.parse_args([]).report is None
    with pytest.raises(ValueError, match="unknown worker pool"):
        cluster.pool_resources("tpu")


def test_atomic_writes_leave_no_temp_and_keep_the_old_file_on_error(tmp_path: Path):
    files.atomic_write_json(tmp_path / "d" / "r.json", {"a": 1, "n": float("nan")})
    assert json.loads((tmp_path / "d" / "r.json").read_text()) == {"a": 1, "n": "nan"}
    assert [p.name for p in (tmp_path / "d").iterdir()] == ["r.json"]
    with pytest.raises(RuntimeError, match="half-way"):
        with files.atomic_path(tmp_path / "d" / "r.json") as tmp:
            Path(tmp).write_text("partial")
            raise RuntimeError("half-way")
    assert json.loads((tmp_path / "d" / "r.json").read_text())["a"] == 1  # the old file is untouched
    assert [p.name for p in (tmp_path / "d").iterdir()] == ["r.json"]


def test_clean_stale_tmp_removes_dead_writers_only(tmp_path: Path):
    import subprocess
    import sys

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead_pid = int(dead.stdout)
    stale = tmp_path / f".x.json.tmp{dead_pid}.json"
    live = tmp_path / f".y.tar.tmp{os.getppid()}"
    stale.write_text("1")
    live.write_text("2")
    assert files.clean_stale_tmp(tmp_path) == [str(stale)]
    assert live.exists() and not stale.exists()


def test_connect_ray_refuses_a_job_api_address(monkeypatch):
    import ray

    monkeypatch.setenv("RAY_ADDRESS", "http://127.0.0.1:8265")
    if ray.is_initialized():
        pytest.skip("a Ray session of another test is still open in this process")
    with pytest.raises(ValueError, match="job API .*ray job submit"):
        cluster.connect_ray()
    assert not ray.is_initialized()
