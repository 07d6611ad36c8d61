"""Camera frames: decode (JPEG/PNG ``CompressedImage`` and raw ``sensor_msgs/Image``), detect corrupt JPEGs,
resize, and composite head | wrist side by side. Pure numpy + cv2 (shared with sim data and deployment).

All decoded images are RGB uint8 ``(H, W, 3)``.

Corrupt-JPEG detection (OpenCV decodes bit-flipped JPEGs to garbage with only a stderr warning, so
``imdecode`` returning an image proves nothing):
  1. structure, before decoding: SOI first; every marker segment's length inside the buffer; one SOF with sane
     dimensions and 1 or 3 components; DQT/DHT before the first SOS; inside entropy-coded data every 0xFF is
     followed by 0x00 (stuffing) or RST0-7, RSTs cycle D0..D7 in order (and their count matches the restart
     interval where DRI is set); EOI present; only zero padding after it;
  2. libjpeg's own warnings during decode ("Corrupt JPEG data: N extraneous bytes", "premature end", "bad
     Huffman code"): captured by pointing fd 2 at a temp file around ``cv2.imdecode``; concurrent decodes
     (threads) share the window and any decode that saw text is decoded again alone, so a warning is always
     pinned on its own frame (``_Stderr``); unrelated text caught in a window is written back to stderr;
  3. the decoded size must equal the SOF size (or its 1/2, 1/4, 1/8 reduction).
A single flipped bit that changes one coefficient without desynchronising the Huffman stream is a valid JPEG
and undetectable by any decoder; ``temporal_outliers`` flags the visible ones against neighbouring frames.
"""
from __future__ import annotations

import collections
import os
import tempfile
import threading

import cv2
import numpy as np

DEFAULT_HW = (384, 640)
_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}
_RAW_CHANNELS = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "8uc1": 1, "8uc3": 3,
                 "mono16": 1, "16uc1": 1}


class FrameError(ValueError):
    """A frame that cannot be trusted; ``str()`` names where it came from and what is wrong."""

    def __init__(self, reason: str, where: str = ""):
        self.reason, self.where = reason, where
        super().__init__(f"{where}: {reason}" if where else reason)


