"""Policy server + client on loopback around the real MobileWAMPolicy (random debug checkpoint).

Must hold (issue 7): (1) loopback answers equal in-process answers for the same seed; (2) every malformed
request class gets an error reply and the server still answers a good request; (3) a server bound off
loopback (or told to require a token) refuses handshakes without the token.

Random weights act like the sampler's N(0, 1) noise (identity normalisation: q01 = -1, q99 = 1), which crosses
the default action bound (normalised +-3) on ~13 % of chunks; these servers use RANDOM_WEIGHTS (margin 4:
+-9) so that every seed gets a result. The guard itself is tested at its defaults in test_serving_guard.py.
"""
import ipaddress
import socket
import threading

import msgpack
import numpy as np
import pytest

from mobilewam.deploy_checkpoint import write_random_checkpoint
from mobilewam.policy import BasePolicy, MobileWAMPolicy
from mobilewam.serving import protocol as P
from mobilewam.serving.client import (ActionChunkBuffer, AuthError, ConnectionLost, PolicyClient, RequestRejected,
                                      ServerBusy, ServerError, healthz)
from mobilewam.serving.server import (PolicyServer, ServerConfig, ServerThread, check_bind, dummy_observation,
                                      is_loopback_host, token_required)

LIMIT = 256 * 1024  # small payload limit so oversize cases stay cheap
TOKEN = "s3cret-token-for-tests"
RANDOM_WEIGHTS = ServerConfig(action_margin=4.0)


@pytest.fixture(scope="module")
def policy(tmp_path_factory):
    ckpt = write_random_checkpoint(tmp_path_factory.mktemp("serving") / "ckpt", preset="debug", seed=0)
    pol = MobileWAMPolicy.from_checkpoint(ckpt)
    pol.infer(dummy_observation(pol.metadata), seed=0)  # warm the kernels once
    return pol


@pytest.fixture(scope="module")
def server(policy):
    cfg = ServerConfig(limits=P.Limits(max_message_bytes=LIMIT), action_margin=RANDOM_WEIGHTS.action_margin)
    with ServerThread(PolicyServer(policy, "127.0.0.1", 0, config=cfg)) as st:
        yield st


@pytest.fixture(scope="module")
def obs(policy):
    return dummy_observation(policy.metadata, seed=1)


@pytest.fixture(scope="module")
def reference(policy, obs):
    """In-process answer for seed 5: what every good request over the wire must reproduce bit for bit."""
    return policy.infer(obs, seed=5).actions


# ------------------------------------------------------------------------------------------ must hold 1


def test_loopback_raw_matches_in_process(server, policy, obs, reference):
    with PolicyClient(server.url) as client:
        assert client.metadata["state_dim"] == policy.metadata["state_dim"]
        res = client.infer_obs(obs, seed=5)
        other = client.infer_obs(obs, seed=6)
    assert res.actions.dtype == np.float32 and res.actions.shape == (policy.metadata["horizon"],
                                                                     policy.metadata["action_dim"])
    np.testing.assert_array_equal(res.actions, reference)
    np.testing.assert_array_equal(other.actions, policy.infer(obs, seed=6).actions)
    assert not np.array_equal(other.actions, reference)  # the seed reaches the policy
    for stage in ("decode", "queue", "encode", "backbone", "denoise", "policy_total", "server_total"):
        assert res.timing_ms[stage] >= 0.0, stage
    assert res.roundtrip_ms >= res.timing_ms["server_total"] >= res.timing_ms["policy_total"]


def test_loopback_jpeg_matches_in_process_on_decoded_images(server, policy, obs):
    with PolicyClient(server.url, image_format="jpeg", jpeg_quality=85) as client:
        res = client.infer_obs(obs, seed=9)
    lim = P.Limits()
    dec = [P.decode_image(P.encode_image(im, "jpeg", 85), "x", lim) for im in (obs.head_rgb, obs.wrist_rgb)]
    ref = policy.infer(type(obs)(dec[0], dec[1], obs.state, obs.instruction), seed=9).actions
    np.testing.assert_array_equal(res.actions, ref)


