"""Storage: local paths and fsspec URLs (``s3://``, ``gs://``, ``file://``, ``memory://`` ...).

  * ``resolve_storage(path) -> (fs, path)``: the filesystem and the path inside it (clear error for unknown or
    uninstalled protocols); ``is_local``, ``join_url``, ``check_storage_url`` (protocol name only, no I/O);
  * ``local_input(url)``: a local folder (or file) holding what ``url`` holds (downloaded when remote);
  * ``local_staging(url)``: a local folder whose contents end up at ``url`` when the block succeeds (uploaded
    file by file, top-level ``*.json`` last, so readers never see a manifest before its data);
  * ``read_json(url)`` / ``write_json(url, obj)``: one JSON document at a path or URL (atomic when local).
"""
from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from typing import Any, Iterator

import fsspec
from fsspec.core import url_to_fs

from mobilewam.runtime.files import atomic_write_json


def is_local(path: str | os.PathLike) -> bool:
    """True for plain paths and ``file://`` URLs (what the local filesystem serves)."""
    s = os.fspath(path)
    return "://" not in s or s.startswith("file://")


def resolve_storage(path: str | os.PathLike) -> tuple[fsspec.AbstractFileSystem, str]:
    """``(filesystem, path inside it)`` for a local path or an fsspec URL.

    Local paths come back absolute with ``~`` expanded. Raises ``ValueError`` naming the URL when the
    protocol is unknown or its fsspec backend (``s3fs``, ``gcsfs``, ...) is not installed.
    """
    s = os.fspath(path)
    if not s:
        raise ValueError("empty storage path")
    if is_local(s):
        s = os.path.expanduser(s[len("file://"):] if s.startswith("file://") else s)
        s = os.path.abspath(s)
    try:
        fs, inner = url_to_fs(s)
    except ImportError as e:  # e.g. "Install s3fs to access S3"
        raise ValueError(f"storage URL {s!r}: its filesystem backend is not installed ({e})") from e
    except ValueError as e:  # "Protocol not known: foo"
        raise ValueError(f"storage URL {s!r}: {e}; known protocols: see fsspec.available_protocols()") from e
    return fs, inner


def join_url(base: str | os.PathLike, *parts: str) -> str:
    """Join path parts onto a local path or URL (URLs always use ``/``)."""
    b = os.fspath(base)
    if is_local(b) and not b.startswith("file://"):
        return os.path.join(b, *parts)
    return "/".join([b.rstrip("/"), *(p.strip("/") for p in parts)])


def check_storage_url(value: str) -> str:
    """``value`` if it is a local path or a URL whose protocol fsspec knows, else ``ValueError``.

    Only the protocol name is checked (no backend import, no I/O), so manifests naming ``s3://`` parse on
    machines without ``s3fs``.
    """
    if not value:
        raise ValueError("empty storage path")
    if not is_local(value):
        proto = value.split("://", 1)[0]
        if proto not in fsspec.available_protocols():
            raise ValueError(f"{value!r}: unknown storage protocol {proto!r}")
    return value


def _remote_files(fs: fsspec.AbstractFileSystem, root: str) -> list[str]:
    return sorted(p for p, info in fs.find(root, detail=True).items() if info.get("type") != "directory")


@contextlib.contextmanager
def local_input(url: str | os.PathLike) -> Iterator[str]:
    """Yield a local path with the contents of ``url`` (a file or a directory tree).

    Local paths are yielded as they are (absolute) and must exist. Remote ones are downloaded into a
    temporary directory that is removed afterwards; a remote file keeps its base name inside it.
    """
    fs, path = resolve_storage(url)
    if is_local(url):
        if not os.path.exists(path):
            raise FileNotFoundError(f"input {os.fspath(url)!r} does not exist")
        yield path
        return
    if not fs.exists(path):
        raise FileNotFoundError(f"input {os.fspath(url)!r} does not exist")
    tmp = tempfile.mkdtemp(prefix="mobilewam-input-")
    try:
        if fs.isfile(path):
            dest = os.path.join(tmp, path.rstrip("/").rsplit("/", 1)[-1])
            fs.get_file(path, dest)
            yield dest
        else:
            _download_tree(fs, path, tmp)
            yield tmp
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _download_tree(fs: fsspec.AbstractFileSystem, root: str, dest: str) -> int:
    root = root.rstrip("/")
    files = _remote_files(fs, root)
    for rpath in _progress(files, "download"):
        local = os.path.join(dest, *rpath[len(root):].strip("/").split("/"))
        os.makedirs(os.path.dirname(local), exist_ok=True)
        fs.get_file(rpath, local)
    return len(files)


def _upload_order(rel_paths: list[str]) -> list[str]:
    """Top-level ``*.json`` (manifest.json, results.json) last: readers never see a manifest before its data."""
    return sorted(rel_paths, key=lambda r: ("/" not in r and r.endswith(".json"), r))


@contextlib.contextmanager
def local_staging(url: str | os.PathLike, *, download_existing: bool = False) -> Iterator[str]:
    """Yield a local directory whose contents end up at ``url`` when the block exits without error.

    * local ``url``: the directory itself (created); the library writes there directly.
    * remote ``url``: a temporary directory, uploaded file by file when the block succeeds (top-level
      ``*.json`` last), then removed. If the block raises, nothing is uploaded and the error propagates.
      ``download_existing=True`` first copies what is already at ``url`` in, so resumable libraries can
      skip finished work.
    """
    fs, path = resolve_storage(url)
    if is_local(url):
        os.makedirs(path, exist_ok=True)
        yield path
        return
    tmp = tempfile.mkdtemp(prefix="mobilewam-stage-")
    try:
        if download_existing and fs.exists(path):
            _download_tree(fs, path, tmp)
        yield tmp
        rels = [os.path.relpath(os.path.join(d, f), tmp).replace(os.sep, "/")
                for d, _, names in os.walk(tmp) for f in names]
        fs.makedirs(path, exist_ok=True)
        for rel in _progress(_upload_order(rels), "upload"):
            target = f"{path.rstrip('/')}/{rel}"
            if "/" in rel:
                fs.makedirs(target.rsplit("/", 1)[0], exist_ok=True)
            fs.put_file(os.path.join(tmp, rel), target)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _progress(items: list, desc: str):
    if len(items) < 20:
        return items
    from tqdm import tqdm

    return tqdm(items, desc=desc, unit="file")




def read_json(url: str | os.PathLike) -> Any:
    """The JSON document at a local path or URL."""
    fs, path = resolve_storage(url)
    with fs.open(path, "r") as f:
        return json.load(f)


def write_json(url: str | os.PathLike, obj: Any) -> None:
    """Write one JSON document to a local path (atomically) or a URL (one upload: readers see all or nothing)."""
    if is_local(url):
        atomic_write_json(resolve_storage(url)[1], obj, indent=2)
        return
    fs, path = resolve_storage(url)
    fs.makedirs(path.rsplit("/", 1)[0], exist_ok=True)
    with fs.open(path, "w") as f:
        f.write(json.dumps(obj, indent=2, sort_keys=True) + "\n")
