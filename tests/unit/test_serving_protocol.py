"""Wire protocol of the policy server: round trips, and every malformed-field class raises a named error."""
import msgpack
import numpy as np
import pytest

from mobilewam.serving import protocol as P
from mobilewam.types import Observation


def _obs(seed=0, hw=(24, 32), d_s=18):
    rng = np.random.default_rng(seed)
    img = lambda: rng.integers(0, 256, (*hw, 3), dtype=np.uint8)  # noqa: E731
    return Observation(img(), img(), rng.standard_normal(d_s).astype(np.float32), "open the drawer")


def test_infer_request_round_trip_raw_is_exact():
    obs = _obs()
    req = P.decode_request(P.encode_infer_request(obs, seed=11, request_id=5), P.Limits(), state_dim=18)
    assert isinstance(req, P.InferRequest) and req.seed == 11 and req.request_id == 5
    np.testing.assert_array_equal(req.obs.head_rgb, obs.head_rgb)
    np.testing.assert_array_equal(req.obs.wrist_rgb, obs.wrist_rgb)
    np.testing.assert_array_equal(req.obs.state, obs.state)
    assert req.obs.state.dtype == np.float32 and req.obs.instruction == "open the drawer"


def test_jpeg_round_trip_is_close_and_rgb_ordered():
    obs = _obs(hw=(48, 64))
    obs.head_rgb[:] = (250, 10, 10)  # pure red: a BGR/RGB swap would show up as blue
    req = P.decode_request(P.encode_infer_request(obs, image_format="jpeg", jpeg_quality=95), P.Limits())
    assert req.obs.head_rgb.shape == (48, 64, 3)
    assert np.abs(req.obs.head_rgb.astype(int) - obs.head_rgb.astype(int)).mean() < 4
    assert req.obs.head_rgb[..., 0].mean() > 200 and req.obs.head_rgb[..., 2].mean() < 50


def test_result_and_error_replies_decode():
    acts = np.arange(8, dtype=np.float32).reshape(2, 4)
    res = P.decode_reply(P.encode_result(acts, {"total": 1.5}, 3))
    assert isinstance(res, P.InferResult) and res.request_id == 3 and res.timing_ms == {"total": 1.5}
    np.testing.assert_array_equal(res.actions, acts)
    err = P.decode_reply(P.encode_error(P.BAD_REQUEST, "obs is missing ['state']", 4))
    assert err == P.ErrorReply(P.BAD_REQUEST, "obs is missing ['state']", 4)
    meta = P.decode_reply(P.encode_metadata({"hw": (1, 2), "n": np.int64(3)}, kind="hello"))
    assert meta == {"hw": [1, 2], "n": 3}


def _frame(obs_map, **top):
    return msgpack.packb({"v": P.PROTOCOL_VERSION, "type": "infer", "id": 1, "obs": obs_map, **top},
                         use_bin_type=True)


def _good_obs_map(obs):
    return {"head_rgb": P.encode_image(obs.head_rgb), "wrist_rgb": P.encode_image(obs.wrist_rgb),
            "state": P.pack_array(obs.state), "instruction": obs.instruction}


@pytest.mark.parametrize("mutate, code, needle", [
    (lambda m: m.pop("state"), P.BAD_REQUEST, "missing ['state']"),
    (lambda m: m.update(state=P.pack_array(np.zeros(5, np.float32))), P.BAD_REQUEST, "expects [18]"),
    (lambda m: m.update(state=P.pack_array(np.zeros(18, np.int64))), P.BAD_REQUEST, "dtype 'int64'"),
    (lambda m: m.update(state=P.pack_array(np.full(18, np.nan, np.float32))), P.BAD_REQUEST, "NaN"),
    (lambda m: m.update(head_rgb=P.pack_array(np.zeros((4, 4), np.uint8)) | {"format": "raw"}),
     P.BAD_REQUEST, "expected 3-D"),
    (lambda m: m.update(head_rgb=P.pack_array(np.zeros((4, 4, 3), np.float32)) | {"format": "raw"}),
     P.BAD_REQUEST, "obs.head_rgb: dtype 'float32'"),
    (lambda m: m["wrist_rgb"].update(data=m["wrist_rgb"]["data"][:-1]), P.BAD_REQUEST, "needs"),
    (lambda m: m.update(wrist_rgb={"format": "jpeg", "data": b"\xff\xd8\xff\xe0garbage"}), P.BAD_REQUEST,
     "corrupt JPEG"),
    (lambda m: m.update(wrist_rgb={"format": "png", "data": b"x"}), P.BAD_REQUEST, "image format"),
    (lambda m: m.update(instruction=7), P.BAD_REQUEST, "instruction must be a string"),
    (lambda m: m.update(instruction="x" * 5000), P.TOO_LARGE, "instruction"),
    (lambda m: m.update(head_rgb={"format": "raw", "dtype": "uint8", "shape": [5000, 10, 3], "data": b""}),
     P.TOO_LARGE, "exceed"),
])
def test_malformed_fields_raise_named_errors(mutate, code, needle):
    m = _good_obs_map(_obs())
    mutate(m)
    with pytest.raises(P.ProtocolError) as ei:
        P.decode_request(_frame(m), P.Limits(), state_dim=18)
    assert ei.value.code == code and needle in str(ei.value), str(ei.value)


