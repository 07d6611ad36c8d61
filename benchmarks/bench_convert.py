"""Bag conversion speed vs the JPEG-decode floor, and peak RSS for a 10 s and a 100 s bag.

    python benchmarks/bench_convert.py [--out runs/bench_convert.json] [--work DIR] [--quick] [--repeats N]

* floor: ``cv2.imdecode`` (full size, no checks) of exactly the camera frames the conversion uses, from memory,
  in one thread (``floor fps``) and in as many threads as the conversion path decodes with (``floor Nt``, N =
  ``pipeline.bags.stream.DECODE_THREADS``); floors and paths run interleaved in one process, best of
  ``--repeats`` (3) each (the CPU is shared with other work); the load average is recorded beside each row;
* conversion path without the VAE (I/O + sync + composite): pass 1 (scan + align) + pass 2 (read, decode
  with the corrupt-JPEG checks, fit, composite) at the default 384x640 composite, OpenCV single-threaded as in
  a bag worker (``ConvertSettings.cv_threads``), with its default N decode threads (``path fps``) and with
  decoding in the reading thread (``path 1t``); frames/s = camera frames decoded per second;
  ``r Nt`` = path / N-thread floor (the goal: >= 0.7), ``ratio`` = path / 1-thread floor, ``r 1t`` = 1-thread
  path / 1-thread floor; CPU ratios = floor CPU seconds / path CPU seconds (process time, all threads: how much
  more work than decoding the path does, robust to other load where wall-clock ratios are not): ``cpu r`` the
  N-thread path vs the 1-thread floor (the goal: >= 0.8), ``cpu Nt`` vs the N-thread floor (threads cost CPU
  time of their own on a loaded machine), ``cpu 1t`` the 1-thread path vs the 1-thread floor;
* ``letterbox``: the same path with both cameras ``aspect: letterbox``: the kept pixels fit a 1/2-scale DCT
  decode, which the path then uses (a reduced-size decode; stretch of 480x640 into 384x320 cannot use one
  without upscaling);
* ``fast``: the default stretch path with both cameras ``jpeg_max_upscale: 2`` (the speed switch: a 1/2-scale
  decode, 240x320, upscaled 1.6x in rows into the 384x320 slot), with its N decode threads and in one thread;
  ``fast PSNR``: its composites against the default path's over every frame (dB, min over frames);
* full conversion to shards with the debug VAE (64x128 composites; the debug VAE at 384x640 costs ~1 s a
  frame on this CPU), for reference;
* peak RSS (ru_maxrss of a fresh process per run) of the conversion path at 384x640 and of the full
  conversion, for a 10 s and a 100 s bag (goal: flat, < 1.5 GB).
Bags: synthetic ARX-style ROS1 bags, two 480x640 JPEG cameras at 30 Hz, 15 Hz control. Prints a table and
writes JSON.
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


def _selected_jpegs(bag: str, prof) -> list[bytes]:
    from pipeline.bags.convert import plan_bag
    from pipeline.bags.reader import BagReader

    with BagReader(bag, prof) as r:
        plan = plan_bag(r, prof, "x")
        need = {c: set(int(k) for k in plan.aligned.cam_index[c]) for c in prof.cameras}
        topic2cam = {prof.cameras[c].topic: c for c in prof.cameras}
        counters = {c: 0 for c in prof.cameras}
        out = []
        for topic, _, raw in r.messages(list(topic2cam)):
            c = topic2cam[topic]
            if counters[c] in need[c]:
                out.append(r.deserialize(raw, topic).data.tobytes())
            counters[c] += 1
    return out


def floor_fps(jpegs: list[bytes], threads: int = 1) -> dict:
    import cv2
    import numpy as np

    def dec(b: bytes):
        return cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR)

    t, c = time.perf_counter(), time.process_time()
    if threads <= 1:
        for b in jpegs:
            dec(b)
    else:
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(threads) as ex:
            for _ in ex.map(dec, jpegs):
                pass
    dt, cpu = time.perf_counter() - t, time.process_time() - c
    return {"frames": len(jpegs), "threads": threads, "seconds": dt, "cpu_seconds": cpu, "fps": len(jpegs) / dt}


def speed(bag: str, repeats: int = 3) -> dict:
    """Floors and conversion paths interleaved in one process, best of ``repeats`` each (the CPU is shared)."""
    from pipeline.bags.profiles import load_profile
    from pipeline.bags.stream import DECODE_THREADS

    n = DECODE_THREADS
    load = [os.getloadavg()[0]]
    jpegs = _selected_jpegs(bag, load_profile("arx_lift2"))
    runs: dict[str, list[dict]] = {"floor": [], "floor_nt": [], "path": [], "path_1t": [], "letterbox": [],
                                   "fast": [], "fast_1t": []}
    for _ in range(repeats):
        runs["floor"].append(floor_fps(jpegs))
        runs["floor_nt"].append(floor_fps(jpegs, n))
        runs["path"].append(path_fps(bag))
        runs["path_1t"].append(path_fps(bag, threads=0))
        runs["letterbox"].append(path_fps(bag, aspect="letterbox"))
        runs["fast"].append(path_fps(bag, max_upscale=2.0))
        runs["fast_1t"].append(path_fps(bag, threads=0, max_upscale=2.0))
        load.append(os.getloadavg()[0])
    best = {k: max(v, key=lambda r: r["fps"]) for k, v in runs.items()}
    cpu = {k: min(r["cpu_seconds"] for r in v) for k, v in runs.items()}  # work, whatever the other load
    return {**best, "decode_threads": n, "ratio": best["path"]["fps"] / best["floor"]["fps"],
            "ratio_vs_nt_floor": best["path"]["fps"] / best["floor_nt"]["fps"],
            "ratio_1t": best["path_1t"]["fps"] / best["floor"]["fps"],
            "cpu_ratio": cpu["floor"] / cpu["path"], "cpu_ratio_vs_nt_floor": cpu["floor_nt"] / cpu["path"],
            "cpu_ratio_1t": cpu["floor"] / cpu["path_1t"],
            "letterbox_ratio_vs_nt_floor": best["letterbox"]["fps"] / best["floor_nt"]["fps"],
            "letterbox_cpu_ratio": cpu["floor"] / cpu["letterbox"],
            "fast_ratio_vs_nt_floor": best["fast"]["fps"] / best["floor_nt"]["fps"],
            "fast_cpu_ratio": cpu["floor"] / cpu["fast"], "fast_cpu_ratio_vs_nt_floor": cpu["floor_nt"] / cpu["fast"],
            "fast_cpu_ratio_1t": cpu["floor"] / cpu["fast_1t"], "fast_psnr_db": fast_psnr(bag),
            "floor_nt_cpu_ratio": cpu["floor"] / cpu["floor_nt"], "load_avg_1min": load}


def fast_psnr(bag: str) -> dict:
    """PSNR of the ``jpeg_max_upscale: 2`` composites against the default path's, every step of the bag."""
    import numpy as np

    a, b = _composites(bag, 1.0), _composites(bag, 2.0)
    ps = []
    for x, y in zip(a, b):
        mse = float(np.mean((x.astype(np.float32) - y.astype(np.float32)) ** 2))
        ps.append(99.0 if mse == 0 else 10 * np.log10(255.0 ** 2 / mse))
    return {"min": float(min(ps)), "mean": float(np.mean(ps)), "frames": len(ps)}


