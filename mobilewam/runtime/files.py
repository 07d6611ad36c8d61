"""Atomic file writes: a reader sees the old file or the new one, never half of one.

Every writer goes through ``atomic_path``: the data is written to a temporary name in the destination's folder
(same filesystem, so the rename is atomic), flushed and fsync'ed, then ``os.replace``d onto the destination; on
any error the temporary file is removed and the destination is untouched.
"""
from __future__ import annotations

import contextlib
import glob
import json
import math
import os
import re
from typing import Any, Iterator

import numpy as np


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, *, fsync: bool = True) -> Iterator[str]:
    """Yield a temporary path beside ``path``; when the block succeeds it becomes ``path``.

    For libraries that write a file themselves (matplotlib, OpenCV's VideoWriter, h5py): hand them the yielded
    name. The temporary name keeps the destination's extension (writers that pick a format from it still work).
    """
    path = os.fspath(path)
    folder, name = os.path.split(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    tmp = os.path.join(folder, f".{name}.tmp{os.getpid()}{os.path.splitext(name)[1]}")  # see clean_stale_tmp
    try:
        yield tmp
        if fsync and os.path.exists(tmp):
            fd = os.open(tmp, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def atomic_write_bytes(path: str | os.PathLike, data: bytes, *, fsync: bool = True) -> None:
    with atomic_path(path, fsync=False) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            if fsync:
                os.fsync(f.fileno())


def atomic_write_text(path: str | os.PathLike, text: str, *, fsync: bool = True) -> None:
    atomic_write_bytes(path, text.encode(), fsync=fsync)


def jsonable(x: Any) -> Any:
    """Plain JSON values from numpy scalars / arrays, tuples and non-finite floats (written as strings)."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, np.generic):
        return jsonable(x.item())
    if isinstance(x, float) and not math.isfinite(x):
        return str(x)
    return x


def atomic_write_json(path: str | os.PathLike, obj: Any, *, indent: int = 1, fsync: bool = True) -> None:
    """``obj`` as sorted, indented JSON (numpy values converted by ``jsonable``), written atomically."""
    atomic_write_text(path, json.dumps(jsonable(obj), indent=indent, sort_keys=True) + "\n", fsync=fsync)


def read_json_file(path: str | os.PathLike) -> Any:
    """A local JSON file; a file that does not parse is one ``ValueError`` naming it."""
    try:
        with open(path) as f:
            return json.load(f)
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: invalid JSON ({e})") from None


_TMP_PID = re.compile(r"\.tmp(\d+)(\.[^./]*)?$")


def clean_stale_tmp(folder: str | os.PathLike) -> list[str]:
    """Remove the temporary files (``.NAME.tmpPID[.EXT]``) of writers that died; a live writer's stay."""
    removed = []
    for path in glob.glob(os.path.join(os.fspath(folder), "**", ".*.tmp*"), recursive=True):
        m = _TMP_PID.search(path)
        alive = False
        if m and int(m.group(1)) != os.getpid():
            try:
                os.kill(int(m.group(1)), 0)
                alive = True  # another live process (a parallel worker) may be writing it
            except ProcessLookupError:
                alive = False
            except PermissionError:
                alive = True
        if not alive and os.path.isfile(path):
            os.remove(path)
            removed.append(path)
    return removed