def test_truncated_jpeg_is_refused():
    obs = _obs(hw=(64, 64))
    data = P.encode_image(obs.head_rgb, "jpeg")["data"]
    m = _good_obs_map(obs) | {"head_rgb": {"format": "jpeg", "data": data[: len(data) * 2 // 3]}}
    with pytest.raises(P.ProtocolError, match="obs.head_rgb.*JPEG"):
        P.decode_request(_frame(m), P.Limits())


def test_jpeg_over_pixel_limit_refused_before_decoding():
    big = np.zeros((300, 200, 3), np.uint8)
    m = _good_obs_map(_obs()) | {"head_rgb": P.encode_image(big, "jpeg")}
    with pytest.raises(P.ProtocolError) as ei:
        P.decode_request(_frame(m), P.Limits(max_image_pixels=200 * 200))
    assert ei.value.code == P.TOO_LARGE and "300x200" in str(ei.value)


@pytest.mark.parametrize("frame, code, needle", [
    (b"\xc1not msgpack", P.BAD_REQUEST, "not valid msgpack"),
    ("a text frame", P.BAD_REQUEST, "text frame"),
    (msgpack.packb([1, 2]), P.BAD_REQUEST, "must be a msgpack map"),
    (msgpack.packb({"v": 99, "type": "infer"}), P.UNSUPPORTED_VERSION, "version 99"),
    (msgpack.packb({"v": 1, "type": "shutdown", "id": 1}), P.BAD_REQUEST, "unknown message type"),
    (msgpack.packb({"v": 1, "type": "infer", "id": 1}), P.BAD_REQUEST, "missing 'obs'"),
    (msgpack.packb({"v": 1, "type": "infer", "id": "x"}), P.BAD_REQUEST, "'id' must be an int"),
    (msgpack.packb({"v": 1, "type": "infer", "id": 2, "seed": -1, "obs": {}}), P.BAD_REQUEST, "'seed'"),
    (msgpack.packb({"v": 1, "type": "infer", "seed": 1, "obs": {}}), P.BAD_REQUEST, "request has no 'id'"),
    (msgpack.packb({"v": 1, "type": "metadata"}), P.BAD_REQUEST, "request has no 'id'"),
    (b"\x00" * 2000, P.TOO_LARGE, "exceeds the limit"),
])
def test_malformed_frames_raise_named_errors(frame, code, needle):
    with pytest.raises(P.ProtocolError) as ei:
        P.decode_request(frame, P.Limits(max_message_bytes=1000))
    assert ei.value.code == code and needle in str(ei.value), str(ei.value)


def test_limits_validate():
    with pytest.raises(ValueError, match="max_message_bytes"):
        P.Limits(max_message_bytes=0)


def test_jpeg_of_thousands_of_empty_scans_is_a_bad_request_before_decoding():
    """A 64x64 header (every size check passes) followed by 2000 empty scans: once minutes of decode-thread
    time per request; now refused by the structure walk."""
    def seg(marker, payload):
        return b"\xff" + bytes([marker]) + (len(payload) + 2).to_bytes(2, "big") + payload

    bomb = (b"\xff\xd8" + seg(0xDB, b"\x00" + b"\x01" * 64)
            + seg(0xC0, bytes([8]) + (64).to_bytes(2, "big") * 2 + bytes([1, 1, 0x11, 0]))
            + seg(0xC4, bytes([0, 1] + [0] * 15 + [0])) + seg(0xDA, bytes([1, 1, 0, 0, 63, 0])) * 2000 + b"\xff\xd9")
    m = _good_obs_map(_obs()) | {"head_rgb": {"format": "jpeg", "data": bomb}}
    with pytest.raises(P.ProtocolError) as ei:
        P.decode_request(_frame(m), P.Limits())
    assert ei.value.code == P.BAD_REQUEST and "more than 256 scans" in str(ei.value)
