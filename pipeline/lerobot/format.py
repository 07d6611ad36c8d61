"""A LeRobotDataset folder on disk, read with pyarrow only (no ``lerobot`` package): v3.0, and v2.0 / v2.1.

Layout (LeRobot ``src/lerobot/datasets/utils.py``; v3.0 = ``CODEBASE_VERSION`` of lerobot >= 0.4):

  meta/info.json        codebase_version, fps (int), features {key: {dtype, shape, names, info?}}, total_*,
                        chunks_size, data_files_size_in_mb, video_files_size_in_mb, data_path, video_path,
                        robot_type, splits
  meta/tasks.parquet    task_index (int64), task (the pandas index: stored as a column named "task")
  meta/episodes/chunk-{c:03d}/file-{f:03d}.parquet   one row per episode: episode_index, tasks (list of str),
                        length, data/chunk_index, data/file_index, dataset_from_index, dataset_to_index,
                        videos/{key}/{chunk_index, file_index, from_timestamp, to_timestamp},
                        meta/episodes/{chunk_index, file_index}, stats/{key}/{min, max, mean, std, count, q..}
  meta/stats.json       {key: {min, max, mean, std, count, q01, q10, q50, q90, q99}} (images: (3, 1, 1), in [0, 1])
  data/chunk-{c:03d}/file-{f:03d}.parquet   rows of many episodes (one row group per episode): every non-video
                        feature (1-D features as fixed-size lists) + timestamp f32, frame_index, episode_index,
                        index (global row), task_index (int64)
  videos/{key}/chunk-{c:03d}/file-{f:03d}.mp4   many episodes per file, back to back: an episode's frame at
                        row timestamp ``t`` is the video frame at ``from_timestamp + t`` (within ``tolerance_s``,
                        LeRobot's default 1e-4 s)

v2.0 / v2.1 (one file per episode): data ``data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet``,
videos ``videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4`` (from_timestamp 0),
``meta/episodes.jsonl`` {episode_index, tasks, length}, ``meta/tasks.jsonl`` {task_index, task}; the templates
are read from info.json, ``episode_chunk = episode_index // chunks_size``.

Errors: ``LeRobotFormatError`` when the folder as a whole cannot be read (no info.json, unsupported version,
unreadable episode / task tables); ``EpisodeError`` for one episode (missing or truncated data file, a feature
named in info.json but absent, rows that disagree with the metadata) - the converter quarantines those.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field

import numpy as np

SUPPORTED_VERSIONS = ("v2.0", "v2.1", "v3.0")
V3 = "v3.0"
V3_DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
V3_VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
V3_EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
TASKS_PATH = "meta/tasks.parquet"
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
CHUNKS_SIZE = 1000  # LeRobot DEFAULT_CHUNK_SIZE: files per chunk folder
DATA_FILE_MB, VIDEO_FILE_MB = 100, 200  # LeRobot defaults: a new file once one would grow past this
DEFAULT_TOLERANCE_S = 1e-4  # LeRobotDataset(tolerance_s=1e-4)
# columns LeRobot adds to every dataset (utils/constants.py DEFAULT_FEATURES)
INDEX_FEATURES = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
NUMERIC = {"float16", "float32", "float64", "int8", "int16", "int32", "int64", "uint8", "bool"}


class LeRobotFormatError(ValueError):
    """The dataset folder as a whole cannot be read; names the file and what is wrong."""


class EpisodeError(ValueError):
    """One episode cannot be read (its files are missing, truncated or disagree with the metadata)."""


@dataclass
class VideoRef:
    path: str  # relative to the dataset root
    from_timestamp: float  # where the episode starts inside the file [s]
    to_timestamp: float


@dataclass
class EpisodeInfo:
    index: int
    length: int
    tasks: list[str]
    data_path: str  # relative to the dataset root
    from_index: int  # global row index of its first row (v3 dataset_from_index; v2: unknown -> -1)
    to_index: int
    videos: dict[str, VideoRef] = field(default_factory=dict)


def feature_names(ft: dict) -> list[str] | None:
    """A feature's per-dimension names: a list, or (older datasets) ``{"motors": [...]}`` with one list."""
    names = ft.get("names")
    if isinstance(names, dict):
        lists = [v for v in names.values() if isinstance(v, list)]
        names = lists[0] if len(lists) == 1 else None
    if isinstance(names, list) and len(names) == 1 and isinstance(names[0], list):  # [[...]]: one axis' names
        names = names[0]
    if isinstance(names, list) and all(isinstance(n, str) for n in names):
        return names
    return None


