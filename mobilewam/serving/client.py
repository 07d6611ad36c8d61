"""Light robot-side client of the policy server: numpy + websockets + msgpack (simplejpeg only for JPEG). No torch.

    with PolicyClient("ws://10.0.0.5:8765", token=os.environ["MOBILEWAM_SERVE_TOKEN"]) as client:
        buffer = ActionChunkBuffer(client)            # executes H = 4 actions per request
        while running:
            robot.apply(buffer.next_action(robot.observe))   # observe() is called only when a new chunk is due

Connecting retries ``connect_retries`` times with exponential backoff (refused, timed out, busy); a connection
found closed at the start of a call is re-opened transparently (the call's observation is fresh); a connection
lost *during* a call raises ``ConnectionLost`` (the observation may be stale by the time a new connection is
up: the caller decides) and the next call reconnects. Every failure is one typed ``ClientError`` (below).
Result chunks are checked here too (finite, the announced shape and action bounds) before they are returned.
See ``examples/robot_loop.py`` for a loop that holds the robot while the server is away.
"""
from __future__ import annotations

import http.client
import inspect
import json
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidStatus
from websockets.protocol import State
from websockets.sync.client import connect

from mobilewam.serving import protocol as P
from mobilewam.serving.guard import ActionBounds, GuardViolation
from mobilewam.types import Observation

# websockets >= 17 wants connect() as a context manager unless legacy=True; older releases lack the flag
_CONNECT_KW = {"legacy": True} if "legacy" in inspect.signature(connect).parameters else {}
# hello fields that must not change across a reconnect (a different policy behind the same URL)
IDENTITY_KEYS = ("protocol", "preset", "horizon", "action_dim", "state_dim", "image_hw", "action_bounds")


class ClientError(Exception):
    """Base of every failure the client raises."""


class ConnectRefused(ClientError, ConnectionRefusedError):
    """Nobody accepted the connection (server down or unreachable), after the retries."""


class RequestTimeout(ClientError, TimeoutError):
    """No handshake or no reply within the timeout (the connection is kept; a late reply is discarded)."""


class AuthError(ClientError, ConnectionError):
    """The server refused the handshake (HTTP 401): missing or wrong token. Never retried."""


class ConnectionLost(ClientError, ConnectionError):
    """The connection closed during a call (server gone, idle close, or a frame over the server's size cap:
    code 1009). The next call reconnects."""


class ProtocolViolation(ClientError):
    """The server's frames do not follow the protocol, or a reconnect found a different policy."""


class ServerError(ClientError):
    """The server answered a request with an error reply; the connection stays usable."""

    def __init__(self, code: str, message: str, request_id: int | None = None):
        super().__init__(f"[{code}] {message}")
        self.code, self.message, self.request_id = code, message, request_id


class RequestRejected(ServerError):
    """bad_request, too_large, unsupported_version, out_of_range: this observation will not be served."""


class ServerBusy(ServerError):
    """busy: the server's queue, this connection's in-flight limit or its connection limit is full; retry."""


class PolicyError(ServerError):
    """internal (the policy raised) or unsafe_output (non-finite / out-of-bounds actions, withheld)."""


_BY_CODE = {P.BUSY: ServerBusy, P.INTERNAL: PolicyError, P.UNSAFE_OUTPUT: PolicyError}


def server_error(code: str, message: str, request_id: int | None = None) -> ServerError:
    return _BY_CODE.get(code, RequestRejected)(code, message, request_id)


