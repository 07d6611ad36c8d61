"""convert-lerobot speed vs the video-decode floor of the same frames, and peak RSS against episode length.

    python benchmarks/bench_lerobot.py [--out runs/bench_lerobot.json] [--work DIR] [--quick] [--repeats N]
                                       [--vcodec libx264|libsvtav1] [--hw 480x640]

Dataset: a LeRobotDataset v3.0 written by ``pipeline.lerobot.writer.V3Writer`` (the export-lerobot writer) with
two cameras of moving, textured content (the synthetic teleop views of ``pipeline.bags.sample``) at ``--hw``
(480x640, 30 fps), episodes back to back in one MP4 per camera (``--vcodec``: libx264 CRF 18 g=2, the export's
default; libsvtav1 is LeRobot's own recording default).

* floor: PyAV, for each episode and camera, seek to the episode and decode its frames to RGB arrays (no
  timestamp matching, no checks, nothing else) - the least work any converter must do for these frames;
* path: what convert-lerobot does per episode up to the VAE: read and check its parquet rows, open and check both
  videos, pick the frame at each row's timestamp (``VideoReader.frames_at``), composite head | wrist at the
  default 384x640; frames/s = camera frames per second; ``ratio`` = path / floor (goal >= 0.7);
  ``cpu ratio`` = floor CPU seconds / path CPU seconds (robust to other load). Floor and path run interleaved in
  one process, best of ``--repeats`` (3);
* full: ``convert_lerobot`` to shards with the debug VAE (at 64x128: the debug VAE at 384x640 costs ~1 s a
  frame on this CPU), its VAE encode time measured and taken out (``full - vae``), for reference;
* peak RSS of the path and of the full conversion for one short and one 10x longer episode (goal: flat): a fresh
  process per run; after its imports and set-up the kernel's peak counter is reset (``/proc/self/clear_refs``)
  so the figure is the conversion's own peak (the process peak with start-up is printed beside it).
Prints a table and writes JSON.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
FPS = 30


def make_dataset(root: str, lengths: list[int], hw: tuple[int, int], codec: str) -> str:
    """A LeRobot v3 folder with ``lengths`` episodes of two textured, moving cameras."""
    import numpy as np

    from pipeline.bags.sample import Motion, _panorama, head_image, wrist_image
    from pipeline.lerobot.writer import CAMERAS, V3Writer

    if os.path.isfile(os.path.join(root, "meta", "info.json")):
        return root
    feats = {"action": {"dtype": "float32", "shape": [10], "names": [f"a{i}" for i in range(10)]},
             "observation.state": {"dtype": "float32", "shape": [10], "names": [f"s{i}" for i in range(10)]}}
    for k in CAMERAS:
        feats[k] = {"dtype": "video", "shape": [hw[0], hw[1], 3], "names": ["height", "width", "channels"],
                    "info": {"video.fps": FPS}}
    tmp = root + ".tmp"
    w = V3Writer(tmp, FPS, feats, "bench", codec=codec, crf=18 if codec == "libx264" else 30, gop=2)
    pano = _panorama(0, hw)
    for i, n in enumerate(lengths):
        m = Motion.random(i)
        t = np.arange(n) / FPS
        state = m.state(t).astype(np.float32)
        frames = ((head_image(pano, m, float(x), hw), wrist_image(m, float(x), hw)) for x in t)
        w.add_episode(state, state, frames, "pick up the cup")
    w.finish()
    with open(os.path.join(tmp, "meta", "mobilewam.json"), "w") as f:
        json.dump({"mapping": {"name": "bench", "cameras": {"head": CAMERAS[0], "wrist": CAMERAS[1]},
                               "state": ["observation.state"], "action": ["action"]}}, f)
    os.replace(tmp, root)
    return root


def floor(folder) -> dict:
    import av

    t, c, n = time.perf_counter(), time.process_time(), 0
    for ep in folder.episodes:
        for ref in ep.videos.values():
            with av.open(folder.path(ref.path)) as cont:
                s = cont.streams.video[0]
                cont.seek(int(ref.from_timestamp / s.time_base), stream=s, backward=True)
                got = 0
                for fr in cont.decode(s):
                    if fr.time < ref.from_timestamp - 1e-4:
                        continue
                    fr.to_ndarray(format="rgb24")
                    got += 1
                    if got == ep.length:
                        break
                n += got
    return {"frames": n, "seconds": time.perf_counter() - t, "cpu_seconds": time.process_time() - c}


def path(folder, res, out_hw=(384, 640)) -> dict:
    import numpy as np

    from pipeline.lerobot.convert import _check_timestamps, episode_frames, open_videos

    t, c, n = time.perf_counter(), time.process_time(), 0
    for ep in folder.episodes:
        rows = folder.read_rows(ep, res.columns)
        res.take(rows, "state"), res.take(rows, "action")
        ts = rows["timestamp"].astype(np.float64)
        _check_timestamps(ts, folder.fps, "bench")
        videos = open_videos(folder, ep, res, 1e-4)
        try:
            for _ in episode_frames(videos, ts, out_hw, 1e-4):
                n += 2
        finally:
            for r, _ in videos:
                r.close()
    return {"frames": n, "seconds": time.perf_counter() - t, "cpu_seconds": time.process_time() - c}


def full(root: str, out: str) -> dict:
    import shutil

    from mobilewam.vae import WanVAE
    from pipeline.lerobot.convert import LeRobotSettings, convert_lerobot

    vae_s = [0.0]
    orig = WanVAE.encode

    def timed(self, *a, **k):
        t = time.perf_counter()
        try:
            return orig(self, *a, **k)
        finally:
            vae_s[0] += time.perf_counter() - t

    WanVAE.encode = timed
    shutil.rmtree(out, ignore_errors=True)
    t = time.perf_counter()
    try:
        r = convert_lerobot(root, LeRobotSettings(out_dir=out, image_hw=(64, 128)), progress=False)
    finally:
        WanVAE.encode = orig
    dt = time.perf_counter() - t
    frames = 2 * sum(x.get("steps", 0) for x in r["results"])
    ep_s = sum(x["seconds"] for x in r["results"])  # the episodes' own time: no imports, model loads, manifest
    return {"frames": frames, "seconds": dt, "episode_seconds": ep_s, "vae_seconds": vae_s[0],
            "episodes": r["manifest"]["counts"]["episodes"], "fps": frames / ep_s,
            "fps_without_vae": frames / max(ep_s - vae_s[0], 1e-9)}


def _status_mb(field: str) -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024
    raise RuntimeError(f"/proc/self/status has no {field}")


def _rss_child(root: str, mode: str, out: str) -> None:
    """Imports and set-up first; then the peak is reset (clear_refs 5) so it measures the conversion itself."""
    import torch  # noqa: F401  (what every run imports anyway)

    from mobilewam.text import load_text_encoder  # noqa: F401
    from mobilewam.vae import load_vae  # noqa: F401
    from pipeline.lerobot.convert import open_dataset

    folder, res = open_dataset(root)
    base = _status_mb("VmRSS")
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")  # resets VmHWM (the peak resident set) to the current RSS
    if mode == "path":
        path(folder, res)
    else:
        full(root, out)
    print(json.dumps({"base_mb": base, "peak_mb": _status_mb("VmHWM"),
                      "ru_maxrss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))


def peak_rss(root: str, mode: str, out: str) -> dict:
    env = {**os.environ, "PYTHONPATH": ROOT}
    p = subprocess.run([sys.executable, __file__, "--rss-child", root, mode, out], capture_output=True, text=True,
                       env=env, check=True)
    return json.loads(p.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="runs/bench_lerobot.json")
    ap.add_argument("--work", default="/tmp/mobilewam-bench-lerobot")
    ap.add_argument("--quick", action="store_true", help="smaller episodes (a smoke run)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--vcodec", default="libx264")
    ap.add_argument("--hw", default="480x640")
    ap.add_argument("--rss-child", nargs=3, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.rss_child:
        _rss_child(*args.rss_child)
        return 0
    from pipeline.lerobot.convert import open_dataset

    hw = tuple(int(v) for v in args.hw.split("x"))
    short = 60 if args.quick else 150
    tag = f"{args.vcodec}-{hw[0]}x{hw[1]}"
    speed_root = make_dataset(os.path.join(args.work, f"speed-{tag}-{short}"), [short] * 4, hw, args.vcodec)
    folder, res = open_dataset(speed_root)
    best = {"floor": None, "path": None}
    for _ in range(args.repeats):
        for name, fn in (("floor", lambda: floor(folder)), ("path", lambda: path(folder, res))):
            r = fn()
            if best[name] is None or r["seconds"] < best[name]["seconds"]:
                best[name] = r
    fl, pa = best["floor"], best["path"]
    assert fl["frames"] == pa["frames"], (fl["frames"], pa["frames"])
    speed = {"frames": fl["frames"], "floor_fps": fl["frames"] / fl["seconds"], "path_fps": pa["frames"] / pa["seconds"],
             "floor_cpu_s": fl["cpu_seconds"], "path_cpu_s": pa["cpu_seconds"]}
    speed["ratio"] = speed["path_fps"] / speed["floor_fps"]
    speed["cpu_ratio"] = fl["cpu_seconds"] / pa["cpu_seconds"]
    ref = full(speed_root, os.path.join(args.work, "full-out"))
    rss = {}
    for n in (short, 10 * short):
        root = make_dataset(os.path.join(args.work, f"rss-{tag}-{n}"), [n], hw, args.vcodec)
        rss[n] = {"path": peak_rss(root, "path", ""), "full": peak_rss(root, "full", os.path.join(args.work, f"rss-out-{n}"))}
    load = os.getloadavg()
    result = {"codec": args.vcodec, "hw": list(hw), "fps": FPS, "speed": speed, "full_debug_vae_64x128": ref,
              "peak_rss": {str(k): v for k, v in rss.items()}, "loadavg": load}
    print(f"video {args.vcodec} {hw[0]}x{hw[1]} @ {FPS} fps, 2 cameras, {speed['frames']} camera frames; load {load[0]:.1f}")
    print(f"  floor (PyAV decode to RGB)   {speed['floor_fps']:8.1f} frames/s   cpu {speed['floor_cpu_s']:.2f} s")
    print(f"  path (rows+seek+composite)   {speed['path_fps']:8.1f} frames/s   cpu {speed['path_cpu_s']:.2f} s")
    print(f"  ratio {speed['ratio']:.2f}  cpu ratio {speed['cpu_ratio']:.2f}   (goal >= 0.7)")
    print(f"  full with debug VAE at 64x128: {ref['fps']:.1f} frames/s, without its VAE time "
          f"{ref['fps_without_vae']:.1f} frames/s ({ref['vae_seconds']:.1f} of the episodes' "
          f"{ref['episode_seconds']:.1f} s in the VAE; {ref['seconds']:.1f} s with start-up)")
    for n, v in rss.items():
        print(f"  one {n}-frame episode: peak RSS during the run (after imports + set-up at "
              f"{v['path']['base_mb']:.0f} MB): path {v['path']['peak_mb']:.1f} MB, full {v['full']['peak_mb']:.1f} MB "
              f"(process peak incl. start-up {v['path']['ru_maxrss_mb']:.0f} / {v['full']['ru_maxrss_mb']:.0f} MB)")
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(result, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
