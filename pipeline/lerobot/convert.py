"""LeRobotDataset folder -> the same WebDataset shards + manifest as the bag pipeline (``DatasetWriter``).

``convert_lerobot(root, settings, workers=n)``: the driver opens the folder (``LeRobotFolder``: a bad info.json
or episode table is one clear error before anything is written), resolves the feature mapping
(``pipeline.lerobot.profile``), creates the dataset, then fans the episodes out over a Ray actor pool
(``pipeline.actor_pool``); each actor holds one VAE and a writer into the shared output folder. The driver then
encodes each unique instruction once and writes the manifest.

Per episode (``convert_episode``), streaming: its rows (state, action, timestamp, task_index) are read from the
data parquet and checked against the metadata; the head and wrist videos are decoded at ``from_timestamp +
timestamp`` of each row within ``tolerance_s`` (``pipeline.lerobot.video``), composited head | wrist at the
window's size, windowed, VAE-encoded and committed atomically. One control step = one row: the dataset's fps is
the control rate. Any bad input becomes a quarantined episode with its reason (``writer.skip_episode``): missing
or truncated data / video files, a feature named in info.json but absent, a video whose fps or size disagrees
with info.json, rows whose timestamps jump (a gap) or leave the episode's video range, an episode shorter than one
training window. Re-running resumes: committed episodes are not redone (each must still be the same recording:
``check_unchanged``), quarantined ones are tried again; an ``--out`` holding another source folder's conversion
is refused.

Episode ids: those recorded by ``export-lerobot`` in ``meta/mobilewam.json``, else ``episode_{index:06d}``. The
instruction is the episode's task (the task of most of its rows when it lists several).
"""
from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
import traceback
from dataclasses import asdict, dataclass

import numpy as np

from pipeline.lerobot.format import DEFAULT_TOLERANCE_S, EpisodeError, EpisodeInfo, LeRobotFolder, video_hw
from pipeline.lerobot.profile import SIDECAR, MappingError, Resolved, from_dataset, load_mapping, resolve
from pipeline.lerobot.video import VideoError, VideoReader
from pipeline.shards import DatasetWriter, WindowSpec

MAX_STEP_RATIO = 1.5  # a row-to-row timestamp step beyond 1.5 / fps is a gap (a dropped frame), quarantined


@dataclass
class LeRobotSettings:
    out_dir: str
    robot: str = ""  # LeRobot profile name or YAML path; "" -> meta/mobilewam.json or an unambiguous info.json
    vae: str = "debug"
    text_encoder: str = ""  # "" -> same as vae
    preset: str = ""  # window spec preset; "" -> debug for the debug VAE, else wan2.2-ti2v-5b
    image_hw: tuple[int, int] | None = None  # composite size override
    stride: int = 0
    maxcount: int = 1000
    source: str = ""  # sim | real; "" -> meta/mobilewam.json's, else real
    tolerance_s: float = DEFAULT_TOLERANCE_S
    min_steps: int = 0  # episodes shorter are quarantined; 0 -> one training window (see min_length)
    encode_batch: int = 4
    torch_threads: int = 1  # per worker on CPU (as convert-bags)
    decode_threads: int = 0  # PyAV decoder threads per video; 0 = decode in the calling thread

    def __post_init__(self):
        if not self.text_encoder:
            self.text_encoder = self.vae
        if not self.preset:
            self.preset = "debug" if self.vae == "debug" else "wan2.2-ti2v-5b"
        self.image_hw = tuple(self.image_hw) if self.image_hw else None
        if self.source not in ("", "sim", "real"):
            raise ValueError(f"source must be sim or real, got {self.source!r}")
        if not 0 < self.tolerance_s < 1:
            raise ValueError(f"tolerance_s (--tolerance-s) must be in (0, 1) s, got {self.tolerance_s}")
        if self.min_steps < 0:
            raise ValueError(f"min_steps (--min-steps) must be >= 0, got {self.min_steps}")

    def window(self) -> WindowSpec:
        from mobilewam.config import get_preset

        spec = WindowSpec.from_model(get_preset(self.preset), stride=self.stride or None)
        if self.image_hw:
            spec = dataclasses.replace(spec, image_hw=tuple(self.image_hw))
        return spec

    def min_length(self) -> int:
        """One training window: the clip (1 + 4 n frames) and the action chunk both inside the episode."""
        spec = self.window()
        return self.min_steps or max(spec.clip_len, spec.action_len)


def sidecar(folder: LeRobotFolder) -> dict:
    path = folder.path(SIDECAR)
    if not os.path.isfile(path):
        return {}
    with open(path) as f:
        return json.load(f)


def episode_ids(folder: LeRobotFolder) -> dict[int, str]:
    ids = {int(k): str(v) for k, v in (sidecar(folder).get("episode_ids") or {}).items()}
    return {e.index: ids.get(e.index, f"episode_{e.index:06d}") for e in folder.episodes}


def open_dataset(root: str, robot: str = "") -> tuple[LeRobotFolder, Resolved]:
    folder = LeRobotFolder(root)
    mapping = load_mapping(robot) if robot else from_dataset(folder)
    return folder, resolve(mapping, folder)


