"""Light robot-side client of the policy server: numpy + websockets + msgpack (cv2 only for JPEG). No torch.

    with PolicyClient("ws://10.0.0.5:8765", token=os.environ["MOBILEWAM_SERVE_TOKEN"]) as client:
        buffer = ActionChunkBuffer(client)            # executes H = 4 actions per request
        while running:
            robot.apply(buffer.next_action(robot.observe))   # observe() is called only when a new chunk is due

See ``examples/robot_loop.py`` for a full loop.
"""
from __future__ import annotations

import http.client
import inspect
import json
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect

from mobilewam.serving import protocol as P
from mobilewam.types import Observation

# websockets >= 17 wants connect() as a context manager unless legacy=True; older releases lack the flag
_CONNECT_KW = {"legacy": True} if "legacy" in inspect.signature(connect).parameters else {}


class ServerError(RuntimeError):
    """The server answered a request with an error reply; the connection stays usable."""

    def __init__(self, code: str, message: str, request_id: int | None = None):
        super().__init__(f"[{code}] {message}")
        self.code, self.message, self.request_id = code, message, request_id


class AuthError(ConnectionError):
    """The server refused the handshake (HTTP 401): missing or wrong token."""


class ConnectionLost(ConnectionError):
    """The connection closed (server gone, or a frame over the server's hard size cap: code 1009)."""


@dataclass
class ChunkResult:
    actions: np.ndarray  # (H, d_a) float32, robot units
    timing_ms: dict[str, float] = field(default_factory=dict)  # server stages (decode, queue, policy..., server_total)
    roundtrip_ms: float = 0.0  # client clock: encode + send + server + receive + decode
    request_id: int = 0

    @property
    def overhead_ms(self) -> float:
        """Everything but the policy itself: encoding, transport, server decode and queueing."""
        return self.roundtrip_ms - self.timing_ms.get("policy_total", self.timing_ms.get("server_total", 0.0))


class PolicyClient:
    """A synchronous connection to ``mobilewam serve``; one request in flight at a time."""

    def __init__(self, url: str = "ws://127.0.0.1:8765", *, token: str | None = None, image_format: str = "raw",
                 jpeg_quality: int = 90, timeout: float = 60.0, open_timeout: float = 10.0,
                 max_reply_bytes: int = 16 * 2**20):
        if image_format not in P.IMAGE_FORMATS:
            raise ValueError(f"image_format must be one of {P.IMAGE_FORMATS}, got {image_format!r}")
        self.url, self.image_format, self.jpeg_quality, self.timeout = url, image_format, jpeg_quality, timeout
        headers = {"Authorization": f"Bearer {token}"} if token else None
        try:
            self._ws = connect(url, additional_headers=headers, compression=None, proxy=None,
                               open_timeout=open_timeout, max_size=max_reply_bytes, ping_timeout=timeout,
                               **_CONNECT_KW)
        except InvalidStatus as e:
            status = e.response.status_code
            body = e.response.body.decode("utf-8", "replace").strip() if e.response.body else ""
            if status == 401:
                raise AuthError(f"{url} refused the connection (401): {body}") from e
            raise ConnectionError(f"{url} refused the websocket handshake with HTTP {status}: {body}") from e
        hello = self._recv_reply()
        if not isinstance(hello, dict):
            raise ConnectionError(f"{url} did not greet with metadata, got {type(hello).__name__}")
        self.metadata: dict[str, Any] = hello
        self._next_id = 1

    # ---- requests
    def infer(self, head_rgb: np.ndarray, wrist_rgb: np.ndarray, state: np.ndarray, instruction: str, *,
              seed: int | None = None) -> ChunkResult:
        return self.infer_obs(Observation(head_rgb, wrist_rgb, state, instruction), seed=seed)

    def infer_obs(self, obs: Observation, *, seed: int | None = None) -> ChunkResult:
        t0 = time.perf_counter()
        rid = self._take_id()
        frame = P.encode_infer_request(obs, seed=seed, request_id=rid, image_format=self.image_format,
                                       jpeg_quality=self.jpeg_quality)
        reply = self._roundtrip(frame, rid)
        if not isinstance(reply, P.InferResult):
            raise ConnectionError(f"expected a result for request {rid}, got {type(reply).__name__}")
        return ChunkResult(reply.actions, reply.timing_ms, (time.perf_counter() - t0) * 1e3, rid)

    def get_metadata(self) -> dict:
        rid = self._take_id()
        reply = self._roundtrip(P.encode_metadata_request(rid), rid)
        if not isinstance(reply, dict):
            raise ConnectionError(f"expected metadata, got {type(reply).__name__}")
        return reply

    def send_raw(self, frame: bytes | str) -> Any:
        """Send an arbitrary frame and return the decoded reply (protocol tests, debugging)."""
        self._send(frame)
        return self._recv_reply()

    # ---- plumbing
    def _take_id(self) -> int:
        rid = self._next_id
        self._next_id += 1
        return rid

    def _roundtrip(self, frame: bytes, rid: int) -> Any:
        self._send(frame)
        while True:
            reply = self._recv_reply()
            got = getattr(reply, "request_id", rid)
            if isinstance(got, int) and got < rid:
                continue  # a late reply to a request that timed out earlier
            if isinstance(reply, P.ErrorReply):
                raise ServerError(reply.code, reply.message, reply.request_id)
            return reply

    def _send(self, frame: bytes | str) -> None:
        try:
            self._ws.send(frame)
        except ConnectionClosed as e:
            raise ConnectionLost(f"connection to {self.url} closed: {_close_reason(e)}") from e

    def _recv_reply(self) -> Any:
        try:
            data = self._ws.recv(timeout=self.timeout)
        except ConnectionClosed as e:
            raise ConnectionLost(f"connection to {self.url} closed: {_close_reason(e)}") from e
        except TimeoutError as e:
            raise TimeoutError(f"no reply from {self.url} within {self.timeout} s") from e
        return P.decode_reply(data)

    def close(self) -> None:
        self._ws.close()

    def __enter__(self) -> "PolicyClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _close_reason(e: ConnectionClosed) -> str:
    rcvd = e.rcvd
    if rcvd is None:
        return "no close frame (network error or server gone)"
    hint = " (message too big for the server)" if rcvd.code == 1009 else ""
    return f"code {rcvd.code} {rcvd.reason!r}{hint}"


