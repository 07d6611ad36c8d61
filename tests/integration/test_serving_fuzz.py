"""Fuzz `mobilewam serve --require-token` (a real process, loopback) with several hundred bounded cases in eight
classes: malformed frames, container bombs, oversized values, bad images, non-finite / huge states, bad tokens,
many connections, disconnects mid-request. After every class: the process is alive, /healthz answers within
1 s, a valid request returns exactly the actions it returned before the attack, and the server's peak RSS grew
by at most ServerConfig.worst_case_bytes() (the documented bound on request data held) + SLACK.

Every case must end in a refusal the protocol names (an error reply, a closed connection, a refused
handshake) or, for mutations that happen to stay valid, a normal result: never a hang or a crash."""
import base64
import os
import socket
import time

import msgpack
import numpy as np
import pytest
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from mobilewam.deploy_checkpoint import write_random_checkpoint
from mobilewam.serving import protocol as P
from mobilewam.serving.client import (AuthError, ClientError, ConnectionLost, PolicyClient, ServerBusy,
                                      healthz)
from mobilewam.serving.server import ServerConfig, dummy_observation
from serve_process import ServeProcess

TOKEN = "fuzz-token-0123456789"
MAX_MB, MAX_CONN, MAX_PIXELS = 1, 6, 320 * 240
SLACK = 64 * 2**20  # allocator and interpreter noise on top of the bound on request data
CONFIG = ServerConfig(limits=P.Limits(max_message_bytes=MAX_MB * 2**20, max_image_pixels=MAX_PIXELS),
                      max_connections=MAX_CONN)
ARGS = ("--token", TOKEN, "--require-token", "--max-message-mb", str(MAX_MB), "--max-connections", str(MAX_CONN),
        "--max-image-pixels", str(MAX_PIXELS), "--action-margin", "4", "--log-level", "WARNING")


class Fuzzer:
    def __init__(self, server: ServeProcess, obs):
        self.server, self.obs, self.rng = server, obs, np.random.default_rng(0)
        self.client = self._client()
        self.outcomes: dict[str, int] = {}

    def _client(self) -> PolicyClient:
        return PolicyClient(self.server.url, token=TOKEN, timeout=60, connect_retries=5, backoff_s=0.1)

    def note(self, outcome: str) -> None:
        self.outcomes[outcome] = self.outcomes.get(outcome, 0) + 1

    def send(self, frame) -> None:
        """One frame: an error reply (the connection keeps serving), a result, or a close (reconnect)."""
        try:
            reply = self.client.send_raw(frame)
        except ConnectionLost:
            self.note("closed")
            self.client = self._client()
            return
        assert isinstance(reply, (P.ErrorReply, P.InferResult)), reply
        self.note(reply.code if isinstance(reply, P.ErrorReply) else "result")
        if isinstance(reply, P.ErrorReply):
            assert reply.code in P.ERROR_CODES and len(reply.message) <= P.MAX_ERROR_CHARS, reply

    # ---- frames
    def good_map(self, fmt="raw") -> dict:
        o = self.obs
        return {"head_rgb": P.encode_image(o.head_rgb, fmt), "wrist_rgb": P.encode_image(o.wrist_rgb, fmt),
                "state": P.pack_array(o.state), "instruction": o.instruction}

    def frame(self, obs_map=None, **top) -> bytes:
        msg = {"v": 1, "type": "infer", "id": 7, "seed": 5, "obs": obs_map if obs_map is not None else self.good_map()}
        return msgpack.packb({**msg, **top}, use_bin_type=True)


# ------------------------------------------------------------------------------------------ the classes
def malformed(f: Fuzzer) -> int:
    good, n = f.frame(), 0
    for _ in range(40):
        f.send(f.rng.integers(0, 256, int(f.rng.integers(1, 2000)), dtype=np.uint8).tobytes())
    for cut in f.rng.integers(1, len(good) - 1, 40):
        f.send(good[:cut])
    for _ in range(20):  # a few flipped bytes in the headers (the first 60 bytes: keys, dtype, shape)
        b = bytearray(good)
        for i in f.rng.integers(0, 60, int(f.rng.integers(1, 4))):
            b[i] ^= int(f.rng.integers(1, 256))
        f.send(bytes(b))
    wrong = [None, True, -1, 2**63, 1.5, "x", b"x", [1], {"a": 1}]
    for path in ("v", "type", "id", "obs", "obs.head_rgb", "obs.state", "obs.instruction", "obs.head_rgb.format",
                 "obs.head_rgb.dtype", "obs.head_rgb.shape", "obs.head_rgb.data", "obs.state.data"):
        for value in wrong:
            m = f.good_map()
            top = {"v": 1, "type": "infer", "id": 7, "obs": m}
            *parents, key = path.split(".")
            node = top
            for p in parents:
                node = node[p]
            if (path, value) in [("id", -1), ("id", 2**63), ("obs.instruction", "x")]:  # still valid requests
                continue
            node[key] = value
            f.send(msgpack.packb(top, use_bin_type=True))
            n += 1
    for text in ("hello", "{}", "\x00" * 100, "é" * 1000, ""):
        f.send(text)
    return 40 + 40 + 20 + n + 5


