"""Test helper: a LeRobotDataset written file by file from LeRobot's documented layout, independently of
``pipeline.lerobot`` (spec: lerobot ``src/lerobot/datasets/utils.py`` / ``dataset_writer.py`` /
``dataset_metadata.py`` at CODEBASE_VERSION v3.0, and ``scripts/convert_dataset_v21_to_v30.py`` for v2.1).

v3.0 as LeRobot writes it: ``meta/info.json`` (features incl. the 5 index features, path templates, chunks_size),
``meta/tasks.parquet`` (pandas DataFrame indexed by ``task``), ``meta/episodes/chunk-000/file-000.parquet`` (one
row per episode, stats/* columns included), ``data/chunk-{c:03d}/file-{f:03d}.parquet`` (one row group per
episode, 1-D features as fixed-size lists), ``videos/{key}/chunk-{c:03d}/file-{f:03d}.mp4`` with episodes back to
back; an episode's ``from_timestamp`` is where it starts in its file. Frames are flat colours that encode
(camera, episode, frame): ``frame_code`` decodes them back, so a test can tell which frame a reader returned.
"""
from __future__ import annotations

import fractions
import json
import os
from dataclasses import dataclass, field

import numpy as np

CAMS = ("observation.images.cam_high", "observation.images.cam_left_wrist")  # ALOHA-style names
STATE_NAMES = ["waist", "shoulder", "elbow", "wrist_angle", "gripper"]
ACTION_NAMES = ["waist", "shoulder", "elbow", "wrist_angle", "gripper", "base_vx"]
STEP = 12  # colour levels 12 apart survive H.264 (+-3)


@dataclass
class Ep:
    length: int
    task: str = "pick up the cube"
    data_file: int = 0  # (chunk 0) file index of its data parquet
    video_file: int = 0
    jitter: float = 0.0  # odd rows' timestamps shifted by this [s]: not multiples of 1 / fps
    gap_before: float = 0.0  # extra seconds of video before the episode in its file: from_timestamp off-grid
    timestamps: np.ndarray | None = field(default=None, repr=False)


