"""Websocket policy server: one policy, many robot clients, one inference at a time, bounded in everything.

* ``ws://HOST:PORT/`` speaks :mod:`mobilewam.serving.protocol` (msgpack frames); ``GET /healthz`` on the same
  port answers plain HTTP (``process_request``), without a token, and reveals only liveness.
* Binds to 127.0.0.1 by default. Any other bind address needs a token (:mod:`mobilewam.serving.auth`).
* Bounds (``ServerConfig``; their worst case in memory: ``ServerConfig.worst_case_bytes``, docs/serving.md):
  at most ``max_connections`` websocket connections (beyond: HTTP 503 ``busy`` at the handshake); one frame of
  at most ``limits.max_message_bytes`` (beyond: close 1009); at most ``max_inflight`` requests per connection
  (beyond: a ``busy`` reply, the frame is dropped unread); at most ``max_queue`` requests waiting for the
  policy (beyond: ``busy``); an authenticated connection idle for ``idle_timeout_s`` is closed (1000).
* Malformed requests get an ``error`` reply and the connection keeps serving. States outside the checkpoint's
  range are refused (``out_of_range``); action chunks that are non-finite or outside the checkpoint's bounds
  are withheld (``unsafe_output``) - see :mod:`mobilewam.serving.guard`.
* The policy runs in a single worker thread, so the event loop keeps answering other clients, pings and
  health checks while a cycle runs; request decoding (msgpack, JPEG) runs in a small separate pool. Requests
  of a client that disconnected are dropped before they reach the policy.

This module imports no torch: the policy object is passed in (see ``jobs.serve``).
"""
from __future__ import annotations

import asyncio
import json
import logging
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from http import HTTPStatus
from typing import Any

import numpy as np
from websockets.asyncio.server import ServerConnection, serve
from websockets.exceptions import ConnectionClosed
from websockets.protocol import State

from mobilewam.serving import protocol as P
from mobilewam.serving.auth import MIN_TOKEN_CHARS, check_bind, is_loopback_host, token_ok, token_required  # noqa: F401
from mobilewam.serving.guard import DEFAULT_ACTION_MARGIN, DEFAULT_STATE_MARGIN, GuardViolation, PolicyGuard
from mobilewam.types import Observation

log = logging.getLogger("mobilewam.serving")

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
HEALTH_PATH = "/healthz"
LOGGED_BAD_REQUESTS = 3  # per connection at WARNING; the rest at DEBUG (a client cannot flood the log)
CLOSE_TIMEOUT_S = 2.0  # how long a closing connection waits for the client's close frame before dropping TCP
_WS_LOG = logging.getLogger("mobilewam.serving.websockets")  # websockets' own per-connection lines: DEBUG
_WS_LOG.setLevel(logging.WARNING)  # (its "connection open / closed" INFO pairs; this module logs one line each)
LOG_BUDGET = (10, 60.0)  # at most 10 WARNING lines of one kind per 60 s, all clients together; then one summary


class _LogBudget:
    """Rate limit for per-client warnings (rejected handshakes, refused connections, bad requests), so that
    reconnecting does not flood the log: ``n`` lines per kind per ``window_s``, the rest counted and reported in
    one line when the window closes."""

    def __init__(self, n: int, window_s: float):
        self.n, self.window_s = n, window_s
        self._kinds: dict[str, list] = {}  # kind -> [window start, lines logged, suppressed]

    def warn(self, kind: str, msg: str, *args) -> None:
        now = time.monotonic()
        k = self._kinds.setdefault(kind, [now, 0, 0])
        if now - k[0] >= self.window_s:
            if k[2]:
                log.warning("%d more %s in the last %.0f s (not logged one by one)", k[2], kind, now - k[0])
            k[:] = [now, 0, 0]
        if k[1] < self.n:
            k[1] += 1
            log.warning(msg, *args)
        else:
            k[2] += 1
            log.debug(msg, *args)


