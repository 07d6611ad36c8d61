"""Bounded msgpack decoding and safe quoting of client values (numpy-free, torch-free: the robot imports it).

msgpack's own ``max_*_len`` limits bound each container and string, but not how many objects a frame holds:
a 3.6 MB frame of nested 60-element arrays of empty arrays unpacks into 268 MB of Python lists (measured
here), and a 15 MB frame into 2 GB. ``scan`` therefore walks the frame's headers first (O(number of objects),
payload bytes are skipped, never copied) and refuses a frame that nests deeper than ``max_depth``, holds more
than ``max_objects`` objects, or has any container / string / bin over its limit, any ext type, truncated data
or trailing bytes. Only then is it unpacked, once, by ``msgpack.unpackb`` with the same explicit limits.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import msgpack

QUOTE_CHARS = 32  # the most of any client value that an error message (reply or log line) repeats


class FrameRejected(ValueError):
    """A frame that is not bounded, well-formed msgpack; ``too_large`` tells a size limit from garbage."""

    def __init__(self, message: str, too_large: bool = False):
        super().__init__(message)
        self.too_large = too_large


@dataclass(frozen=True)
class MsgpackLimits:
    max_depth: int = 6  # a request nests 4 deep: message -> obs -> image map -> shape list
    max_objects: int = 256  # a request holds ~45 objects (keys count)
    max_array_len: int = 16  # shapes are (H, W, 3) / (d_s,)
    max_map_len: int = 16  # the largest map (the message) has 5 keys
    max_str_len: int = 16 * 1024  # bytes of UTF-8: the instruction (4096 characters) is the longest string
    max_bin_len: int = 16 * 2**20  # one image / array payload

    def __post_init__(self):
        for name, v in self.__dict__.items():
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"MsgpackLimits.{name} must be an int >= 1, got {v!r}")


def quote(value: Any, limit: int = QUOTE_CHARS) -> str:
    """A short, ASCII-escaped rendering of a client value for error messages: never more than ~limit + 20
    characters whatever the value's size, and no control characters or terminal escapes reach a log."""
    if isinstance(value, (bytes, bytearray, memoryview)):
        head, n, unit = ascii(bytes(value[:limit])), len(value), "bytes"
    elif isinstance(value, str):
        head, n, unit = ascii(value[:limit]), len(value), "chars"
    elif value is None or isinstance(value, (bool, int, float)):
        text = repr(value)
        return text if len(text) <= limit else text[:limit] + "..."
    else:  # containers: their type and size, never their content
        size = f" of {len(value)}" if hasattr(value, "__len__") else ""
        return f"<{type(value).__name__}{size}>"
    return head if n <= limit else f"{head}... ({n} {unit})"


_FIXED = {0xC0: 0, 0xC2: 0, 0xC3: 0, 0xCA: 4, 0xCB: 8, 0xCC: 1, 0xCD: 2, 0xCE: 4, 0xCF: 8,
          0xD0: 1, 0xD1: 2, 0xD2: 4, 0xD3: 8}  # nil, false, true, float32/64, uint8..64, int8..64: payload bytes
_STR = {0xD9: 1, 0xDA: 2, 0xDB: 4}  # str8/16/32: bytes of the length field
_BIN = {0xC4: 1, 0xC5: 2, 0xC6: 4}
_ARRAY = {0xDC: 2, 0xDD: 4}
_MAP = {0xDE: 2, 0xDF: 4}


def scan(data: bytes, limits: MsgpackLimits) -> int:
    """Walk the msgpack headers of ``data`` without building anything; returns the number of objects.

    Raises FrameRejected naming the first violation (position in bytes, limit)."""
    n, pos, objects = len(data), 0, 0
    remaining = [1]  # items still to read at each open nesting level (the top level holds one object)

    def length(width: int) -> int:
        nonlocal pos
        if pos + width > n:
            raise FrameRejected(f"msgpack truncated at byte {pos}")
        v = int.from_bytes(data[pos: pos + width], "big")
        pos += width
        return v

    while remaining:
        if remaining[-1] == 0:
            remaining.pop()
            continue
        remaining[-1] -= 1
        if pos >= n:
            raise FrameRejected(f"msgpack truncated at byte {pos}")
        objects += 1
        if objects > limits.max_objects:
            raise FrameRejected(f"msgpack frame holds more than {limits.max_objects} objects", too_large=True)
        b = data[pos]
        pos += 1
        if b <= 0x7F or b >= 0xE0:  # positive / negative fixint
            continue
        if b in _FIXED:
            pos += _FIXED[b]
            continue
        if 0x80 <= b <= 0x9F or b in _ARRAY or b in _MAP:  # containers
            is_map = b <= 0x8F or b in _MAP
            count = (b & 0x0F) if b <= 0x9F else length((_ARRAY | _MAP)[b])
            cap = limits.max_map_len if is_map else limits.max_array_len
            if count > cap:
                raise FrameRejected(f"msgpack {'map' if is_map else 'array'} of {count} entries at byte {pos} "
                                    f"exceeds the limit of {cap}", too_large=True)
            if len(remaining) > limits.max_depth:  # remaining[0] is the top level, not a container
                raise FrameRejected(f"msgpack nests deeper than {limits.max_depth} levels", too_large=True)
            remaining.append(2 * count if is_map else count)
            continue
        if 0xA0 <= b <= 0xBF or b in _STR:
            size, cap, what = (b & 0x1F) if b <= 0xBF else length(_STR[b]), limits.max_str_len, "string"
        elif b in _BIN:
            size, cap, what = length(_BIN[b]), limits.max_bin_len, "bin"
        elif 0xC7 <= b <= 0xC9 or 0xD4 <= b <= 0xD8:
            raise FrameRejected(f"msgpack ext type (0x{b:02x}) at byte {pos - 1} is not part of the protocol")
        else:  # 0xC1: never used
            raise FrameRejected(f"invalid msgpack type byte 0x{b:02x} at byte {pos - 1}")
        if size > cap:
            raise FrameRejected(f"msgpack {what} of {size} bytes at byte {pos} exceeds the limit of {cap}",
                                too_large=True)
        pos += size
    if pos > n:
        raise FrameRejected(f"msgpack truncated: {pos} bytes announced, {n} received")
    if pos < n:
        raise FrameRejected(f"{n - pos} trailing bytes after the msgpack object")
    return objects


def unpack(data: bytes, limits: MsgpackLimits) -> Any:
    """``scan`` then one ``msgpack.unpackb`` with the same explicit limits (string map keys only)."""
    scan(data, limits)
    try:
        return msgpack.unpackb(data, raw=False, strict_map_key=True, use_list=True,
                               max_str_len=limits.max_str_len, max_bin_len=limits.max_bin_len,
                               max_array_len=limits.max_array_len, max_map_len=limits.max_map_len,
                               max_ext_len=0)
    except Exception as e:  # msgpack raises several unrelated types (invalid UTF-8, non-string keys, ...)
        raise FrameRejected(f"invalid msgpack ({type(e).__name__}: {quote(str(e), 80)})") from None
