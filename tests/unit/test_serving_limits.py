"""Connection limits (max connections -> busy, idle close + transparent reconnect, per-connection in-flight
limit, requests of departed clients dropped) and valid JPEG frames never rejected while other clients fail
handshakes and make the server log (the old fd-2 redirection read those log lines as libjpeg warnings)."""
import logging
import threading
import time

import numpy as np
import pytest
from websockets.sync.client import connect

from mobilewam.deploy_checkpoint import write_random_checkpoint
from mobilewam.policy import BasePolicy, MobileWAMPolicy
from mobilewam.serving import protocol as P
from mobilewam.serving.client import AuthError, PolicyClient, ServerBusy, healthz
from mobilewam.serving.server import PolicyServer, ServerConfig, ServerThread, dummy_observation

TOKEN = "limits-test-token"
MARGIN = 4.0  # random weights act like N(0, 1) noise: see test_serving.py


@pytest.fixture(scope="module")
def policy(tmp_path_factory):
    ckpt = write_random_checkpoint(tmp_path_factory.mktemp("limits") / "ckpt", preset="debug", seed=0)
    pol = MobileWAMPolicy.from_checkpoint(ckpt)
    pol.infer(dummy_observation(pol.metadata), seed=0)
    return pol


@pytest.fixture(scope="module")
def obs(policy):
    return dummy_observation(policy.metadata, seed=1)


class _Gated(BasePolicy):
    """The real policy behind a gate (requests deterministically in flight), counting the cycles it runs."""

    def __init__(self, inner):
        self.inner, self.metadata, self.norm = inner, inner.metadata, inner.norm
        self.gate, self.calls = threading.Event(), 0

    def infer(self, obs, *, seed=None):
        self.calls += 1
        assert self.gate.wait(60), "gate never opened"
        return self.inner.infer(obs, seed=seed)


def _wait(cond, timeout=30.0):
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, "condition not reached"
        time.sleep(0.01)


def test_connections_beyond_the_limit_get_a_typed_busy(policy, obs):
    cfg = ServerConfig(max_connections=2, action_margin=MARGIN)
    with ServerThread(PolicyServer(policy, "127.0.0.1", 0, config=cfg)) as st:
        a, b = PolicyClient(st.url), PolicyClient(st.url)
        with pytest.raises(ServerBusy, match="2 connections open"):
            PolicyClient(st.url, connect_retries=1, backoff_s=0.05)
        assert healthz("127.0.0.1", st.server.port)["status"] == "ok"  # health checks are not connections
        b.close()
        _wait(lambda: st.server.stats.open_connections == 1)
        with PolicyClient(st.url) as c:
            np.testing.assert_array_equal(c.infer_obs(obs, seed=5).actions, policy.infer(obs, seed=5).actions)
        a.close()


def test_idle_connection_is_closed_and_the_next_call_reconnects(policy, obs):
    cfg = ServerConfig(idle_timeout_s=0.5, action_margin=MARGIN)
    with ServerThread(PolicyServer(policy, "127.0.0.1", 0, config=cfg)) as st, PolicyClient(st.url) as c:
        first = c.infer_obs(obs, seed=5).actions
        _wait(lambda: not c.connected, 10)  # closed by the server after 0.5 s without a request
        # the client sees the close frame before the server's closing handshake ends and it counts the
        # connection gone: wait for that too (asserting at once raced it on a loaded machine)
        _wait(lambda: st.server.stats.open_connections == 0, 10)
        again = c.infer_obs(obs, seed=5).actions  # transparent: found closed before the call
        assert c.connects == 2
        np.testing.assert_array_equal(again, first)


def test_per_connection_inflight_limit_answers_busy(policy, obs):
    gated = _Gated(policy)
    cfg = ServerConfig(max_inflight=1, action_margin=MARGIN)
    with ServerThread(PolicyServer(gated, "127.0.0.1", 0, config=cfg)) as st, connect(st.url) as ws:
        P.decode_reply(ws.recv(timeout=30))  # hello
        ws.send(P.encode_infer_request(obs, seed=5, request_id=1))
        ws.send(P.encode_infer_request(obs, seed=6, request_id=2))  # over the limit: refused unread
        busy = P.decode_reply(ws.recv(timeout=30))
        assert isinstance(busy, P.ErrorReply) and busy.code == P.BUSY and "max 1" in busy.message
        assert busy.request_id is None
        gated.gate.set()
        res = P.decode_reply(ws.recv(timeout=60))
        assert isinstance(res, P.InferResult) and res.request_id == 1 and gated.calls == 1
        np.testing.assert_array_equal(res.actions, policy.infer(obs, seed=5).actions)


