"""Wire protocol of the policy server: typed messages, bounded msgpack framing, validation with clear errors.

Light on purpose: numpy + msgpack (+ simplejpeg for JPEG, imported lazily). The robot-side client imports this
module, so it must never import torch. The full specification, limits and error codes: ``docs/serving.md``.

One websocket binary frame = one msgpack map with string keys. Every message has ``v`` (PROTOCOL_VERSION) and
``type``. Arrays travel as ``{"dtype": str, "shape": [int], "data": bytes}`` (C order, little endian); images
as that with ``format: "raw"`` (uint8, (H, W, 3), RGB) or as ``{"format": "jpeg", "data": bytes}``.

  client -> server   {"type": "infer", "id": int, "seed": int | None,
                      "obs": {"head_rgb": IMG, "wrist_rgb": IMG, "state": ARR (d_s,) float32, "instruction": str}}
                     {"type": "metadata", "id": int}
  server -> client   {"type": "hello", "metadata": {...}}                  (once, right after the handshake)
                     {"type": "result", "id": int, "actions": ARR (H, d_a) float32, "timing_ms": {stage: ms}}
                     {"type": "metadata", "id": int, "metadata": {...}}
                     {"type": "error", "id": int | None, "code": str, "message": str}

Every frame is unpacked once (``wire.unpack``: headers scanned against ``Limits.msgpack`` first); the request
id found there is carried by every later error. Error messages quote at most ``wire.QUOTE_CHARS`` characters
of any client value, escaped.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np

from mobilewam.serving.wire import FrameRejected, MsgpackLimits, quote, unpack
from mobilewam.types import Observation

PROTOCOL_VERSION = 1
IMAGE_KEYS = ("head_rgb", "wrist_rgb")
IMAGE_FORMATS = ("raw", "jpeg")
STATE_DTYPES = ("float32", "float64")  # float64 is accepted and cast; anything else is refused
MAX_ERROR_CHARS = 400  # an error message is cut to this, whatever produced it

# error codes carried by {"type": "error"}
BAD_REQUEST = "bad_request"  # malformed message: missing keys, wrong shapes / dtypes, undecodable image, NaN state
TOO_LARGE = "too_large"  # over a size limit (message, container, string, image pixels)
UNSUPPORTED_VERSION = "unsupported_version"
OUT_OF_RANGE = "out_of_range"  # a finite state outside the checkpoint's recorded range (+ margin)
BUSY = "busy"  # the inference queue or this connection's in-flight limit is full: retry later
INTERNAL = "internal"  # the policy raised; the server keeps serving
UNSAFE_OUTPUT = "unsafe_output"  # the policy produced non-finite / out-of-bounds actions: withheld, never sent
ERROR_CODES = (BAD_REQUEST, TOO_LARGE, UNSUPPORTED_VERSION, OUT_OF_RANGE, BUSY, INTERNAL, UNSAFE_OUTPUT)


class ProtocolError(ValueError):
    """A message that cannot be accepted; ``code`` is one of the error codes above, ``request_id`` the id the
    frame carried (None when the frame could not be unpacked far enough to read it)."""

    def __init__(self, message: str, code: str = BAD_REQUEST, request_id: int | None = None):
        super().__init__(message[:MAX_ERROR_CHARS])
        self.code, self.request_id = code, request_id


@dataclass(frozen=True)
class Limits:
    """Bounds on what one request may carry; all are part of the protocol (sent in ``hello``)."""

    max_message_bytes: int = 16 * 2**20  # one frame; a larger websocket frame closes the connection (1009)
    max_image_side: int = 4096
    max_image_pixels: int = 1920 * 1200  # per view: a JPEG is refused from its header beyond this
    max_state_dim: int = 1024
    max_state_abs: float = 1e6  # |state| in robot units; far beyond any joint or pose, far below float32 overflow
    max_instruction_chars: int = 4096
    msgpack: MsgpackLimits = field(default_factory=MsgpackLimits)

    def __post_init__(self):
        for name in ("max_message_bytes", "max_image_side", "max_image_pixels", "max_state_dim",
                     "max_instruction_chars"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ValueError(f"Limits.{name} must be an int >= 1, got {getattr(self, name)!r}")
        if not self.max_state_abs > 0:
            raise ValueError(f"Limits.max_state_abs must be > 0, got {self.max_state_abs}")
        if self.msgpack.max_bin_len > self.max_message_bytes:  # a bin can never exceed its frame
            object.__setattr__(self, "msgpack", _replace_bin(self.msgpack, self.max_message_bytes))

    def to_wire(self) -> dict:
        return {"max_message_bytes": self.max_message_bytes, "max_image_side": self.max_image_side,
                "max_image_pixels": self.max_image_pixels, "max_state_dim": self.max_state_dim,
                "max_state_abs": self.max_state_abs, "max_instruction_chars": self.max_instruction_chars,
                "msgpack": dict(self.msgpack.__dict__)}


def _replace_bin(m: MsgpackLimits, n: int) -> MsgpackLimits:
    return MsgpackLimits(**{**m.__dict__, "max_bin_len": n})


@dataclass
class InferRequest:
    obs: Observation
    seed: int | None = None
    request_id: int = 0


@dataclass
class MetadataRequest:
    request_id: int = 0


@dataclass
class InferResult:
    actions: np.ndarray  # (H, d_a) float32, robot units
    timing_ms: dict[str, float] = field(default_factory=dict)  # server-side stages
    request_id: int = 0


@dataclass
class ErrorReply:
    code: str
    message: str
    request_id: int | None = None


# ---------------------------------------------------------------------------------------------- arrays


def pack_array(a: np.ndarray) -> dict:
    a = np.ascontiguousarray(a)
    if a.dtype.byteorder == ">":
        a = a.astype(a.dtype.newbyteorder("<"))
    return {"dtype": a.dtype.name, "shape": list(a.shape), "data": memoryview(a).cast("B")}  # no copy


def unpack_array(d: Any, what: str, *, dtypes: tuple[str, ...] | None = None, ndim: int | None = None,
                 max_elems: int | None = None) -> np.ndarray:
    """Strictly decode ``{"dtype", "shape", "data"}``; every inconsistency is a ProtocolError naming ``what``."""
    if not isinstance(d, dict):
        raise ProtocolError(f"{what}: expected an array map {{dtype, shape, data}}, got {type(d).__name__}")
    missing = [k for k in ("dtype", "shape", "data") if k not in d]
    if missing:
        raise ProtocolError(f"{what}: array map is missing {missing}")
    dtype_name, shape, data = d["dtype"], d["shape"], d["data"]
    if not isinstance(dtype_name, str):
        raise ProtocolError(f"{what}: dtype must be a string, got {type(dtype_name).__name__}")
    if dtypes is not None and dtype_name not in dtypes:
        raise ProtocolError(f"{what}: dtype {quote(dtype_name)} not accepted, expected one of {list(dtypes)}")
    try:
        dtype = np.dtype(dtype_name)
    except TypeError:
        raise ProtocolError(f"{what}: unknown dtype {quote(dtype_name)}") from None
    if dtype.hasobject or dtype.kind not in "biuf":
        raise ProtocolError(f"{what}: dtype {quote(dtype_name)} is not a numeric dtype")
    if not isinstance(shape, list) or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0
                                              for s in shape):
        raise ProtocolError(f"{what}: shape must be a list of non-negative ints, got {quote(shape)}")
    if ndim is not None and len(shape) != ndim:
        raise ProtocolError(f"{what}: expected {ndim}-D, got shape {shape}")
    n = math.prod(shape)
    if max_elems is not None and n > max_elems:
        raise ProtocolError(f"{what}: {n} elements exceed the limit of {max_elems}", TOO_LARGE)
    if not isinstance(data, bytes):
        raise ProtocolError(f"{what}: data must be binary, got {type(data).__name__}")
    if len(data) != n * dtype.itemsize:
        raise ProtocolError(f"{what}: shape {shape} x {dtype.name} needs {n * dtype.itemsize} bytes, "
                            f"got {len(data)}")
    return np.frombuffer(data, dtype=dtype.newbyteorder("<")).reshape(shape)


# ---------------------------------------------------------------------------------------------- images


def encode_image(img: np.ndarray, fmt: str = "raw", jpeg_quality: int = 90) -> dict:
    """(H, W, 3) uint8 RGB -> wire map. JPEG uses simplejpeg (libjpeg-turbo; 2.5x faster than cv2 here)."""
    img = np.asarray(img)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"images must be (H, W, 3) uint8 RGB, got {img.dtype} {img.shape}")
    if fmt == "raw":
        return {"format": "raw", **pack_array(img)}
    if fmt == "jpeg":
        import simplejpeg  # only JPEG needs it

        data = simplejpeg.encode_jpeg(np.ascontiguousarray(img), quality=int(jpeg_quality), colorspace="RGB",
                                      colorsubsampling="420")
        return {"format": "jpeg", "data": data}
    raise ValueError(f"image format must be one of {IMAGE_FORMATS}, got {fmt!r}")


def _check_image_size(h: int, w: int, what: str, limits: Limits) -> None:
    if h < 1 or w < 1:
        raise ProtocolError(f"{what}: empty image {h}x{w}")
    if max(h, w) > limits.max_image_side or h * w > limits.max_image_pixels:
        raise ProtocolError(f"{what}: image {h}x{w} exceeds the limits (side <= {limits.max_image_side}, "
                            f"pixels <= {limits.max_image_pixels})", TOO_LARGE)


def decode_image(d: Any, what: str, limits: Limits) -> np.ndarray:
    """Wire map -> (H, W, 3) uint8 RGB; a ProtocolError naming ``what`` if it is not a valid image.

    Sizes are checked before any pixel buffer exists: raw from the shape field, JPEG from its frame header."""
    if not isinstance(d, dict):
        raise ProtocolError(f"{what}: expected an image map with 'format', got {type(d).__name__}")
    fmt = d.get("format")
    if fmt not in IMAGE_FORMATS:
        raise ProtocolError(f"{what}: image format must be one of {list(IMAGE_FORMATS)}, got {quote(fmt)}")
    if fmt == "raw":
        shape = d.get("shape")
        if isinstance(shape, list) and len(shape) == 3 and all(isinstance(v, int) for v in shape):
            _check_image_size(shape[0], shape[1], what, limits)  # before the byte count: a clear TOO_LARGE
        img = unpack_array(d, what, dtypes=("uint8",), ndim=3, max_elems=3 * limits.max_image_pixels)
        if img.shape[2] != 3:
            raise ProtocolError(f"{what}: expected 3 channels (H, W, 3), got shape {list(img.shape)}")
        _check_image_size(img.shape[0], img.shape[1], what, limits)
        return img  # read-only view of the frame's bytes: no copy
    data = d.get("data")
    if not isinstance(data, bytes) or not data:
        raise ProtocolError(f"{what}: JPEG 'data' must be non-empty bytes")
    import simplejpeg

    from mobilewam.frames import FrameError, decode_jpeg  # server side only

    try:
        h, w, _, _ = simplejpeg.decode_jpeg_header(data)  # the SOF size, before anything is decoded
    except ValueError as e:
        raise ProtocolError(f"{what}: corrupt JPEG: no readable header ({quote(str(e), 60)})") from None
    _check_image_size(h, w, what, limits)
    try:  # strict per call: libjpeg warnings are errors of this call only; max_pixels: refused from the header
        img = decode_jpeg(data, where=what, strict=True, max_pixels=limits.max_image_pixels)
    except FrameError as e:
        raise ProtocolError(str(e)) from None
    _check_image_size(img.shape[0], img.shape[1], what, limits)
    return img


# ---------------------------------------------------------------------------------------------- messages


def _pack(msg: dict) -> bytes:
    return msgpack.packb({"v": PROTOCOL_VERSION, **msg}, use_bin_type=True)


def _unpack(data: Any, limits: Limits) -> dict:
    if isinstance(data, str):
        raise ProtocolError("expected a binary msgpack frame, got a text frame")
    if len(data) > limits.max_message_bytes:
        raise ProtocolError(f"message of {len(data)} bytes exceeds the limit of {limits.max_message_bytes} bytes",
                            TOO_LARGE)
    try:
        msg = unpack(data, limits.msgpack)
    except FrameRejected as e:
        raise ProtocolError(f"message is not valid msgpack: {e}", TOO_LARGE if e.too_large else BAD_REQUEST) \
            from None
    if not isinstance(msg, dict):
        raise ProtocolError(f"message must be a msgpack map, got {type(msg).__name__}")
    rid = msg.get("id")
    rid = rid if isinstance(rid, int) and not isinstance(rid, bool) else None
    v = msg.get("v")
    if type(v) is not int or v != PROTOCOL_VERSION:  # True == 1 and 1.0 == 1 in Python: not versions
        raise ProtocolError(f"protocol version {quote(v)} not supported (server speaks "
                            f"{PROTOCOL_VERSION})", UNSUPPORTED_VERSION, rid)
    return msg


def encode_infer_request(obs: Observation, *, seed: int | None = None, request_id: int = 0,
                         image_format: str = "raw", jpeg_quality: int = 90) -> bytes:
    return _pack({
        "type": "infer", "id": int(request_id), "seed": None if seed is None else int(seed),
        "obs": {
            "head_rgb": encode_image(obs.head_rgb, image_format, jpeg_quality),
            "wrist_rgb": encode_image(obs.wrist_rgb, image_format, jpeg_quality),
            "state": pack_array(np.asarray(obs.state, np.float32)),
            "instruction": obs.instruction,
        },
    })


def encode_metadata_request(request_id: int = 0) -> bytes:
    return _pack({"type": "metadata", "id": int(request_id)})


def decode_request(data: Any, limits: Limits, *, state_dim: int | None = None) -> InferRequest | MetadataRequest:
    """Validate one client frame (unpacked once); ``state_dim`` (from the policy metadata) pins the proprio
    length. Every ProtocolError carries the frame's request id once it could be read.

    Image sizes are not pinned: the policy resizes each view into its half of the composite frame."""
    msg = _unpack(data, limits)
    if "id" not in msg:  # the protocol's every request carries one: its reply must be matchable
        raise ProtocolError("request has no 'id' (an int the reply echoes)")
    rid = msg["id"]
    if not isinstance(rid, int) or isinstance(rid, bool) or not -2**63 <= rid < 2**64:
        raise ProtocolError(f"'id' must be an int, got {quote(rid)}")
    try:
        return _decode_body(msg, rid, limits, state_dim)
    except ProtocolError as e:
        e.request_id = rid
        raise


def _decode_body(msg: dict, rid: int, limits: Limits, state_dim: int | None) -> InferRequest | MetadataRequest:
    kind = msg.get("type")
    if kind == "metadata":
        return MetadataRequest(rid)
    if kind != "infer":
        raise ProtocolError(f"unknown message type {quote(kind)}; expected 'infer' or 'metadata'")
    seed = msg.get("seed")
    if seed is not None and (not isinstance(seed, int) or isinstance(seed, bool) or not 0 <= seed < 2**63):
        raise ProtocolError(f"'seed' must be null or an int in [0, 2**63), got {quote(seed)}")
    obs = msg.get("obs")
    if not isinstance(obs, dict):
        raise ProtocolError("missing 'obs' map (head_rgb, wrist_rgb, state, instruction)")
    missing = [k for k in (*IMAGE_KEYS, "state", "instruction") if k not in obs]
    if missing:
        raise ProtocolError(f"obs is missing {missing}")
    instruction = obs["instruction"]
    if not isinstance(instruction, str):
        raise ProtocolError(f"obs.instruction must be a string, got {type(instruction).__name__}")
    if len(instruction) > limits.max_instruction_chars:
        raise ProtocolError(f"obs.instruction has {len(instruction)} characters, limit {limits.max_instruction_chars}",
                            TOO_LARGE)
    state = unpack_array(obs["state"], "obs.state", dtypes=STATE_DTYPES, ndim=1, max_elems=limits.max_state_dim)
    if state_dim is not None and state.shape != (state_dim,):
        raise ProtocolError(f"obs.state has shape {list(state.shape)}, the policy expects [{state_dim}]")
    bad = np.flatnonzero(~np.isfinite(state))
    if bad.size:
        raise ProtocolError(f"obs.state contains NaN or inf ({bad.size} values, first at index {int(bad[0])})")
    big = np.flatnonzero(np.abs(state) > limits.max_state_abs)
    if big.size:
        raise ProtocolError(f"obs.state[{int(big[0])}] = {float(state[big[0]])!r} exceeds |state| <= "
                            f"{limits.max_state_abs:g} ({big.size} values)", OUT_OF_RANGE)
    images = {k: decode_image(obs[k], f"obs.{k}", limits) for k in IMAGE_KEYS}
    try:
        obs = Observation(images["head_rgb"], images["wrist_rgb"], state.astype(np.float32), instruction)
    except ValueError as e:  # the shared contract's own checks
        raise ProtocolError(f"obs: {e}") from None
    return InferRequest(obs, seed, rid)


def encode_result(actions: np.ndarray, timing_ms: dict[str, float], request_id: int) -> bytes:
    return _pack({"type": "result", "id": request_id, "actions": pack_array(np.asarray(actions, np.float32)),
                  "timing_ms": {str(k): float(v) for k, v in timing_ms.items()}})


def encode_error(code: str, message: str, request_id: int | None = None) -> bytes:
    return _pack({"type": "error", "id": request_id, "code": code, "message": message[:MAX_ERROR_CHARS]})


def encode_metadata(metadata: dict, request_id: int | None = None, kind: str = "metadata") -> bytes:
    return _pack({"type": kind, "id": request_id, "metadata": to_wire(metadata)})


def to_wire(x: Any) -> Any:
    """Make metadata msgpack-safe (tuples -> lists, numpy scalars -> Python)."""
    if isinstance(x, dict):
        return {str(k): to_wire(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [to_wire(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if x is None or isinstance(x, (bool, int, float, str, bytes)):
        return x
    return str(x)


# Server frames are trusted more than client frames, but still bounded: metadata may hold lists of a few
# hundred numbers (action bounds) and strings (the preset, the state layout).
REPLY_LIMITS = Limits(msgpack=MsgpackLimits(max_depth=8, max_objects=65536, max_array_len=4096,
                                            max_map_len=256, max_str_len=64 * 1024))


def decode_reply(data: Any, limits: Limits = REPLY_LIMITS) -> InferResult | ErrorReply | dict:
    """Client side: a server frame -> InferResult, ErrorReply, or the metadata dict (hello / metadata)."""
    msg = _unpack(data, limits)
    kind = msg.get("type")
    rid = msg.get("id")
    if kind == "result":
        actions = unpack_array(msg.get("actions"), "result.actions", dtypes=("float32",), ndim=2)
        timing = msg.get("timing_ms") or {}
        if not isinstance(timing, dict):
            raise ProtocolError("result.timing_ms must be a map")
        return InferResult(actions.copy(), dict(timing), rid if isinstance(rid, int) else 0)
    if kind == "error":
        return ErrorReply(str(msg.get("code")), str(msg.get("message"))[:MAX_ERROR_CHARS],
                          rid if isinstance(rid, int) else None)
    if kind in ("hello", "metadata"):
        meta = msg.get("metadata")
        if not isinstance(meta, dict):
            raise ProtocolError(f"{kind} message without a metadata map")
        return meta
    raise ProtocolError(f"unknown reply type {quote(kind)}")