@dataclass
class ServerConfig:
    """Every bound of the server (defaults: docs/serving.md)."""

    limits: P.Limits = field(default_factory=P.Limits)
    max_connections: int = 8  # open websocket connections (health checks do not count)
    max_inflight: int = 2  # requests per connection being decoded / queued / run
    max_queue: int = 16  # requests waiting for or in the policy, all connections together
    idle_timeout_s: float = 120.0  # an authenticated connection without a request for this long is closed
    handshake_timeout_s: float = 10.0  # TCP connect -> websocket handshake done (slow-loris bound)
    action_margin: float = DEFAULT_ACTION_MARGIN  # see guard.py; inf = only finiteness
    state_margin: float = DEFAULT_STATE_MARGIN
    decode_threads: int = 2
    receive_queue_frames: int = 1  # websockets' receive buffer high-water mark (then TCP backpressure)

    def __post_init__(self):
        for name in ("max_connections", "max_inflight", "max_queue", "decode_threads", "receive_queue_frames"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ValueError(f"ServerConfig.{name} must be an int >= 1, got {getattr(self, name)!r}")
        for name in ("idle_timeout_s", "handshake_timeout_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"ServerConfig.{name} must be > 0, got {getattr(self, name)}")
        for name in ("action_margin", "state_margin"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"ServerConfig.{name} must be >= 0 (inf: no range check), got {getattr(self, name)}")

    def worst_case_bytes(self) -> int:
        """Upper bound of request data the server holds at once (above its idle RSS), F = max frame:
        per connection the frame being received + the receive queue (high-water + 1 frames) + ``max_inflight``
        requests (each a frame or its decoded observation, <= max(F, 2 views x 3 x max_image_pixels)); plus,
        per decode thread, the one copy msgpack makes of a frame and a request's decoded JPEG pixels."""
        F = self.limits.max_message_bytes
        pixels = 2 * 3 * self.limits.max_image_pixels
        per_conn = F * (2 + self.receive_queue_frames) + self.max_inflight * max(F, pixels)
        return self.max_connections * per_conn + self.decode_threads * (F + pixels)


@dataclass
class ServerStats:
    requests: int = 0
    errors: dict[str, int] = field(default_factory=dict)
    connections: int = 0
    open_connections: int = 0


class _Conn:
    """Per-connection state shared by its reader and its request tasks (event-loop thread only, except
    ``closed``, which the policy thread reads)."""

    def __init__(self, ws: ServerConnection):
        self.ws, self.peer = ws, ws.remote_address
        self.inflight, self.bad_requests, self.closed = 0, 0, False
        self.last_active = time.monotonic()


class _Dropped(Exception):
    """The request's client went away before the policy got to it."""


class PolicyServer:
    """Serve ``policy`` (any object with ``infer(obs, seed=) -> PolicyOutput`` and ``metadata``; bounds come from
    its ``norm`` when it has one, see guard.py)."""

    def __init__(self, policy: Any, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, *,
                 token: str | None = None, require_token: bool = False, config: ServerConfig | None = None,
                 limits: P.Limits | None = None, max_queue: int | None = None):
        self.enforce_token = check_bind(host, token, require_token)
        cfg = config or ServerConfig()
        if limits is not None or max_queue is not None:  # shorthands for the two most tuned bounds
            cfg = ServerConfig(**{**cfg.__dict__, **({"limits": limits} if limits is not None else {}),
                                  **({"max_queue": max_queue} if max_queue is not None else {})})
        self.config, self.limits = cfg, cfg.limits
        self.policy, self.host, self.port = policy, host, port
        self._token = token
        self.metadata = dict(getattr(policy, "metadata", {}) or {})
        self._state_dim = self.metadata.get("state_dim")  # pins obs.state; image sizes are free (policy resizes)
        self.guard = PolicyGuard.for_policy(policy, cfg.action_margin, cfg.state_margin)
        self.stats = ServerStats()
        self._pending = 0  # requests submitted to the policy thread and not finished (event-loop thread only)
        self._admitted: set[ServerConnection] = set()
        self._tasks: set[asyncio.Task] = set()  # requests being served
        self._policy_pool: ThreadPoolExecutor | None = None
        self._decode_pool: ThreadPoolExecutor | None = None
        self._stop: asyncio.Event | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._log = _LogBudget(*LOG_BUDGET)

    # ---- handshake: /healthz, token, connection limit
    def _process_request(self, connection: ServerConnection, request):
        path = request.path.split("?", 1)[0]
        if path == HEALTH_PATH:
            body = json.dumps({"status": "ok", "protocol": P.PROTOCOL_VERSION, "pending": self._pending})
            resp = connection.respond(HTTPStatus.OK, body + "\n")
            resp.headers["Content-Type"] = "application/json"
            return resp
        if self.enforce_token and not token_ok(request.headers, self._token):
            self._log.warn("rejected handshakes", "rejected handshake from %s: missing or invalid token",
                           connection.remote_address)
            self._count_error("unauthorized")
            return connection.respond(HTTPStatus.UNAUTHORIZED,
                                      "missing or invalid token: send 'Authorization: Bearer <token>'\n")
        # handshakes that failed, and connections already closing (their close handshake may wait for a stuck
        # client up to CLOSE_TIMEOUT_S; their handler is done, so they no longer hold a slot)
        self._admitted = {c for c in self._admitted if c.state in (State.CONNECTING, State.OPEN)}
        if len(self._admitted) >= self.config.max_connections:
            self._count_error(P.BUSY)
            self._log.warn("refused connections", "refused a connection from %s: %d open (max %d)",
                           connection.remote_address, len(self._admitted), self.config.max_connections)
            resp = connection.respond(HTTPStatus.SERVICE_UNAVAILABLE,
                                      f"busy: {len(self._admitted)} connections open (max "
                                      f"{self.config.max_connections}); retry later\n")
            resp.headers["Retry-After"] = "1"
            return resp
        self._admitted.add(connection)
        return None

    def wire_metadata(self) -> dict:
        """What ``hello`` and every ``metadata`` reply carry: the policy's metadata, the protocol, the limits, the
        action bounds a client can check results against and the state bounds its observations must keep to."""
        return {**self.metadata, "protocol": P.PROTOCOL_VERSION, "image_formats": list(P.IMAGE_FORMATS),
                "max_message_bytes": self.limits.max_message_bytes, "limits": self.limits.to_wire(),
                "max_inflight": self.config.max_inflight,
                "action_bounds": self.guard.actions.to_wire() if self.guard.actions is not None else None,
                "state_bounds": self.guard.state.to_wire() if self.guard.state is not None else None}

    def _count_error(self, code: str) -> None:
        self.stats.errors[code] = self.stats.errors.get(code, 0) + 1

    # ---- one connection: a reader that hands each frame to a task (at most max_inflight at a time)
    async def _handler(self, ws: ServerConnection) -> None:
        conn = _Conn(ws)
        self.stats.connections += 1
        self.stats.open_connections += 1
        try:
            await ws.send(self._hello_frame)
            while True:
                try:
                    idle = self.config.idle_timeout_s
                    wait = idle if conn.inflight else idle - (time.monotonic() - conn.last_active)
                    message = await asyncio.wait_for(ws.recv(), max(wait, 0.01))
                except TimeoutError:
                    if conn.inflight or time.monotonic() - conn.last_active < self.config.idle_timeout_s:
                        continue  # a request still runs, or one just finished: not idle
                    log.info("closing idle connection %s (%.0f s without a request)", conn.peer,
                             self.config.idle_timeout_s)
                    await ws.close(1000, "idle timeout")
                    break
                conn.last_active = time.monotonic()
                if conn.inflight >= self.config.max_inflight:  # dropped unread: its id is not known
                    self._count_error(P.BUSY)
                    await ws.send(P.encode_error(P.BUSY, f"{conn.inflight} requests of this connection in flight "
                                                         f"(max {self.config.max_inflight})"))
                    continue
                conn.inflight += 1
                task = asyncio.create_task(self._serve_one(conn, [message]))
                del message  # the task owns the frame now (and drops it once decoded)
                self._tasks.add(task)  # a strong reference until it ends (the loop keeps only weak ones)
                task.add_done_callback(self._tasks.discard)
        except ConnectionClosed as e:
            log.info("connection %s closed: %s", conn.peer, P.quote(str(e), 120))  # the reason is client text
        finally:
            conn.closed = True
            self._admitted.discard(ws)
            self.stats.open_connections -= 1
            if conn.bad_requests > LOGGED_BAD_REQUESTS:
                log.warning("connection %s sent %d bad requests in all", conn.peer, conn.bad_requests)

    async def _serve_one(self, conn: _Conn, box: list) -> None:
        try:
            reply = await self._reply(conn, box)
        finally:
            conn.inflight -= 1
            conn.last_active = time.monotonic()
        if reply is not None and not conn.closed:
            try:
                await conn.ws.send(reply)
            except ConnectionClosed:
                pass  # the client left while its request ran; the reader logs the close

    def _bad_request(self, conn: _Conn, e: P.ProtocolError) -> bytes:
        conn.bad_requests += 1
        self._count_error(e.code)
        if conn.bad_requests <= LOGGED_BAD_REQUESTS:
            self._log.warn("bad requests", "bad request %s from %s: [%s] %s%s", e.request_id, conn.peer, e.code,
                           e, " (further ones at DEBUG)" if conn.bad_requests == LOGGED_BAD_REQUESTS else "")
        else:
            log.debug("bad request %s from %s: [%s] %s", e.request_id, conn.peer, e.code, e)
        return P.encode_error(e.code, str(e), e.request_id)

    async def _reply(self, conn: _Conn, box: list) -> bytes | None:
        """The reply frame to one request frame (``box`` = [frame], emptied here so that nothing else keeps
        the frame alive once it is decoded); None when the client is gone."""
        t0 = time.perf_counter()
        message = box.pop()
        try:
            req = await asyncio.wrap_future(self._decode_pool.submit(self._decode, message))
        except P.ProtocolError as e:
            return self._bad_request(conn, e)
        except Exception as e:  # a bug in decoding, not the client's fault: report it, keep serving
            log.exception("failed to decode a request from %s", conn.peer)
            self._count_error(P.INTERNAL)
            return P.encode_error(P.INTERNAL, f"server failed to decode the request: {type(e).__name__}")
        del message  # the frame's bytes: raw images now live in the unpacked payloads, JPEGs as pixels
        if isinstance(req, P.MetadataRequest):
            return P.encode_metadata(self._wire_meta, req.request_id)
        if self._pending >= self.config.max_queue:
            self._count_error(P.BUSY)
            return P.encode_error(P.BUSY, f"{self._pending} requests queued (max {self.config.max_queue}); "
                                          "retry later", req.request_id)
        t_decoded = time.perf_counter()
        self._pending += 1
        fut = self._policy_pool.submit(self._infer, conn, req.obs, req.seed, t_decoded)
        fut.add_done_callback(lambda _: self._loop.call_soon_threadsafe(self._release))  # when it really ends
        try:
            out, queue_ms = await asyncio.wrap_future(fut)
            actions = np.asarray(out.actions, dtype=np.float32)
            self.guard.check_actions(actions)
        except _Dropped:
            return None
        except GuardViolation as e:  # never sent as a result: the robot must not execute it
            log.error("withheld unsafe actions for request %s from %s: %s", req.request_id, conn.peer, e)
            self._count_error(P.UNSAFE_OUTPUT)
            return P.encode_error(P.UNSAFE_OUTPUT, f"policy output withheld: {e}", req.request_id)
        except Exception as e:  # the policy failed on this request: report it, keep serving
            log.exception("policy failed on request %s from %s", req.request_id, conn.peer)
            self._count_error(P.INTERNAL)
            return P.encode_error(P.INTERNAL, f"policy raised {type(e).__name__}: {str(e)[:200]}", req.request_id)
        self.stats.requests += 1
        timing = {"decode": (t_decoded - t0) * 1e3, "queue": queue_ms}
        timing.update({("policy_total" if k == "total" else k): float(v) for k, v in (out.timing_ms or {}).items()})
        timing["server_total"] = (time.perf_counter() - t0) * 1e3
        return P.encode_result(actions, timing, req.request_id)

    def _release(self) -> None:
        self._pending -= 1

    def _decode(self, message: Any) -> P.InferRequest | P.MetadataRequest:
        req = P.decode_request(message, self.limits, state_dim=self._state_dim)
        if isinstance(req, P.InferRequest):
            try:
                self.guard.check_state(req.obs.state)
            except GuardViolation as e:
                raise P.ProtocolError(str(e), P.OUT_OF_RANGE, req.request_id) from None
        return req

    def _infer(self, conn: _Conn, obs: Observation, seed: int | None, t_submit: float):
        if conn.closed:
            raise _Dropped()
        t_start = time.perf_counter()
        return self.policy.infer(obs, seed=seed), (t_start - t_submit) * 1e3

    # ---- lifecycle
    async def serve_forever(self, on_ready: Any = None) -> None:
        """Run until :meth:`stop`. ``on_ready(port)`` is called once the socket is bound."""
        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        self._wire_meta = self.wire_metadata()
        self._hello_frame = P.encode_metadata(self._wire_meta, kind="hello")
        self._policy_pool = ThreadPoolExecutor(1, thread_name_prefix="policy")
        self._decode_pool = ThreadPoolExecutor(self.config.decode_threads, thread_name_prefix="decode")
        try:
            async with serve(self._handler, self.host, self.port, process_request=self._process_request,
                             max_size=self.limits.max_message_bytes, max_queue=self.config.receive_queue_frames,
                             compression=None, open_timeout=self.config.handshake_timeout_s,
                             close_timeout=CLOSE_TIMEOUT_S, ping_interval=20, ping_timeout=60,
                             logger=_WS_LOG) as ws_server:
                self.port = ws_server.sockets[0].getsockname()[1]
                log.info("serving %s on ws://%s:%d (token %s; bounds: actions %s, state %s)",
                         self.metadata.get("preset", "policy"), self.host, self.port,
                         "required" if self.enforce_token else "not required",
                         "from the checkpoint" if self.guard.actions is not None else "finite only",
                         "from the checkpoint" if self.guard.state is not None else "finite only")
                if on_ready is not None:
                    on_ready(self.port)
                await self._stop.wait()
        finally:
            self._policy_pool.shutdown(wait=True, cancel_futures=True)
            self._decode_pool.shutdown(wait=True, cancel_futures=True)

    def stop(self) -> None:
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"


class ServerThread:
    """Run a PolicyServer in a background thread (tests, benchmarks, notebooks)."""

    def __init__(self, server: PolicyServer, start_timeout: float = 30.0):
        self.server = server
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="policy-server", daemon=True)
        self._thread.start()
        if not self._ready.wait(start_timeout):
            raise TimeoutError(f"policy server did not start within {start_timeout} s")
        if self._error is not None:
            raise RuntimeError(f"policy server failed to start: {self._error}") from self._error

    def _run(self) -> None:
        try:
            asyncio.run(self.server.serve_forever(on_ready=lambda port: self._ready.set()))
        except BaseException as e:  # surfaced to the starting thread by __init__
            self._error = e
            self._ready.set()
            if not isinstance(e, OSError):
                log.exception("policy server thread crashed")

    @property
    def url(self) -> str:
        return self.server.url

    def stop(self, timeout: float = 30.0) -> None:
        self.server.stop()
        self._thread.join(timeout)
        if self._thread.is_alive():
            raise TimeoutError("policy server thread did not stop")

    def __enter__(self) -> "ServerThread":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def view_hw(metadata: dict) -> tuple[int, int]:
    """(H, W) of one camera view that the policy composites without resizing: (H, W/2) of ``image_hw``."""
    h, w = metadata.get("image_hw", (128, 256))
    return int(h), int(w) // 2


def dummy_observation(metadata: dict, seed: int = 0, view: tuple[int, int] | None = None) -> Observation:
    """A random observation sized for the policy (warm-up, benchmarks): each view fills half the composite
    (or is ``view`` = (H, W)); state ~ N(0, 1)."""
    rng = np.random.default_rng(seed)
    h, w = view or view_hw(metadata)
    img = lambda: rng.integers(0, 256, (h, w, 3), dtype=np.uint8)  # noqa: E731
    state = rng.standard_normal(int(metadata["state_dim"])).astype(np.float32)
    return Observation(img(), img(), state, "pick up the apple")


def warmup(policy: Any, n: int = 1) -> list[float]:
    """Run ``n`` cycles on a dummy observation (compiles / captures GPU graphs); returns their wall times (ms)."""
    obs = dummy_observation(policy.metadata)
    times = []
    for i in range(n):
        t = time.perf_counter()
        policy.infer(obs, seed=i)
        times.append((time.perf_counter() - t) * 1e3)
    return times