def video_hw(ft: dict, where: str) -> tuple[int, int]:
    """(height, width) of a video feature: ``shape`` is (H, W, C) unless its ``names`` say which axis is which
    (LeRobot also writes channel-first ``[3, H, W]`` with names ``[channels, height, width]``)."""
    shape = [int(v) for v in ft.get("shape") or []]
    names = ft.get("names")
    if len(shape) != 3:
        raise LeRobotFormatError(f"{where}: a video feature's shape must have 3 axes (height, width, channels), "
                                 f"got {shape}")
    if isinstance(names, list) and len(names) == 3 and all(isinstance(n, str) for n in names):
        axes = [n.lower() for n in names]
        if "height" in axes and "width" in axes:
            return shape[axes.index("height")], shape[axes.index("width")]
    if shape[0] in (1, 3, 4) and shape[2] not in (1, 3, 4):  # no names: channels first by its size
        return shape[1], shape[2]
    return shape[0], shape[1]


def _load_json(path: str, what: str) -> dict:
    if not os.path.isfile(path):
        raise LeRobotFormatError(f"{path}: missing ({what})")
    try:
        with open(path) as f:
            return json.load(f)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise LeRobotFormatError(f"{path}: not valid JSON ({e})") from e


def _jsonl(path: str) -> list[dict]:
    if not os.path.isfile(path):
        raise LeRobotFormatError(f"{path}: missing (v2 episode / task table)")
    out = []
    with open(path) as f:
        for n, line in enumerate(f, 1):
            if line.strip():
                try:
                    out.append(json.loads(line))
                except json.JSONDecodeError as e:
                    raise LeRobotFormatError(f"{path}:{n}: not valid JSON ({e})") from e
    return out


def _read_parquet(path: str, columns: list[str] | None = None, filters=None, *, episode: bool = False):
    import pyarrow as pa
    import pyarrow.parquet as pq

    err = EpisodeError if episode else LeRobotFormatError
    if not os.path.isfile(path):
        raise err(f"{path}: missing")
    try:
        return pq.read_table(path, columns=columns, filters=filters)
    except (pa.ArrowInvalid, pa.ArrowIOError, OSError) as e:
        raise err(f"{path}: unreadable parquet ({type(e).__name__}: {e})") from e


def _parquet_columns(path: str, *, episode: bool = False) -> list[str]:
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        return list(pq.ParquetFile(path).schema_arrow.names)
    except (pa.ArrowInvalid, OSError) as e:
        raise (EpisodeError if episode else LeRobotFormatError)(
            f"{path}: unreadable parquet ({type(e).__name__}: {e})") from e


def column_array(table, name: str, shape: list[int], where: str) -> np.ndarray:
    """A table column as numpy: scalars -> (N,), 1-D features (fixed-size or plain lists) -> (N, d)."""
    col = table.column(name).combine_chunks()
    n = len(col)
    if len(shape) == 1 and shape[0] == 1 and not hasattr(col, "flatten"):
        return np.asarray(col.to_numpy(zero_copy_only=False))
    if not hasattr(col, "flatten"):
        raise EpisodeError(f"{where}: column {name!r} holds scalars, info.json says shape {shape}")
    if col.null_count:
        raise EpisodeError(f"{where}: column {name!r} has {col.null_count} null rows")
    flat = np.asarray(col.flatten().to_numpy(zero_copy_only=False))
    d = int(np.prod(shape))
    if flat.size != n * d:
        raise EpisodeError(f"{where}: column {name!r} has {flat.size} values for {n} rows, info.json shape {shape}")
    return flat.reshape(n, *shape)