def _writer(s: LeRobotSettings, folder: LeRobotFolder, res: Resolved, vae, text, overwrite: bool = False):
    source = s.source or sidecar(folder).get("source") or "real"
    profile = {"lerobot": {"codebase_version": folder.version, "fps": folder.fps, "mapping": res.mapping.to_dict(),
                           "state_names": res.state_names, "action_names": res.action_names,
                           "tolerance_s": s.tolerance_s, "min_steps": s.min_length()}}
    root, old = os.path.realpath(folder.root), _existing_profile(s.out_dir)
    if old is not None and "root" in old and old["root"] != root and not overwrite:
        raise ValueError(f"{s.out_dir} holds a conversion of {old['root']}: converting {root} into it would mix "
                         f"their episodes (named alike); use another --out or --overwrite")
    if old is None or "root" in old or overwrite:  # (datasets begun before the source was recorded lack it)
        profile["lerobot"]["root"] = root
    return DatasetWriter(s.out_dir, s.window(), vae, text, robot=res.mapping.name, source=source,
                         overwrite=overwrite, maxcount=s.maxcount, profile=profile, encode_batch=s.encode_batch,
                         action_dim=len(res.action_names), state_dim=len(res.state_names))


def _existing_profile(out_dir: str) -> dict | None:
    """The LeRobot part of an existing dataset's settings (None: a new dataset, or not a LeRobot conversion)."""
    path = os.path.join(out_dir, "dataset.json")
    if not os.path.isfile(path):
        return None
    with open(path) as f:
        return ((json.load(f).get("profile") or {}).get("lerobot")) or None


def check_unchanged(writer: DatasetWriter, folder: LeRobotFolder, ids: dict[int, str]) -> None:
    """Resuming: every episode already written must still be the same recording (rows, files), else the dataset
    at the source changed (re-recorded?) and its old episodes would silently stay."""
    for ep in folder.episodes:
        rec = writer.record(ids[ep.index])
        if rec is None or rec.get("status") != "ok":
            continue
        was = (rec.get("report") or {}).get("lerobot") or {}
        now = {"episode_index": ep.index, "data": ep.data_path, "length": ep.length}
        diff = [f"{k} {was.get(k)!r} -> {v!r}" for k, v in now.items() if k in was and was[k] != v]
        if diff:
            raise ValueError(f"{folder.root}: episode {ep.index} changed since {writer.out_dir} converted it as "
                             f"{ids[ep.index]} ({', '.join(diff)}): re-convert with --overwrite")


def _check_timestamps(ts: np.ndarray, fps: float, where: str) -> None:
    steps = np.diff(ts)
    if len(steps) and steps.min() <= 0:
        k = int(np.argmin(steps))
        raise EpisodeError(f"{where}: row timestamps do not increase at frame {k + 1} "
                           f"({ts[k]:.4f} -> {ts[k + 1]:.4f} s)")
    if len(steps) and steps.max() > MAX_STEP_RATIO / fps:
        k = int(np.argmax(steps))
        raise EpisodeError(f"{where}: row timestamps jump by {steps[k]:.4f} s at frame {k + 1} (fps {fps:g}): a gap")


def _instruction(folder: LeRobotFolder, ep: EpisodeInfo, task_index: np.ndarray, where: str) -> str:
    values, counts = np.unique(task_index.astype(np.int64), return_counts=True)
    text = folder.task_text(int(values[np.argmax(counts)]), where)
    if not text.strip():
        raise EpisodeError(f"{where}: empty task text (the instruction)")
    return text


def open_videos(folder: LeRobotFolder, ep: EpisodeInfo, res: Resolved, tolerance_s: float,
                threads: int = 0) -> list[tuple[VideoReader, float]]:
    """(reader, from_timestamp) of the head and wrist videos, checked: file present, fps and size as info.json,
    the episode's rows inside its range of the file."""
    out: list[tuple[VideoReader, float]] = []
    try:
        for key in (res.mapping.head, res.mapping.wrist):
            ref = ep.videos[key]
            hw = video_hw(folder.features[key], folder.path("meta/info.json") + f" feature {key!r}")
            out.append((VideoReader(folder.path(ref.path), fps=folder.fps, hw=hw, threads=threads),
                        ref.from_timestamp))
            end = ref.from_timestamp + (ep.length - 1) / folder.fps
            if end > ref.to_timestamp + tolerance_s:
                raise EpisodeError(f"{out[-1][0].path}: episode {ep.index} needs frames to {end:.4f} s, past its "
                                   f"video range {ref.from_timestamp:.4f}..{ref.to_timestamp:.4f} s")
    except BaseException:
        for r, _ in out:
            r.close()
        raise
    return out


def episode_frames(videos: list[tuple[VideoReader, float]], ts: np.ndarray, out_hw, tolerance_s: float):
    """Composited (H, W, 3) frames, one per row timestamp ``ts``, as ``(frame, True)``."""
    from mobilewam.frames import composite

    streams = [r.frames_at(start + ts, tolerance_s) for r, start in videos]
    try:
        for head, wrist in zip(*streams):
            yield composite(head, wrist, out_hw), True
    finally:
        for s in streams:
            s.close()