def bombs(f: Fuzzer) -> int:
    cases = [msgpack.packb(v) for v in (
        [[[[[[[[[[]]]]]]]]]], [[]] * 17, [[[[]] * 16] * 16] * 16, [[[[[]] * 16] * 16] * 16] * 16,
        {str(i): i for i in range(17)}, {str(i): {} for i in range(16)}, ["a"] * 300, [b""] * 17)]
    cases += [b"\x91" * d + b"\xc0" for d in (7, 50, 500, 5000)]  # deep nesting
    cases += [b"\xdd" + n.to_bytes(4, "big") for n in (17, 2**16, 2**31, 2**32 - 1)]  # array32 headers
    cases += [b"\xdf" + n.to_bytes(4, "big") for n in (17, 2**20, 2**32 - 1)]  # map32 headers
    cases += [b"\xc6" + n.to_bytes(4, "big") for n in (2**21, 2**32 - 1)]  # bin32 claiming more than a frame
    cases += [b"\xdb" + n.to_bytes(4, "big") + b"x" for n in (2**15, 2**32 - 1)]  # str32
    cases += [f.frame(pad=[[[[]] * 16] * 16] * 16), f.frame(pad=[[[]] * 16] * 16), f.frame(pad=[[[[[[0]]]]]])]
    cases += [msgpack.packb([[0] * 16] * k) for k in range(2, 12)]
    for c in cases:
        f.send(c)
    # 0.9 MB frames of 0.9 M empty arrays (62 MiB each once built), two in flight on each of 5 connections
    big = msgpack.packb([[[[[[]] * 16] * 16] * 16] * 16] * 13)
    clients = [f._client() for _ in range(MAX_CONN - 1)]
    for c in clients:
        c._ws.send(big)
        c._ws.send(big)
    for c in clients:
        for _ in range(2):
            reply = P.decode_reply(c._ws.recv(timeout=60))
            assert isinstance(reply, P.ErrorReply) and reply.code == P.TOO_LARGE, reply
            f.note(reply.code)
        c.close()
    return len(cases) + 2 * len(clients)


def oversized(f: Fuzzer) -> int:
    cases = [f.frame(f.good_map() | {"instruction": "x" * n}) for n in (4097, 8000, 16000, 20000)]
    cases += [f.frame(f.good_map() | {"state": P.pack_array(np.zeros(n, np.float32))}) for n in (19, 1025, 100_000)]
    cases += [f.frame(f.good_map() | {"head_rgb": {"format": "raw", "dtype": "uint8", "shape": s, "data": b""}})
              for s in ([5000, 10, 3], [10, 5000, 3], [400, 400, 3], [2**31, 2**31, 3], [10, 10, 2**40])]
    cases += [f.frame(f.good_map(), pad=b"\x00" * n) for n in (2**20 - 1000, 2**20 + 10, 3 * 2**20)]  # frames
    cases += [f.frame(f.good_map() | {"state": P.pack_array(f.obs.state) | {"data": b"\x00" * n}})
              for n in (73, 10_000, 900_000)]
    cases += [msgpack.packb({"k" * n: 1}) for n in (100, 17_000, 60_000)]
    cases += [f.frame(type="x" * 20_000), f.frame(id=2**64 - 1), f.frame(seed=2**63), f.frame(seed=2**64 - 1)]
    cases += [f.frame(f.good_map() | {"head_rgb": P.encode_image(np.zeros((h, w, 3), np.uint8), "jpeg")})
              for h, w in ((241, 320), (320, 241), (4097, 8), (600, 600))]
    for c in cases:
        f.send(c)
    return len(cases)


