"""A real multi-node Ray cluster on one machine for tests: one `ray start --block` process per node.

Every node has its own Ray temp dir, its own custom resources and its own scratch directory (``TMPDIR`` of every
process on the node, so ``tempfile`` in a worker writes there); killing a node SIGKILLs every process of its
session and deletes its scratch, as losing a machine loses its local disk. Loopback only, free ports, a fresh
auth token per cluster; never `ray stop` (other people's Ray on this machine must survive).
"""
from __future__ import annotations

import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from ray_head import kill_session, session_pids


def free_ports(n: int) -> list[int]:
    """n distinct free loopback ports (all bound at once, so none is handed out twice)."""
    socks = []
    try:
        for _ in range(n):
            s = socket.socket()
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


@dataclass
class RayNode:
    name: str
    proc: subprocess.Popen
    scratch: Path
    temp_dir: Path
    log: Path

    def alive(self) -> bool:
        return self.proc.poll() is None

    def kill(self) -> None:
        """Lose the node: SIGKILL every process of its session, then its local disk."""
        kill_session(self.proc)
        shutil.rmtree(self.scratch, ignore_errors=True)

    def stop(self, grace: float = 20.0) -> None:
        if self.alive():
            self.proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + grace
        while session_pids(self.proc.pid) and time.monotonic() < deadline:
            time.sleep(0.3)
        self.kill()

    def log_tail(self, n: int = 30) -> str:
        return "\n".join(self.log.read_text(errors="replace").splitlines()[-n:]) if self.log.exists() else ""


@dataclass
class LocalCluster:
    """Head + worker nodes. ``env`` is the environment of the test process for `ray.init(address=gcs)`."""

    root: Path
    gcs: str
    env: dict[str, str]
    nodes: dict[str, RayNode] = field(default_factory=dict)

    @classmethod
    def start(cls, head_cpus: float = 1, head_resources: dict | None = None, timeout: float = 90) -> "LocalCluster":
        root = Path(tempfile.mkdtemp(prefix="mwc-", dir="/tmp"))
        token = root / "auth_token"
        token.write_text(secrets.token_hex(32))
        token.chmod(0o600)
        env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_ADDRESS")}
        # node death is noticed after a few missed health checks (defaults: 5 x 3 s)
        # several nodes need RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER unset or 1 (0 refuses a second node); every node
        # still binds loopback through --node-ip-address 127.0.0.1
        env.pop("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", None)
        env.update(RAY_AUTH_TOKEN_PATH=str(token), RAY_USAGE_STATS_ENABLED="0",
                   RAY_health_check_period_ms="1000", RAY_health_check_failure_threshold="3",
                   RAY_health_check_initial_delay_ms="1000", PYTHONUNBUFFERED="1")
        c = cls(root, f"127.0.0.1:{free_ports(1)[0]}", env)
        try:
            c.add_node("head", head_cpus, head_resources or {}, head=True, timeout=timeout)
        except BaseException:
            c.shutdown()
            raise
        return c

    def add_node(self, name: str, cpus: float, resources: dict, *, head: bool = False, timeout: float = 90) -> RayNode:
        scratch = self.root / f"scratch-{name}"
        temp_dir = self.root / f"ray-{name}"  # unix socket paths must stay short: /tmp/mwc-XXXX/ray-NAME
        scratch.mkdir()
        temp_dir.mkdir()
        lo = 20000 + secrets.randbelow(20000)
        resources = {**resources, f"mw_node_{name}": 1}  # names the node, so joining is observable exactly
        gcs_port = int(self.gcs.rsplit(":", 1)[1])
        ports = [p for p in free_ports(10) if p != gcs_port and not lo <= p <= lo + 100][:8]
        cmd = ["ray", "start", "--block", "--disable-usage-stats", "--node-ip-address", "127.0.0.1",
               "--num-cpus", str(cpus), "--resources", json.dumps(resources), "--temp-dir", str(temp_dir),
               "--node-manager-port", str(ports[0]), "--object-manager-port", str(ports[1]),
               "--runtime-env-agent-port", str(ports[2]), "--metrics-export-port", str(ports[3]),
               "--dashboard-agent-listen-port", str(ports[4]), "--dashboard-agent-grpc-port", str(ports[5]),
               "--min-worker-port", str(lo), "--max-worker-port", str(lo + 100)]
        if head:
            cmd += ["--head", "--port", str(gcs_port), "--include-dashboard", "false",
                    "--dashboard-port", str(ports[6]), "--ray-client-server-port", str(ports[7])]
        else:
            cmd += ["--address", self.gcs]
        env = {**self.env, "TMPDIR": str(scratch)}
        log = self.root / f"{name}.log"
        with open(log, "w") as f:
            proc = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, env=env, start_new_session=True)
        node = RayNode(name, proc, scratch, temp_dir, log)
        self.nodes[name] = node
        try:
            self._wait_joined(node, resources, timeout)
        except BaseException:
            node.stop()
            raise
        return node

    def _wait_joined(self, node: RayNode, resources: dict, timeout: float) -> None:
        """Until the GCS lists the node alive with its resources (asked by a short subprocess: no driver here;
        loopback: RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 keeps a driver on 127.0.0.1)."""
        probe = ("import ray, json, sys; ray.init(address=sys.argv[1], logging_level='ERROR'); "
                 "print(json.dumps([n['Resources'] for n in ray.nodes() if n['Alive']]))")
        env = {**self.env, "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}
        deadline, last = time.monotonic() + timeout, ""
        while time.monotonic() < deadline:
            if not node.alive():
                raise RuntimeError(f"ray start ({node.name}) exited with {node.proc.returncode}:\n{node.log_tail()}")
            try:
                r = subprocess.run(["python", "-c", probe, self.gcs], env=env, capture_output=True, text=True,
                                   timeout=60)
                last = f"probe exit {r.returncode}: {(r.stdout + r.stderr)[-500:]}"
                alive = json.loads(r.stdout.strip().splitlines()[-1]) if r.returncode == 0 else []
            except (subprocess.TimeoutExpired, ValueError, IndexError) as e:  # a busy GCS: ask again
                last, alive = f"probe failed: {e!r}", []
            if any(all(n.get(k, 0) >= v for k, v in resources.items()) for n in alive):
                return
            time.sleep(1)
        raise TimeoutError(f"node {node.name} did not join within {timeout:.0f} s ({last}):\n{node.log_tail()}")

    def shutdown(self) -> None:
        for name in reversed(list(self.nodes)):  # workers first, the head last
            self.nodes[name].stop()
        shutil.rmtree(self.root, ignore_errors=True)