def convert_episode(folder: LeRobotFolder, ep: EpisodeInfo, res: Resolved, writer: DatasetWriter, eid: str,
                    s: LeRobotSettings) -> dict:
    """Convert one episode into ``writer``; returns its result (ok / skipped / exists)."""
    if writer.is_written(eid):  # a quarantined episode is tried again (its input may have been fixed)
        return {"episode": eid, "status": "exists"}
    where = f"{folder.root} episode {ep.index}"
    try:
        if ep.length < s.min_length():
            raise EpisodeError(f"{where}: {ep.length} frames, shorter than one training window ({s.min_length()} "
                               f"steps: clip of {writer.spec.clip_len} frames, {writer.spec.action_len} actions)")
        rows = folder.read_rows(ep, res.columns)
        instruction = _instruction(folder, ep, rows["task_index"], where)
        videos = open_videos(folder, ep, res, s.tolerance_s, s.decode_threads)
        try:
            ts = rows["timestamp"].astype(np.float64)
            _check_timestamps(ts, folder.fps, where)
            report = {"lerobot": {"episode_index": ep.index, "data": ep.data_path, "length": ep.length,
                                  "videos": {k: ep.videos[k].path for k in (res.mapping.head, res.mapping.wrist)}}}
            actions, state = res.take(rows, "action"), res.take(rows, "state")
            for what, arr, names in (("action", actions, res.action_names), ("state", state, res.state_names)):
                bad = np.argwhere(~np.isfinite(arr))
                if len(bad):
                    r, d = (int(v) for v in bad[0])
                    raise EpisodeError(f"{folder.path(ep.data_path)}: episode {ep.index} row {r}: {what} dimension "
                                       f"{names[d]!r} is {arr[r, d]} ({len(bad)} non-finite values)")
            n = writer.add_stream(eid, actions, state,
                                  episode_frames(videos, ts, writer.spec.image_hw, s.tolerance_s), instruction,
                                  report=report)
        finally:
            for r, _ in videos:
                r.close()
        return {"episode": eid, "status": "ok", "samples": n, "steps": ep.length}
    except (EpisodeError, VideoError, MappingError, ValueError) as e:
        reason = str(e)
    except Exception as e:  # an unforeseen failure of one episode must not end the job: quarantine + traceback
        traceback.print_exc(file=sys.stderr)
        reason = f"unexpected {type(e).__name__} in {where}: {e}"
    writer.skip_episode(eid, reason, lerobot_episode=ep.index)
    return {"episode": eid, "status": "skipped", "reason": reason}


class LeRobotWorker:
    """One process: the dataset's metadata, one VAE and a writer into the shared out_dir."""

    def __init__(self, settings: dict):
        import torch

        from mobilewam.vae import load_vae

        args = dict(settings)
        self.root = args.pop("root")
        self.s = LeRobotSettings(**args)
        device = "cuda" if torch.cuda.is_available() else "cpu"
        if device == "cpu" and self.s.torch_threads:
            torch.set_num_threads(self.s.torch_threads)
        self.folder, self.res = open_dataset(self.root, self.s.robot)
        self.ids = episode_ids(self.folder)
        self.by_index = {e.index: e for e in self.folder.episodes}
        self.writer = _writer(self.s, self.folder, self.res, load_vae(self.s.vae, device=device), self.s.text_encoder)

    def convert(self, index: int) -> list[dict]:
        t0 = time.perf_counter()
        r = convert_episode(self.folder, self.by_index[index], self.res, self.writer, self.ids[index], self.s)
        r.update(lerobot_episode=index, seconds=round(time.perf_counter() - t0, 3), worker_pid=os.getpid())
        return [r]


def convert_lerobot(root: str, settings: LeRobotSettings, *, workers: int = 1, overwrite: bool = False,
                    use_ray: bool | None = None, progress: bool = True, episodes: list[int] | None = None) -> dict:
    """Convert the LeRobotDataset at ``root`` into ``settings.out_dir``; returns ``{manifest, results, mapping}``."""
    from mobilewam.text import load_text_encoder
    from pipeline.actor_pool import run_pool

    folder, res = open_dataset(root, settings.robot)  # raises before anything is written
    ids = episode_ids(folder)
    if len(set(ids.values())) != len(ids):
        raise ValueError(f"{folder.path(SIDECAR)}: episode ids repeat")
    todo = [e.index for e in folder.episodes if episodes is None or e.index in set(episodes)]
    driver = _writer(settings, folder, res, settings.vae, load_text_encoder(settings.text_encoder), overwrite)
    check_unchanged(driver, folder, ids)
    sdict = {**asdict(settings), "root": folder.root}
    results = run_pool(LeRobotWorker, sdict, todo, "convert", workers=workers, use_ray=use_ray,
                       desc="convert-lerobot", unit="ep", progress=progress)
    manifest = driver.close()
    results.sort(key=lambda r: r["lerobot_episode"])
    return {"manifest": manifest, "results": results, "mapping": res}
