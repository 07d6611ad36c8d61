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


def remove(run_dir: str, *parts: str) -> None:
    """Delete one file of the run folder (a path or URL) if it is there."""
    fs, inner = resolve_storage(join_url(run_dir, *parts))
    try:
        fs.rm(inner)
    except FileNotFoundError:
        pass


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


# ------------------------------------------------------------------------------------------- the run's lease
LEASE = "lease.json"
LEASE_BEAT_S = 15.0  # the holder rewrites its lease this often
LEASE_STALE_S = 60.0  # a lease not rewritten for this long belongs to a driver that is gone (killed, its pod lost)


class RunLease:
    """One driver trains into a run folder at a time: ``RUN/lease.json`` names the holder (host, pid, token) and
    is rewritten every ``LEASE_BEAT_S`` by a daemon thread while the run lasts; removed at the end. A second run
    into the same folder waits while the lease might be a dead driver's (up to ``LEASE_STALE_S``, so a RayJob
    retry after a crash proceeds) and is refused when its holder is still alive. Local paths and URLs alike
    (fsspec); without atomic create on object stores, two drivers starting in the same second are told apart by
    writing, waiting a second and reading the token back (local folders: an atomic exclusive create). A holder
    on this host whose process is gone (killed) is taken over at once."""

    def __init__(self, run_dir: str, *, beat_s: float = LEASE_BEAT_S, stale_s: float = LEASE_STALE_S,
                 clock=None, sleep=None):
        import socket
        import time
        import uuid

        self.path, self.beat_s, self.stale_s = join_url(run_dir, LEASE), beat_s, stale_s
        self.clock, self.sleep = clock or time.time, sleep or time.sleep
        self.me = {"host": socket.gethostname(), "pid": os.getpid(), "token": uuid.uuid4().hex}
        self._stop = None

    def _read(self) -> dict | None:
        """The lease, None when there is none; a file that exists but does not parse (a holder killed while
        writing it) reads as a holder that beat when the file was last modified, so it goes stale in time."""
        from mobilewam.runtime.storage import read_json

        try:
            doc = read_json(self.path)
        except FileNotFoundError:
            return None
        except (ValueError, OSError):
            doc = None
        if isinstance(doc, dict):
            return doc
        fs, inner = resolve_storage(self.path)
        try:
            info = fs.info(inner)
        except FileNotFoundError:
            return None
        mtime = info.get("mtime") or info.get("LastModified") or info.get("updated") or 0
        if hasattr(mtime, "timestamp"):
            mtime = mtime.timestamp()
        return {"host": "?", "pid": -1, "token": "unreadable", "heartbeat": float(mtime or 0)}

    def _write(self) -> None:
        write_json(self.path, {**self.me, "heartbeat": self.clock()})

    def _dead_here(self, held: dict) -> bool:
        """The holder ran on this host and its process is gone (killed): no need to wait for its lease to age."""
        if held.get("host") != self.me["host"] or not isinstance(held.get("pid"), int) or held["pid"] <= 0:
            return False
        try:
            os.kill(held["pid"], 0)
        except ProcessLookupError:
            return True
        except (PermissionError, ValueError, OverflowError):
            return False
        return False

    def _create(self) -> bool:
        """Write the lease if none exists: atomically on a local filesystem (O_EXCL); False when another won."""
        if not is_local(self.path):
            self._write()
            self.sleep(1.0)  # another driver writing in the same moment: the last write wins, the other sees it
            return (self._read() or {}).get("token") == self.me["token"]
        import json

        inner = resolve_storage(self.path)[1]
        tmp = f"{inner}.{self.me['token']}.tmp"
        with open(tmp, "w") as f:  # complete before it appears under the lease's name (a link is atomic)
            json.dump({**self.me, "heartbeat": self.clock()}, f)
        try:
            os.link(tmp, inner)
        except FileExistsError:
            return False
        finally:
            os.remove(tmp)
        return True

    def acquire(self) -> "RunLease":
        waited, seen = 0.0, None
        while True:
            held = self._read()
            if held is None:
                if self._create():
                    break
                continue  # another driver created it first: look at it
            if held.get("token") == self.me["token"]:
                break
            age = self.clock() - float(held.get("heartbeat", 0))
            if age > self.stale_s or self._dead_here(held):
                print(f"[mobilewam] {self.path}: taking over the lease of pid {held.get('pid')} on "
                      f"{held.get('host')} (no heartbeat for {age:.0f} s; the process is gone)", flush=True)
                self._write()
                break
            if seen is not None and held.get("heartbeat") != seen.get("heartbeat") or waited > self.stale_s:
                raise FileExistsError(f"{self.path}: another training run (pid {held.get('pid')} on "
                                      f"{held.get('host')}) is writing this run folder now (heartbeat {age:.0f} s "
                                      f"ago); wait for it to end or give another --out")
            if seen is None:
                print(f"[mobilewam] {self.path}: held by pid {held.get('pid')} on {held.get('host')} ({age:.0f} s "
                      f"ago); waiting up to {self.stale_s:.0f} s to see whether it is alive", flush=True)
            seen = held
            self.sleep(self.beat_s / 3)
            waited += self.beat_s / 3
        if (self._read() or {}).get("token") != self.me["token"]:
            raise FileExistsError(f"{self.path}: another training run took this run folder at the same moment")
        self._start_beat()
        return self

    def _start_beat(self) -> None:
        import threading

        self._stop = threading.Event()

        def beat():
            while not self._stop.wait(self.beat_s):
                try:
                    self._write()
                except Exception:  # noqa: BLE001 - a storage hiccup: the next beat tries again (stale after stale_s)
                    pass
        self._thread = threading.Thread(target=beat, name="run-lease", daemon=True)
        self._thread.start()

    def release(self) -> None:
        if self._stop is not None:
            self._stop.set()
            self._thread.join()  # a beat in flight must not write the lease back after it is removed
        if (self._read() or {}).get("token") == self.me["token"]:
            remove(self.path)

    def __enter__(self) -> "RunLease":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()