def test_concurrent_clients_each_get_their_own_answer(server, policy, obs):
    seeds = [11, 12, 13, 14]
    results, errors = {}, []

    def work(seed):
        try:
            with PolicyClient(server.url) as c:
                results[seed] = c.infer_obs(obs, seed=seed).actions
        except Exception as e:  # collected and re-raised by the main thread
            errors.append(e)

    threads = [threading.Thread(target=work, args=(s,)) for s in seeds]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert not errors, errors
    for s in seeds:
        np.testing.assert_array_equal(results[s], policy.infer(obs, seed=s).actions)


def test_action_chunk_buffer_executes_horizon_actions_per_request(server, policy, obs):
    H = policy.metadata["horizon"]
    with PolicyClient(server.url) as client:
        buf = ActionChunkBuffer(client, seed=100)
        calls = []
        actions = [buf.next_action(lambda: calls.append(1) or obs) for _ in range(2 * H + 1)]
    assert buf.execute_steps == H and buf.requests == 3 and len(calls) == 3 and buf.pending == H - 1
    chunk0, chunk1 = (policy.infer(obs, seed=100 + i).actions for i in range(2))
    np.testing.assert_array_equal(np.stack(actions[:H]), chunk0)
    np.testing.assert_array_equal(np.stack(actions[H:2 * H]), chunk1)
    with pytest.raises(ValueError, match="exceeds the policy horizon"):
        ActionChunkBuffer(client, execute_steps=H + 1)


def test_healthz_and_metadata(server):
    assert healthz("127.0.0.1", server.server.port) == {"status": "ok", "protocol": P.PROTOCOL_VERSION,
                                                         "pending": 0}
    with PolicyClient(server.url) as client:
        meta = client.get_metadata()
    assert meta["preset"] == "debug" and meta["horizon"] == 4


# ------------------------------------------------------------------------------------------ must hold 2


def _raw(obs_map, **top):
    return msgpack.packb({"v": 1, "type": "infer", "id": 77, "obs": obs_map, **top}, use_bin_type=True)


def _good_map(obs):
    return {"head_rgb": P.encode_image(obs.head_rgb), "wrist_rgb": P.encode_image(obs.wrist_rgb),
            "state": P.pack_array(obs.state), "instruction": obs.instruction}


