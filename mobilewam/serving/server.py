"""Websocket policy server: one policy, many robot clients, one inference at a time.

* ``ws://HOST:PORT/`` speaks :mod:`mobilewam.serving.protocol` (msgpack frames); ``GET /healthz`` on the same
  port answers plain HTTP (``process_request``), without a token, and reveals only liveness.
* Binds to 127.0.0.1 by default. Any other bind address needs a token (``Authorization: Bearer <token>`` at
  the handshake, compared in constant time); a handshake without it gets HTTP 401.
* Malformed requests get an ``error`` reply and the connection keeps serving; oversize frames beyond the
  hard cap (4x the payload limit) close that one connection with 1009, never the server.
* The policy runs in a single worker thread (a FIFO queue of at most ``max_queue`` requests), so the event
  loop keeps answering other clients, pings and health checks while a cycle runs; request decoding (JPEG)
  runs in a small separate pool.

This module imports no torch: the policy object is passed in (see ``jobs.serve``).
"""
from __future__ import annotations

import asyncio
import hmac
import ipaddress
import json
import logging
import socket
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from http import HTTPStatus
from typing import Any

import numpy as np
from websockets.asyncio.server import ServerConnection, serve
from websockets.exceptions import ConnectionClosed

from mobilewam.serving import protocol as P
from mobilewam.types import Observation

log = logging.getLogger("mobilewam.serving")

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
HEALTH_PATH = "/healthz"
MIN_TOKEN_CHARS = 8


# ---------------------------------------------------------------------------------------------- auth


def is_loopback_host(host: str) -> bool:
    """True only if every address ``host`` names is a loopback address ("" and 0.0.0.0 / :: are not)."""
    if host in ("", "0.0.0.0", "::"):
        return False
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        pass  # not an IP literal: resolve the name (local resolver only, /etc/hosts on this machine)
    try:
        infos = socket.getaddrinfo(host, None, proto=socket.IPPROTO_TCP)
    except socket.gaierror as e:
        raise ValueError(f"cannot resolve bind host {host!r}: {e}") from e
    return bool(infos) and all(ipaddress.ip_address(i[4][0].split("%")[0]).is_loopback for i in infos)


def token_required(host: str, require_token: bool = False) -> bool:
    """The auth rule: a token is required unless the server is bound to loopback (or asked to require one)."""
    return bool(require_token) or not is_loopback_host(host)


def check_bind(host: str, token: str | None, require_token: bool = False) -> bool:
    """Validate (host, token) before binding; returns whether the token is enforced on every handshake."""
    if token is not None and len(token) < MIN_TOKEN_CHARS:
        raise ValueError(f"token must have at least {MIN_TOKEN_CHARS} characters")
    if token_required(host, require_token) and not token:
        why = "require_token is set" if require_token else f"host {host!r} is not a loopback address"
        raise ValueError(f"refusing to serve without a token: {why}; pass --token or set MOBILEWAM_SERVE_TOKEN")
    return bool(token)


def token_ok(headers: Any, token: str) -> bool:
    """Exactly one ``Authorization: Bearer <token>`` header, compared in constant time."""
    values = headers.get_all("Authorization") if headers is not None else []
    if len(values) != 1:
        return False
    return hmac.compare_digest(values[0].encode("utf-8", "replace"), f"Bearer {token}".encode())


# ---------------------------------------------------------------------------------------------- server


@dataclass
class ServerStats:
    requests: int = 0
    errors: dict[str, int] = field(default_factory=dict)
    connections: int = 0
    open_connections: int = 0