def _composites(bag: str, max_upscale: float, hw=(384, 640)):
    from pipeline.bags.convert import plan_bag
    from pipeline.bags.profiles import load_profile
    from pipeline.bags.reader import BagReader
    from pipeline.bags.stream import frame_stream

    prof = load_profile("arx_lift2")
    for cam in prof.cameras.values():
        cam.jpeg_max_upscale = max_upscale
    with BagReader(bag, prof) as r:  # a generator: both paths stream side by side, memory stays flat
        plan = plan_bag(r, prof, "x")
        for s in frame_stream(r, prof, plan.aligned, hw, bag):
            yield s[1]


def path_fps(bag: str, hw=(384, 640), threads: int | None = None, aspect: str = "stretch",
             max_upscale: float = 1.0) -> dict:
    import cv2

    from pipeline.bags.convert import plan_bag
    from pipeline.bags.parallel import ConvertSettings
    from pipeline.bags.profiles import load_profile
    from pipeline.bags.reader import BagReader
    from pipeline.bags.stream import frame_stream

    prof = load_profile("arx_lift2")
    for cam in prof.cameras.values():
        cam.aspect, cam.jpeg_max_upscale = aspect, max_upscale
    cv_threads = cv2.getNumThreads()
    cv2.setNumThreads(ConvertSettings.cv_threads)  # as a bag worker runs it
    t, c = time.perf_counter(), time.process_time()
    with BagReader(bag, prof) as r:
        plan = plan_bag(r, prof, "x")
        t1 = time.perf_counter()
        steps = sum(1 for s in frame_stream(r, prof, plan.aligned, hw, bag, threads=threads) if s[2])
    dt, cpu = time.perf_counter() - t, time.process_time() - c
    cv2.setNumThreads(cv_threads)
    frames = sum(len(set(int(k) for k in plan.aligned.cam_index[c])) for c in prof.cameras)
    return {"frames": frames, "steps": steps, "seconds": dt, "cpu_seconds": cpu, "pass1_seconds": t1 - t,
            "fps": frames / dt, "threads": "default" if threads is None else threads, "aspect": aspect,
            "jpeg_max_upscale": max_upscale}


