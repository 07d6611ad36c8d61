"""MP4 frames in and out with PyAV: frames at given timestamps (streaming), and an episode-appending encoder.

``VideoReader(path, fps=..., hw=...)`` opens one video file and checks it against info.json (frame rate from the
stream's frame count / duration, within ``FPS_RTOL``; frame size). ``frames_at(timestamps, tolerance_s)`` yields,
for each query timestamp in order, the decoded frame nearest to it, as LeRobot's PyAV path picks it: seek to the
key frame at or before the first query, decode forward, and take the closest frame whose presentation time is
within ``tolerance_s`` of the query (else ``VideoError``). Only the two frames around the current query are held,
so memory does not grow with the episode, and a v3 file holding many episodes is never decoded past the episode.

``VideoWriter(path, fps, hw)`` encodes frames back to back (presentation time = frame number / fps), so several
episodes go into one file, each starting at ``frames_written / fps`` (its ``from_timestamp``). H.264 (libx264,
yuv420p, CRF 18, a key frame every 2 frames as LeRobot's encoder default ``g=2``) plays in browsers, which
LeRobot's dataset visualiser needs.
"""
from __future__ import annotations

import contextlib
import fractions
import os
from typing import Iterable, Iterator

import numpy as np

from mobilewam.runtime.files import atomic_path

FPS_RTOL = 0.02  # 29.97 vs 30 passes, 15 / 25 vs 30 do not


class VideoError(ValueError):
    """A video that cannot serve the requested frames; names the file and what is wrong."""


def _av():
    try:
        import av
    except ImportError as e:  # the optional extra
        raise ImportError("reading / writing LeRobot videos needs PyAV: pip install 'mobilewam[lerobot]'") from e
    return av


class VideoReader:
    def __init__(self, path: str, *, fps: float | None = None, hw: tuple[int, int] | None = None,
                 threads: int = 0):
        av = _av()
        self.path = path
        if not os.path.isfile(path):
            raise VideoError(f"{path}: video file missing")
        try:
            self.container = av.open(path)
        except (av.error.FFmpegError, OSError) as e:
            raise VideoError(f"{path}: cannot open video ({e})") from e
        if not self.container.streams.video:
            self.container.close()
            raise VideoError(f"{path}: no video stream")
        self.stream = s = self.container.streams.video[0]
        if threads:
            s.thread_type, s.thread_count = "AUTO", threads
        self.time_base = s.time_base
        self.rate = self._rate()
        if fps is not None and self.rate is not None and abs(self.rate - fps) > FPS_RTOL * fps:
            self.close()
            raise VideoError(f"{path}: video runs at {self.rate:.3f} fps, info.json says {fps:g}")
        if hw is not None and (s.height, s.width) != tuple(hw):
            self.close()
            raise VideoError(f"{path}: frames are {s.height}x{s.width}, info.json says {hw[0]}x{hw[1]}")

    def _rate(self) -> float | None:
        s = self.stream
        if s.frames and s.duration:
            return s.frames / float(s.duration * s.time_base)
        return float(s.average_rate) if s.average_rate else None

    def frames_at(self, timestamps: Iterable[float], tolerance_s: float) -> Iterator[np.ndarray]:
        """(H, W, 3) uint8 RGB frame nearest each timestamp [s, from the file's start]; non-decreasing order."""
        ts = [float(t) for t in timestamps]
        if not ts:
            return
        if any(b < a for a, b in zip(ts, ts[1:])):
            raise VideoError(f"{self.path}: query timestamps are not in order")
        av = _av()
        tb = self.time_base
        try:
            self.container.seek(max(0, int((ts[0] - tolerance_s) / tb) - 1), stream=self.stream, backward=True,
                                any_frame=False)
            frames = self._timed(self.container.decode(self.stream))
            prev = cur = None
            cur = next(frames, None)
            cache: tuple | None = None  # (frame id, ndarray): a frame picked twice is converted once
            for q in ts:
                while cur is not None and cur[0] <= q:
                    prev, cur = cur, next(frames, None)
                cands = [c for c in (prev, cur) if c is not None]
                if not cands:
                    raise VideoError(f"{self.path}: no frames decoded around t={q:.4f} s")
                best = min(cands, key=lambda c: abs(c[0] - q))
                if abs(best[0] - q) > tolerance_s:
                    near = ", ".join(f"{c[0]:.4f}" for c in cands)
                    raise VideoError(f"{self.path}: no frame within {tolerance_s:g} s of t={q:.4f} s (nearest at "
                                     f"{near} s): timestamps and video disagree")
                if cache is None or cache[0] is not best[1]:
                    cache = (best[1], best[1].to_ndarray(format="rgb24"))
                yield cache[1]
        except av.error.FFmpegError as e:
            raise VideoError(f"{self.path}: decoding failed ({e})") from e

    @staticmethod
    def _timed(frames) -> Iterator[tuple[float, object]]:
        for f in frames:
            if f.pts is not None:
                yield float(f.pts * f.time_base), f

    def close(self) -> None:
        self.container.close()

    def __enter__(self) -> "VideoReader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class VideoWriter:
    """Append frames to one MP4 (a temp name beside it; ``close`` renames it into place, ``abort`` removes it)."""

    def __init__(self, path: str, fps: int, hw: tuple[int, int], *, codec: str = "libx264", crf: int = 18,
                 gop: int = 2, pix_fmt: str = "yuv420p", threads: int = 1):
        av = _av()
        if hw[0] % 2 or hw[1] % 2:
            raise ValueError(f"video frames must have even height and width for {pix_fmt}, got {hw}")
        self.path, self.fps, self.hw = path, fps, hw
        self._file = contextlib.ExitStack()  # the temp name of mobilewam.runtime.files.atomic_path until close()
        self.tmp = self._file.enter_context(atomic_path(path))
        self.container = av.open(self.tmp, "w", options={"movflags": "faststart"})
        opts = {"crf": str(crf), "g": str(gop)}
        if codec == "libx264":
            opts["preset"] = "veryfast"
        self.stream = self.container.add_stream(codec, rate=fps, options=opts)
        self.stream.width, self.stream.height, self.stream.pix_fmt = hw[1], hw[0], pix_fmt
        self.stream.codec_context.time_base = fractions.Fraction(1, fps)
        if threads:
            self.stream.thread_count = threads
        self.frames = 0

    def write(self, img: np.ndarray) -> None:
        av = _av()
        if img.shape != (*self.hw, 3) or img.dtype != np.uint8:
            raise ValueError(f"{self.path}: frame {img.dtype} {img.shape} != ({self.hw[0]}, {self.hw[1]}, 3) uint8")
        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
        frame.pts, frame.time_base = self.frames, fractions.Fraction(1, self.fps)
        for packet in self.stream.encode(frame):
            self.container.mux(packet)
        self.frames += 1

    @property
    def seconds(self) -> float:
        return self.frames / self.fps

    def size_mb(self) -> float:
        return os.path.getsize(self.tmp) / 2**20 if os.path.exists(self.tmp) else 0.0

    def close(self) -> None:
        for packet in self.stream.encode():
            self.container.mux(packet)
        self.container.close()
        self._file.close()  # fsync + rename into place

    def abort(self) -> None:
        try:
            self.container.close()
        finally:
            err = RuntimeError(f"{self.path}: writing aborted")
            self._file.__exit__(RuntimeError, err, None)  # atomic_path removes the temp file