def bad_images(f: Fuzzer) -> int:
    jpeg = P.encode_image(f.obs.head_rgb, "jpeg")["data"]
    imgs = [{"format": "jpeg", "data": jpeg[:k]} for k in np.linspace(2, len(jpeg) - 2, 12).astype(int)]
    imgs += [{"format": "jpeg", "data": b"\xff\xd8" + f.rng.bytes(int(n))} for n in (0, 10, 1000, 50_000)]
    imgs += [{"format": "jpeg", "data": d} for d in (b"", b"\x89PNG\r\n\x1a\n" + b"\x00" * 100, "text", 5, [jpeg])]
    big = bytearray(jpeg)
    sof = big.index(b"\xff\xc0")
    for h, w in ((60000, 60000), (1, 65535), (4096, 4096), (0, 10), (10, 0)):
        b = bytearray(big)
        b[sof + 5: sof + 9] = h.to_bytes(2, "big") + w.to_bytes(2, "big")
        imgs.append({"format": "jpeg", "data": bytes(b)})
    for _ in range(8):  # random byte damage after the headers: refused, or (no checksum in JPEG) decoded
        b = bytearray(jpeg)
        for i in f.rng.integers(sof + 20, len(b) - 2, 6):
            b[i] = int(f.rng.integers(0, 256))
        imgs.append({"format": "jpeg", "data": bytes(b)})
    raw = P.encode_image(f.obs.head_rgb)
    imgs += [raw | {"shape": s} for s in ([raw["shape"][0], raw["shape"][1], 4], [0, 0, 3], [-1, 8, 3], [8, 8])]
    imgs += [raw | {"dtype": d} for d in ("float32", "int8", "bool", "object", "U8", "complex64", "<u1", "x" * 99)]
    imgs += [{"format": fmt, **{k: v for k, v in raw.items() if k != "format"}} for fmt in ("png", "RAW", None, 3)]
    imgs += [{"format": "raw", "dtype": "uint8", "shape": [8, 8, 3], "data": b"\x00" * n} for n in (0, 191, 193)]
    imgs += [{}, {"format": "raw"}, [], None, b"\xff\xd8\xff"]
    for img in imgs:
        key = "head_rgb" if len(f.outcomes) % 2 else "wrist_rgb"
        f.send(f.frame(f.good_map() | {key: img}))
    return len(imgs)


def states(f: Fuzzer) -> int:
    d, n = len(f.obs.state), 0
    values = [np.nan, np.inf, -np.inf, 3e38, -3e38, 1e7, -1e7, 1.5e6, 6.0, -5.5, 1e30]
    for v in values:
        for where in ("one", "all"):
            s = np.zeros(d, np.float32) if where == "one" else np.full(d, v, np.float32)
            s[int(f.rng.integers(0, d))] = v
            f.send(f.frame(f.good_map() | {"state": P.pack_array(s)}))
            n += 1
    for s in (np.full(d, 1e300), np.full(d, np.nan), np.zeros(d, np.float16), np.zeros(d, np.int32),
              np.zeros(d - 1, np.float32), np.zeros(d + 1, np.float32), np.zeros(0, np.float32),
              np.zeros((d, 1), np.float32), np.zeros(d, np.complex64), np.array([np.nan] * d, ">f4")):
        f.send(f.frame(f.good_map() | {"state": P.pack_array(s)}))
        n += 1
    return n


def tokens(f: Fuzzer) -> int:
    bad = [None, "", "x", TOKEN[:-1], TOKEN + "x", TOKEN.upper(), " " + TOKEN, "Bearer " + TOKEN, "a" * 8000]
    bad += ["".join(chr(c) for c in f.rng.integers(33, 127, int(f.rng.integers(8, 64)))) for _ in range(16)]
    for tok in bad:
        try:
            PolicyClient(f.server.url, token=tok, connect_retries=0, timeout=10)
        except (AuthError, ClientError) as e:  # 401, or the handshake refused outright (an 8 KB header)
            f.note(type(e).__name__)
        else:
            raise AssertionError(f"token {tok!r:.40} was accepted")
    headers = [[("Authorization", f"Bearer {TOKEN}")] * 2, [("Authorization", f"Basic {TOKEN}")],
               [("authorization", f"bearer {TOKEN}")], [("Authorization", f"Bearer {TOKEN}"), ("Authorization", "")],
               [("X-Token", TOKEN)]]
    for h in headers:
        with pytest.raises(InvalidStatus) as ei:
            with connect(f.server.url, additional_headers=h, open_timeout=10):
                pass
        assert ei.value.response.status_code == 401
        f.note("401")
    return len(bad) + len(headers)