@dataclass
class ChunkResult:
    actions: np.ndarray  # (H, d_a) float32, robot units; finite and inside the announced bounds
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
                 connect_retries: int = 3, backoff_s: float = 0.25, max_backoff_s: float = 2.0,
                 max_reply_bytes: int = 16 * 2**20, connect_now: bool = True):
        if image_format not in P.IMAGE_FORMATS:
            raise ValueError(f"image_format must be one of {P.IMAGE_FORMATS}, got {image_format!r}")
        if connect_retries < 0 or backoff_s < 0 or max_backoff_s < backoff_s:
            raise ValueError("need connect_retries >= 0 and 0 <= backoff_s <= max_backoff_s")
        self.url, self.image_format, self.jpeg_quality, self.timeout = url, image_format, jpeg_quality, timeout
        self.open_timeout, self.max_reply_bytes = open_timeout, max_reply_bytes
        self.connect_retries, self.backoff_s, self.max_backoff_s = connect_retries, backoff_s, max_backoff_s
        self._headers = {"Authorization": f"Bearer {token}"} if token else None
        self._ws = None
        self.metadata: dict[str, Any] = {}
        self.bounds: ActionBounds | None = None
        self.connects = 0  # successful handshakes (1 + reconnects)
        self._next_id = 1
        if connect_now:
            self.connect()

    # ---- connection
    @property
    def connected(self) -> bool:
        return self._ws is not None and self._ws.protocol.state is State.OPEN

    def connect(self) -> None:
        """Open a connection, retrying refused / timed-out / busy attempts with exponential backoff."""
        delay = self.backoff_s
        for attempt in range(self.connect_retries + 1):
            try:
                self._connect_once()
                return
            except (ConnectRefused, RequestTimeout, ServerBusy):
                if attempt == self.connect_retries:
                    raise
            time.sleep(delay)
            delay = min(2 * delay, self.max_backoff_s)

    def _connect_once(self) -> None:
        self._drop()
        try:
            ws = connect(self.url, additional_headers=self._headers, compression=None, proxy=None,
                         open_timeout=self.open_timeout, max_size=self.max_reply_bytes, ping_timeout=self.timeout,
                         **_CONNECT_KW)
        except InvalidStatus as e:
            status = e.response.status_code
            body = e.response.body.decode("utf-8", "replace").strip()[:200] if e.response.body else ""
            if status == 401:
                raise AuthError(f"{self.url} refused the connection (401): {body}") from None
            if status == 503:
                raise ServerBusy(P.BUSY, f"{self.url}: {body}") from None
            raise ProtocolViolation(f"{self.url} refused the websocket handshake with HTTP {status}: {body}") \
                from None
        except TimeoutError as e:
            raise RequestTimeout(f"{self.url}: no websocket handshake within {self.open_timeout} s") from e
        except InvalidHandshake as e:
            raise ProtocolViolation(f"{self.url}: invalid websocket handshake ({e})") from None
        except OSError as e:  # refused, reset, unreachable, name resolution
            raise ConnectRefused(f"cannot connect to {self.url}: {e.strerror or e}") from None
        self._ws = ws
        try:
            hello = self._recv_reply()
        except ClientError:
            self._drop()
            raise
        if not isinstance(hello, dict):
            self._drop()
            raise ProtocolViolation(f"{self.url} did not greet with metadata, got {type(hello).__name__}")
        if self.metadata:
            changed = [k for k in IDENTITY_KEYS if hello.get(k) != self.metadata.get(k)]
            if changed:
                self._drop()
                raise ProtocolViolation(f"{self.url} now serves a different policy (changed: {changed}); "
                                        "make a new client to accept it")
        try:
            self.bounds = ActionBounds.from_wire(hello["action_bounds"]) if hello.get("action_bounds") else None
        except ValueError as e:
            self._drop()
            raise ProtocolViolation(f"{self.url}: bad action_bounds in hello ({e})") from None
        self.metadata = hello
        self.connects += 1

    def _drop(self) -> None:
        ws, self._ws = self._ws, None
        if ws is not None:
            ws.close()

    # ---- requests
    def infer(self, head_rgb: np.ndarray, wrist_rgb: np.ndarray, state: np.ndarray, instruction: str, *,
              seed: int | None = None) -> ChunkResult:
        return self.infer_obs(Observation(head_rgb, wrist_rgb, state, instruction), seed=seed)

    def infer_obs(self, obs: Observation, *, seed: int | None = None) -> ChunkResult:
        t0 = time.perf_counter()
        if not self.connected:
            self.connect()  # found closed before this call: transparent, this observation is fresh
        rid = self._take_id()
        frame = P.encode_infer_request(obs, seed=seed, request_id=rid, image_format=self.image_format,
                                       jpeg_quality=self.jpeg_quality)
        reply = self._roundtrip(frame, rid)
        if not isinstance(reply, P.InferResult):
            self._drop()
            raise ProtocolViolation(f"expected a result for request {rid}, got {type(reply).__name__}")
        self._check_actions(reply.actions, rid)
        return ChunkResult(reply.actions, reply.timing_ms, (time.perf_counter() - t0) * 1e3, rid)

    def _check_actions(self, actions: np.ndarray, rid: int) -> None:
        """Defence in depth: the server withholds such chunks already; a robot must never execute one."""
        horizon, dim = self.metadata.get("horizon"), self.metadata.get("action_dim")
        try:
            if (horizon and actions.shape[0] != horizon) or (dim and actions.shape[1] != dim):
                raise GuardViolation(f"actions of shape {list(actions.shape)}, the server announced "
                                     f"[{horizon}, {dim}]")
            if self.bounds is not None:
                self.bounds.check(actions, "actions")
            elif not np.all(np.isfinite(actions)):
                raise GuardViolation("actions contain NaN or inf")
        except GuardViolation as e:
            raise PolicyError(P.UNSAFE_OUTPUT, f"result refused by the client: {e}", rid) from None

    def get_metadata(self) -> dict:
        if not self.connected:
            self.connect()
        rid = self._take_id()
        reply = self._roundtrip(P.encode_metadata_request(rid), rid)
        if not isinstance(reply, dict):
            raise ProtocolViolation(f"expected metadata, got {type(reply).__name__}")
        return reply

    def send_raw(self, frame: bytes | str) -> Any:
        """Send an arbitrary frame and return the decoded reply (protocol tests, debugging)."""
        if not self.connected:
            self.connect()
        self._send(frame)
        return self._recv_reply()

    # ---- plumbing
    def _take_id(self) -> int:
        rid = self._next_id
        self._next_id += 1
        return rid

    def _roundtrip(self, frame: bytes, rid: int) -> Any:
        limit = self.metadata.get("max_message_bytes")
        if isinstance(limit, int) and len(frame) > limit:
            raise RequestRejected(P.TOO_LARGE, f"request of {len(frame)} bytes exceeds the server's limit of "
                                               f"{limit} bytes (not sent)", rid)
        self._send(frame)
        while True:
            reply = self._recv_reply()
            got = getattr(reply, "request_id", rid)
            if isinstance(got, int) and got < rid:
                continue  # a late reply to a request that timed out earlier
            if isinstance(reply, P.ErrorReply):
                raise server_error(reply.code, reply.message, reply.request_id)
            return reply

    def _send(self, frame: bytes | str) -> None:
        try:
            self._ws.send(frame)
        except ConnectionClosed as e:
            self._drop()
            raise ConnectionLost(f"connection to {self.url} closed: {_close_reason(e)}") from None

    def _recv_reply(self) -> Any:
        try:
            data = self._ws.recv(timeout=self.timeout)
        except ConnectionClosed as e:
            self._drop()
            raise ConnectionLost(f"connection to {self.url} closed: {_close_reason(e)}") from None
        except TimeoutError:
            raise RequestTimeout(f"no reply from {self.url} within {self.timeout} s") from None
        try:
            return P.decode_reply(data)
        except P.ProtocolError as e:
            self._drop()
            raise ProtocolViolation(f"{self.url} sent a frame that is not protocol: {e}") from None

    def close(self) -> None:
        self._drop()

    def __enter__(self) -> "PolicyClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _close_reason(e: ConnectionClosed) -> str:
    rcvd = e.rcvd
    if rcvd is None:
        return "no close frame (network error or server gone)"
    hint = " (message too big for the server)" if rcvd.code == 1009 else ""
    return f"code {rcvd.code} {P.quote(rcvd.reason, 60)}{hint}"