def frame_colour(cam: int, ep: int, k: int) -> tuple[int, int, int]:
    return (20 + STEP * (k % 18), 20 + STEP * (k // 18 % 18), 20 + STEP * (3 * ep + cam))


def frame_code(img: np.ndarray) -> tuple[int, int]:
    """(episode-and-camera code, frame number) of a flat frame made by ``frame_colour``."""
    r, g, b = (int(round((float(img[..., c].mean()) - 20) / STEP)) for c in range(3))
    return b, r + 18 * g


def rows(i: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(n, dtype=np.float32)[:, None]
    state = (np.sin(t * 0.1 + np.arange(len(STATE_NAMES))) + i).astype(np.float32)
    action = (np.cos(t * 0.1 + np.arange(len(ACTION_NAMES))) - i).astype(np.float32)
    return state, action


def _write_video(path: str, episodes: list[tuple[int, Ep]], cam: int, fps: int, hw,
                 gaps: bool = True) -> dict[int, tuple]:
    import av

    os.makedirs(os.path.dirname(path), exist_ok=True)
    tb = fractions.Fraction(1, 10000)
    refs, t0 = {}, 0.0
    with av.open(path, "w") as c:
        s = c.add_stream("libx264", rate=fps, options={"crf": "10", "g": "2", "preset": "veryfast"})
        s.width, s.height, s.pix_fmt = hw[1], hw[0], "yuv420p"
        s.codec_context.time_base = tb
        for i, ep in episodes:
            t0 += ep.gap_before if gaps else 0.0
            for k, ts in enumerate(ep.timestamps):
                img = np.empty((*hw, 3), np.uint8)
                img[:] = frame_colour(cam, i, k)
                f = av.VideoFrame.from_ndarray(img, format="rgb24")
                f.pts, f.time_base = int(round((t0 + float(ts)) * 10000)), tb
                for p in s.encode(f):
                    c.mux(p)
            refs[i] = (t0, t0 + ep.length / fps)
            t0 += ep.length / fps
        for p in s.encode():
            c.mux(p)
    return refs


def _features(fps: int, hw, version: str) -> dict:
    info = {"video.height": hw[0], "video.width": hw[1], "video.codec": "h264", "video.pix_fmt": "yuv420p",
            "video.is_depth_map": False, "video.fps": fps, "video.channels": 3, "has_audio": False}
    feats = {k: {"dtype": "video", "shape": [hw[0], hw[1], 3], "names": ["height", "width", "channels"],
                 "info": info} for k in CAMS}
    feats["observation.state"] = {"dtype": "float32", "shape": [len(STATE_NAMES)], "names": STATE_NAMES}
    feats["action"] = {"dtype": "float32", "shape": [len(ACTION_NAMES)], "names": ACTION_NAMES}
    for k, dt in (("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64"),
                  ("index", "int64"), ("task_index", "int64")):
        feats[k] = {"dtype": dt, "shape": [1], "names": None}
    if version == "v3.0":
        for k, ft in feats.items():
            if ft["dtype"] != "video":
                ft["fps"] = fps
    return feats


def _table(i: int, ep: Ep, start: int, task_index: int):
    import pyarrow as pa

    state, action = rows(i, ep.length)

    def vec(a):
        return pa.FixedSizeListArray.from_arrays(pa.array(a.reshape(-1)), a.shape[1])

    return pa.table({"observation.state": vec(state), "action": vec(action),
                     "timestamp": pa.array(ep.timestamps.astype(np.float32)),
                     "frame_index": pa.array(np.arange(ep.length, dtype=np.int64)),
                     "episode_index": pa.array(np.full(ep.length, i, np.int64)),
                     "index": pa.array(np.arange(start, start + ep.length, dtype=np.int64)),
                     "task_index": pa.array(np.full(ep.length, task_index, np.int64))})


def write_dataset(root: str, episodes: list[Ep], *, fps: int = 10, hw=(32, 32), version: str = "v3.0",
                  robot_type: str = "aloha", chunks_size: int = 1000) -> str:
    import pandas as pd
    import pyarrow.parquet as pq

    for ep in episodes:
        ts = np.arange(ep.length) / fps
        ts[1::2] += ep.jitter
        ep.timestamps = ts
    tasks = list(dict.fromkeys(ep.task for ep in episodes))
    os.makedirs(os.path.join(root, "meta"), exist_ok=True)
    starts = np.concatenate([[0], np.cumsum([e.length for e in episodes])])
    v3 = version == "v3.0"
    if v3:
        pd.DataFrame({"task_index": range(len(tasks))}, index=pd.Index(tasks, name="task")).to_parquet(
            os.path.join(root, "meta/tasks.parquet"))
        meta = [{"episode_index": i, "tasks": [ep.task], "length": ep.length, "data/chunk_index": 0,
                 "data/file_index": ep.data_file, "dataset_from_index": int(starts[i]),
                 "dataset_to_index": int(starts[i + 1])} for i, ep in enumerate(episodes)]
        for f in sorted({ep.data_file for ep in episodes}):
            mine = [(i, ep) for i, ep in enumerate(episodes) if ep.data_file == f]
            path = os.path.join(root, f"data/chunk-000/file-{f:03d}.parquet")
            os.makedirs(os.path.dirname(path), exist_ok=True)
            tables = [_table(i, ep, int(starts[i]), tasks.index(ep.task)) for i, ep in mine]
            with pq.ParquetWriter(path, tables[0].schema, compression="snappy") as w:
                for t in tables:
                    w.write_table(t)  # one row group per episode, as LeRobot's writer
        for cam, key in enumerate(CAMS):
            for f in sorted({ep.video_file for ep in episodes}):
                mine = [(i, ep) for i, ep in enumerate(episodes) if ep.video_file == f]
                refs = _write_video(os.path.join(root, f"videos/{key}/chunk-000/file-{f:03d}.mp4"), mine, cam, fps, hw)
                for i, (a, b) in refs.items():
                    meta[i].update({f"videos/{key}/chunk_index": 0, f"videos/{key}/file_index": f,
                                    f"videos/{key}/from_timestamp": a, f"videos/{key}/to_timestamp": b})
        for m in meta:
            state, action = rows(m["episode_index"], m["length"])
            for name, arr in (("observation.state", state), ("action", action)):
                m.update({f"stats/{name}/min": arr.min(0).tolist(), f"stats/{name}/max": arr.max(0).tolist(),
                          f"stats/{name}/mean": arr.mean(0).tolist(), f"stats/{name}/std": arr.std(0).tolist(),
                          f"stats/{name}/count": [len(arr)]})
            m.update({"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0})
        path = os.path.join(root, "meta/episodes/chunk-000/file-000.parquet")
        os.makedirs(os.path.dirname(path), exist_ok=True)
        pd.DataFrame(meta).to_parquet(path, index=False)
        data_path = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
        video_path = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    else:  # v2.1: one parquet / mp4 per episode, jsonl tables
        data_path = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
        video_path = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
        with open(os.path.join(root, "meta/tasks.jsonl"), "w") as f:
            for k, t in enumerate(tasks):
                f.write(json.dumps({"task_index": k, "task": t}) + "\n")
        with open(os.path.join(root, "meta/episodes.jsonl"), "w") as f:
            for i, ep in enumerate(episodes):
                f.write(json.dumps({"episode_index": i, "tasks": [ep.task], "length": ep.length}) + "\n")
        for i, ep in enumerate(episodes):
            fmt = {"episode_chunk": i // chunks_size, "episode_index": i}
            path = os.path.join(root, data_path.format(**fmt))
            os.makedirs(os.path.dirname(path), exist_ok=True)
            pq.write_table(_table(i, ep, int(starts[i]), tasks.index(ep.task)), path)
            for cam, key in enumerate(CAMS):
                _write_video(os.path.join(root, video_path.format(video_key=key, **fmt)), [(i, ep)], cam, fps, hw,
                             gaps=False)
    info = {"codebase_version": version, "robot_type": robot_type, "total_episodes": len(episodes),
            "total_frames": int(starts[-1]), "total_tasks": len(tasks), "chunks_size": chunks_size, "fps": fps,
            "splits": {"train": f"0:{len(episodes)}"}, "data_path": data_path, "video_path": video_path,
            "features": _features(fps, hw, version)}
    if v3:
        info.update(data_files_size_in_mb=100, video_files_size_in_mb=200)
    else:
        info.update(total_chunks=1, total_videos=len(episodes) * len(CAMS))
    with open(os.path.join(root, "meta/info.json"), "w") as f:
        json.dump(info, f, indent=4)
    return root
