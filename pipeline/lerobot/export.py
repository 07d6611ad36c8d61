"""A mobilewam dataset folder (gen-sim or convert-bags) -> a LeRobotDataset v3.0 folder.

What a dataset folder keeps: the shards hold VAE latents, not frames; ``episodes/{id}.safetensors`` holds the exact
actions (the training labels) and state of every written episode, and ``episodes/{id}.json`` its instruction.
Camera frames survive only where the dataset came from:

* ``gen-sim``: ``trajectories/{subtask}.h5`` (ManiSkill trajectories; ``obs/sensor_data/fetch_head|fetch_hand/rgb``
  at the rendered ``obs_hw``, unless generated with ``--no-obs``) -> exported at that native size;
* ``convert-bags``: only the bags. ``--bags DIR`` re-reads each episode's bag (its name and step range are in the
  manifest) through the bag pipeline's own frame stream, so the frames are the composited halves the shards were
  encoded from (``window.image_hw``, (H, W/2) per camera). Without ``--bags`` the export stops with that advice.

Written per episode: ``action`` = the labels, ``observation.state`` = the state, ``observation.images.head`` /
``.wrist`` = the two cameras as H.264 videos, the instruction as the task, plus ``meta/mobilewam.json`` (the
mapping back, the episode ids, the source) so ``convert-lerobot`` needs no ``--robot`` for it. Episodes the
dataset quarantined are not exported (listed in the sidecar). Everything is written into a temporary folder
renamed into place at the end: a failed export leaves nothing.
"""
from __future__ import annotations

import glob
import json
import os
import shutil
from typing import Iterator

import numpy as np

from pipeline.lerobot.profile import SIDECAR
from pipeline.lerobot.writer import CAMERAS, V3Writer
from pipeline.manifest import load_manifest

SIM_CONTROL_HZ = 20  # ManiSkill3's default control_freq (SimConfig: sim 100 Hz, control 20 Hz), used by gen-sim
FETCH_ACTION_NAMES = ["shoulder_pan", "shoulder_lift", "upperarm_roll", "elbow_flex", "forearm_roll", "wrist_flex",
                      "wrist_roll", "gripper", "head_pan", "head_tilt", "torso_lift", "base_vx", "base_wz"]
BLOCK = 32  # trajectory frames read per h5 access
CODEC_NAMES = {"libx264": "h264", "libsvtav1": "av1", "libaom-av1": "av1", "libx265": "hevc"}  # info.json names


class ExportError(ValueError):
    pass


# ------------------------------------------------------------------------------------------ dimension names
def _layout_names(layout: str | None, dim: int) -> list[str] | None:
    """The sim state's per-dimension names from its layout (``pipeline.sim.layouts``): goal_pos_wrt_base_0, ..."""
    from pipeline.sim.layouts import STATE_LAYOUTS

    if layout not in STATE_LAYOUTS:
        return None
    names = [f"{k}_{i}" if hi - lo > 1 else k for k, (lo, hi) in STATE_LAYOUTS[layout].items()
             for i in range(hi - lo)]
    return names if len(names) == dim else None


def _component_names(comps: list[dict], groups: dict) -> list[str]:
    names = []
    for c in comps:
        if c.get("group"):
            suffix = "" if c.get("value", "position") == "position" else f".{c['value']}"
            names += [f"{j}{suffix}" for j in groups[c["group"]]]
        else:
            base = f"{c['stream']}.{c['field']}"
            size = int(c.get("size", 1))
            names += [base] if size == 1 else [f"{base}[{i}]" for i in range(size)]
    return names


def dimension_names(m: dict) -> tuple[list[str], list[str]]:
    """(action names, state names) from a manifest's profile, generic ``action_i`` / ``state_i`` otherwise."""
    da, ds, prof = m["action_dim"], m["state_dim"], m.get("profile") or {}
    action = state = None
    if m["source"] == "sim":
        action = FETCH_ACTION_NAMES if da == len(FETCH_ACTION_NAMES) else None
        state = _layout_names(prof.get("state_layout"), ds)
    elif isinstance(prof.get("action"), list):
        try:
            action = _component_names(prof["action"], prof.get("joint_groups") or {})
            state = _component_names(prof["state"], prof.get("joint_groups") or {})
        except (KeyError, TypeError):
            action = state = None
    action = action if action and len(action) == da else [f"action_{i}" for i in range(da)]
    state = state if state and len(state) == ds else [f"state_{i}" for i in range(ds)]
    return action, state