def healthz(host: str = "127.0.0.1", port: int = 8765, timeout: float = 5.0) -> dict:
    """GET /healthz on the server's port (plain HTTP, no token needed)."""
    conn = http.client.HTTPConnection(host, port, timeout=timeout)
    try:
        conn.request("GET", "/healthz")
        resp = conn.getresponse()
        body = resp.read().decode("utf-8", "replace")
    finally:
        conn.close()
    if resp.status != 200:
        raise ConnectionError(f"healthz on {host}:{port} answered HTTP {resp.status}: {body.strip()}")
    return json.loads(body)


class ActionChunkBuffer:
    """Executes ``execute_steps`` actions of each chunk (default: the policy horizon H = 4), then replans.

    ``next_action(observe)`` returns one (d_a,) action per control step; it calls ``observe()`` (which returns an
    Observation) and requests a new chunk only when the buffer is empty, as in the paper's deployment.
    """

    def __init__(self, client: PolicyClient, execute_steps: int | None = None, seed: int | None = None):
        horizon = int(client.metadata.get("horizon", 0) or 0)
        self.execute_steps = int(execute_steps if execute_steps is not None else horizon)
        if self.execute_steps < 1:
            raise ValueError("execute_steps must be >= 1 (the server metadata gave no horizon)")
        if horizon and self.execute_steps > horizon:
            raise ValueError(f"execute_steps={self.execute_steps} exceeds the policy horizon {horizon}")
        self.client, self.seed = client, seed
        self.requests = 0
        self.last: ChunkResult | None = None
        self._queue: list[np.ndarray] = []

    @property
    def pending(self) -> int:
        return len(self._queue)

    def reset(self) -> None:
        """Drop the remaining actions (new episode, or the robot was interrupted)."""
        self._queue.clear()

    def next_action(self, observe: Callable[[], Observation]) -> np.ndarray:
        if not self._queue:
            seed = None if self.seed is None else self.seed + self.requests
            result = self.client.infer_obs(observe(), seed=seed)
            if len(result.actions) < self.execute_steps:
                raise ValueError(f"server returned {len(result.actions)} actions, buffer executes "
                                 f"{self.execute_steps} per request")
            self._queue = list(result.actions[: self.execute_steps])
            self.last, self.requests = result, self.requests + 1
        return self._queue.pop(0)
