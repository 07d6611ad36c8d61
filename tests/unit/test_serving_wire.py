"""Bounded msgpack decoding and quoting: bombs are refused from their headers (before anything is built), every
limit is enforced, error messages stay short whatever the client sent, and the request id survives into errors."""
import resource

import msgpack
import numpy as np
import pytest

from mobilewam.serving import protocol as P
from mobilewam.serving.wire import FrameRejected, MsgpackLimits, quote, scan, unpack
from mobilewam.types import Observation

LIM = MsgpackLimits()


def _request(obs_map=None, **top):
    obs_map = obs_map if obs_map is not None else {}
    return msgpack.packb({"v": 1, "type": "infer", "id": 41, "obs": obs_map, **top}, use_bin_type=True)


def test_valid_request_scans_within_the_default_limits():
    rng = np.random.default_rng(0)
    obs = Observation(rng.integers(0, 256, (8, 8, 3), dtype=np.uint8), np.zeros((8, 8, 3), np.uint8),
                      np.zeros(18, np.float32), "x" * P.Limits().max_instruction_chars)
    for fmt in P.IMAGE_FORMATS:
        frame = P.encode_infer_request(obs, seed=3, request_id=9, image_format=fmt)
        n = scan(frame, LIM)
        assert 20 < n < LIM.max_objects
        assert unpack(frame, LIM) == msgpack.unpackb(frame)


@pytest.mark.parametrize("value, needle", [
    ([[[[[[[]]]]]]], "nests deeper than 6"),
    ([0] * 17, "array of 17 entries"),
    ({str(i): 0 for i in range(17)}, "map of 17 entries"),
    ("é" * 9000, "string of 18000 bytes"),
    (b"\x00" * (LIM.max_bin_len + 1), "bin of"),
    ([[0] * 16] * 16, "more than 256 objects"),
])
def test_limits_are_enforced(value, needle):
    with pytest.raises(FrameRejected, match=needle) as ei:
        scan(msgpack.packb(value, use_bin_type=True), LIM)
    assert ei.value.too_large


@pytest.mark.parametrize("data, needle", [
    (b"\xc1", "invalid msgpack type byte 0xc1"),
    (msgpack.packb(msgpack.ExtType(1, b"abc")), "ext type"),
    (msgpack.packb([1, 2])[:-1], "truncated"),
    (b"\xdd\xff\xff\xff\xff", "exceeds the limit"),  # array32 announcing 4 G entries in 5 bytes
    (b"\xc6\x00\x00\x10\x00abc", "truncated"),  # bin32 announcing 4 KB, holding 3 bytes
    (msgpack.packb(1) + b"\x00", "1 trailing bytes"),
    (b"", "truncated"),
])
def test_malformed_msgpack_is_refused(data, needle):
    with pytest.raises(FrameRejected, match=needle):
        unpack(data, LIM)


def test_container_bomb_is_refused_before_any_object_is_built():
    """The issue's attack: a frame of nested arrays of empty arrays. msgpack alone (with its per-container
    limits) builds all of them (16^4 lists from 90 KB; 15 MB of them grew the old server by 2 GB). The scan stops
    after max_objects."""
    bomb = msgpack.packb([[[[[]] * 16] * 16] * 16] * 16)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    with pytest.raises(P.ProtocolError) as ei:
        P.decode_request(bomb, P.Limits())
    assert ei.value.code == P.TOO_LARGE and "objects" in str(ei.value)
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before < 20_000  # KiB: nothing was built


def test_quote_is_short_and_escaped():
    assert quote("abc") == "'abc'"
    long = quote("\x1b[2J" + "x" * 10_000_000)
    assert len(long) < 80 and "\\x1b" in long and "10000004 chars" in long
    assert quote(b"\xff" * 1000).startswith("b'\\xff") and "1000 bytes" in quote(b"\xff" * 1000)
    assert quote(list(range(10**6))) == "<list of 1000000>"
    assert quote({"a": 1}) == "<dict of 1>" and quote(3.5) == "3.5" and quote(None) == "None"
    assert quote("日本") == "'\\u65e5\\u672c'"  # non-ASCII escaped: nothing a terminal interprets


@pytest.mark.parametrize("make", [
    lambda v: _request(type=v),
    lambda v: _request({"head_rgb": {"format": v}, "wrist_rgb": {}, "instruction": "",
                        "state": P.pack_array(np.zeros(3, np.float32))}),
    lambda v: _request({"head_rgb": {}, "wrist_rgb": {}, "instruction": "",
                        "state": {"dtype": v, "shape": [1], "data": b""}}),
    lambda v: msgpack.packb({"v": v, "type": "infer"}),
])
def test_error_messages_quote_a_short_prefix_of_client_values(make):
    value = "A" * 15000 + "\n\x1b[31mFAKE LOG LINE"
    with pytest.raises(P.ProtocolError) as ei:
        P.decode_request(make(value), P.Limits())
    msg = str(ei.value)
    assert len(msg) < 200 and "AAAA" in msg and "FAKE" not in msg and "\n" not in msg, msg
    assert len(P.encode_error(ei.value.code, msg)) < 300


def test_errors_carry_the_request_id_once_it_was_read():
    with pytest.raises(P.ProtocolError) as ei:
        P.decode_request(_request({"head_rgb": 1}), P.Limits())
    assert ei.value.request_id == 41 and "missing" in str(ei.value)
    with pytest.raises(P.ProtocolError) as ei:
        P.decode_request(msgpack.packb({"v": 7, "id": 41}), P.Limits())
    assert ei.value.request_id == 41 and ei.value.code == P.UNSUPPORTED_VERSION
    with pytest.raises(P.ProtocolError) as ei:
        P.decode_request(b"\xc1", P.Limits())
    assert ei.value.request_id is None


@pytest.mark.parametrize("state, code, needle", [
    (np.full(18, 3e38, np.float32), P.OUT_OF_RANGE, "exceeds |state|"),
    (np.array([0.0] * 17 + [np.inf], np.float32), P.BAD_REQUEST, "NaN or inf"),
    (np.array([np.nan] * 18, np.float64), P.BAD_REQUEST, "NaN or inf"),
])
def test_non_finite_and_huge_states_are_refused(state, code, needle):
    img = np.zeros((8, 8, 3), np.uint8)
    m = {"head_rgb": P.encode_image(img), "wrist_rgb": P.encode_image(img), "state": P.pack_array(state),
         "instruction": "x"}
    with pytest.raises(P.ProtocolError) as ei:
        P.decode_request(_request(m), P.Limits(), state_dim=18)
    assert ei.value.code == code and needle in str(ei.value) and ei.value.request_id == 41


def test_jpeg_header_claiming_a_huge_image_is_refused_before_decoding():
    data = bytearray(P.encode_image(np.zeros((16, 16, 3), np.uint8), "jpeg")["data"])
    sof = data.index(b"\xff\xc0")
    data[sof + 5: sof + 9] = (60000).to_bytes(2, "big") * 2  # SOF height, width = 60000 x 60000
    img = np.zeros((8, 8, 3), np.uint8)
    m = {"head_rgb": {"format": "jpeg", "data": bytes(data)}, "wrist_rgb": P.encode_image(img),
         "state": P.pack_array(np.zeros(18, np.float32)), "instruction": "x"}
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    with pytest.raises(P.ProtocolError) as ei:
        P.decode_request(_request(m), P.Limits(max_image_side=100_000))
    assert ei.value.code == P.TOO_LARGE and "60000x60000" in str(ei.value)
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before < 20_000  # 10.8 GB never allocated