# ----------------------------------------------------------------------------------------------- JPEG structure
def jpeg_info(data: bytes) -> dict:
    """Walk the marker structure; returns ``{height, width, components, progressive, restarts}`` or raises."""
    n = len(data)
    if n < 4 or data[0] != 0xFF or data[1] != 0xD8:
        raise FrameError("not a JPEG (no SOI marker 0xFFD8 at the start)")
    pos, info, seen_tables, restart_interval, eoi = 2, None, set(), 0, None
    rst_counts: list[int] = []
    while pos < n:
        if data[pos] != 0xFF:
            raise FrameError(f"JPEG marker expected at byte {pos}, found 0x{data[pos]:02x}")
        while pos < n and data[pos] == 0xFF:  # fill bytes
            pos += 1
        if pos >= n:
            break
        marker = data[pos]
        pos += 1
        if marker == 0xD9:
            eoi = pos
            break
        if marker in (0xD8, 0x00) or 0xD0 <= marker <= 0xD7:
            raise FrameError(f"unexpected JPEG marker 0xFF{marker:02x} at byte {pos - 2}")
        if pos + 2 > n:
            raise FrameError("JPEG truncated inside a marker segment")
        seg_len = (data[pos] << 8) | data[pos + 1]
        if seg_len < 2 or pos + seg_len > n:
            raise FrameError(f"JPEG segment 0xFF{marker:02x} length {seg_len} runs past the end ({n} bytes)")
        seg = data[pos + 2: pos + seg_len]
        if marker in _SOF:
            if info is not None:
                raise FrameError("JPEG has more than one SOF (frame header)")
            if len(seg) < 6:
                raise FrameError("JPEG SOF segment too short")
            h, w, nc = (seg[1] << 8) | seg[2], (seg[3] << 8) | seg[4], seg[5]
            if h == 0 or w == 0 or nc not in (1, 3) or len(seg) < 6 + 3 * nc:
                raise FrameError(f"JPEG SOF has bad size {w}x{h} or {nc} components")
            info = {"height": h, "width": w, "components": nc, "progressive": marker in (0xC2, 0xC6, 0xCA),
                    "samp": [(seg[7 + 3 * c] >> 4, seg[7 + 3 * c] & 15) for c in range(nc)]}
        elif marker in (0xC4, 0xDB):
            seen_tables.add(marker)
        elif marker == 0xDD:
            if len(seg) < 2:
                raise FrameError("JPEG DRI segment too short")
            restart_interval = (seg[0] << 8) | seg[1]
        pos += seg_len
        if marker == 0xDA:
            if info is None or 0xDB not in seen_tables:
                raise FrameError("JPEG scan (SOS) before the frame header or quantisation tables")
            pos, rsts = _scan_entropy(data, pos)
            rst_counts.append(rsts)
    if info is None:
        raise FrameError("JPEG has no frame header (SOF)")
    if eoi is None:
        raise FrameError("JPEG truncated: no EOI marker (0xFFD9)")
    if not rst_counts:
        raise FrameError("JPEG has no scan (SOS)")
    tail = data[eoi:]
    if tail and tail.count(0) != len(tail):
        raise FrameError(f"{len(tail)} non-padding bytes after the JPEG EOI marker")
    if restart_interval and not info["progressive"]:
        hmax = max(s[0] for s in info["samp"])
        vmax = max(s[1] for s in info["samp"])
        mcus = -(-info["width"] // (8 * hmax)) * -(-info["height"] // (8 * vmax))
        expect = -(-mcus // restart_interval) - 1
        if rst_counts[0] != expect:
            raise FrameError(f"JPEG has {rst_counts[0]} restart markers, the restart interval implies {expect}")
    info["restarts"] = sum(rst_counts)
    return info


def _scan_entropy(data: bytes, pos: int) -> tuple[int, int]:
    """Check entropy-coded bytes from ``pos`` (vectorised); returns (position of the next real marker, RSTs)."""
    arr = np.frombuffer(data, np.uint8, offset=pos)
    ff = np.flatnonzero(arr[:-1] == 0xFF)
    nxt = arr[ff + 1]
    rst_mask = (nxt >= 0xD0) & (nxt <= 0xD7)
    marker = ~((nxt == 0x00) | (nxt == 0xFF) | rst_mask)
    if not marker.any():
        raise FrameError("JPEG truncated inside entropy-coded data (no marker after the scan)")
    m = int(np.argmax(marker))
    j, code = pos + int(ff[m]), int(nxt[m])
    rst = nxt[:m][rst_mask[:m]].astype(np.int64) - 0xD0
    wrong = np.flatnonzero(rst != np.arange(len(rst)) % 8)
    if wrong.size:
        k = int(wrong[0])
        raise FrameError(f"JPEG restart markers out of order (RST{rst[k]} where RST{k % 8} was due)")
    if code in (0xD9, 0xC4, 0xDA, 0xDB, 0xDD, 0xDC, 0xFE) or 0xE0 <= code <= 0xEF:
        return j, len(rst)
    raise FrameError(f"invalid byte pair 0xFF{code:02x} inside JPEG entropy-coded data at byte {j}")


# ------------------------------------------------------------------------------------ decode with warnings
class _Period:
    """Text caught while the shared capture was open; flushed (what no exclusive re-decode claimed) once
    every decode that saw text in it has been re-decoded alone."""

    def __init__(self):
        self.lines: list[str] = []
        self.claimed: list[str] = []
        self.suspects = 0
        self.closed = False


class _Stderr:
    """Capture C-level writes to fd 2 (libjpeg warnings) around decodes, from any number of threads.

    fd 2 is process-wide, so text cannot be attributed to one of several concurrent decodes. Concurrent decodes
    share one capture window (``shared``: fd 2 points at a temp file while at least one decode runs); a decode
    during which the file grew is a suspect and is decoded again alone (``exclusive``: no other decode runs, as
    when every decode was serialised) - its text, and only its, decides. libjpeg is deterministic, so the
    re-decode prints exactly what the first one did. Text of a shared window that no re-decode accounts for
    (OpenCV's "[ WARN:..." log, other threads' writes) is written back to the real stderr, once the window closes.
    As before, a non-log line another thread writes during the (exclusive) window of a frame is taken for a
    libjpeg warning of that frame. A child forked while a window is open gets its real stderr back
    (``register_at_fork``); a subprocess spawned by another thread meanwhile inherits fd 2 on the temp file, and
    what it writes there is passed on (late) when a window closes or the next one opens."""

    cond = threading.Condition()
    _file = None
    _pid = None
    _active = 0  # decodes inside the shared window
    _excl = 0  # exclusive captures waiting or running (new shared windows wait for them)
    _excl_busy = False
    _saved: int | None = None  # the real fd 2 while a window (shared or exclusive) has fd 2 on the temp file
    _period: _Period | None = None
    _seen = 0  # bytes of the temp file already read

    @classmethod
    def _after_fork_in_child(cls) -> None:
        """A child forked while a window was open gets its real stderr back and a fresh, unlocked state."""
        if cls._saved is not None:
            os.dup2(cls._saved, 2)
            os.close(cls._saved)
        cls.cond = threading.Condition()
        cls._file = cls._pid = cls._saved = cls._period = None
        cls._active = cls._excl = cls._seen = 0
        cls._excl_busy = False

    @classmethod
    def _tmp(cls):
        """The temp file, emptied for a new window (under ``cond``, fd 2 real); text written to it after the
        last read (by a process that inherited fd 2 during a window) is passed on first."""
        if cls._file is None or cls._pid != os.getpid():
            cls._file, cls._pid, cls._seen = tempfile.TemporaryFile(), os.getpid(), 0
        f = cls._file
        size = os.fstat(f.fileno()).st_size
        if size > cls._seen:
            f.seek(cls._seen)
            cls._write_back([ln for ln in f.read().decode("utf-8", "replace").splitlines() if ln])
        if size:
            f.seek(0)
            f.truncate()
        cls._seen = 0
        return f

    @staticmethod
    def _redirect(f) -> int:
        """Point fd 2 at ``f``; returns a descriptor of the real stderr."""
        saved = os.dup(2)
        try:
            os.dup2(f.fileno(), 2)
        except OSError:
            os.close(saved)
            raise
        return saved

    @classmethod
    def _read(cls, f) -> list[str]:
        size = os.fstat(f.fileno()).st_size
        if size == 0:
            return []
        f.seek(0)
        data = f.read(size)
        cls._seen = size
        return [ln for ln in data.decode("utf-8", "replace").splitlines() if ln]

    @classmethod
    def _write_back(cls, lines: list[str]) -> None:
        if lines:  # the real stderr: fd 2 itself unless a shared window has it pointed at the temp file
            os.write(cls._saved if cls._saved is not None else 2, ("\n".join(lines) + "\n").encode())

    @classmethod
    def _flush(cls, p: _Period) -> None:
        """Under ``cond``: once closed and all suspects re-decoded, write back the unclaimed lines."""
        if not p.closed or p.suspects:
            return
        claimed = collections.Counter(p.claimed)
        rest = []
        for ln in p.lines:
            if claimed[ln]:
                claimed[ln] -= 1
            else:
                rest.append(ln)
        p.lines, p.claimed = [], []
        cls._write_back(rest)

    @classmethod
    def shared(cls, fn, *args):
        """``(fn(*args), period or None)``: the period when fd 2 received text during this call."""
        with cls.cond:
            while cls._excl:
                cls.cond.wait()
            if cls._active == 0:
                cls._saved = cls._redirect(cls._tmp())
                cls._period = _Period()
            cls._active += 1
            period, f = cls._period, cls._file
            start = os.fstat(f.fileno()).st_size
        ok = False
        try:
            out = fn(*args)
            ok = True
        finally:
            with cls.cond:
                grew = ok and os.fstat(f.fileno()).st_size > start
                period.suspects += grew
                cls._active -= 1
                if cls._active == 0:
                    os.dup2(cls._saved, 2)
                    os.close(cls._saved)
                    cls._saved, cls._period = None, None
                    period.lines, period.closed = cls._read(f), True
                    cls._flush(period)
                    cls.cond.notify_all()
        return out, (period if grew else None)

    @classmethod
    def exclusive(cls, fn, *args) -> tuple[object, list[str]]:
        """``(fn(*args), lines fd 2 received)`` with no other capture open: the text is this call's alone."""
        with cls.cond:
            cls._excl += 1
            while cls._active or cls._excl_busy:
                cls.cond.wait()
            cls._excl_busy = True
        try:
            with cls.cond:  # (held only around the switches: write-backs meanwhile go to cls._saved)
                f = cls._tmp()
                cls._saved = cls._redirect(f)
            try:
                out = fn(*args)
            finally:
                with cls.cond:
                    os.dup2(cls._saved, 2)
                    os.close(cls._saved)
                    cls._saved = None
            lines = cls._read(f)
        finally:
            with cls.cond:
                cls._excl -= 1
                cls._excl_busy = False
                cls.cond.notify_all()
        return out, lines

    @classmethod
    def call(cls, fn, *args):
        """``(fn(*args), warnings)``: libjpeg's lines joined by '; ' ("[ WARN:..." = OpenCV's log, passed on)."""
        out, period = cls.shared(fn, *args)
        if period is None:
            return out, ""
        lines: list[str] = []
        try:
            out, lines = cls.exclusive(fn, *args)
        finally:
            with cls.cond:
                period.claimed.extend(lines)
                period.suspects -= 1
                cls._flush(period)  # the period's copy of these lines is claimed: each is written back once, here
                cls._write_back([ln for ln in lines if ln.startswith("[")])
        return out, "; ".join(ln for ln in lines if not ln.startswith("["))


os.register_at_fork(after_in_child=_Stderr._after_fork_in_child)


def _reduction(src_hw: tuple[int, int], want_hw: tuple[int, int] | None) -> int:
    if want_hw is None:
        return 1
    for r in (8, 4, 2):
        if src_hw[0] // r >= want_hw[0] and src_hw[1] // r >= want_hw[1]:
            return r
    return 1


_REDUCED = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
            8: cv2.IMREAD_REDUCED_COLOR_8}
# libjpeg writing RGB itself (OpenCV >= 4.11): the same pixels as BGR + cvtColor, one pass fewer
_RGB_FLAG = getattr(cv2, "IMREAD_COLOR_RGB", None)
_REDUCED_RGB = {r: (f & ~cv2.IMREAD_COLOR) | _RGB_FLAG for r, f in _REDUCED.items()} if _RGB_FLAG else None


def decode_jpeg(data: bytes, *, where: str = "", min_hw: tuple[int, int] | None = None,
                strict: bool = True, bgr: bool = False) -> np.ndarray:
    """JPEG bytes -> RGB uint8 (h, w, 3). ``min_hw``: decode at 1/2, 1/4 or 1/8 scale while still >= min_hw
    (libjpeg's DCT scaling, ~1.7x faster at 1/2). ``strict``: structural + libjpeg-warning checks (see top).
    ``bgr``: return OpenCV's BGR order (callers that resize first convert the smaller image)."""
    data = bytes(data)
    try:
        info = jpeg_info(data)
    except FrameError as e:
        if strict:
            raise FrameError(f"corrupt JPEG: {e.reason}", where) from None
        info = None
    r = _reduction((info["height"], info["width"]), min_hw) if info else 1
    buf = np.frombuffer(data, np.uint8)
    rgb_direct = not bgr and _REDUCED_RGB is not None
    flag = _REDUCED_RGB[r] if rgb_direct else _REDUCED[r]
    if strict:
        img, warn = _Stderr.call(cv2.imdecode, buf, flag)
        if warn:
            raise FrameError(f"corrupt JPEG: libjpeg warned '{warn}'", where)
    else:
        img = cv2.imdecode(buf, flag)
    if img is None:
        raise FrameError("undecodable JPEG (cv2.imdecode returned None)", where)
    if info is not None:
        want = (-(-info["height"] // r), -(-info["width"] // r))
        if img.shape[:2] != want:
            raise FrameError(f"JPEG decoded to {img.shape[1]}x{img.shape[0]}, its header says "
                             f"{want[1]}x{want[0]}", where)
    return img if bgr or rgb_direct else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def decode_compressed(data: bytes, fmt: str = "jpeg", *, where: str = "",
                      min_hw: tuple[int, int] | None = None, strict: bool = True,
                      out_hw: tuple[int, int] | None = None, dst: np.ndarray | None = None) -> np.ndarray:
    """``sensor_msgs/CompressedImage`` (format e.g. 'jpeg', 'png', 'rgb8; jpeg compressed bgr8') -> RGB;
    ``out_hw``: also resize to (H, W) (per channel, so the same pixels in either channel order), into ``dst``
    (an (H, W, 3) view) when given."""
    if dst is not None and out_hw is None:
        raise ValueError("decode_compressed: dst needs out_hw")
    data = bytes(data)
    f = (fmt or "").lower()
    is_png = "png" in f or data[:8] == b"\x89PNG\r\n\x1a\n"
    if not is_png:
        if "jpeg" not in f and "jpg" not in f and f not in ("", "compressed"):
            raise FrameError(f"unsupported CompressedImage format {fmt!r}", where)
        img = decode_jpeg(data, where=where, min_hw=min_hw or out_hw, strict=strict)
        return resize(img, out_hw, dst) if out_hw is not None else img
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise FrameError("undecodable PNG", where)
    img = _to_rgb(img, "bgr", where)
    return resize(img, out_hw, dst) if out_hw is not None else img


def _to_rgb(img: np.ndarray, order: str, where: str) -> np.ndarray:
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    if img.ndim == 2 or img.shape[2] == 1:
        return cv2.cvtColor(img.reshape(img.shape[:2]), cv2.COLOR_GRAY2RGB)
    if img.shape[2] == 4:
        img = img[:, :, :3]
    if img.shape[2] != 3:
        raise FrameError(f"image has {img.shape[2]} channels", where)
    return np.ascontiguousarray(img[:, :, ::-1] if order == "bgr" else img)


def decode_raw(height: int, width: int, encoding: str, step: int, data, is_bigendian: int = 0, *,
               where: str = "") -> np.ndarray:
    """``sensor_msgs/Image`` fields -> RGB uint8 (height, width, 3); validates sizes against ``step``."""
    enc = (encoding or "").lower()
    if enc not in _RAW_CHANNELS:
        raise FrameError(f"unsupported raw Image encoding {encoding!r} (supported: {sorted(_RAW_CHANNELS)})",
                         where)
    ch = _RAW_CHANNELS[enc]
    depth = 2 if "16" in enc else 1
    if height <= 0 or width <= 0 or step < width * ch * depth:
        raise FrameError(f"raw Image {width}x{height} {encoding} has step {step} < {width * ch * depth}", where)
    buf = np.frombuffer(bytes(data), np.uint8)
    if buf.size != step * height:
        raise FrameError(f"raw Image data has {buf.size} bytes, step*height = {step * height}", where)
    rows = buf.reshape(height, step)[:, : width * ch * depth]
    if depth == 2:
        img = rows.view(">u2" if is_bigendian else "<u2").astype(np.uint16).reshape(height, width, ch)
    else:
        img = rows.reshape(height, width, ch)
    return _to_rgb(img, "bgr" if enc.startswith("bgr") else "rgb", where)


# ------------------------------------------------------------------------------------- resize + composite
def resize(img: np.ndarray, hw: tuple[int, int], dst: np.ndarray | None = None) -> np.ndarray:
    """(h, w, 3) uint8 -> (H, W, 3) uint8; area filter when both sides shrink 2x or more (anti-aliasing),
    bilinear otherwise (INTER_AREA at non-integer ratios costs ~5x more: 2.3 vs 0.45 ms for 480x640->384x320).
    ``dst``: an (H, W, 3) uint8 array or view (e.g. one half of a composite) to write into; returned."""
    H, W = int(hw[0]), int(hw[1])
    if img.shape[:2] == (H, W):
        if dst is None:
            return np.ascontiguousarray(img)
        dst[...] = img
        return dst
    big_shrink = img.shape[0] >= 2 * H and img.shape[1] >= 2 * W
    interp = cv2.INTER_AREA if big_shrink else cv2.INTER_LINEAR
    if dst is None:
        return cv2.resize(img, (W, H), interpolation=interp)
    out = cv2.resize(img, (W, H), dst=dst, interpolation=interp)
    if out.__array_interface__["data"][0] != dst.__array_interface__["data"][0] or out.shape != dst.shape:
        dst[...] = out  # OpenCV allocated its own output (dst of another shape / type): copy it in
    return dst


def check_out_hw(out_hw: tuple[int, int]) -> tuple[int, int]:
    H, W = int(out_hw[0]), int(out_hw[1])
    if H < 1 or W < 2 or W % 2:
        raise ValueError(f"composite size must be (H, W) with W even, got {out_hw}")
    return H, W


def composite(head: np.ndarray, wrist: np.ndarray, out_hw: tuple[int, int] = DEFAULT_HW) -> np.ndarray:
    """Head | wrist side by side: each RGB view resized to (H, W/2) -> (H, W, 3) uint8."""
    H, W = check_out_hw(out_hw)
    for name, img in (("head", head), ("wrist", wrist)):
        if not isinstance(img, np.ndarray) or img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
            raise ValueError(f"composite: {name} image must be (h, w, 3) uint8, got "
                             f"{getattr(img, 'dtype', type(img))} {getattr(img, 'shape', '')}")
    out = np.empty((H, W, 3), np.uint8)
    out[:, : W // 2] = resize(head, (H, W // 2))
    out[:, W // 2:] = resize(wrist, (H, W // 2))
    return out


def composite_many(head: np.ndarray, wrist: np.ndarray, out_hw: tuple[int, int] = DEFAULT_HW) -> np.ndarray:
    """(T, h, w, 3) x 2 -> (T, H, W, 3)."""
    if len(head) != len(wrist):
        raise ValueError(f"composite_many: {len(head)} head frames vs {len(wrist)} wrist frames")
    H, W = check_out_hw(out_hw)
    out = np.empty((len(head), H, W, 3), np.uint8)
    for i in range(len(head)):
        out[i] = composite(head[i], wrist[i], (H, W))
    return out


# ------------------------------------------------------------------------------------- temporal outliers
def thumbnail(img: np.ndarray, size: int = 16) -> np.ndarray:
    """Tiny grey float32 (size, size) summary used by ``temporal_outliers``."""
    step = max(1, min(img.shape[0], img.shape[1]) // (4 * size))  # subsample first: the summary stays coarse
    rows = img[::step]  # grey is per pixel: converting the kept rows, then taking every step-th column, is the
    g = cv2.cvtColor(rows, cv2.COLOR_RGB2GRAY) if img.ndim == 3 else rows  # same as subsampling first (and
    g = np.ascontiguousarray(g[:, ::step])  # a strided copy of 1-byte pixels is far cheaper than of 3-byte ones)
    return cv2.resize(g, (size, size), interpolation=cv2.INTER_AREA).astype(np.float32)


def temporal_outliers(thumbs: np.ndarray, ratio: float = 2.0, floor: float = 6.0) -> np.ndarray:
    """(N, s, s) thumbnails of one camera in time order -> (N,) bool: frames far from BOTH neighbours while
    the neighbours agree: min(d(prev, t), d(t, next)) > ratio * d(prev, next) + floor, d = mean abs grey
    difference. Under smooth motion d(prev, t) ~ d(prev, next) / 2, so ratio 2 leaves a 4x margin."""
    n = len(thumbs)
    bad = np.zeros(n, bool)
    if n < 3:
        return bad
    t = thumbs.reshape(n, -1)
    d_prev = np.abs(t[1:-1] - t[:-2]).mean(1)
    d_next = np.abs(t[1:-1] - t[2:]).mean(1)
    d_skip = np.abs(t[2:] - t[:-2]).mean(1)
    bad[1:-1] = np.minimum(d_prev, d_next) > ratio * d_skip + floor
    return bad