def test_requests_of_a_departed_client_never_reach_the_policy(policy, obs):
    gated = _Gated(policy)
    with ServerThread(PolicyServer(gated, "127.0.0.1", 0, config=ServerConfig(action_margin=MARGIN))) as st:
        a, b = PolicyClient(st.url), PolicyClient(st.url)
        first = {}
        t = threading.Thread(target=lambda: first.update(r=a.infer_obs(obs, seed=5)))
        t.start()
        _wait(lambda: gated.calls == 1)  # A's request holds the policy
        b._ws.send(P.encode_infer_request(obs, seed=6, request_id=1))  # B's request queues behind it ...
        _wait(lambda: st.server._pending == 2)
        b.close()  # ... and B leaves
        _wait(lambda: st.server.stats.open_connections == 1)
        gated.gate.set()
        t.join(60)
        _wait(lambda: st.server._pending == 0)
        assert gated.calls == 1 and st.server.stats.requests == 1
        np.testing.assert_array_equal(first["r"].actions, policy.infer(obs, seed=5).actions)
        a.close()


def test_valid_jpeg_frames_never_rejected_while_others_fail_and_log(policy, caplog):
    """Valid JPEG requests (64x64 and 1280x720 views) from two clients while three others hammer the server
    with failed handshakes (401, a WARNING line each), malformed requests and corrupt JPEGs (WARNING lines, then
    DEBUG), and the whole server logs at DEBUG to stderr: every valid frame gets its exact answer."""
    rng = np.random.default_rng(0)
    views = {"small": (64, 64), "hd": (720, 1280)}
    obs = {k: dummy_observation(policy.metadata, seed=3, view=hw) for k, hw in views.items()}
    for o in obs.values():  # smooth content: JPEG of noise is unrealistic and slow
        o.head_rgb[:] = np.linspace(0, 255, o.head_rgb.shape[1], dtype=np.uint8)[None, :, None]
        o.wrist_rgb[:] = rng.integers(0, 256, 3, dtype=np.uint8)
    lim = P.Limits()
    ref = {}
    for k, o in obs.items():  # in-process answers on the very images the server will decode
        dec = [P.decode_image(P.encode_image(im, "jpeg"), "x", lim) for im in (o.head_rgb, o.wrist_rgb)]
        ref[k] = policy.infer(type(o)(dec[0], dec[1], o.state, o.instruction), seed=7).actions
    jpeg = P.encode_image(obs["small"].head_rgb, "jpeg")["data"]
    truncated = _with_jpeg(jpeg[: len(jpeg) * 2 // 3], obs["small"])  # refused: corrupt JPEG
    handler = logging.StreamHandler()  # the server's log lines on the process's stderr, as in `mobilewam serve`
    log = logging.getLogger("mobilewam.serving")
    log.addHandler(handler)
    caplog.set_level(logging.DEBUG, logger="mobilewam.serving")
    stop, errors, noise = threading.Event(), [], {"401": 0, "bad": 0}
    server = PolicyServer(policy, "127.0.0.1", 0, token=TOKEN, require_token=True,
                          config=ServerConfig(action_margin=MARGIN))
    try:
        with ServerThread(server) as st:
            def attacker(kind):
                try:
                    while not stop.is_set():
                        if kind == "401":
                            with pytest.raises(AuthError):
                                PolicyClient(st.url, token="wrong-token-xyz")
                        else:
                            with PolicyClient(st.url, token=TOKEN) as c:
                                for _ in range(5):
                                    reply = c.send_raw(b"\xc1garbage" if kind == "garbage" else truncated)
                                    assert isinstance(reply, P.ErrorReply) and reply.code == P.BAD_REQUEST, reply
                        noise["401" if kind == "401" else "bad"] += 1
                except Exception as e:  # surfaced by the main thread
                    errors.append(e)

            def robot(k, n):
                try:
                    with PolicyClient(st.url, token=TOKEN, image_format="jpeg") as c:
                        for _ in range(n):
                            np.testing.assert_array_equal(c.infer_obs(obs[k], seed=7).actions, ref[k])
                except Exception as e:
                    errors.append(e)

            attackers = [threading.Thread(target=attacker, args=(k,)) for k in ("401", "401", "garbage", "jpeg")]
            robots = [threading.Thread(target=robot, args=("small", 12)), threading.Thread(target=robot,
                                                                                        args=("hd", 4))]
            for t in attackers + robots:
                t.start()
            for t in robots:
                t.join(300)
            stop.set()
            for t in attackers:
                t.join(60)
    finally:
        log.removeHandler(handler)
    assert not errors, errors[:3]
    assert noise["401"] >= 5 and noise["bad"] >= 2, noise  # the noise really overlapped the valid requests
    assert server.stats.requests == 16 and server.stats.errors.get("unauthorized", 0) >= 5
    assert server.stats.errors.get(P.BAD_REQUEST, 0) >= 10 and "rejected handshake" in caplog.text


def _with_jpeg(data, o):
    m = {"head_rgb": {"format": "jpeg", "data": bytes(data)}, "wrist_rgb": P.encode_image(o.wrist_rgb, "jpeg"),
         "state": P.pack_array(o.state), "instruction": o.instruction}
    return P._pack({"type": "infer", "id": 1, "obs": m})


def _frames(sock):
    """Server frames (unmasked) from a raw socket -> (opcode, payload) until the server closes."""
    buf = b""

    def take(n):
        nonlocal buf
        while len(buf) < n:
            chunk = sock.recv(65536)
            if not chunk:
                raise EOFError
            buf += chunk
        out, buf = buf[:n], buf[n:]
        return out

    while True:
        b0, b1 = take(2)
        n = b1 & 0x7F
        n = int.from_bytes(take(2 if n == 126 else 8), "big") if n >= 126 else n
        yield b0 & 0x0F, take(n)


def test_a_stuck_client_closed_for_idleness_frees_its_slot_at_once(policy, obs):
    """A client that stalls mid-frame (declares 1 MiB, sends 10 bytes) and never answers the close handshake is
    closed at the idle timeout; from then on it no longer holds a connection slot (it did for the close
    timeout, 10 s, so a robot reconnecting meanwhile was told busy)."""
    import base64
    import os
    import socket

    cfg = ServerConfig(max_connections=1, idle_timeout_s=0.5, action_margin=MARGIN)
    with ServerThread(PolicyServer(policy, "127.0.0.1", 0, config=cfg)) as st:
        s = socket.create_connection(("127.0.0.1", st.server.port), timeout=30)
        key = base64.b64encode(os.urandom(16)).decode()
        s.sendall(f"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                  f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n".encode())
        head = b""
        while b"\r\n\r\n" not in head:
            head += s.recv(1)
        assert b" 101 " in head.split(b"\r\n")[0], head
        s.sendall(b"\x82\xff" + (1 << 20).to_bytes(8, "big") + os.urandom(4) + b"x" * 10)  # stalls mid-frame
        t0 = time.monotonic()
        for op, _ in _frames(s):
            if op == 8:  # the server's close frame: idle timeout; the client never answers it
                break
        with PolicyClient(st.url, connect_retries=1, backoff_s=0.05) as c:  # admitted at once
            np.testing.assert_array_equal(c.infer_obs(obs, seed=5).actions, policy.infer(obs, seed=5).actions)
        assert time.monotonic() - t0 < 10
        s.close()


def test_metadata_reply_is_the_hello_metadata(policy):
    with ServerThread(PolicyServer(policy, "127.0.0.1", 0, config=ServerConfig(action_margin=MARGIN))) as st, \
            connect(st.url) as ws:
        hello = P.decode_reply(ws.recv(timeout=30))
        ws.send(P.encode_metadata_request(request_id=4))
        meta = P.decode_reply(ws.recv(timeout=30))
        assert isinstance(meta, dict) and meta == hello  # a metadata reply carried only the policy's part
        assert meta["action_bounds"]["low"] and meta["limits"]["max_image_side"] == 4096


def test_client_warnings_are_rate_limited_across_connections(policy, caplog):
    """Reconnecting does not flood the log: 15 handshakes without the token give 10 WARNING lines (the rest at
    DEBUG); once the window has passed, one line counts the ones not logged."""
    from mobilewam.serving import server as S

    caplog.set_level(logging.DEBUG, logger="mobilewam.serving")
    srv = PolicyServer(policy, "127.0.0.1", 0, token=TOKEN, require_token=True, config=ServerConfig())
    with ServerThread(srv) as st:
        for _ in range(15):
            with pytest.raises(AuthError):
                PolicyClient(st.url, token="wrong-token-xyz", connect_retries=1)
    warned = [r for r in caplog.records if r.levelno == logging.WARNING and "rejected handshake" in r.message]
    assert len(warned) == S.LOG_BUDGET[0] == 10
    assert not [r for r in caplog.records if r.name.startswith("mobilewam.serving.websockets")
                and r.levelno < logging.WARNING]
    budget = S._LogBudget(2, 0.05)
    caplog.clear()
    for i in range(5):
        budget.warn("bad requests", "bad request %d", i)
    time.sleep(0.06)
    budget.warn("bad requests", "bad request %d", 5)
    lines = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert lines[:2] == ["bad request 0", "bad request 1"] and lines[2].startswith("3 more bad requests in the last")
    assert lines[3] == "bad request 5"
