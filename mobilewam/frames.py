"""Camera frames: decode (JPEG/PNG ``CompressedImage`` and raw ``sensor_msgs/Image``), detect corrupt JPEGs,
resize, and composite head | wrist side by side. Pure numpy + OpenCV + simplejpeg; shared by the data pipeline
(bags, simulation, shards), the deployment policy and the policy server (core floor: imports nothing above it).

All decoded images are RGB uint8 ``(H, W, 3)``.

Corrupt-JPEG detection (OpenCV decodes bit-flipped JPEGs to garbage with only a libjpeg warning on stderr, so
an image coming back proves nothing):
  1. structure, before decoding: SOI first; every marker segment's length inside the buffer; one SOF with sane
     dimensions and 1 or 3 components; DQT/DHT before the first SOS; inside entropy-coded data every 0xFF is
     followed by 0x00 (stuffing) or RST0-7, RSTs cycle D0..D7 in order (and their count matches the restart
     interval where DRI is set); EOI present; only zero padding after it;
  2. libjpeg(-turbo)'s own warnings during decode ("Corrupt JPEG data: N extraneous bytes", "premature end",
     "bad Huffman code"): ``simplejpeg.decode_jpeg(strict=True)`` turns each into an error of *that* call, so
     decoding is strict per call and thread-safe (it also releases the GIL); nothing process-wide (no fd 2
     redirection) is touched;
  3. the decoded size must equal the SOF size (or its 1/2, 1/4, 1/8 reduction).
What this cannot catch: JPEG has no checksum, so a flipped bit that changes a coefficient without
desynchronising the Huffman stream (or that resynchronises before the end) is a valid JPEG and undetectable by
any decoder: of single random byte flips most decode without a warning (82 of 100 six-byte flips did). Only
storage that checksums its payload can catch those (MCAP chunk CRCs, checked by ``pipeline.bags.storage``);
``temporal_outliers`` flags the visible ones against neighbouring frames; the rest pass.

Aspect ratio (``fit``): ``stretch`` (each axis scaled on its own: the paper's composite, the default),
``letterbox`` (scaled to fit whole, centred, black bars) or ``crop`` (scaled to cover, centred, the overhang
cut off). JPEGs decode at libjpeg's 1/2, 1/4 or 1/8 DCT scale when that still covers the pixels kept; with
``max_upscale`` m > 1 (a named speed switch, default 1: full detail) also when the fit then upscales the decoded
image by at most m per axis: 480x640 stretched into a 384x320 slot decodes at 1/2 scale (240x320) with m = 2,
1.34x less CPU for decode + fit (1.20 vs 1.61 ms a frame), 38 dB PSNR against the full-size decode
(``benchmarks/bench_convert.py``).

simplejpeg and OpenCV both decode with libjpeg-turbo's accurate integer DCT and fancy upsampling: the pixels are
identical (max |diff| 0 at full, 1/2 and 1/4 scale, checked in tests/unit/test_frames.py).
"""
from __future__ import annotations

import cv2
import numpy as np
import simplejpeg

