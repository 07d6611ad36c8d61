"""Fault injection from the tests' side: a real SIGKILL of a Ray actor's process, no hook in production code.

``ActorKiller(class_name, when)`` watches (in a thread) until ``when()`` is true, then kills the process of one
live actor of that class (its pid from this session's GCS actor table: the public state API needs the dashboard,
which the tests' private Rays do not start) and records what it killed; ``join()`` re-raises a
failure of the watcher so a test never passes because its fault silently did not happen.
"""
from __future__ import annotations

import os
import signal
import threading
import time
from typing import Callable


class ActorKiller(threading.Thread):
    def __init__(self, class_name: str, when: Callable[[], bool], *, timeout_s: float = 600, poll_s: float = 0.2):
        super().__init__(daemon=True)
        self.class_name, self.when, self.timeout_s, self.poll_s = class_name, when, timeout_s, poll_s
        self.killed: dict | None = None
        self.error: BaseException | None = None
        self._halt = threading.Event()

    def run(self) -> None:
        from ray._private import state  # the GCS actor table of the Ray this process is connected to

        try:
            deadline = time.monotonic() + self.timeout_s
            while not self._halt.is_set() and time.monotonic() < deadline:
                if self.when():
                    pids = sorted(a["Pid"] for a in state.actors().values()
                                  if a.get("ActorClassName") == self.class_name and a.get("State") == "ALIVE"
                                  and a.get("Pid"))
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