class PolicyServer:
    """Serve ``policy`` (any object with ``infer(obs, seed=) -> PolicyOutput`` and ``metadata``)."""

    def __init__(self, policy: Any, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, *,
                 token: str | None = None, require_token: bool = False, limits: P.Limits | None = None,
                 max_queue: int = 16):
        self.enforce_token = check_bind(host, token, require_token)
        if max_queue < 1:
            raise ValueError("max_queue must be >= 1")
        self.policy, self.host, self.port = policy, host, port
        self._token = token
        self.limits = limits or P.Limits()
        self.max_queue = max_queue
        meta = dict(getattr(policy, "metadata", {}) or {})
        self.metadata = meta
        self._state_dim = meta.get("state_dim")  # pins obs.state; image sizes are free (the policy resizes)
        self.stats = ServerStats()
        self._pending = 0
        self._policy_pool: ThreadPoolExecutor | None = None
        self._decode_pool: ThreadPoolExecutor | None = None
        self._stop: asyncio.Event | None = None
        self._loop: asyncio.AbstractEventLoop | None = None

    # ---- handshake: /healthz and token check
    def _process_request(self, connection: ServerConnection, request):
        path = request.path.split("?", 1)[0]
        if path == HEALTH_PATH:
            body = json.dumps({"status": "ok", "protocol": P.PROTOCOL_VERSION, "pending": self._pending})
            resp = connection.respond(HTTPStatus.OK, body + "\n")
            resp.headers["Content-Type"] = "application/json"
            return resp
        if self.enforce_token and not token_ok(request.headers, self._token):
            log.warning("rejected handshake from %s: missing or invalid token", connection.remote_address)
            self._count_error("unauthorized")
            return connection.respond(HTTPStatus.UNAUTHORIZED,
                                      "missing or invalid token: send 'Authorization: Bearer <token>'\n")
        return None

    def _hello(self) -> bytes:
        meta = {**self.metadata, "protocol": P.PROTOCOL_VERSION, "image_formats": list(P.IMAGE_FORMATS),
                "max_message_bytes": self.limits.max_message_bytes}
        return P.encode_metadata(meta, kind="hello")

    def _count_error(self, code: str) -> None:
        self.stats.errors[code] = self.stats.errors.get(code, 0) + 1

    # ---- one connection
    async def _handler(self, connection: ServerConnection) -> None:
        self.stats.connections += 1
        self.stats.open_connections += 1
        try:
            await connection.send(self._hello())
            async for message in connection:
                await connection.send(await self._reply(message, connection.remote_address))
        except ConnectionClosed as e:
            log.info("connection %s closed: %s", connection.remote_address, e)
        finally:
            self.stats.open_connections -= 1

    async def _reply(self, message: Any, peer: Any) -> bytes:
        t0 = time.perf_counter()
        loop = asyncio.get_running_loop()
        try:
            req = await loop.run_in_executor(self._decode_pool, self._decode, message)
        except P.ProtocolError as e:
            rid = getattr(e, "request_id", None)
            log.warning("bad request %s from %s: [%s] %s", rid, peer, e.code, e)
            self._count_error(e.code)
            return P.encode_error(e.code, str(e), rid)
        except Exception as e:  # a bug in decoding, not the client's fault: report it, keep serving
            log.exception("failed to decode a request from %s", peer)
            self._count_error(P.INTERNAL)
            return P.encode_error(P.INTERNAL, f"server failed to decode the request: {type(e).__name__}: {e}")
        if isinstance(req, P.MetadataRequest):
            return P.encode_metadata(self.metadata, req.request_id)
        if self._pending >= self.max_queue:
            self._count_error(P.BUSY)
            return P.encode_error(P.BUSY, f"{self._pending} requests queued (max {self.max_queue}); retry later",
                                  req.request_id)
        t_decoded = time.perf_counter()
        self._pending += 1
        try:
            out, queue_ms = await loop.run_in_executor(self._policy_pool, self._infer, req.obs, req.seed,
                                                       t_decoded)
            actions = np.asarray(out.actions, dtype=np.float32)
            if actions.ndim != 2:
                raise RuntimeError(f"policy returned actions of shape {actions.shape}, expected (H, d_a)")
        except Exception as e:  # the policy failed on this request: report it, keep serving
            log.exception("policy failed on request %s from %s", req.request_id, peer)
            self._count_error(P.INTERNAL)
            return P.encode_error(P.INTERNAL, f"policy raised {type(e).__name__}: {e}", req.request_id)
        finally:
            self._pending -= 1
        self.stats.requests += 1
        timing = {"decode": (t_decoded - t0) * 1e3, "queue": queue_ms}
        timing.update({("policy_total" if k == "total" else k): float(v) for k, v in (out.timing_ms or {}).items()})
        timing["server_total"] = (time.perf_counter() - t0) * 1e3
        return P.encode_result(actions, timing, req.request_id)

    def _decode(self, message: Any) -> P.InferRequest | P.MetadataRequest:
        try:
            return P.decode_request(message, self.limits, state_dim=self._state_dim)
        except P.ProtocolError as e:
            e.request_id = P.peek_request_id(message) if len(message) <= self.limits.max_message_bytes else None
            raise

    def _infer(self, obs: Observation, seed: int | None, t_submit: float):
        t_start = time.perf_counter()
        return self.policy.infer(obs, seed=seed), (t_start - t_submit) * 1e3

    # ---- lifecycle
    async def serve_forever(self, on_ready: Any = None) -> None:
        """Run until :meth:`stop`. ``on_ready(port)`` is called once the socket is bound."""
        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        self._policy_pool = ThreadPoolExecutor(1, thread_name_prefix="policy")
        self._decode_pool = ThreadPoolExecutor(2, thread_name_prefix="decode")
        try:
            async with serve(self._handler, self.host, self.port, process_request=self._process_request,
                             max_size=4 * self.limits.max_message_bytes, compression=None,
                             ping_interval=20, ping_timeout=60) as ws_server:
                self.port = ws_server.sockets[0].getsockname()[1]
                log.info("serving %s on ws://%s:%d (token %s)", self.metadata.get("preset", "policy"), self.host,
                         self.port, "required" if self.enforce_token else "not required")
                if on_ready is not None:
                    on_ready(self.port)
                await self._stop.wait()
        finally:
            self._policy_pool.shutdown(wait=True)
            self._decode_pool.shutdown(wait=True)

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


def dummy_observation(metadata: dict, seed: int = 0) -> Observation:
    """A random observation sized for the policy (warm-up, benchmarks): each view fills half the composite."""
    rng = np.random.default_rng(seed)
    h, w = view_hw(metadata)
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