DEFAULT_HW = (384, 640)  # the paper's composited frame (H, W)
ASPECTS = ("stretch", "letterbox", "crop")
# The Wan2.2 VAE compresses 16x in space and 4x in time: a composite of (H, W) pixels is an (H/16, W/16) latent
# grid, and 1 + 4k frames are 1 + k latent frames (causal: the first frame alone is one latent frame).
VAE_STRIDE = 16
VAE_TEMPORAL = 4
# the structure walk refuses files beyond these before decoding (decode cost grows with the scans: a crafted
# progressive JPEG of 2660 scans took 50x a normal one's time); libjpeg-turbo's own tools guard scans the same way
JPEG_MAX_SCANS = 256
JPEG_MAX_SEGMENTS = 4096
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
    segments = 0
    while pos < n:
        segments += 1
        if segments > JPEG_MAX_SEGMENTS:
            raise FrameError(f"JPEG has more than {JPEG_MAX_SEGMENTS} marker segments (a camera frame has a few "
                             f"dozen): refused unread")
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
            if len(rst_counts) >= JPEG_MAX_SCANS:
                raise FrameError(f"JPEG has more than {JPEG_MAX_SCANS} scans (a progressive camera frame has about "
                                 f"10): refused unread, decoding it would cost a scan's work each")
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
    """Check entropy-coded bytes from ``pos`` (vectorised); returns (position of the next real marker, RSTs).
    Reads in windows that double until the marker turns up, so the cost is linear in the scan's own length (one
    pass over the whole rest of the buffer per scan would make many short scans quadratic: a 1.5 MB file of
    empty scans then took minutes)."""
    n, start, win = len(data), pos, 1 << 16
    rst_parts = []
    while True:
        end = min(n, start + win)
        arr = np.frombuffer(data, np.uint8, count=end - start, offset=start)
        ff = np.flatnonzero(arr[:-1] == 0xFF)
        nxt = arr[ff + 1]
        rst_mask = (nxt >= 0xD0) & (nxt <= 0xD7)
        marker = ~((nxt == 0x00) | (nxt == 0xFF) | rst_mask)
        if marker.any():
            break
        rst_parts.append(nxt[rst_mask])
        if end >= n:
            raise FrameError("JPEG truncated inside entropy-coded data (no marker after the scan)")
        start, win = end - 1, win * 2  # the window's last byte pairs with the next one's first
    m = int(np.argmax(marker))
    j, code = start + int(ff[m]), int(nxt[m])
    rst_parts.append(nxt[:m][rst_mask[:m]])
    rst = np.concatenate(rst_parts).astype(np.int64) - 0xD0
    wrong = np.flatnonzero(rst != np.arange(len(rst)) % 8)
    if wrong.size:
        k = int(wrong[0])
        raise FrameError(f"JPEG restart markers out of order (RST{rst[k]} where RST{k % 8} was due)")
    if code in (0xD9, 0xC4, 0xDA, 0xDB, 0xDD, 0xDC, 0xFE) or 0xE0 <= code <= 0xEF:
        return j, len(rst)
    raise FrameError(f"invalid byte pair 0xFF{code:02x} inside JPEG entropy-coded data at byte {j}")


def _reduction(src_hw: tuple[int, int], want_hw: tuple[int, int] | None) -> int:
    if want_hw is None:
        return 1
    for r in (8, 4, 2):
        if src_hw[0] // r >= want_hw[0] and src_hw[1] // r >= want_hw[1]:
            return r
    return 1


