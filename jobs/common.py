"""Shared helpers for the `ray job submit` entry points in ``jobs/`` (a small, stable API).

Every job is ``python -m jobs.NAME ARGS`` and follows the same shape::

    from jobs.common import add_common_args, connect_ray, local_input, local_staging, report_outputs

    def build_parser() -> argparse.ArgumentParser:       # check_manifests parses RayJob args with it
        p = argparse.ArgumentParser(prog="python -m jobs.NAME")
        p.add_argument("--input", type=storage_arg, required=True)
        p.add_argument("--output", type=storage_arg, required=True)
        add_common_args(p)                                 # --ray-address, --num-cpus
        return p

    def main(argv: list[str] | None = None) -> int:
        args = build_parser().parse_args(argv)
        connect_ray(args.num_cpus, address=args.ray_address)
        with local_input(args.input) as src, local_staging(args.output) as out:
            library_function(src, out)                     # the library writes to local directories
        report_outputs({"shards": args.output})
        return 0

    if __name__ == "__main__":
        sys.exit(main())

API (keep it stable; other modules depend on it):
  * ``connect_ray(num_cpus=None, *, address=None)`` - join the cluster named by ``address`` or ``RAY_ADDRESS``
    (``ray job submit`` sets it for the driver), else start a private local Ray (no dashboard).
  * ``resolve_storage(path) -> (fs, path)`` - an fsspec filesystem for a local path or URL
    (``s3://``, ``gs://``, ``file://``, ``memory://`` ...), with a clear error for unknown or uninstalled ones.
  * ``local_input(url)`` - context manager: a local directory (or file) holding what ``url`` holds.
  * ``local_staging(url)`` - context manager: a local directory whose contents end up at ``url``.
  * ``report_outputs(outputs)`` - print where the outputs went (human lines plus one machine-readable line).
  * ``parse_outputs(text)`` - read that machine-readable line back from a job's logs (the sweep uses it).
  * ``join_url(base, *parts)``, ``is_local(path)``, ``storage_arg`` (argparse type), ``add_common_args``,
    ``pool_resources("cpu" | "gpu")`` - Ray custom resources that pin work to a KubeRay worker group.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import sys
import tempfile
from pathlib import Path
from typing import IO, Any, Iterator, Mapping

import fsspec
from fsspec.core import url_to_fs

OUTPUTS_MARKER = "MOBILEWAM_OUTPUTS"
# Custom Ray resources advertised by the KubeRay worker groups (infra/k8s/base/raycluster.yaml).
POOL_RESOURCES = {"cpu": "mobilewam_cpu", "gpu": "mobilewam_gpu"}
# Amount asked per task/actor: tiny, so the pool resource only steers placement and CPU/GPU still count.
POOL_RESOURCE_AMOUNT = 0.001


# ----------------------------------------------------------------------------------------------- Ray
def connect_ray(num_cpus: int | None = None, *, address: str | None = None) -> None:
    """Connect to Ray once per process.

    * ``address`` (or env ``RAY_ADDRESS``, which ``ray job submit`` sets for the job's driver) given:
      ``ray.init(address=...)``; ``"auto"`` finds a cluster started on this machine with ``ray start``.
      ``num_cpus`` is ignored there (the cluster owns its resources).
    * otherwise: a private local Ray with ``num_cpus`` CPUs (all if None) and no dashboard. A cluster
      already running on the machine is never joined silently: pass ``--ray-address auto`` for that.
    """
    import ray  # lazy: `--help` of a job does not import Ray

    if ray.is_initialized():
        return
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    address = address or os.environ.get("RAY_ADDRESS") or None
    if address and address.startswith(("http://", "https://")):
        raise ValueError(f"Ray address {address!r} is a job API (dashboard) address, which `ray job submit` "
                         "takes; to run this job on that cluster submit it with `ray job submit`, or pass the "
                         "cluster's GCS address (host:6379) or 'auto'")
    if address:
        ray.init(address=address, log_to_driver=True)
        where = f"cluster at {address}"
    else:
        ray.init(num_cpus=num_cpus, include_dashboard=False)
        where = f"local Ray ({num_cpus if num_cpus is not None else 'all'} CPUs)"
    res = ray.cluster_resources()
    print(f"[mobilewam] connected to {where}: CPU={res.get('CPU', 0):g} GPU={res.get('GPU', 0):g}", flush=True)


def pool_resources(pool: str) -> dict[str, float]:
    """Ray ``resources=`` that pin a task/actor to a KubeRay worker group, if this cluster has that group.

    ``pool`` is ``"cpu"`` (simulation, conversion, evaluation) or ``"gpu"`` (training, encoding). On a
    cluster without the custom resource (a laptop, a test cluster) this returns ``{}``, so the same code runs
    everywhere. Needs a connected Ray. Use: ``Actor.options(resources=pool_resources("cpu")).remote()``.
    """
    import ray

    if pool not in POOL_RESOURCES:
        raise ValueError(f"unknown worker pool {pool!r}; choose from {sorted(POOL_RESOURCES)}")
    name = POOL_RESOURCES[pool]
    return {name: POOL_RESOURCE_AMOUNT} if ray.cluster_resources().get(name, 0) > 0 else {}


# ------------------------------------------------------------------------------------------- storage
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


def storage_arg(value: str) -> str:
    """argparse ``type=`` for storage paths: accepts local paths and URLs whose protocol fsspec knows.

    Only the protocol name is checked (no backend import, no I/O), so manifests naming ``s3://`` parse on
    machines without ``s3fs``.
    """
    if not value:
        raise argparse.ArgumentTypeError("empty storage path")
    if not is_local(value):
        proto = value.split("://", 1)[0]
        if proto not in fsspec.available_protocols():
            raise argparse.ArgumentTypeError(f"{value!r}: unknown storage protocol {proto!r}")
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


# ------------------------------------------------------------------------------------------- outputs
def report_outputs(outputs: Mapping[str, Any], *, file: IO[str] | None = None) -> dict[str, str]:
    """Print where a job's outputs went: one ``name: location`` line each, then one line
    ``MOBILEWAM_OUTPUTS {json}`` that ``parse_outputs`` reads back from the job's logs. Returns the dict."""
    out = {str(k): os.fspath(v) if isinstance(v, os.PathLike) else str(v) for k, v in outputs.items()}
    stream = file or sys.stdout
    width = max((len(k) for k in out), default=0)
    print("[mobilewam] outputs:", file=stream)
    for k, v in out.items():
        print(f"  {k.ljust(width)}  {v}", file=stream)
    print(f"{OUTPUTS_MARKER} {json.dumps(out, sort_keys=True)}", file=stream, flush=True)
    return out


def parse_outputs(text: str) -> dict[str, str]:
    """The outputs dict of the last ``MOBILEWAM_OUTPUTS`` line in ``text`` (a job's logs); {} if none."""
    found: dict[str, str] = {}
    for line in text.splitlines():
        idx = line.find(OUTPUTS_MARKER + " {")
        if idx >= 0:
            found = json.loads(line[idx + len(OUTPUTS_MARKER) + 1:])
    return found


def write_json_atomic(path: str | os.PathLike, obj: Any) -> None:
    """Write JSON to a local path via a temporary name and ``os.replace``."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(f".{p.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=True) + "\n")
    os.replace(tmp, p)


# ------------------------------------------------------------------------------------------- argparse
def add_common_args(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Options every job shares: ``--ray-address`` and ``--num-cpus`` (for a local Ray only)."""
    g = parser.add_argument_group("ray")
    g.add_argument("--ray-address", default=None,
                   help="Ray cluster to join ('auto' = the one `ray start` made here); default: env RAY_ADDRESS "
                        "(set by `ray job submit`), else a private local Ray")
    g.add_argument("--num-cpus", type=int, default=None,
                   help="CPUs of the private local Ray (ignored on a cluster)")
    return parser