# ------------------------------------------------------------------------------------------ frame sources
class SimFrames:
    """Frames of gen-sim episodes from the ManiSkill trajectories of the dataset folder."""

    def __init__(self, dataset_dir: str):
        self.where = os.path.join(dataset_dir, "trajectories")
        self.index: dict[str, tuple[str, str]] = {}
        for js in sorted(glob.glob(os.path.join(self.where, "*.json"))):
            with open(js) as f:
                doc = json.load(f)
            h5 = os.path.splitext(js)[0] + ".h5"
            for ep in doc.get("episodes", []):
                if "mw_episode_id" in ep:
                    self.index[ep["mw_episode_id"]] = (h5, f"traj_{ep['episode_id']}")
        for h5 in glob.glob(os.path.join(self.where, "stage", "*.h5")):  # a run whose merge never happened
            self.index.setdefault(os.path.splitext(os.path.basename(h5))[0], (h5, "traj_0"))

    def frames(self, eid: str, T: int) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        import h5py

        if eid not in self.index:
            raise ExportError(f"{self.where}: no trajectory holds episode {eid} (camera frames are kept only in "
                              f"the gen-sim trajectories)")
        path, group = self.index[eid]
        with h5py.File(path, "r") as f:
            sd = f[group].get("obs/sensor_data")
            if sd is None:
                raise ExportError(f"{path}:{group} (episode {eid}) has no camera frames (generated with --no-obs): "
                                  f"re-render them with `mobilewam data replay-sim`, then export that dataset")
            head, wrist = sd["fetch_head/rgb"], sd["fetch_hand/rgb"]
            if len(head) < T or len(wrist) < T:
                raise ExportError(f"{path}:{group}: {len(head)} frames for the dataset's {T} steps")
            for a in range(0, T, BLOCK):
                b = min(a + BLOCK, T)
                hb, wb = head[a:b], wrist[a:b]
                for i in range(b - a):
                    yield hb[i], wb[i]


class BagFrames:
    """Frames of convert-bags episodes, re-read from their bags through the bag pipeline's frame stream."""

    def __init__(self, bags_dir: str, manifest: dict):
        from pipeline.bags.profiles import load_profile

        self.dir, self.hw = bags_dir, tuple(manifest["window"]["image_hw"])
        self.profile = load_profile(manifest["robot"])

    def frames(self, eid: str, T: int, report: dict) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        from pipeline.bags.convert import plan_bag
        from pipeline.bags.reader import BagReader
        from pipeline.bags.stream import frame_stream

        path = os.path.join(self.dir, report.get("bag", ""))
        if not report.get("bag") or not os.path.exists(path):
            raise ExportError(f"episode {eid}: its bag {report.get('bag')!r} is not in {self.dir}")
        a, b = report.get("segment", [0, T])
        half = self.hw[1] // 2
        with BagReader(path, self.profile) as reader:
            plan = plan_bag(reader, self.profile, "export")
            gen = frame_stream(reader, self.profile, plan.aligned, self.hw, path)
            try:
                for s, img, _ok, _problem in gen:
                    if a <= s < b:
                        yield img[:, :half], img[:, half:]
                    if s >= b - 1:
                        break
            finally:
                gen.close()


# ------------------------------------------------------------------------------------------------- export
def _features(action_names, state_names, hw_head, hw_wrist, fps, codec, crf, gop) -> dict:
    def video(hw):
        return {"dtype": "video", "shape": [hw[0], hw[1], 3], "names": ["height", "width", "channels"],
                "info": {"video.height": hw[0], "video.width": hw[1], "video.codec": CODEC_NAMES.get(codec, codec),
                         "video.pix_fmt": "yuv420p", "video.is_depth_map": False, "video.fps": fps,
                         "video.channels": 3, "video.g": gop, "video.crf": crf, "has_audio": False,
                         "is_depth_map": False}}
    return {"action": {"dtype": "float32", "shape": [len(action_names)], "names": action_names},
            "observation.state": {"dtype": "float32", "shape": [len(state_names)], "names": state_names},
            CAMERAS[0]: video(hw_head), CAMERAS[1]: video(hw_wrist)}


