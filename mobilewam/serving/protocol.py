"""Wire protocol of the policy server: typed messages, msgpack framing, validation with clear errors.

Light on purpose: numpy + msgpack only (cv2 is imported lazily, for JPEG). The robot-side client imports this
module, so it must never import torch.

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
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np

from mobilewam.types import Observation

PROTOCOL_VERSION = 1
IMAGE_KEYS = ("head_rgb", "wrist_rgb")
IMAGE_FORMATS = ("raw", "jpeg")
STATE_DTYPES = ("float32", "float64")  # float64 is accepted and cast; anything else is refused

# error codes carried by {"type": "error"}
BAD_REQUEST = "bad_request"  # malformed message: missing keys, wrong shapes / dtypes, undecodable image
TOO_LARGE = "too_large"  # payload over Limits.max_message_bytes or an image over the pixel limits
UNSUPPORTED_VERSION = "unsupported_version"
BUSY = "busy"  # the inference queue is full
INTERNAL = "internal"  # the policy raised; the server keeps serving


class ProtocolError(ValueError):
    """A message that cannot be accepted; ``code`` is one of the error codes above."""

    def __init__(self, message: str, code: str = BAD_REQUEST):
        super().__init__(message)
        self.code = code


@dataclass
class Limits:
    """Server-side bounds on what one request may carry (checked before any image is decoded)."""

    max_message_bytes: int = 16 * 2**20
    max_image_side: int = 4096
    max_image_pixels: int = 4096 * 4096
    max_state_dim: int = 1024
    max_instruction_chars: int = 4096

    def __post_init__(self):
        for name in ("max_message_bytes", "max_image_side", "max_image_pixels", "max_state_dim",
                     "max_instruction_chars"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"Limits.{name} must be >= 1, got {getattr(self, name)}")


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
    return {"dtype": a.dtype.name, "shape": list(a.shape), "data": a.tobytes()}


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
        raise ProtocolError(f"{what}: dtype {dtype_name!r} not accepted, expected one of {list(dtypes)}")
    try:
        dtype = np.dtype(dtype_name)
    except TypeError as e:
        raise ProtocolError(f"{what}: unknown dtype {dtype_name!r}") from e
    if dtype.hasobject or dtype.kind not in "biuf":
        raise ProtocolError(f"{what}: dtype {dtype_name!r} is not a numeric dtype")
    if not isinstance(shape, (list, tuple)) or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0
                                                       for s in shape):
        raise ProtocolError(f"{what}: shape must be a list of non-negative ints, got {shape!r}")
    if ndim is not None and len(shape) != ndim:
        raise ProtocolError(f"{what}: expected {ndim}-D, got shape {list(shape)}")
    n = math.prod(shape)
    if max_elems is not None and n > max_elems:
        raise ProtocolError(f"{what}: {n} elements exceed the limit of {max_elems}", TOO_LARGE)
    if not isinstance(data, (bytes, bytearray)):
        raise ProtocolError(f"{what}: data must be binary, got {type(data).__name__}")
    if len(data) != n * dtype.itemsize:
        raise ProtocolError(f"{what}: shape {list(shape)} x {dtype.name} needs {n * dtype.itemsize} bytes, "
                            f"got {len(data)}")
    return np.frombuffer(data, dtype=dtype.newbyteorder("<")).reshape(shape)


# ---------------------------------------------------------------------------------------------- images


def encode_image(img: np.ndarray, fmt: str = "raw", jpeg_quality: int = 90) -> dict:
    """(H, W, 3) uint8 RGB -> wire map. JPEG needs cv2 on the robot."""
    img = np.asarray(img)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"images must be (H, W, 3) uint8 RGB, got {img.dtype} {img.shape}")
    if fmt == "raw":
        return {"format": "raw", **pack_array(img)}
    if fmt == "jpeg":
        import cv2  # optional on the robot: only JPEG needs it

        ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(img[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY,
                                                                           int(jpeg_quality)])
        if not ok:
            raise ValueError("cv2.imencode failed to encode the image as JPEG")
        return {"format": "jpeg", "data": buf.tobytes()}
    raise ValueError(f"image format must be one of {IMAGE_FORMATS}, got {fmt!r}")


def _check_image_size(h: int, w: int, what: str, limits: Limits) -> None:
    if h < 1 or w < 1:
        raise ProtocolError(f"{what}: empty image {h}x{w}")
    if max(h, w) > limits.max_image_side or h * w > limits.max_image_pixels:
        raise ProtocolError(f"{what}: image {h}x{w} exceeds the limits (side <= {limits.max_image_side}, "
                            f"pixels <= {limits.max_image_pixels})", TOO_LARGE)


def decode_image(d: Any, what: str, limits: Limits) -> np.ndarray:
    """Wire map -> (H, W, 3) uint8 RGB; a ProtocolError naming ``what`` if it is not a valid image."""
    if not isinstance(d, dict):
        raise ProtocolError(f"{what}: expected an image map with 'format', got {type(d).__name__}")
    fmt = d.get("format")
    if fmt not in IMAGE_FORMATS:
        raise ProtocolError(f"{what}: image format must be one of {list(IMAGE_FORMATS)}, got {fmt!r}")
    if fmt == "raw":
        shape = d.get("shape")
        if isinstance(shape, (list, tuple)) and len(shape) == 3 and all(isinstance(v, int) for v in shape):
            _check_image_size(shape[0], shape[1], what, limits)  # before the byte count: a clear TOO_LARGE
        img = unpack_array(d, what, dtypes=("uint8",), ndim=3, max_elems=3 * limits.max_image_pixels)
        h, w, c = img.shape
        if c != 3:
            raise ProtocolError(f"{what}: expected 3 channels (H, W, 3), got shape {list(img.shape)}")
    else:
        data = d.get("data")
        if not isinstance(data, (bytes, bytearray)) or not data:
            raise ProtocolError(f"{what}: JPEG 'data' must be non-empty bytes")
        from mobilewam.frames import FrameError, decode_jpeg, jpeg_info  # server side only (cv2)

        data = bytes(data)
        try:
            info = jpeg_info(data)  # structure and size from the headers, before any pixel is decoded
        except FrameError as e:
            raise ProtocolError(f"{what}: corrupt JPEG: {e.reason}") from None
        h, w = info["height"], info["width"]
    _check_image_size(h, w, what, limits)
    if fmt == "jpeg":
        try:  # strict: libjpeg warnings (corrupt entropy data) are errors, not garbage pixels
            img = decode_jpeg(data, where=what, strict=True)
        except FrameError as e:
            raise ProtocolError(str(e)) from None
    return np.ascontiguousarray(img)


# ---------------------------------------------------------------------------------------------- messages


def _pack(msg: dict) -> bytes:
    return msgpack.packb({"v": PROTOCOL_VERSION, **msg}, use_bin_type=True)


def _unpack(data: Any, max_bytes: int | None = None) -> dict:
    if isinstance(data, str):
        raise ProtocolError("expected a binary msgpack frame, got a text frame")
    if max_bytes is not None and len(data) > max_bytes:
        raise ProtocolError(f"message of {len(data)} bytes exceeds the limit of {max_bytes} bytes", TOO_LARGE)
    try:
        msg = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except Exception as e:  # msgpack raises several unrelated types for garbage input
        raise ProtocolError(f"message is not valid msgpack ({type(e).__name__}: {e})") from e
    if not isinstance(msg, dict):
        raise ProtocolError(f"message must be a msgpack map, got {type(msg).__name__}")
    if msg.get("v") != PROTOCOL_VERSION:
        raise ProtocolError(f"protocol version {msg.get('v')!r} not supported (server speaks {PROTOCOL_VERSION})",
                            UNSUPPORTED_VERSION)
    return msg


def _request_id(msg: dict) -> int:
    rid = msg.get("id", 0)
    if not isinstance(rid, int) or isinstance(rid, bool):
        raise ProtocolError(f"'id' must be an int, got {type(rid).__name__}")
    return rid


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


def peek_request_id(data: Any) -> int | None:
    """Best-effort id of a (possibly malformed) request, so that error replies can name it."""
    try:
        msg = msgpack.unpackb(data, raw=False) if isinstance(data, (bytes, bytearray)) else None
    except Exception:  # malformed input is reported by decode_request; here an unknown id is the answer
        return None
    rid = msg.get("id") if isinstance(msg, dict) else None
    return rid if isinstance(rid, int) and not isinstance(rid, bool) else None


def decode_request(data: Any, limits: Limits, *, state_dim: int | None = None) -> InferRequest | MetadataRequest:
    """Validate one client frame; ``state_dim`` (from the policy metadata) pins the proprio length.

    Image sizes are not pinned: the policy resizes each view into its half of the composite frame."""
    msg = _unpack(data, limits.max_message_bytes)
    rid = _request_id(msg)
    kind = msg.get("type")
    if kind == "metadata":
        return MetadataRequest(rid)
    if kind != "infer":
        raise ProtocolError(f"unknown message type {kind!r}; expected 'infer' or 'metadata'")
    seed = msg.get("seed")
    if seed is not None and (not isinstance(seed, int) or isinstance(seed, bool) or not 0 <= seed < 2**63):
        raise ProtocolError(f"'seed' must be null or an int in [0, 2**63), got {seed!r}")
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
    if not np.all(np.isfinite(state)):
        raise ProtocolError("obs.state contains NaN or inf")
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
    return _pack({"type": "error", "id": request_id, "code": code, "message": message})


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


def decode_reply(data: Any) -> InferResult | ErrorReply | dict:
    """Client side: a server frame -> InferResult, ErrorReply, or the metadata dict (hello / metadata)."""
    msg = _unpack(data)
    kind = msg.get("type")
    if kind == "result":
        actions = unpack_array(msg.get("actions"), "result.actions", dtypes=("float32",), ndim=2)
        return InferResult(actions.copy(), dict(msg.get("timing_ms") or {}), msg.get("id") or 0)
    if kind == "error":
        return ErrorReply(str(msg.get("code")), str(msg.get("message")), msg.get("id"))
    if kind in ("hello", "metadata"):
        meta = msg.get("metadata")
        if not isinstance(meta, dict):
            raise ProtocolError(f"{kind} message without a metadata map")
        return meta
    raise ProtocolError(f"unknown reply type {kind!r}")