class LeRobotFolder:
    """Metadata of a local LeRobotDataset folder plus per-episode row access; see the module docstring."""

    def __init__(self, root: str):
        self.root = os.path.abspath(root)
        if not os.path.isdir(self.root):
            raise LeRobotFormatError(f"{self.root}: no such folder")
        self.info = _load_json(os.path.join(self.root, INFO_PATH), "every LeRobotDataset has meta/info.json")
        where = os.path.join(self.root, INFO_PATH)
        for key in ("codebase_version", "fps", "features"):
            if key not in self.info:
                raise LeRobotFormatError(f"{where}: lacks {key!r}")
        self.version = str(self.info["codebase_version"])
        if self.version not in SUPPORTED_VERSIONS:
            raise LeRobotFormatError(f"{where}: codebase_version {self.version} is not supported "
                                     f"(supported: {', '.join(SUPPORTED_VERSIONS)})")
        fps = self.info["fps"]
        if not isinstance(fps, (int, float)) or fps <= 0:
            raise LeRobotFormatError(f"{where}: fps must be a positive number, got {fps!r}")
        self.fps = float(fps)
        self.features: dict[str, dict] = self.info["features"]
        if not isinstance(self.features, dict) or not self.features:
            raise LeRobotFormatError(f"{where}: features must be a non-empty mapping")
        for key, ft in self.features.items():
            if not isinstance(ft, dict) or "dtype" not in ft or "shape" not in ft:
                raise LeRobotFormatError(f"{where}: feature {key!r} needs dtype and shape")
        self.video_keys = [k for k, ft in self.features.items() if ft["dtype"] == "video"]
        if self.video_keys and not self.info.get("video_path"):
            raise LeRobotFormatError(f"{where}: video features {self.video_keys} but no video_path template")
        self.robot_type = self.info.get("robot_type")
        self.tasks = self._load_tasks()
        self.episodes = self._load_episodes_v3() if self.version == V3 else self._load_episodes_v2()

    @property
    def is_v3(self) -> bool:
        return self.version == V3

    def path(self, rel: str) -> str:
        return os.path.join(self.root, rel)

    # ------------------------------------------------------------------------------------------- tables
    def _load_tasks(self) -> dict[int, str]:
        if not self.is_v3:
            rows = _jsonl(self.path("meta/tasks.jsonl"))
            return {int(r["task_index"]): str(r["task"]) for r in rows}
        path = self.path(TASKS_PATH)
        table = _read_parquet(path)
        names = table.column_names
        text_col = "task" if "task" in names else "__index_level_0__" if "__index_level_0__" in names else None
        if "task_index" not in names or text_col is None:
            raise LeRobotFormatError(f"{path}: needs columns task_index and task (have {names})")
        idx = table.column("task_index").to_pylist()
        return {int(i): str(t) for i, t in zip(idx, table.column(text_col).to_pylist())}

    def _load_episodes_v3(self) -> list[EpisodeInfo]:
        folder = self.path("meta/episodes")
        files = sorted(os.path.join(d, f) for d, _, fs in os.walk(folder) for f in fs if f.endswith(".parquet"))
        if not files:
            raise LeRobotFormatError(f"{folder}: no episode metadata parquet files")
        need = ["episode_index", "tasks", "length", "data/chunk_index", "data/file_index", "dataset_from_index",
                "dataset_to_index"]
        for k in self.video_keys:
            need += [f"videos/{k}/{c}" for c in ("chunk_index", "file_index", "from_timestamp", "to_timestamp")]
        eps: list[EpisodeInfo] = []
        data_tpl, video_tpl = self.info.get("data_path") or V3_DATA_PATH, self.info.get("video_path") or ""
        for path in files:
            have = _parquet_columns(path)
            missing = [c for c in need if c not in have]
            if missing:
                raise LeRobotFormatError(f"{path}: episode metadata lacks columns {missing}")
            rows = _read_parquet(path, columns=need).to_pylist()
            for r in rows:
                try:
                    data = data_tpl.format(chunk_index=int(r["data/chunk_index"]), file_index=int(r["data/file_index"]))
                    videos = {k: VideoRef(video_tpl.format(video_key=k, chunk_index=int(r[f"videos/{k}/chunk_index"]),
                                                           file_index=int(r[f"videos/{k}/file_index"])),
                                          float(r[f"videos/{k}/from_timestamp"]), float(r[f"videos/{k}/to_timestamp"]))
                              for k in self.video_keys}
                except (TypeError, KeyError, ValueError) as e:
                    raise LeRobotFormatError(f"{path}: episode {r.get('episode_index')}: bad file reference "
                                             f"({e})") from e
                eps.append(EpisodeInfo(int(r["episode_index"]), int(r["length"]), [str(t) for t in r["tasks"] or []],
                                       data, int(r["dataset_from_index"]), int(r["dataset_to_index"]), videos))
        return self._check_episodes(eps, folder)

    def _load_episodes_v2(self) -> list[EpisodeInfo]:
        rows = _jsonl(self.path("meta/episodes.jsonl"))
        chunks = int(self.info.get("chunks_size") or CHUNKS_SIZE)
        data_tpl = self.info.get("data_path")
        if not data_tpl:
            raise LeRobotFormatError(f"{self.path(INFO_PATH)}: lacks data_path")
        eps = []
        for r in rows:
            i, n = int(r["episode_index"]), int(r["length"])
            fmt = {"episode_chunk": i // chunks, "episode_index": i}
            videos = {k: VideoRef(self.info["video_path"].format(video_key=k, **fmt), 0.0, n / self.fps)
                      for k in self.video_keys}
            eps.append(EpisodeInfo(i, n, [str(t) for t in r.get("tasks") or []], data_tpl.format(**fmt), -1, -1,
                                   videos))
        return self._check_episodes(eps, self.path("meta/episodes.jsonl"))

    def _check_episodes(self, eps: list[EpisodeInfo], where: str) -> list[EpisodeInfo]:
        eps.sort(key=lambda e: e.index)
        idx = [e.index for e in eps]
        if len(set(idx)) != len(idx):
            raise LeRobotFormatError(f"{where}: episode indices repeat")
        total = self.info.get("total_episodes")
        if isinstance(total, int) and total != len(eps):
            raise LeRobotFormatError(f"{where}: {len(eps)} episodes listed, info.json total_episodes says {total}")
        return eps

    # --------------------------------------------------------------------------------------------- rows
    def task_text(self, task_index: int, where: str) -> str:
        if task_index not in self.tasks:
            raise EpisodeError(f"{where}: task_index {task_index} is not in the tasks table")
        return self.tasks[task_index]

    def read_rows(self, ep: EpisodeInfo, keys: list[str]) -> dict[str, np.ndarray]:
        """The episode's rows of ``keys`` (non-video features) plus timestamp / frame_index / task_index, checked
        against the metadata: length, episode_index, frame_index 0..n-1, v3 global index range."""
        path = self.path(ep.data_path)
        where = f"{path} (episode {ep.index})"
        cols = _parquet_columns(path, episode=True)
        extra = ["timestamp", "frame_index", "task_index"] + (["index"] if self.is_v3 else [])
        for k in keys + extra:
            if k not in cols:
                raise EpisodeError(f"{where}: feature {k!r} is in info.json but not in the data file "
                                   f"(columns: {', '.join(cols)})")
        table = _read_parquet(path, columns=list(dict.fromkeys(keys + extra + ["episode_index"])),
                              filters=[("episode_index", "=", ep.index)], episode=True)
        if table.num_rows != ep.length:
            raise EpisodeError(f"{where}: {table.num_rows} rows, the episode metadata says length {ep.length}")
        out = {k: column_array(table, k, list(self.features.get(k, INDEX_FEATURES.get(k, {"shape": [1]}))["shape"]),
                               where) for k in keys + extra}
        order = np.argsort(out["frame_index"], kind="stable")
        out = {k: v[order] for k, v in out.items()}
        if not np.array_equal(out["frame_index"], np.arange(ep.length)):
            raise EpisodeError(f"{where}: frame_index is not 0..{ep.length - 1}")
        if self.is_v3 and (out["index"][0] != ep.from_index or out["index"][-1] != ep.to_index - 1):
            raise EpisodeError(f"{where}: global index {out['index'][0]}..{out['index'][-1]} outside the metadata's "
                               f"dataset_from_index..to_index {ep.from_index}..{ep.to_index - 1}")
        return out
