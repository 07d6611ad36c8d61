"""Write a LeRobotDataset v3.0 folder episode by episode (the layout of ``pipeline.lerobot.format``).

``V3Writer(root, fps, features, robot_type)``: ``add_episode(actions (T, d_a), state (T, d_s), frames, task)``
streams the episode's (head, wrist) frames into one MP4 per camera (episodes back to back; a new file once one
passes ``VIDEO_FILE_MB``) and its rows into one parquet row group of the current data file (a new file past
``DATA_FILE_MB``); ``finish()`` writes ``meta/`` (tasks, episodes, info, stats). Feature statistics are exact:
numbers from all rows, images from per-channel histograms of every frame (uint8 -> exact quantiles), in
LeRobot's conventions (images (3, 1, 1) in [0, 1]; quantiles q01, q10, q50, q90, q99). The caller writes into a
temporary folder and renames it, so a failed export leaves nothing.
"""
from __future__ import annotations

import json
import os

import numpy as np

from pipeline.lerobot.format import (CHUNKS_SIZE, DATA_FILE_MB, INDEX_FEATURES, STATS_PATH, TASKS_PATH, V3,
                                     V3_DATA_PATH, V3_EPISODES_PATH, V3_VIDEO_PATH, VIDEO_FILE_MB)
from pipeline.lerobot.video import VideoWriter

QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
CAMERAS = ("observation.images.head", "observation.images.wrist")


def _next(chunk: int, file: int) -> tuple[int, int]:
    return (chunk + 1, 0) if file == CHUNKS_SIZE - 1 else (chunk, file + 1)