MALFORMED = {
    "missing_obs": (lambda o: msgpack.packb({"v": 1, "type": "infer", "id": 77}), P.BAD_REQUEST, "missing 'obs'"),
    "missing_key": (lambda o: _raw({k: v for k, v in _good_map(o).items() if k != "wrist_rgb"}), P.BAD_REQUEST,
                    "missing ['wrist_rgb']"),
    "wrong_state_shape": (lambda o: _raw(_good_map(o) | {"state": P.pack_array(o.state[:7])}), P.BAD_REQUEST,
                          "expects [18]"),
    "wrong_image_shape": (lambda o: _raw(_good_map(o) | {"head_rgb": P.encode_image(o.head_rgb) | {
        "shape": [o.head_rgb.shape[0] * 3, o.head_rgb.shape[1], 1]}}), P.BAD_REQUEST, "3 channels"),
    "wrong_image_dtype": (lambda o: _raw(_good_map(o) | {"head_rgb": {"format": "raw", **P.pack_array(
        o.head_rgb.astype(np.float32))}}), P.BAD_REQUEST, "dtype 'float32'"),
    "wrong_state_dtype": (lambda o: _raw(_good_map(o) | {"state": P.pack_array(o.state.astype(np.int32))}),
                          P.BAD_REQUEST, "dtype 'int32'"),
    "byte_count_mismatch": (lambda o: _raw(_good_map(o) | {"state": P.pack_array(o.state) | {"data": b"12"}}),
                            P.BAD_REQUEST, "needs 72 bytes"),
    "undecodable_jpeg": (lambda o: _raw(_good_map(o) | {"wrist_rgb": {"format": "jpeg",
                                                                      "data": b"\xff\xd8" + bytes(range(256))}}),
                         P.BAD_REQUEST, "corrupt JPEG"),
    "oversize_image": (lambda o: _raw(_good_map(o) | {"head_rgb": {"format": "raw", "dtype": "uint8",
                                                                   "shape": [5000, 10, 3], "data": b""}}),
                       P.TOO_LARGE, "exceeds the limits"),
    "container_bomb": (lambda o: _raw(_good_map(o), pad=[[[[]] * 15] * 15] * 15), P.TOO_LARGE, "objects"),
    "ext_type": (lambda o: _raw(_good_map(o), pad=msgpack.ExtType(5, b"x")), P.BAD_REQUEST, "ext type"),
    "not_msgpack": (lambda o: b"\xc1\xc1\xc1", P.BAD_REQUEST, "not valid msgpack"),
    "text_frame": (lambda o: "hello", P.BAD_REQUEST, "text frame"),
    "bad_version": (lambda o: msgpack.packb({"v": 0, "type": "infer"}), P.UNSUPPORTED_VERSION, "version 0"),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_malformed_request_gets_error_then_server_still_answers(server, obs, reference, case):
    make, code, needle = MALFORMED[case]
    with PolicyClient(server.url) as client:
        reply = client.send_raw(make(obs))
        assert isinstance(reply, P.ErrorReply), reply
        assert reply.code == code and needle in reply.message, reply
        good = client.infer_obs(obs, seed=5)  # same connection keeps serving
    np.testing.assert_array_equal(good.actions, reference)


class _FaultInjecting(BasePolicy):
    """The real policy, made to raise on one seed: the only way to reach the server's 'policy raised' path,
    since the real policy does not fail on requests that pass validation."""

    def __init__(self, inner):
        self.inner, self.metadata = inner, inner.metadata

    def infer(self, obs, *, seed=None):
        if seed == 13:
            raise RuntimeError("injected fault")
        return self.inner.infer(obs, seed=seed)


def test_policy_failure_is_reported_and_server_keeps_serving(policy, obs, reference):
    with ServerThread(PolicyServer(_FaultInjecting(policy), "127.0.0.1", 0, config=RANDOM_WEIGHTS)) as st, \
            PolicyClient(st.url) as client:
        with pytest.raises(ServerError) as ei:
            client.infer_obs(obs, seed=13)
        assert ei.value.code == P.INTERNAL and "RuntimeError: injected fault" in ei.value.message
        assert isinstance(ei.value, ServerError)
        np.testing.assert_array_equal(client.infer_obs(obs, seed=5).actions, reference)
        assert st.server.stats.errors == {P.INTERNAL: 1} and st.server.stats.requests == 1


class _Gated(BasePolicy):
    """The real policy behind a gate, so that a request is deterministically in flight."""

    def __init__(self, inner):
        self.inner, self.metadata, self.gate = inner, inner.metadata, threading.Event()

    def infer(self, obs, *, seed=None):
        assert self.gate.wait(60), "gate never opened"
        return self.inner.infer(obs, seed=seed)


def test_full_queue_answers_busy_and_recovers(policy, obs, reference):
    gated = _Gated(policy)
    with ServerThread(PolicyServer(gated, "127.0.0.1", 0, config=RANDOM_WEIGHTS, max_queue=1)) as st, \
            PolicyClient(st.url) as a, PolicyClient(st.url) as b:
        first = {}
        t = threading.Thread(target=lambda: first.update(r=a.infer_obs(obs, seed=5)))
        t.start()
        for _ in range(6000):  # until A's request holds the only queue slot
            if healthz("127.0.0.1", st.server.port)["pending"] == 1:
                break
        with pytest.raises(ServerBusy) as ei:
            b.infer_obs(obs, seed=5)
        assert ei.value.code == P.BUSY and "max 1" in ei.value.message
        gated.gate.set()
        t.join(60)
        np.testing.assert_array_equal(first["r"].actions, reference)
        np.testing.assert_array_equal(b.infer_obs(obs, seed=5).actions, reference)


def test_frame_over_limit_closes_only_that_connection(server, obs, reference):
    big = type(obs)(np.zeros((300, 300, 3), np.uint8), obs.wrist_rgb, obs.state, obs.instruction)  # 270 KB raw
    with PolicyClient(server.url) as client:
        with pytest.raises(RequestRejected, match="not sent") as ei:  # the client knows the limit from hello
            client.infer_obs(big, seed=5)
        assert ei.value.code == P.TOO_LARGE
        np.testing.assert_array_equal(client.infer_obs(obs, seed=5).actions, reference)  # still connected
        with pytest.raises(ConnectionLost, match="1009"):  # a client that ignores it is cut off
            client.send_raw(b"\x00" * (LIMIT + 1))
    with PolicyClient(server.url) as client:
        np.testing.assert_array_equal(client.infer_obs(obs, seed=5).actions, reference)


# ------------------------------------------------------------------------------------------ must hold 3


@pytest.mark.parametrize("host, loopback", [
    ("127.0.0.1", True), ("127.0.0.2", True), ("::1", True), ("localhost", True),
    ("0.0.0.0", False), ("", False), ("::", False), ("192.0.2.2", False), ("10.1.2.3", False), ("fd00::2", False),
])
def test_token_rule_is_a_function_of_the_bind_host(host, loopback):
    assert is_loopback_host(host) is loopback
    assert token_required(host) is (not loopback)
    assert token_required(host, require_token=True) is True
    if loopback:
        assert check_bind(host, None) is False
    else:
        with pytest.raises(ValueError, match="not a loopback address"):
            check_bind(host, None)
    assert check_bind(host, TOKEN) is True
    with pytest.raises(ValueError, match="at least"):
        check_bind(host, "short")


def test_token_check_needs_exactly_one_matching_header():
    from websockets.datastructures import Headers

    from mobilewam.serving.server import token_ok

    assert token_ok(Headers([("Authorization", f"Bearer {TOKEN}")]), TOKEN)
    assert not token_ok(Headers([("Authorization", f"Bearer {TOKEN}x")]), TOKEN)
    assert not token_ok(Headers([("Authorization", TOKEN)]), TOKEN)
    assert not token_ok(Headers([("Authorization", f"Bearer {TOKEN}")] * 2), TOKEN)
    assert not token_ok(Headers(), TOKEN)


def _assert_token_enforced(url, port, host, obs, reference):
    with pytest.raises(AuthError, match="401"):
        PolicyClient(url)
    with pytest.raises(AuthError, match="401"):
        PolicyClient(url, token=TOKEN + "x")
    assert healthz(host, port)["status"] == "ok"  # liveness stays open, it reveals nothing
    with PolicyClient(url, token=TOKEN) as client:
        np.testing.assert_array_equal(client.infer_obs(obs, seed=5).actions, reference)


def test_server_with_require_token_refuses_without_it(policy, obs, reference):
    with pytest.raises(ValueError, match="require_token"):
        PolicyServer(policy, "127.0.0.1", 0, require_token=True)
    with ServerThread(PolicyServer(policy, "127.0.0.1", 0, token=TOKEN, require_token=True,
                                   config=RANDOM_WEIGHTS)) as st:
        _assert_token_enforced(st.url, st.server.port, "127.0.0.1", obs, reference)


def _local_non_loopback_ipv4() -> str | None:
    """An IPv4 address of one of this machine's own interfaces that is not loopback (never an outside host)."""
    import fcntl
    import struct

    for _, name in socket.if_nameindex():
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            try:
                packed = fcntl.ioctl(s.fileno(), 0x8915, struct.pack("256s", name[:15].encode()))  # SIOCGIFADDR
            except OSError:
                continue  # interface without an IPv4 address
        ip = socket.inet_ntoa(packed[20:24])
        if not ipaddress.ip_address(ip).is_loopback:
            return ip
    return None


def test_non_loopback_bound_server_refuses_without_token(policy, obs, reference):
    ip = _local_non_loopback_ipv4()
    if ip is None:
        pytest.skip("this machine has no non-loopback IPv4 interface to bind to")
    with pytest.raises(ValueError, match="not a loopback address"):
        PolicyServer(policy, ip, 0)  # no token, not loopback: refused before binding
    with ServerThread(PolicyServer(policy, ip, 0, token=TOKEN, config=RANDOM_WEIGHTS)) as st:
        assert st.server.enforce_token
        _assert_token_enforced(st.url, st.server.port, ip, obs, reference)