def healthz(host: str = "127.0.0.1", port: int = 8765, timeout: float = 5.0) -> dict:
    """GET /healthz on the server's port (plain HTTP, no token needed)."""
    conn = http.client.HTTPConnection(host, port, timeout=timeout)
    try:
        conn.request("GET", "/healthz")
        resp = conn.getresponse()
        body = resp.read(4096).decode("utf-8", "replace")
    finally:
        conn.close()
    if resp.status != 200:
        raise ConnectionError(f"healthz on {host}:{port} answered HTTP {resp.status}: {body.strip()[:200]}")
    return json.loads(body)


class ActionChunkBuffer:
    """Executes ``execute_steps`` actions of each chunk (default: the policy horizon H = 4), then replans.

    ``next_action(observe)`` returns one (d_a,) action per control step; it calls ``observe()`` (which returns an
    Observation) and requests a new chunk only when the buffer is empty, as in the paper's deployment.
    ``max_age_s``: actions of a chunk whose observation is older than this are dropped, never executed (a
    paused loop, a slow reply); ``reset()`` drops them explicitly (call it whenever the robot was held).
    """

    def __init__(self, client: PolicyClient, execute_steps: int | None = None, seed: int | None = None,
                 max_age_s: float | None = None):
        horizon = int(client.metadata.get("horizon", 0) or 0)
        self.execute_steps = int(execute_steps if execute_steps is not None else horizon)
        if self.execute_steps < 1:
            raise ValueError("execute_steps must be >= 1 (the server metadata gave no horizon)")
        if horizon and self.execute_steps > horizon:
            raise ValueError(f"execute_steps={self.execute_steps} exceeds the policy horizon {horizon}")
        if max_age_s is not None and not max_age_s > 0:
            raise ValueError(f"max_age_s must be > 0, got {max_age_s}")
        self.client, self.seed, self.max_age_s = client, seed, max_age_s
        self.requests, self.expired = 0, 0
        self.last: ChunkResult | None = None
        self.observed_at = 0.0  # time.monotonic() when the current chunk's observation was taken
        self._queue: list[np.ndarray] = []

    @property
    def pending(self) -> int:
        return len(self._queue)

    def reset(self) -> None:
        """Drop the remaining actions (new episode, the robot was held or interrupted)."""
        self._queue.clear()

    def next_action(self, observe: Callable[[], Observation]) -> np.ndarray:
        if self._queue and self.max_age_s is not None and time.monotonic() - self.observed_at > self.max_age_s:
            self._queue.clear()
            self.expired += 1
        if not self._queue:
            seed = None if self.seed is None else self.seed + self.requests
            observed_at = time.monotonic()
            result = self.client.infer_obs(observe(), seed=seed)
            if len(result.actions) < self.execute_steps:
                raise ValueError(f"server returned {len(result.actions)} actions, buffer executes "
                                 f"{self.execute_steps} per request")
            if self.max_age_s is not None and time.monotonic() - observed_at > self.max_age_s:
                self.expired += 1
                raise RequestTimeout(f"chunk {result.request_id} arrived {time.monotonic() - observed_at:.2f} s "
                                     f"after its observation (max_age_s {self.max_age_s}); dropped")
            self._queue = list(result.actions[: self.execute_steps])
            self.last, self.requests, self.observed_at = result, self.requests + 1, observed_at
        return self._queue.pop(0)
