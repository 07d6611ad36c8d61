"""A real single-node Ray cluster for tests: `ray start --head --block` on loopback, stopped by process id.

* loopback only: node IP 127.0.0.1 (RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 keeps Ray from picking the machine's
  outward address), dashboard / job API on 127.0.0.1, every port chosen free;
* Ray 2.61 token auth: a fresh token file for this cluster (RAY_AUTH_TOKEN_PATH), passed to `ray job` too;
* its own short --temp-dir (unix socket paths must stay short), removed at the end;
* stopping never uses `ray stop` (that would kill other people's Ray on this machine): SIGTERM to the
  `ray start --block` process, then SIGKILL to whatever is left in its session (found by session id).
"""
from __future__ import annotations

import os
import secrets
import shutil
import signal
import socket
import subprocess
import tempfile
import time
import urllib.request
from dataclasses import dataclass
from pathlib import Path


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def session_pids(sid: int) -> list[int]:
    """Processes whose session id is ``sid`` (the head started with start_new_session)."""
    pids = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
        except OSError:  # the process exited while we looked
            continue
        fields = stat.rsplit(")", 1)[1].split()  # after "pid (comm)": state ppid pgrp session ...
        if int(fields[3]) == sid and fields[0] != "Z":
            pids.append(int(entry))
    return pids


def kill_session(proc: subprocess.Popen) -> None:
    """SIGKILL every process of ``proc``'s session (it was started with start_new_session), then reap ``proc``."""
    for pid in session_pids(proc.pid):
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:  # exited between the scan and the kill
            continue
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()


@dataclass
class RayHead:
    address: str  # job API, e.g. http://127.0.0.1:PORT
    gcs_address: str
    env: dict[str, str]  # environment for `ray job ...` / JobSubmissionClient subprocesses
    temp_dir: Path
    log: Path
    proc: subprocess.Popen

    @classmethod
    def start(cls, num_cpus: int = 2, timeout: float = 120.0) -> "RayHead":
        temp_dir = Path(tempfile.mkdtemp(prefix="mwray-", dir="/tmp"))
        token = temp_dir / "auth_token"
        token.write_text(secrets.token_hex(32))
        token.chmod(0o600)
        env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_ADDRESS")}
        env.update(RAY_AUTH_TOKEN_PATH=str(token), RAY_USAGE_STATS_ENABLED="0", HF_HUB_OFFLINE="1",
                   RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER="0", PYTHONUNBUFFERED="1")
        gcs, dash = free_port(), free_port()
        worker_lo = 20000 + secrets.randbelow(20000)
        cmd = ["ray", "start", "--head", "--block", "--disable-usage-stats",
               "--node-ip-address", "127.0.0.1", "--port", str(gcs), "--num-cpus", str(num_cpus),
               "--include-dashboard", "true", "--dashboard-host", "127.0.0.1", "--dashboard-port", str(dash),
               "--ray-client-server-port", str(free_port()), "--dashboard-agent-listen-port", str(free_port()),
               "--dashboard-agent-grpc-port", str(free_port()), "--metrics-export-port", str(free_port()),
               "--runtime-env-agent-port", str(free_port()), "--node-manager-port", str(free_port()),
               "--object-manager-port", str(free_port()), "--min-worker-port", str(worker_lo),
               "--max-worker-port", str(worker_lo + 200), "--temp-dir", str(temp_dir / "ray")]
        log = temp_dir / "head.log"
        with open(log, "w") as f:
            proc = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, env=env, start_new_session=True)
        head = cls(f"http://127.0.0.1:{dash}", f"127.0.0.1:{gcs}", env, temp_dir, log, proc)
        try:
            head._wait_ready(token.read_text(), timeout)
        except BaseException:
            head.stop()
            raise
        return head

    def _wait_ready(self, token: str, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        req = urllib.request.Request(f"{self.address}/api/version", headers={"Authorization": f"Bearer {token}"})
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"ray start exited with {self.proc.returncode}:\n{self.log_tail()}")
            try:
                with urllib.request.urlopen(req, timeout=2) as r:
                    if r.status == 200:
                        return
            except OSError:  # not listening yet (connection refused / reset / 5xx)
                time.sleep(0.5)
        raise TimeoutError(f"Ray job API at {self.address} not ready after {timeout}s:\n{self.log_tail()}")

    def log_tail(self, n: int = 40) -> str:
        return "\n".join(self.log.read_text(errors="replace").splitlines()[-n:]) if self.log.exists() else ""

    def submit(self, entrypoint: list[str], cwd: Path, runtime_env: str = "jobs/runtime_env.yaml",
               timeout: float = 300.0) -> subprocess.CompletedProcess:
        """The real `ray job submit` (waits for the job and streams its logs)."""
        cmd = ["ray", "job", "submit", "--address", self.address, "--working-dir", ".",
               "--runtime-env", runtime_env, "--", *entrypoint]
        return subprocess.run(cmd, cwd=cwd, env=self.env, capture_output=True, text=True, timeout=timeout)

    def stop(self, grace: float = 30.0) -> None:
        sid = self.proc.pid
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + grace
        while session_pids(sid) and time.monotonic() < deadline:
            time.sleep(0.5)
        kill_session(self.proc)
        shutil.rmtree(self.temp_dir, ignore_errors=True)