def reduced_hw(src_hw: tuple[int, int], min_hw: tuple[int, int] | None) -> tuple[int, int]:
    """The size libjpeg decodes an (h, w) JPEG to at the largest DCT reduction (1/2, 1/4, 1/8) keeping both
    sides >= ``min_hw`` (full size when None)."""
    r = _reduction(src_hw, min_hw)
    return -(-int(src_hw[0]) // r), -(-int(src_hw[1]) // r)


def decode_jpeg(data: bytes, *, where: str = "", min_hw: tuple[int, int] | None = None,
                strict: bool = True, bgr: bool = False, max_pixels: int | None = None) -> np.ndarray:
    """JPEG bytes -> RGB uint8 (h, w, 3). ``min_hw``: decode at 1/2, 1/4 or 1/8 scale while still >= min_hw
    (libjpeg's DCT scaling, ~1.7x faster at 1/2). ``strict``: structural + libjpeg-warning checks (see top).
    ``bgr``: return BGR order. ``max_pixels``: refuse, from the header alone (before any pixel buffer exists),
    an image whose full size has more pixels than this."""
    return _decode_jpeg(data, where, min_hw, strict, bgr, max_pixels)


def _decode_jpeg(data, where, min_hw, strict, bgr, max_pixels, fit_to: tuple | None = None) -> np.ndarray:
    """``decode_jpeg``; ``fit_to``: ((H, W), aspect, max_upscale) - ``min_hw`` from the header (already parsed
    for the checks) for that fit (``decode_size``): the smallest DCT scale the fit upscales by <= max_upscale."""
    data = bytes(data)
    try:
        info = jpeg_info(data)
    except FrameError as e:
        if strict:
            raise FrameError(f"corrupt JPEG: {e.reason}", where) from None
        info = None
    if info is None:
        try:
            h, w, _, _ = simplejpeg.decode_jpeg_header(data)
        except ValueError as e:
            raise FrameError(f"undecodable JPEG ({e})", where) from None
        info = {"height": h, "width": w}
    if max_pixels is not None and info["height"] * info["width"] > max_pixels:
        raise FrameError(f"JPEG is {info['width']}x{info['height']}, more than the {max_pixels}-pixel limit", where)
    if fit_to is not None and min_hw is None:
        min_hw = decode_size((info["height"], info["width"]), *fit_to)
    want = reduced_hw((info["height"], info["width"]), min_hw)
    try:  # min_height/min_width pick libjpeg's scale 1/r (the largest reduction keeping both sides >= them)
        img = simplejpeg.decode_jpeg(data, colorspace="BGR" if bgr else "RGB", min_height=want[0],
                                     min_width=want[1], strict=strict)
    except ValueError as e:  # strict: a libjpeg warning of this very call ("Corrupt JPEG data: ...")
        raise FrameError(f"corrupt JPEG: libjpeg warned '{e}'" if strict else f"undecodable JPEG ({e})",
                         where) from None
    if img.shape[:2] != want:
        raise FrameError(f"JPEG decoded to {img.shape[1]}x{img.shape[0]}, its header says {want[1]}x{want[0]}",
                         where)
    return img


def format_problem(fmt: str) -> str | None:
    """Why a ``CompressedImage`` format string cannot be decoded as a camera view (None: JPEG or PNG)."""
    f = (fmt or "").lower()
    if "compresseddepth" in f:
        return (f"unsupported CompressedImage format {fmt!r}: compressedDepth (a depth image behind a 12-byte "
                f"depth-quantisation header) is not a colour or grey view")
    if "png" in f or "jpeg" in f or "jpg" in f or f in ("", "compressed"):
        return None
    return f"unsupported CompressedImage format {fmt!r}"


def is_png(data: bytes, fmt: str = "") -> bool:
    """A ``CompressedImage`` payload is PNG by its format string or its magic bytes (else it is taken as JPEG)."""
    return "png" in (fmt or "").lower() or bytes(data[:8]) == b"\x89PNG\r\n\x1a\n"


def image_size(data: bytes, fmt: str = "jpeg") -> tuple[int, int]:
    """(h, w) of a ``CompressedImage`` payload from its header alone."""
    data = bytes(data)
    problem = format_problem(fmt)
    if problem:
        raise FrameError(problem)
    if is_png(data, fmt):
        if len(data) < 24:
            raise FrameError("PNG too short for its header")
        return int.from_bytes(data[20:24], "big"), int.from_bytes(data[16:20], "big")
    try:
        h, w, _, _ = simplejpeg.decode_jpeg_header(data)
    except ValueError as e:
        raise FrameError(f"undecodable JPEG header ({e})") from None
    return int(h), int(w)


def decode_compressed(data: bytes, fmt: str = "jpeg", *, where: str = "",
                      min_hw: tuple[int, int] | None = None, strict: bool = True,
                      out_hw: tuple[int, int] | None = None, dst: np.ndarray | None = None,
                      aspect: str = "stretch", max_upscale: float = 1.0) -> np.ndarray:
    """``sensor_msgs/CompressedImage`` (format e.g. 'jpeg', 'png', 'rgb8; jpeg compressed bgr8') -> RGB;
    ``out_hw``: also fit to (H, W) under the ``aspect`` policy (per channel, so the same pixels in either
    channel order), into ``dst`` (an (H, W, 3) view) when given; JPEGs then decode at the smallest DCT scale
    that the fit upscales by at most ``max_upscale`` per axis (1: none, the kept pixels fully covered)."""
    if dst is not None and out_hw is None:
        raise ValueError("decode_compressed: dst needs out_hw")
    data = bytes(data)
    problem = format_problem(fmt)
    if problem:
        raise FrameError(problem, where)
    if not is_png(data, fmt):
        if out_hw is None:
            return decode_jpeg(data, where=where, min_hw=min_hw, strict=strict)
        img = _decode_jpeg(data, where, min_hw, strict, False, None, fit_to=(out_hw, aspect, max_upscale))
        return fit(img, out_hw, aspect, dst)
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise FrameError("undecodable PNG", where)
    img = _to_rgb(img, "bgr", where)
    return fit(img, out_hw, aspect, dst) if out_hw is not None else img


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


def fit_box(src_hw: tuple[int, int], hw: tuple[int, int], aspect: str = "stretch") -> tuple[tuple, tuple]:
    """Where an (h, w) image goes in an (H, W) slot: ((y0, y1, x0, x1) source crop, (y0, y1, x0, x1) target
    box). stretch: all of it into all of the slot; letterbox: all of it, scaled to fit, centred; crop: the
    centred part with the slot's aspect ratio, into all of the slot."""
    h, w = int(src_hw[0]), int(src_hw[1])
    H, W = int(hw[0]), int(hw[1])
    if aspect not in ASPECTS:
        raise ValueError(f"aspect must be one of {ASPECTS}, got {aspect!r}")
    if aspect == "stretch" or h * W == w * H:
        return (0, h, 0, w), (0, H, 0, W)
    if aspect == "letterbox":
        s = min(H / h, W / w)
        ph, pw = max(1, min(H, round(h * s))), max(1, min(W, round(w * s)))
        oy, ox = (H - ph) // 2, (W - pw) // 2
        return (0, h, 0, w), (oy, oy + ph, ox, ox + pw)
    if h * W > w * H:  # crop: the source is taller than the slot -> cut rows
        ch = max(1, round(w * H / W))
        y0 = (h - ch) // 2
        return (y0, y0 + ch, 0, w), (0, H, 0, W)
    cw = max(1, round(h * W / H))
    x0 = (w - cw) // 2
    return (0, h, x0, x0 + cw), (0, H, 0, W)


def decode_size(src_hw: tuple[int, int], hw: tuple[int, int], aspect: str = "stretch",
                max_upscale: float = 1.0) -> tuple[int, int]:
    """The smallest full-image size (h', w') whose ``fit`` into ``hw`` upscales by at most ``max_upscale`` per
    axis (1: not at all): the ``min_hw`` for a reduced-scale JPEG decode."""
    if not max_upscale >= 1:
        raise ValueError(f"max_upscale must be >= 1, got {max_upscale}")
    (y0, y1, x0, x1), (ty0, ty1, tx0, tx1) = fit_box(src_hw, hw, aspect)
    sy, sx = (ty1 - ty0) / (y1 - y0), (tx1 - tx0) / (x1 - x0)  # target pixels per source pixel
    return int(np.ceil(src_hw[0] * sy / max_upscale)), int(np.ceil(src_hw[1] * sx / max_upscale))


def fit(img: np.ndarray, hw: tuple[int, int], aspect: str = "stretch", dst: np.ndarray | None = None) -> np.ndarray:
    """(h, w, 3) uint8 -> (H, W, 3) uint8 under an aspect policy (see ``fit_box``); ``stretch`` is ``resize``.
    ``dst``: an (H, W, 3) array or view to write into; returned."""
    if aspect == "stretch":
        return resize(img, hw, dst)
    H, W = int(hw[0]), int(hw[1])
    (y0, y1, x0, x1), (ty0, ty1, tx0, tx1) = fit_box(img.shape[:2], (H, W), aspect)
    out = dst if dst is not None else np.empty((H, W, 3), np.uint8)
    if (ty0, ty1, tx0, tx1) != (0, H, 0, W):
        out[:ty0], out[ty1:], out[ty0:ty1, :tx0], out[ty0:ty1, tx1:] = 0, 0, 0, 0
    resize(img[y0:y1, x0:x1], (ty1 - ty0, tx1 - tx0), out[ty0:ty1, tx0:tx1])
    return out


def check_obs_hw(obs_hw) -> tuple[int, int]:
    """A camera resolution (H, W) as ints, both >= 16 (what the simulated cameras and the evaluation render)."""
    hw = tuple(int(v) for v in obs_hw)
    if len(hw) != 2 or min(hw) < 16:
        raise ValueError(f"obs_hw must be (H, W) with both >= 16, got {tuple(obs_hw)}")
    return hw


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