def connections(f: Fuzzer) -> int:
    f.client.close()
    held = [PolicyClient(f.server.url, token=TOKEN) for _ in range(MAX_CONN)]
    n = 0
    for _ in range(12):  # beyond the limit: a typed busy, no retry
        with pytest.raises(ServerBusy):
            PolicyClient(f.server.url, token=TOKEN, connect_retries=0)
        n += 1
    raw = [socket.create_connection(("127.0.0.1", f.server.port)) for _ in range(30)]  # TCP, no handshake
    t = time.monotonic()
    healthz("127.0.0.1", f.server.port, timeout=1.0)
    assert time.monotonic() - t < 1.0
    np.testing.assert_array_equal(held[0].infer_obs(f.obs, seed=5).actions, f.reference)  # the held ones serve
    for s in raw:
        s.close()
    for c in held:
        c.close()
    f.client = f._client()  # connection slots come back once the connections close
    return n + len(raw) + len(held)


def disconnects(f: Fuzzer) -> int:
    frame = f.frame()
    for _ in range(10):  # a whole request, then gone before the reply
        c = f._client()
        c._ws.send(frame)
        c.close()
    for k in (10, 1000, 10_000, 100_000, 500_000):  # half a frame, then the socket closes
        for _ in range(2):
            s = _handshake(f.server.port)
            n = len(frame) + k  # a masked binary frame header announcing n bytes (64-bit length), then 10 bytes
            s.sendall(b"\x82\xff" + n.to_bytes(8, "big") + b"\x00\x00\x00\x00" + frame[:10])
            s.close()
    for req in (b"GET / HTTP/1.1\r\n", b"GET / HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\n", b"\x16\x03\x01",
                b"garbage\r\n\r\n", b""):  # broken handshakes
        for _ in range(2):
            s = socket.create_connection(("127.0.0.1", f.server.port))
            s.sendall(req)
            s.close()
    return 10 + 10 + 10


def _handshake(port: int) -> socket.socket:
    """A websocket opening handshake by hand (with the token), so that the test owns the raw socket."""
    s = socket.create_connection(("127.0.0.1", port), timeout=10)
    key = base64.b64encode(os.urandom(16))
    s.sendall(b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
              b"Sec-WebSocket-Key: " + key + b"\r\nSec-WebSocket-Version: 13\r\n"
              b"Authorization: Bearer " + TOKEN.encode() + b"\r\n\r\n")
    head = b""
    while b"\r\n\r\n" not in head:
        chunk = s.recv(4096)
        assert chunk, "server closed during the handshake"
        head += chunk
    assert head.startswith(b"HTTP/1.1 101"), head[:100]
    return s


CLASSES = [malformed, bombs, oversized, bad_images, states, tokens, connections, disconnects]


@pytest.mark.slow
def test_fuzz_server_stays_alive_correct_and_bounded(tmp_path):
    t_start = time.monotonic()
    ckpt = write_random_checkpoint(tmp_path / "ckpt", preset="debug", seed=0)
    server = ServeProcess(ckpt, tmp_path / "serve.log", args=ARGS)
    try:
        h, w = 48, 64  # small views: the policy resizes them; keeps every JPEG case cheap
        with PolicyClient(server.url, token=TOKEN) as c:
            obs = dummy_observation(c.metadata, seed=1, view=(h, w))
            reference = c.infer_obs(obs, seed=5).actions
        f = Fuzzer(server, obs)
        f.reference = reference
        server.reset_peak()
        base = server.rss()
        bound = CONFIG.worst_case_bytes() + SLACK
        total, report = 0, []
        for cls in CLASSES:
            total += cls(f)
            assert server.alive, f"server died during {cls.__name__}: {server.log_path.read_text()[-2000:]}"
            t = time.monotonic()
            assert healthz("127.0.0.1", server.port, timeout=1.0)["status"] == "ok"
            health_s = time.monotonic() - t
            assert health_s < 1.0, (cls.__name__, health_s)
            np.testing.assert_array_equal(f.client.infer_obs(obs, seed=5).actions, reference)
            grew = server.peak_rss() - base
            report.append((cls.__name__, total, round(health_s, 3), grew // 2**20))
            assert grew <= bound, f"{cls.__name__}: peak RSS grew {grew / 2**20:.0f} MiB > {bound / 2**20:.0f} MiB"
        f.client.close()
        print(f"\nfuzz: {total} cases in {time.monotonic() - t_start:.0f} s; (class, cases so far, healthz s, "
              f"peak RSS growth MiB): {report}; bound {bound / 2**20:.0f} MiB; outcomes {f.outcomes}")
        assert total >= 300
        assert f.outcomes.get("closed", 0) >= 2 and f.outcomes.get(P.TOO_LARGE, 0) >= 20
        assert f.outcomes.get(P.BAD_REQUEST, 0) >= 150 and f.outcomes.get(P.OUT_OF_RANGE, 0) >= 10
    finally:
        code = server.stop()
    assert code == 0