def full_convert(bag: str, out: str) -> dict:
    from pipeline.bags.parallel import ConvertSettings, convert_bags

    t = time.perf_counter()
    res = convert_bags([bag], ConvertSettings(out_dir=out, image_hw=(64, 128)), overwrite=True, progress=False)
    dt = time.perf_counter() - t
    return {"samples": res["manifest"]["counts"]["samples"], "seconds_incl_model_load": dt,
            "status": res["results"][0]["status"]}


def child(mode: str, bag: str, out: str) -> None:
    if mode == "speed":
        res = speed(bag, int(os.environ.get("BENCH_REPEATS", "3")))
    else:
        res = path_fps(bag) if mode == "path" else full_convert(bag, out)
    res["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print("RESULT " + json.dumps(res))


def run_child(mode: str, bag: str, out: str) -> dict:
    env = dict(os.environ, PYTHONPATH=ROOT, HF_HUB_OFFLINE="1", RAY_USAGE_STATS_ENABLED="0")
    p = subprocess.run([sys.executable, __file__, "--child", mode, bag, out], capture_output=True, text=True,
                       env=env, check=False)
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("RESULT ")]
    if p.returncode or not lines:
        raise RuntimeError(f"benchmark child {mode} {bag} failed:\n{p.stderr[-3000:]}")
    return json.loads(lines[-1][7:])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=os.path.join(ROOT, "runs", "bench_convert.json"))
    ap.add_argument("--work", default=os.path.join(ROOT, "runs", "bench_convert_work"))
    ap.add_argument("--quick", action="store_true", help="3 s and 30 s bags instead of 10 s and 100 s")
    ap.add_argument("--repeats", type=int, default=3, help="best of N for floors and paths (default 3)")
    ap.add_argument("--child", nargs=3, metavar=("MODE", "BAG", "OUT"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(*args.child)
        return 0
    os.environ["BENCH_REPEATS"] = str(max(1, args.repeats))
    from pipeline.bags.sample import write_sample_bag

    durations = (3.0, 30.0) if args.quick else (10.0, 100.0)
    rows = []
    for dur in durations:
        bag = os.path.join(args.work, f"bench_{int(dur)}s.bag")
        if not os.path.exists(bag):
            t = time.perf_counter()
            write_sample_bag(bag, "ros1", duration_s=dur, image_hw=(480, 640), seed=1, progress=True)
            print(f"wrote {bag} ({os.path.getsize(bag) / 1e6:.0f} MB) in {time.perf_counter() - t:.0f} s")
        sp = run_child("speed", bag, "")
        pa = run_child("path", bag, "")  # a fresh process: its peak RSS is the conversion path's alone
        fu = run_child("full", bag, os.path.join(args.work, f"ds_{int(dur)}s"))
        rows.append({"bag_seconds": dur, "bag_mb": os.path.getsize(bag) / 1e6, "floor": sp["floor"],
                     "floor_nt": sp["floor_nt"], "decode_threads": sp["decode_threads"],
                     "path": {**sp["path"], "peak_rss_mb": pa["peak_rss_mb"], "single_run_fps": pa["fps"]},
                     "path_1t": sp["path_1t"], "letterbox": sp["letterbox"], "fast": sp["fast"],
                     "fast_1t": sp["fast_1t"], "full": fu,
                     "ratio_vs_floor": sp["ratio"], "ratio_vs_nt_floor": sp["ratio_vs_nt_floor"],
                     "ratio_1t_vs_floor": sp["ratio_1t"], "cpu_ratio": sp["cpu_ratio"],
                     "cpu_ratio_vs_nt_floor": sp["cpu_ratio_vs_nt_floor"], "cpu_ratio_1t": sp["cpu_ratio_1t"],
                     "letterbox_ratio_vs_nt_floor": sp["letterbox_ratio_vs_nt_floor"],
                     "letterbox_cpu_ratio": sp["letterbox_cpu_ratio"],
                     **{k: sp[k] for k in ("fast_ratio_vs_nt_floor", "fast_cpu_ratio", "fast_cpu_ratio_vs_nt_floor",
                                           "fast_cpu_ratio_1t", "fast_psnr_db", "floor_nt_cpu_ratio")},
                     "load_avg_1min": sp["load_avg_1min"]})
    n = rows[0]["decode_threads"]
    nt = f"{n}t"
    print(f"\n{'bag':>6} {'frames':>7} {'floor fps':>10} {'floor ' + nt:>9} {'path fps':>9} {'r ' + nt:>6} "
          f"{'ratio':>6} {'path 1t':>8} {'r 1t':>5} {'cpu r':>6} {'cpu ' + nt:>6} {'cpu 1t':>6} {'lbox r':>7} "
          f"{'lbox cpu':>8} {'path RSS MB':>12} {'full s':>7} {'samples':>8} {'full RSS MB':>12} {'load':>10}")
    for r in rows:
        ld = r["load_avg_1min"]
        print(f"{r['bag_seconds']:>5.0f}s {r['path']['frames']:>7} {r['floor']['fps']:>10.0f} "
              f"{r['floor_nt']['fps']:>9.0f} {r['path']['fps']:>9.0f} {r['ratio_vs_nt_floor']:>6.2f} "
              f"{r['ratio_vs_floor']:>6.2f} {r['path_1t']['fps']:>8.0f} {r['ratio_1t_vs_floor']:>5.2f} "
              f"{r['cpu_ratio']:>6.2f} {r['cpu_ratio_vs_nt_floor']:>6.2f} {r['cpu_ratio_1t']:>6.2f} "
              f"{r['letterbox_ratio_vs_nt_floor']:>7.2f} {r['letterbox_cpu_ratio']:>8.2f} "
              f"{r['path']['peak_rss_mb']:>12.0f} {r['full']['seconds_incl_model_load']:>7.1f} "
              f"{r['full']['samples']:>8} {r['full']['peak_rss_mb']:>12.0f} {min(ld):>4.1f}-{max(ld):<4.1f}")
    print(f"r {nt}: the path with its {n} decode threads vs the floor decoded in {n} threads (goal >= 0.7); ratio: "
          f"the same path vs the 1-thread floor; path 1t / r 1t: decoding in the reading thread vs the 1-thread "
          f"floor; cpu r: CPU seconds of the 1-thread floor / of the path (goal >= 0.8), cpu {nt}: of the {n}-thread "
          f"floor / of the path, cpu 1t: 1-thread floor / 1-thread path; lbox: the path with aspect letterbox "
          f"(1/2-scale decode) vs the {nt} floor and its CPU ratio; load: 1-min load average during the run")
    print(f"\n{'bag':>6} {'floor ' + nt + ' cpu r':>16} {'fast r ' + nt:>10} {'fast cpu r':>11} {'fast cpu ' + nt:>11} "
          f"{'fast cpu 1t':>12} {'fast PSNR min/mean dB':>22}")
    for r in rows:
        p = r["fast_psnr_db"]
        print(f"{r['bag_seconds']:>5.0f}s {r['floor_nt_cpu_ratio']:>16.2f} {r['fast_ratio_vs_nt_floor']:>10.2f} "
              f"{r['fast_cpu_ratio']:>11.2f} {r['fast_cpu_ratio_vs_nt_floor']:>11.2f} {r['fast_cpu_ratio_1t']:>12.2f} "
              f"{p['min']:>10.1f} / {p['mean']:<10.1f}")
    print(f"floor {nt} cpu r: CPU seconds of the 1-thread floor / of the same decodes in {n} threads (what {n} threads "
          f"cost this machine in CPU time by themselves: the bound on any {n}-thread cpu r); fast: the path with "
          f"jpeg_max_upscale: 2 (1/2-scale decode), PSNR of its composites against the default path's")
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump({"benchmark": "bench_convert", "cpu_count": os.cpu_count(), "load_avg": os.getloadavg(), "rows": rows,
                   "goals": {"ratio_vs_nt_floor": ">= 0.7", "cpu_ratio": ">= 0.8",
                             "peak_rss_mb": "< 1536, flat in bag length"}}, f, indent=1)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
