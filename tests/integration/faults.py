"""Fault injection from the tests' side: a real SIGKILL of a Ray actor's process, no hook in production code.

``ActorKiller(class_name, when)`` watches (in a thread) until ``when()`` is true, then kills the process of one
live actor of that class (``actor_pids``: a descendant of this test's raylet) and records what it killed; ``join()`` re-raises a
failure of the watcher so a test never passes because its fault silently did not happen.
"""
from __future__ import annotations

import os
import signal
import threading
import time
from pathlib import Path
from typing import Callable


def _processes() -> dict[int, tuple[int, str]]:
    """pid -> (parent pid, command line) of every process (one /proc scan)."""
    out = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
            cmd = Path(f"/proc/{entry}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:  # the process exited while we looked
            continue
        out[int(entry)] = (int(stat.rsplit(")", 1)[1].split()[1]), cmd)
    return out


def actor_pids(class_name: str) -> list[int]:
    """Processes running an actor of ``class_name`` on THIS test's Ray (descendants of its raylets, found by their
    socket paths from ``ray.nodes()``): other people's Ray clusters on the machine are never touched, and no
    dashboard / state API is needed."""
    import ray

    sockets = [n["RayletSocketName"] for n in ray.nodes() if n["Alive"]]
    procs = _processes()
    frontier = [pid for pid, (_, cmd) in procs.items() if any(f"--raylet_socket_name={s}" in cmd for s in sockets)]
    children: dict[int, list[int]] = {}
    for pid, (ppid, _) in procs.items():
        children.setdefault(ppid, []).append(pid)
    found = []
    while frontier:
        pid = frontier.pop()
        for child in children.get(pid, []):
            frontier.append(child)
            if procs[child][1].startswith(f"ray::{class_name}"):
                found.append(child)
    return sorted(found)


class ActorKiller(threading.Thread):
    def __init__(self, class_name: str, when: Callable[[], bool], *, timeout_s: float = 600, poll_s: float = 0.2):
        super().__init__(daemon=True)
        self.class_name, self.when, self.timeout_s, self.poll_s = class_name, when, timeout_s, poll_s
        self.killed: dict | None = None
        self.error: BaseException | None = None
        self._halt = threading.Event()  # not _stop: threading.Thread has a _stop method

    def run(self) -> None:
        try:
            deadline = time.monotonic() + self.timeout_s
            while not self._halt.is_set() and time.monotonic() < deadline:
                if self.when():
                    pids = actor_pids(self.class_name)
                    if pids:
                        os.kill(pids[-1], signal.SIGKILL)
                        self.killed = {"pid": pids[-1], "alive_before": len(pids), "t": time.monotonic()}
                        return
                time.sleep(self.poll_s)
            if not self._halt.is_set():
                raise TimeoutError(f"no live {self.class_name} actor to kill within {self.timeout_s:.0f} s")
        except BaseException as e:  # reported by join()
            self.error = e

    def stop(self) -> None:
        self._halt.set()

    def join(self, timeout: float | None = None) -> None:  # noqa: D401 - re-raise the watcher's failure
        super().join(timeout)
        if self.error is not None:
            raise self.error