def number_stats(x: np.ndarray) -> dict:
    """(N, d) -> LeRobot feature stats (lists)."""
    x = np.asarray(x, np.float64).reshape(len(x), -1)
    out = {"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0), "count": np.array([len(x)])}
    out.update({f"q{int(q * 100):02d}": np.quantile(x, q, axis=0) for q in QUANTILES})
    return {k: v.tolist() for k, v in out.items()}


class ImageStats:
    """Per-channel histograms of uint8 frames -> exact min / max / mean / std / quantiles in [0, 1]."""

    def __init__(self):
        self.hist = np.zeros((3, 256), np.int64)
        self.frames = 0

    def add(self, img: np.ndarray) -> None:
        for c in range(3):
            self.hist[c] += np.bincount(img[..., c].ravel(), minlength=256)
        self.frames += 1

    def merge(self, other: "ImageStats") -> None:
        self.hist += other.hist
        self.frames += other.frames

    def stats(self) -> dict:
        v = np.arange(256) / 255.0
        n = self.hist.sum(1)
        cdf = np.cumsum(self.hist, 1) / n[:, None]
        mean = (self.hist * v).sum(1) / n
        std = np.sqrt(np.maximum((self.hist * v**2).sum(1) / n - mean**2, 0))
        nz = self.hist > 0
        out = {"min": v[nz.argmax(1)], "max": v[255 - nz[:, ::-1].argmax(1)], "mean": mean, "std": std}
        out.update({f"q{int(q * 100):02d}": v[(cdf >= q).argmax(1)] for q in QUANTILES})
        res = {k: val.reshape(3, 1, 1).tolist() for k, val in out.items()}
        res["count"] = [self.frames]
        return res


class V3Writer:
    def __init__(self, root: str, fps: int, features: dict, robot_type: str, *, codec: str = "libx264",
                 crf: int = 18, gop: int = 2):
        if int(fps) != fps or fps <= 0:
            raise ValueError(f"LeRobot datasets need a whole-number fps, got {fps}")
        self.root, self.fps, self.robot_type = root, int(fps), robot_type
        self.features = {**features, **{k: dict(v) for k, v in INDEX_FEATURES.items()}}
        for ft in self.features.values():
            if ft["dtype"] != "video":
                ft["fps"] = self.fps
        self.codec, self.crf, self.gop = codec, crf, gop
        self.tasks: dict[str, int] = {}
        self.episodes: list[dict] = []
        self.rows = 0
        self.videos: dict[str, dict] = {k: {"chunk": 0, "file": 0, "writer": None} for k in CAMERAS}
        self.data = {"chunk": 0, "file": 0, "writer": None, "bytes": 0}
        self.numbers: dict[str, list[np.ndarray]] = {"action": [], "observation.state": []}
        self.images = {k: ImageStats() for k in CAMERAS}

    # ---------------------------------------------------------------------------------------------- videos
    def _video(self, key: str, hw: tuple[int, int]) -> VideoWriter:
        v = self.videos[key]
        if v["writer"] is not None and v["writer"].size_mb() >= VIDEO_FILE_MB:
            v["writer"].close()
            v["writer"] = None
            v["chunk"], v["file"] = _next(v["chunk"], v["file"])
        if v["writer"] is None:
            path = os.path.join(self.root, V3_VIDEO_PATH.format(video_key=key, chunk_index=v["chunk"],
                                                                file_index=v["file"]))
            v["writer"] = VideoWriter(path, self.fps, hw, codec=self.codec, crf=self.crf, gop=self.gop)
        return v["writer"]

    # ------------------------------------------------------------------------------------------------ data
    def _data_writer(self, table):
        import pyarrow.parquet as pq

        d = self.data
        if d["writer"] is not None and d["bytes"] >= DATA_FILE_MB * 2**20:
            d["writer"].close()
            d["writer"], d["bytes"] = None, 0
            d["chunk"], d["file"] = _next(d["chunk"], d["file"])
        if d["writer"] is None:
            path = os.path.join(self.root, V3_DATA_PATH.format(chunk_index=d["chunk"], file_index=d["file"]))
            os.makedirs(os.path.dirname(path), exist_ok=True)
            d["writer"] = pq.ParquetWriter(path, table.schema, compression="snappy", use_dictionary=True)
        return d["writer"]

    def _rows_table(self, index: int, actions: np.ndarray, state: np.ndarray, task: int):
        import pyarrow as pa

        T = len(actions)

        def vec(a):
            a = np.ascontiguousarray(a, np.float32)
            return pa.FixedSizeListArray.from_arrays(pa.array(a.reshape(-1)), a.shape[1])

        return pa.table({
            "action": vec(actions), "observation.state": vec(state),
            "timestamp": pa.array((np.arange(T) / self.fps).astype(np.float32)),
            "frame_index": pa.array(np.arange(T, dtype=np.int64)),
            "episode_index": pa.array(np.full(T, index, np.int64)),
            "index": pa.array(np.arange(self.rows, self.rows + T, dtype=np.int64)),
            "task_index": pa.array(np.full(T, task, np.int64)),
        })

    # --------------------------------------------------------------------------------------------- episodes
    def add_episode(self, actions: np.ndarray, state: np.ndarray, frames, task: str) -> int:
        """``frames`` yields T ``(head, wrist)`` (h, w, 3) uint8 pairs; returns the episode index."""
        index, T = len(self.episodes), len(actions)
        task_index = self.tasks.setdefault(task, len(self.tasks))
        meta = {"episode_index": index, "tasks": [task], "length": T}
        starts, ep_images = {}, {k: ImageStats() for k in CAMERAS}
        n = 0
        for pair in frames:
            if n >= T:
                raise ValueError(f"episode {index}: more frames than its {T} rows")
            for key, img in zip(CAMERAS, pair):
                w = self._video(key, img.shape[:2]) if n == 0 else self.videos[key]["writer"]
                if n == 0:
                    starts[key] = (w.seconds, self.videos[key]["chunk"], self.videos[key]["file"])
                w.write(img)
                ep_images[key].add(img)
            n += 1
        if n != T:
            raise ValueError(f"episode {index}: {n} frames for {T} rows")
        for key in CAMERAS:
            start, chunk, file = starts[key]
            meta.update({f"videos/{key}/chunk_index": chunk, f"videos/{key}/file_index": file,
                         f"videos/{key}/from_timestamp": start, f"videos/{key}/to_timestamp": start + T / self.fps})
            self.images[key].merge(ep_images[key])
        table = self._rows_table(index, actions, state, task_index)
        self._data_writer(table).write_table(table)  # one row group per episode
        self.data["bytes"] += table.nbytes
        meta.update({"data/chunk_index": self.data["chunk"], "data/file_index": self.data["file"],
                     "dataset_from_index": self.rows, "dataset_to_index": self.rows + T,
                     "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0})
        cols = {"action": actions, "observation.state": state, "timestamp": np.arange(T) / self.fps,
                "frame_index": np.arange(T), "episode_index": np.full(T, index), "task_index": np.full(T, task_index),
                "index": np.arange(self.rows, self.rows + T)}
        for k, v in cols.items():
            meta.update({f"stats/{k}/{s}": val for s, val in number_stats(v).items()})
        for k, st in ep_images.items():
            meta.update({f"stats/{k}/{s}": val for s, val in st.stats().items()})
        self.numbers["action"].append(np.asarray(actions, np.float32))
        self.numbers["observation.state"].append(np.asarray(state, np.float32))
        self.episodes.append(meta)
        self.rows += T
        return index

    # ---------------------------------------------------------------------------------------------- finish
    def finish(self) -> dict:
        import pandas as pd

        for v in self.videos.values():
            if v["writer"] is not None:
                v["writer"].close()
        if self.data["writer"] is not None:
            self.data["writer"].close()
        tasks = pd.DataFrame({"task_index": list(self.tasks.values())}, index=pd.Index(list(self.tasks), name="task"))
        os.makedirs(os.path.join(self.root, "meta"), exist_ok=True)
        tasks.to_parquet(os.path.join(self.root, TASKS_PATH))  # LeRobot reads it with pandas: task = the index
        ep_path = os.path.join(self.root, V3_EPISODES_PATH.format(chunk_index=0, file_index=0))
        os.makedirs(os.path.dirname(ep_path), exist_ok=True)
        pd.DataFrame(self.episodes).to_parquet(ep_path, index=False)
        stats = {k: number_stats(np.concatenate(v)) for k, v in self.numbers.items() if v}
        stats.update({k: s.stats() for k, s in self.images.items() if s.frames})
        T = self.rows
        for k, v in {"timestamp": np.concatenate([np.arange(e["length"]) / self.fps for e in self.episodes]),
                     "frame_index": np.concatenate([np.arange(e["length"]) for e in self.episodes]),
                     "episode_index": np.repeat(np.arange(len(self.episodes)), [e["length"] for e in self.episodes]),
                     "index": np.arange(T),
                     "task_index": np.concatenate([np.full(e["length"], self.tasks[e["tasks"][0]])
                                                   for e in self.episodes])}.items():
            stats[k] = number_stats(v)
        with open(os.path.join(self.root, STATS_PATH), "w") as f:
            json.dump(stats, f, indent=1)
        info = {"codebase_version": V3, "robot_type": self.robot_type, "total_episodes": len(self.episodes),
                "total_frames": T, "total_tasks": len(self.tasks), "chunks_size": CHUNKS_SIZE,
                "data_files_size_in_mb": DATA_FILE_MB, "video_files_size_in_mb": VIDEO_FILE_MB, "fps": self.fps,
                "splits": {"train": f"0:{len(self.episodes)}"}, "data_path": V3_DATA_PATH, "video_path": V3_VIDEO_PATH,
                "features": self.features}
        with open(os.path.join(self.root, "meta", "info.json"), "w") as f:
            json.dump(info, f, indent=4)
        return info

    def abort(self) -> None:
        for v in self.videos.values():
            if v["writer"] is not None:
                v["writer"].abort()
        if self.data["writer"] is not None:
            self.data["writer"].close()
