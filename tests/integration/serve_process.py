"""`python -m jobs.serve` as a real process for tests: start (waits for its ``ready:`` line), memory (RSS and
peak RSS from /proc, the peak resettable), SIGKILL / SIGTERM. Its log goes to a file (a pipe nobody drains
would block a server that logs)."""
from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


class ServeProcess:
    def __init__(self, checkpoint: Path, log_path: Path, *, port: int = 0, args: tuple[str, ...] = (),
                 start_timeout: float = 240.0):
        env = {**os.environ, "PYTHONPATH": str(ROOT), "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
        self.log_path = Path(log_path)
        self._log = open(self.log_path, "ab")
        self.proc = subprocess.Popen([sys.executable, "-m", "jobs.serve", "--checkpoint", str(checkpoint),
                                      "--port", str(port), *args], stdout=subprocess.PIPE, stderr=self._log,
                                     env=env, text=True)
        self.url = None
        deadline = time.monotonic() + start_timeout
        while self.url is None and time.monotonic() < deadline and self.proc.poll() is None:
            if select.select([self.proc.stdout], [], [], 0.5)[0]:
                line = self.proc.stdout.readline()
                if line.startswith("ready: "):
                    self.url = line.split()[1]
        if self.url is None:
            self.kill()
            raise RuntimeError(f"server did not start: {self.log_path.read_text()[-2000:]}")
        self.port = int(self.url.rsplit(":", 1)[1])

    @property
    def alive(self) -> bool:
        return self.proc.poll() is None

    def _status(self, key: str) -> int:
        for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
            if line.startswith(key + ":"):
                return int(line.split()[1]) * 1024
        raise KeyError(key)

    def rss(self) -> int:
        return self._status("VmRSS")

    def peak_rss(self) -> int:
        return self._status("VmHWM")

    def reset_peak(self) -> None:
        Path(f"/proc/{self.proc.pid}/clear_refs").write_text("5")  # VmHWM := VmRSS (Linux >= 4.0)

    def kill(self) -> None:
        if self.alive:
            self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(60)
        self._log.close()

    def stop(self) -> int:
        """SIGTERM: the server's clean shutdown; returns the exit code."""
        if self.alive:
            self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(60)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            raise
        finally:
            self._log.close()
