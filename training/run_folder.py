"""The run folder RUN on a shared path or behind an fsspec URL: the only place a run's ranks and its driver share.

A local RUN (a path every node mounts, e.g. NFS or the KubeRay PVC) is read and written in place. A URL RUN
(``s3://bucket/runs/exp1``, any fsspec protocol) is reached through fsspec only:
  * checkpoints: Ray Train writes them there itself (``ray_storage``: its ``storage_path`` + a pyarrow wrapper of
    the fsspec filesystem); a resume downloads the newest complete one into the rank's own scratch
    (``latest_checkpoint`` / ``fetch``);
  * rank 0's files (``logs/``, ``loss_curves.png``, ``deploy/``) are written into a local mirror (``Mirror``) in its
    scratch, which first receives what an earlier attempt left in RUN/logs (so metrics.jsonl keeps appending)
    and is uploaded after every checkpoint and at the end;
  * the driver's ``config.json`` and its checks go through fsspec as well.
Nothing here assumes that two processes see the same local disk.
"""
from __future__ import annotations

import os
import shutil
import tempfile

from mobilewam.runtime.storage import is_local, join_url, resolve_storage, write_json
from training import train_checkpoint as tc


def ray_storage(run_dir: str) -> dict:
    """``RunConfig`` keywords placing Ray Train's checkpoints at RUN: name, storage_path (, storage_filesystem)."""
    if is_local(run_dir):
        run = os.path.abspath(resolve_storage(run_dir)[1])
        return {"name": os.path.basename(run), "storage_path": os.path.dirname(run)}
    import pyarrow.fs

    fs, inner = resolve_storage(run_dir)
    inner = inner.rstrip("/")
    parent, name = inner.rsplit("/", 1)
    return {"name": name, "storage_path": parent,
            "storage_filesystem": pyarrow.fs.PyFileSystem(pyarrow.fs.FSSpecHandler(fs))}


def _remote_complete(fs, path: str) -> bool:
    """``train_checkpoint.is_complete`` for a remote folder: its DCP metadata (downloaded) names files that exist."""
    if not (fs.exists(f"{path}/.metadata") and fs.exists(f"{path}/{tc.STATE_FILE}")):
        return False
    tmp = tempfile.mkdtemp(prefix="mobilewam-meta-")
    try:
        fs.get_file(f"{path}/.metadata", os.path.join(tmp, ".metadata"))
        import torch.distributed.checkpoint as dcp

        try:
            meta = dcp.FileSystemReader(tmp).read_metadata()
        except Exception:  # a truncated upload: not a checkpoint (as is_complete treats a local one)
            return False
        files = {info.relative_path for info in (meta.storage_data or {}).values()}
        return all(fs.exists(f"{path}/{f}") for f in files)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def latest_checkpoint(run_dir: str) -> str | None:
    """The newest complete checkpoint of RUN (a path or URL), or None (also when RUN does not exist)."""
    if is_local(run_dir):
        path = resolve_storage(run_dir)[1]
        return tc.latest_checkpoint(path) if os.path.isdir(path) else None
    fs, inner = resolve_storage(run_dir)
    if not fs.exists(inner):
        return None
    names = sorted((p.rstrip("/").rsplit("/", 1)[-1] for p in fs.ls(inner, detail=False)), reverse=True)
    for name in names:
        if name.startswith(tc.PREFIX) and name[len(tc.PREFIX):].isdigit() and _remote_complete(fs, f"{inner}/{name}"):
            return join_url(run_dir, name)
    return None


def fetch(checkpoint: str) -> str:
    """A local folder holding ``checkpoint``: itself when local, else downloaded into this process's scratch."""
    if is_local(checkpoint):
        return resolve_storage(checkpoint)[1]
    fs, inner = resolve_storage(checkpoint)
    dest = tempfile.mkdtemp(prefix="mobilewam-resume-")
    for rpath in fs.find(inner):
        local = os.path.join(dest, rpath[len(inner.rstrip("/")):].strip("/"))
        os.makedirs(os.path.dirname(local), exist_ok=True)
        fs.get_file(rpath, local)
    return dest


def read_trainer_state(checkpoint: str) -> dict:
    """``train_checkpoint.read_trainer_state`` of a checkpoint folder or URL (its state file alone is downloaded)."""
    if is_local(checkpoint):
        return tc.read_trainer_state(resolve_storage(checkpoint)[1])
    fs, inner = resolve_storage(checkpoint)
    tmp = tempfile.mkdtemp(prefix="mobilewam-state-")
    try:
        if not fs.exists(f"{inner}/{tc.STATE_FILE}"):
            raise FileNotFoundError(f"{checkpoint}: not a training checkpoint (no {tc.STATE_FILE})")
        fs.get_file(f"{inner}/{tc.STATE_FILE}", os.path.join(tmp, tc.STATE_FILE))
        return tc.read_trainer_state(tmp)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def exists(run_dir: str, *parts: str) -> bool:
    fs, inner = resolve_storage(join_url(run_dir, *parts))
    return fs.exists(inner)


def write_config(run_dir: str, obj: dict) -> str:
    path = join_url(run_dir, "config.json")
    write_json(path, obj)
    return path


class Mirror:
    """Where rank 0 writes its files: RUN itself when local, else a scratch folder synced to the URL."""

    def __init__(self, run_dir: str, enabled: bool):
        self.run_dir, self.remote = run_dir, not is_local(run_dir)
        self.enabled = enabled
        self.root = tempfile.mkdtemp(prefix="mobilewam-run-") if self.remote and enabled else \
            (resolve_storage(run_dir)[1] if not self.remote else "")
        if enabled and not self.remote:
            os.makedirs(self.root, exist_ok=True)
        if enabled and self.remote:  # what an earlier attempt logged: the JSONL keeps appending
            fs, inner = resolve_storage(join_url(run_dir, "logs", "metrics.jsonl"))
            if fs.exists(inner):
                os.makedirs(os.path.join(self.root, "logs"), exist_ok=True)
                fs.get_file(inner, os.path.join(self.root, "logs", "metrics.jsonl"))

    def path(self, *parts: str) -> str:
        return os.path.join(self.root, *parts)

    def push(self, *parts: str) -> None:
        """Upload these files or folders (relative to RUN) to a URL RUN; nothing to do for a local one."""
        if not (self.remote and self.enabled):
            return
        fs, inner = resolve_storage(self.run_dir)
        for rel in parts:
            local = self.path(rel)
            files = [local] if os.path.isfile(local) else \
                [os.path.join(d, f) for d, _, names in os.walk(local) for f in names]
            for f in sorted(files, key=lambda p: p.endswith(".json")):  # manifests (deploy's JSON) last
                target = f"{inner.rstrip('/')}/{os.path.relpath(f, self.root).replace(os.sep, '/')}"
                fs.makedirs(target.rsplit("/", 1)[0], exist_ok=True)
                fs.put_file(f, target)

    def close(self) -> None:
        if self.remote and self.root:
            shutil.rmtree(self.root, ignore_errors=True)