def _frame_hw(source, eid: str, T: int, rec: dict):
    gen = source.frames(eid, T) if isinstance(source, SimFrames) else source.frames(eid, T, rec.get("report", {}))
    try:
        head, wrist = next(gen)
    finally:
        gen.close()
    return head.shape[:2], wrist.shape[:2]


def export_lerobot(dataset_dir: str, out_dir: str, *, bags: str | None = None, fps: int | None = None,
                   codec: str = "libx264", crf: int = 18, gop: int = 2, overwrite: bool = False,
                   progress: bool = True) -> dict:
    """Export the dataset at ``dataset_dir`` to ``out_dir``; returns ``{info, episodes, skipped, out}``."""
    from safetensors.numpy import load_file
    from tqdm import tqdm

    m = load_manifest(dataset_dir)
    out_dir = os.path.abspath(out_dir)
    if os.path.exists(out_dir) and not overwrite:
        raise ExportError(f"{out_dir} exists; pass --overwrite to replace it")
    if not m["episodes"]:
        raise ExportError(f"{dataset_dir}: the manifest lists no written episode (nothing to export)")
    lerobot = (m.get("profile") or {}).get("lerobot")
    if lerobot is not None:  # its frames are that dataset's videos; the shards hold only latents
        raise ExportError(f"{dataset_dir}: converted from a LeRobotDataset ({lerobot.get('root') or 'its folder'}, "
                          f"{lerobot.get('codebase_version')}): that dataset is already the LeRobot form of "
                          f"these episodes (export-lerobot writes datasets converted from bags or simulation)")
    if m["source"] == "sim":
        source = SimFrames(dataset_dir)
        rate = fps or SIM_CONTROL_HZ
    elif bags:
        source = BagFrames(bags, m)
        rate = fps or (m.get("profile") or {}).get("control_rate_hz")
    else:
        raise ExportError(f"{dataset_dir}: a convert-bags dataset keeps no camera frames (its shards hold VAE "
                          f"latents); pass --bags DIR with the bags it was converted from")
    if not rate or float(rate) != int(rate):
        raise ExportError(f"{dataset_dir}: LeRobot needs a whole-number fps (control rate {rate}); pass --fps")
    action_names, state_names = dimension_names(m)
    recs = {}
    for e in m["episodes"]:
        with open(os.path.join(dataset_dir, "episodes", f"{e['episode']}.json")) as f:
            recs[e["episode"]] = json.load(f)
    first = m["episodes"][0]["episode"]
    hw = _frame_hw(source, first, recs[first]["steps"], recs[first])
    tmp = f"{out_dir}.tmp-export{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    w = V3Writer(tmp, int(rate), _features(action_names, state_names, *hw, int(rate), codec, crf, gop),
                 m["robot"], codec=codec, crf=crf, gop=gop)
    ids = {}
    try:
        for e in tqdm(m["episodes"], desc="export-lerobot", unit="ep", disable=not progress):
            eid, rec = e["episode"], recs[e["episode"]]
            arr = load_file(os.path.join(dataset_dir, "episodes", f"{eid}.safetensors"))
            T = len(arr["actions"])
            frames = source.frames(eid, T) if isinstance(source, SimFrames) else source.frames(eid, T, rec["report"])
            ids[w.add_episode(arr["actions"], arr["state"], frames, rec["instruction"])] = eid
        info = w.finish()
        sidecar = {"exported_by": "mobilewam export-lerobot", "source_dataset": os.path.abspath(dataset_dir),
                   "source": m["source"], "robot": m["robot"], "episode_ids": {str(k): v for k, v in ids.items()},
                   "skipped": [s["episode"] for s in m["skipped"]],
                   "video": {"codec": codec, "crf": crf, "gop": gop, "pix_fmt": "yuv420p"},
                   "mapping": {"name": m["robot"], "cameras": {"head": CAMERAS[0], "wrist": CAMERAS[1]},
                               "state": [{"key": "observation.state"}], "action": [{"key": "action"}],
                               "state_dim": m["state_dim"], "action_dim": m["action_dim"]}}
        with open(os.path.join(tmp, SIDECAR), "w") as f:
            json.dump(sidecar, f, indent=1)
    except BaseException:
        w.abort()
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if os.path.exists(out_dir):
        shutil.rmtree(out_dir)
    os.replace(tmp, out_dir)
    return {"out": out_dir, "info": info, "episodes": len(ids), "skipped": sidecar["skipped"]}
