"""Training speed: 2-rank FSDP2 vs 1 process, loader throughput vs what a step consumes, GPU MFU.

    python benchmarks/bench_train.py [--out runs/benchmarks/bench_train.json] [--data DIR] [--steps 12]
                                     [--skip-ray-data] [--mfu-preset wan2.2-ti2v-5b] [--mfu-batch 4]
    python benchmarks/bench_train.py --small-only [--small-steps 3] [--small-micro 1] [--small-settings NAME,...]
    python benchmarks/bench_train.py --collectives
    python benchmarks/bench_train.py --cache [--steps 40] [--repeats 3]

* step time (debug model, fp32, 1 torch thread per rank, no checkpoints): 1 process (plain module) vs 2 ranks
  (FSDP2 over gloo), same global batch and micro-batch (so the 1-process run accumulates twice as many
  micro-batches). per-sample time = median step time / samples a rank computes per step; overhead = 2-rank /
  1-process per-sample time (goal <= 1.5x), in wall time and in process CPU time; also vs two independent
  1-process runs at once (the same use of both cores, without communication: isolates the FSDP cost from
  the 2-core contention). Settings: the debug preset
  (micro-batch 2), micro-batch 8, and micro-batch 8 without resharding after forward (ZeRO-2-like). Fresh
  processes, three times, interleaved; the best of each is kept (the CPU is shared with other work).
* FSDP overhead at a compute-bound size (``--small-only``): the ``small`` preset (243 M parameters, activation
  checkpointing), micro-batch 1, 1 torch thread per process: 1 process at global batch 2 vs 2 FSDP2 ranks at
  global batch 2, per-sample wall and CPU time, for per-block units (default), explicit prefetching 2 units
  ahead, no resharding after forward (ZeRO-2-like) and the root as the only unit (goal <= 1.25x per sample);
  ``--small-micro N``: the same at micro-batch N (compute per step grows, the collectives' bytes do not);
* collectives (``--collectives``): one gloo all-gather and one reduce-scatter of the `small` preset's whole
  fp32 parameter set between 2 one-thread processes: the communication a step pays on this CPU.
* decoded-sample cache (``--cache``): the ``quickstart`` train preset (2 FSDP2 ranks, global batch 128) on a
  synthetic dataset of the quickstart's sample shapes (1600 samples: an epoch every 12.5 steps), per-step wall
  and CPU time with ``data.cache_mb=0`` (every sample read and decoded at every visit, as before) vs the preset's
  cache, medians over the steps after the first two epochs (all cache hits), fresh processes, interleaved.
* loader: samples/s of this project's reader (``training.data``, 1 process), of a plain ``webdataset``
  pipeline decoding the same records, and of Ray Data ``read_webdataset`` (one block per shard), vs the
  samples/s one training step consumes on one rank (goal: reader >= 5x consumption).
* MFU (only where CUDA exists): forward + backward of the full model (world expert + action expert + CoF) in
  bf16, FLOPs counted by torch's FlopCounterMode (training = 3x forward), vs the device's dense bf16 peak.
Prints a table and writes JSON.
"""
from __future__ import annotations

import argparse
import io
import json
import os
import statistics
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


# ---------------------------------------------------------------------------------------------- step time
SETTINGS = {  # name: (global batch, micro-batch, reshard_after_forward)
    "debug (micro 2, ZeRO-3)": (8, 2, True),
    "micro 8, ZeRO-3": (16, 8, True),
    "micro 8, ZeRO-2 (no reshard)": (16, 8, False),
}


def _job(data: str, run: str, steps: int, gb: int, mb: int, reshard: bool):
    from training.config import get_train_preset
    from training.loop import Job

    cfg = get_train_preset("debug", max_steps=steps, export_deploy=False,
                           **{"data.global_batch": gb, "data.micro_batch": mb, "optim.foreach": True,
                              "parallel.reshard_after_forward": reshard})
    return Job(cfg.to_dict(), data, run, torch_threads=1, save_checkpoints=False, write_logs=False).to_dict()


def _per_sample(summary: dict, per_rank: int, warmup: int, key: str) -> float:
    return statistics.median(h[key] for h in summary["history"][warmup:]) / per_rank


def step_times(data: str, steps: int, gb: int, mb: int, reshard: bool, repeats: int = 3) -> dict:
    """Best-of-`repeats` per-sample wall and CPU time: 1 process alone, 2 independent 1-process runs at once
    (the same core usage as 2 ranks, no communication), and 2 FSDP ranks; fresh processes each time."""
    from concurrent.futures import ThreadPoolExecutor

    from training.loop import spawn_local

    warmup, runs = 3, {k: [] for k in ("one", "one_cpu", "pair", "pair_cpu", "two", "two_cpu")}
    for _ in range(repeats):
        with tempfile.TemporaryDirectory() as tmp:
            job = lambda name: _job(data, os.path.join(tmp, name), steps, gb, mb, reshard)  # noqa: E731
            s1 = spawn_local([job("one")], 1)[0][0]
            with ThreadPoolExecutor(2) as ex:
                pair = [f.result()[0][0] for f in [ex.submit(spawn_local, [job(f"p{i}")], 1) for i in range(2)]]
            s2 = spawn_local([job("two")], 2)[0]
        runs["one"].append(_per_sample(s1, gb, warmup, "step_time_s"))
        runs["one_cpu"].append(_per_sample(s1, gb, warmup, "cpu_time_s"))
        runs["pair"].append(max(_per_sample(s, gb, warmup, "step_time_s") for s in pair))
        runs["pair_cpu"].append(statistics.mean(_per_sample(s, gb, warmup, "cpu_time_s") for s in pair))
        runs["two"].append(max(_per_sample(s, gb // 2, warmup, "step_time_s") for s in s2))
        runs["two_cpu"].append(_per_sample(s2[0], gb // 2, warmup, "cpu_time_s"))  # rank-averaged
    b = {k: min(v) for k, v in runs.items()}
    return {"one_process_s_per_sample": b["one"], "two_independent_s_per_sample": b["pair"],
            "two_rank_s_per_sample": b["two"], "overhead": b["two"] / b["one"],
            "overhead_vs_two_independent": b["two"] / b["pair"], "cpu_overhead": b["two_cpu"] / b["one_cpu"],
            "one_process_samples_per_s": 1 / b["one"], "two_rank_samples_per_s_total": 2 / b["two"],
            "runs": runs, "steps": steps, "warmup_steps": warmup, "global_batch": gb, "micro_batch": mb,
            "reshard_after_forward": reshard}


# ------------------------------------------------------------------------------ decoded-sample cache
def cache_speedup(data: str, steps: int, repeats: int) -> dict:
    """Median per-step wall / CPU time of the quickstart preset on 2 ranks, cache off vs the preset's cache."""
    from training.config import get_train_preset
    from training.loop import Job, spawn_local

    on_mb = get_train_preset("quickstart").data.cache_mb
    warm = 26  # > 2 epochs of 1600 samples at global batch 128: every later read is a cache hit
    runs: dict[str, list] = {k: [] for k in ("off", "off_cpu", "off_data", "on", "on_cpu", "on_data")}
    for _ in range(repeats):
        for name, mb in (("off", 0.0), ("on", on_mb)):
            with tempfile.TemporaryDirectory() as tmp:
                cfg = get_train_preset("quickstart", max_steps=steps, export_deploy=False, log_every=1,
                                       **{"data.cache_mb": mb})
                job = Job(cfg.to_dict(), data, os.path.join(tmp, name), torch_threads=1, save_checkpoints=False,
                          write_logs=False).to_dict()
                ranks = spawn_local([job], 2)[0]
            hist = [r["history"][warm:] for r in ranks]
            runs[name].append(statistics.median(max(h[i]["step_time_s"] for h in hist) for i in range(len(hist[0]))))
            runs[name + "_cpu"].append(statistics.median(h["cpu_time_s"] for r in hist for h in r))
            runs[name + "_data"].append(statistics.median(h["data_wait_s"] for r in hist for h in r))
    med = {k: statistics.median(v) for k, v in runs.items()}
    return {"cache_mb": on_mb, "steps": steps, "measured_from_step": warm, "repeats": repeats, "runs": runs,
            "off_s_per_step": med["off"], "on_s_per_step": med["on"], "wall_speedup": med["off"] / med["on"],
            "cpu_speedup": med["off_cpu"] / med["on_cpu"], "off_data_s": med["off_data"], "on_data_s": med["on_data"]}


# ------------------------------------------------- FSDP overhead at a compute-bound size (the `small` preset)
SMALL_SETTINGS = {  # name: parallel overrides of the `small` train preset (activation checkpointing on)
    "per-block units / ZeRO-3 (default)": {},
    "per-block units / prefetch 2": {"parallel.prefetch": 2},
    "per-block units / ZeRO-2 (no reshard)": {"parallel.reshard_after_forward": False},
    "root-only unit": {"parallel.shard_blocks": False},
}


def small_dataset(path: str) -> str:
    """A synthetic dataset at the `small` preset's size (384x640 frames, 512-d debug text encoder)."""
    from training.data import write_synthetic_dataset

    write_synthetic_dataset(path, episodes=2, steps=24, n_future=3, image_hw=(384, 640), text_encoder="debug:512")
    return path


def _small_job(data: str, run: str, steps: int, gb: int, over: dict, mb: int = 1):
    from training.config import get_train_preset
    from training.loop import Job

    cfg = get_train_preset("small", max_steps=steps, export_deploy=False,
                           **{"data.global_batch": gb, "data.micro_batch": mb, "data.num_workers": 0,
                              "parallel.device": "cpu", **over})
    return Job(cfg.to_dict(), data, run, torch_threads=1, save_checkpoints=False, write_logs=False).to_dict()


def small_overhead(data: str, steps: int, settings: list[str], micro: int = 1) -> dict:
    """Per-sample time of the `small` preset (micro-batch `micro`, 1 torch thread per process, step 1 discarded):
    1 process at global batch 2 x micro (two micro-batches) vs 2 FSDP2 ranks at global batch 2 x micro (one
    micro-batch each), per setting; also 2 independent 1-process runs at once (global batch = micro: the same
    core use without communication). Wall and CPU time."""
    from concurrent.futures import ThreadPoolExecutor

    from training.loop import spawn_local

    def per_sample(hist, n, key):
        return statistics.median(h[key] for h in hist[1:]) / n

    m = micro
    out = {"steps": steps, "warmup_steps": 1, "micro_batch": m, "load_avg_start": os.getloadavg()}
    with tempfile.TemporaryDirectory() as tmp:
        one = spawn_local([_small_job(data, os.path.join(tmp, "one"), steps, 2 * m, {}, m)], 1, timeout_s=7200)[0][0]
        out["one_process"] = {"s_per_sample": per_sample(one["history"], 2 * m, "step_time_s"),
                              "cpu_s_per_sample": per_sample(one["history"], 2 * m, "cpu_time_s")}
        with ThreadPoolExecutor(2) as ex:
            futs = [ex.submit(spawn_local, [_small_job(data, os.path.join(tmp, f"p{i}"), steps, m, {}, m)], 1, 7200)
                    for i in range(2)]
            pair = [f.result()[0][0] for f in futs]
        out["two_independent"] = {"s_per_sample": max(per_sample(p["history"], m, "step_time_s") for p in pair)}
        base, cpu_base = out["one_process"]["s_per_sample"], out["one_process"]["cpu_s_per_sample"]
        out["settings"] = {}
        for name in settings:
            ranks = spawn_local([_small_job(data, os.path.join(tmp, f"two{len(out['settings'])}"), steps, 2 * m,
                                            SMALL_SETTINGS[name], m)], 2, timeout_s=7200)[0]
            wall = max(per_sample(r["history"], m, "step_time_s") for r in ranks)
            cpu = per_sample(ranks[0]["history"], m, "cpu_time_s")  # rank-averaged in the history
            out["settings"][name] = {"s_per_sample": wall, "cpu_s_per_sample": cpu, "overhead": wall / base,
                                     "overhead_vs_two_independent": wall / out["two_independent"]["s_per_sample"],
                                     "cpu_overhead": cpu / cpu_base, "overrides": SMALL_SETTINGS[name]}
            print(f"[small] {name}: {wall:.1f} s/sample, {wall / base:.2f}x wall, {cpu / cpu_base:.2f}x CPU",
                  flush=True)
    out["load_avg_end"] = os.getloadavg()
    return out


def _collective_rank(rank: int, store: str, numel: int, reps: int, q) -> None:
    import torch
    import torch.distributed as dist

    torch.set_num_threads(1)
    dist.init_process_group("gloo", store=dist.FileStore(store, 2), rank=rank, world_size=2)
    shard = -(-numel // 2)
    x, full = torch.randn(shard), torch.empty(2 * shard)
    grads, out = torch.randn(2 * shard), torch.empty(shard)
    res = {}
    for name, fn in (("all_gather", lambda: dist.all_gather_into_tensor(full, x)),
                     ("reduce_scatter", lambda: dist.reduce_scatter_tensor(out, grads))):
        fn()
        dist.barrier()
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(reps):
            fn()
        dist.barrier()
        res[name] = {"s": (time.perf_counter() - t0) / reps, "cpu_s": (time.process_time() - c0) / reps}
    dist.destroy_process_group()
    q.put((rank, res))


def collectives(preset: str = "small", reps: int = 3) -> dict:
    """One all-gather and one reduce-scatter of the preset's whole fp32 parameter set over gloo, 2 processes of
    1 thread (what each FSDP2 step does per unit, summed over units: ZeRO-3 with activation checkpointing
    all-gathers twice and reduce-scatters once per step, ZeRO-2 all-gathers once), wall and CPU s per call."""
    import warnings

    import torch
    import torch.multiprocessing as mp

    from mobilewam.config import get_preset
    from mobilewam.model.mobilewam import MobileWAM

    with torch.device("meta"):
        numel = sum(p.numel() for p in MobileWAM(get_preset(preset)).parameters())
    ctx, store = mp.get_context("spawn"), tempfile.mktemp(prefix="mobilewam-coll-")
    q = ctx.Queue()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)
        procs = [ctx.Process(target=_collective_rank, args=(r, store, numel, reps, q)) for r in range(2)]
        for p in procs:
            p.start()
        got = dict(q.get(timeout=900) for _ in procs)
        for p in procs:
            p.join()
    if os.path.exists(store):
        os.remove(store)
    per = {k: {m: max(got[r][k][m] for r in got) for m in ("s", "cpu_s")} for k in got[0]}
    return {"preset": preset, "parameters": numel, "bytes_fp32": 4 * numel, **per}


# ------------------------------------------------------------------------------------------------ loaders
def loader_ours(data: str, n: int) -> dict:
    from training.config import get_train_preset
    from training.data import MicroBatchStream, open_dataset
    from training.loop import model_config

    info = open_dataset(data)
    cfg = model_config(get_train_preset("debug"), info)
    stream = MicroBatchStream(info, cfg, micro_batch=8, rank=0, world_size=1, start_sample=0, seed=0,
                              shuffle_shards=0)
    it = iter(stream)
    next(it)  # shard indices built, files open
    t = time.perf_counter()
    for _ in range(n // 8):
        next(it)
    dt = time.perf_counter() - t
    return {"samples": n // 8 * 8, "seconds": dt, "samples_per_s": (n // 8 * 8) / dt}


def loader_webdataset(data: str, n: int) -> dict:
    import numpy as np
    import webdataset as wds

    from pipeline.manifest import shard_paths

    def decode(sample):
        return {k: np.load(io.BytesIO(v), allow_pickle=False) if k.endswith(".npy") else
                (json.loads(v) if k.endswith(".json") else v) for k, v in sample.items()}

    paths = shard_paths(data)
    paths = paths * (1 + n // sum(1 for _ in wds.WebDataset(paths, shardshuffle=False, empty_check=False)))
    count, t = 0, time.perf_counter()
    for _ in wds.WebDataset(paths, shardshuffle=False, empty_check=False).map(decode):  # one pipeline
        count += 1
        if count >= n:
            break
    dt = time.perf_counter() - t
    return {"samples": count, "seconds": dt, "samples_per_s": count / dt}


def loader_ray_data(data: str, n: int) -> dict:
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    import ray

    from pipeline.manifest import shard_paths

    t0 = time.perf_counter()
    ray.init(num_cpus=2, include_dashboard=False)
    try:
        from pipeline.manifest import load_manifest

        paths = shard_paths(data)
        paths = paths * (1 + n // load_manifest(data)["counts"]["samples"])  # one streaming execution
        start = time.perf_counter() - t0
        count, t = 0, time.perf_counter()
        for _ in ray.data.read_webdataset(paths, override_num_blocks=len(paths)).iter_rows():
            count += 1
            if count >= n:
                break
        dt = time.perf_counter() - t
    finally:
        ray.shutdown()
    return {"samples": count, "seconds": dt, "samples_per_s": count / dt, "ray_init_s": start}


# ---------------------------------------------------------------------------------------------------- MFU
def mfu(preset: str, batch: int, steps: int = 6, device: str = "cuda") -> dict:
    """fwd+bwd of the full model (bf16 weights, no optimiser) on one GPU; FLOPs from FlopCounterMode,
    training = 3x forward."""
    import torch

    from mobilewam.config import get_preset
    from mobilewam.model.mobilewam import build_model
    from mobilewam.types import Batch
    from training.metrics import forward_flops, peak_flops

    dev = torch.device(device)
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    cfg = get_preset(preset)
    model = build_model(cfg, device=dev, dtype=torch.bfloat16)
    n, hw, A = cfg.n_future, cfg.latent_hw, cfg.action_tokens
    g = torch.Generator(device=dev).manual_seed(0)
    b = Batch(torch.randn(batch, 48, 1 + n, *hw, device=dev, generator=g),
              torch.randn(batch, A, cfg.action.action_dim, device=dev, generator=g),
              torch.ones(batch, A, device=dev), torch.randn(batch, cfg.action.state_dim, device=dev, generator=g),
              torch.randn(batch, cfg.text_len, cfg.world.text_dim, device=dev, generator=g))
    seeds = list(range(batch))
    flops = 3 * forward_flops(lambda: model(b, seeds=seeds))
    times = []
    for i in range(steps):
        sync()
        t = time.perf_counter()
        loss, _ = model(b, seeds=seeds)
        loss.backward()
        model.zero_grad(set_to_none=True)
        sync()
        times.append(time.perf_counter() - t)
    dt = statistics.median(times[2:])
    peak = peak_flops(dev)
    cuda = dev.type == "cuda"
    return {"preset": preset, "batch": batch, "device": torch.cuda.get_device_name(dev) if cuda else "cpu",
            "step_s": dt,
            "train_flops_per_step": flops, "tflops_per_s": flops / dt / 1e12,
            "mfu": flops / dt / peak if peak else None, "peak_tflops": peak / 1e12 if peak else None,
            "max_mem_gib": torch.cuda.max_memory_allocated(dev) / 2**30 if cuda else None}


# --------------------------------------------------------------------------------------------------- main
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=os.path.join(ROOT, "runs", "benchmarks", "bench_train.json"))
    ap.add_argument("--data", default=None, help="dataset folder (default: a synthetic one in a temp folder)")
    ap.add_argument("--steps", type=int, default=14)
    ap.add_argument("--loader-samples", type=int, default=4000)
    ap.add_argument("--skip-ray-data", action="store_true")
    ap.add_argument("--mfu-preset", default="wan2.2-ti2v-5b")
    ap.add_argument("--mfu-batch", type=int, default=4)
    ap.add_argument("--mfu-only", action="store_true", help="only the MFU measurement (GPU machines)")
    ap.add_argument("--mfu-device", default="cuda", help="cpu: dry-run the MFU code path (no peak, no MFU)")
    ap.add_argument("--small-only", action="store_true",
                    help="only the FSDP overhead on the `small` preset (SMALL_SETTINGS)")
    ap.add_argument("--small-steps", type=int, default=3)
    ap.add_argument("--small-micro", type=int, default=1, help="micro-batch of the --small-only runs (default 1)")
    ap.add_argument("--collectives", action="store_true",
                    help="only time one gloo all-gather / reduce-scatter of the small preset's parameters")
    ap.add_argument("--cache", action="store_true",
                    help="only the decoded-sample cache: quickstart preset, 2 ranks, data.cache_mb off vs on")
    ap.add_argument("--repeats", type=int, default=3, help="--cache: runs of each setting (interleaved)")
    ap.add_argument("--small-settings", default=",".join(SMALL_SETTINGS), help="comma-separated SMALL_SETTINGS")
    args = ap.parse_args(argv)
    import torch

    from training.data import write_synthetic_dataset

    if args.collectives:
        res = {"collectives": collectives()}
        c = res["collectives"]
        print(f"gloo, 2 ranks x 1 thread, {c['bytes_fp32'] / 1e9:.2f} GB of fp32 parameters ({c['preset']}):")
        for k in ("all_gather", "reduce_scatter"):
            print(f"  {k:15s} {c[k]['s']:6.2f} s wall  {c[k]['cpu_s']:6.2f} s CPU per call")
        _write(args.out, res)
        return 0
    if args.cache:
        data = args.data or os.path.join(tempfile.gettempdir(), "mobilewam_bench_train_cache")
        if not args.data:  # the quickstart's sample shapes: 64x128 composites, 3 future latents, every step
            write_synthetic_dataset(data, episodes=32, steps=200, n_future=3)  # stride 4: 1600
        res = {"cache": cache_speedup(data, max(args.steps, 40), args.repeats), "load_avg": os.getloadavg()}
        c = res["cache"]
        print(f"quickstart preset, 2 ranks, median s/step after step {c['measured_from_step']}: cache off "
              f"{c['off_s_per_step']:.3f}, on ({c['cache_mb']:.0f} MiB) {c['on_s_per_step']:.3f}: "
              f"{c['wall_speedup']:.3f}x wall, {c['cpu_speedup']:.3f}x CPU; data wait per step "
              f"{c['off_data_s'] * 1e3:.1f} -> {c['on_data_s'] * 1e3:.1f} ms")
        _write(args.out, res)
        return 0
    if args.small_only:
        data = small_dataset(args.data or os.path.join(tempfile.gettempdir(), "mobilewam_bench_train_small"))
        res = {"small": small_overhead(data, args.small_steps, args.small_settings.split(","),
                                      args.small_micro)}
        print(f"\n{'setting (small preset, 2 ranks vs 1 process)':48s} {'wall':>7s} {'vs 2 indep.':>11s} {'CPU':>7s}")
        for name, r in res["small"]["settings"].items():
            print(f"{name:48s} {r['overhead']:6.2f}x {r['overhead_vs_two_independent']:10.2f}x "
                  f"{r['cpu_overhead']:6.2f}x")
        _write(args.out, res)
        return 0
    if args.mfu_only:
        res = mfu(args.mfu_preset, args.mfu_batch, device=args.mfu_device)
        print(json.dumps(res, indent=1))
        _write(args.out, {"mfu": res})
        return 0
    data = args.data or os.path.join(tempfile.gettempdir(), "mobilewam_bench_train_ds200")
    if not args.data:  # 4 episodes x 200 steps (MS-HAB length), stride 4: 50 samples per shard, 200 in all
        write_synthetic_dataset(data, episodes=4, steps=200, n_future=3)
    res: dict = {"load_avg_start": os.getloadavg(), "cpus": os.cpu_count(), "torch": torch.__version__}
    res["step_time"] = {name: step_times(data, args.steps, *v) for name, v in SETTINGS.items()}
    st = res["step_time"]["debug (micro 2, ZeRO-3)"]
    res["loader"] = ld = {"ours": loader_ours(data, args.loader_samples),
                          "webdataset": loader_webdataset(data, args.loader_samples)}
    if not args.skip_ray_data:
        ld["ray_data"] = loader_ray_data(data, min(args.loader_samples, 1000))
    consume = st["one_process_samples_per_s"]  # what one rank's training step consumes
    res["loader_vs_step"] = {k: v["samples_per_s"] / consume for k, v in ld.items()}
    res["mfu"] = mfu(args.mfu_preset, args.mfu_batch) if torch.cuda.is_available() else \
        {"skipped": "no CUDA device on this machine"}
    res["load_avg_end"] = os.getloadavg()

    print(f"\n{'measure':60s} {'value':>10s}  goal")
    rows = []
    for name, r in res["step_time"].items():
        rows += [(f"[{name}] 1 process, ms / sample", f"{r['one_process_s_per_sample'] * 1e3:.1f}", ""),
                 (f"[{name}] 2-rank FSDP2, ms / sample / rank", f"{r['two_rank_s_per_sample'] * 1e3:.1f}", ""),
                 (f"[{name}] 2 independent processes, ms / sample",
                  f"{r['two_independent_s_per_sample'] * 1e3:.1f}", ""),
                 (f"[{name}] overhead (wall) vs 1 process", f"{r['overhead']:.2f}x", "<= 1.5x"),
                 (f"[{name}] overhead (wall) vs 2 independent", f"{r['overhead_vs_two_independent']:.2f}x", ""),
                 (f"[{name}] overhead (CPU time)", f"{r['cpu_overhead']:.2f}x", "")]
    rows.append(("training step consumes (1 rank, debug)", f"{consume:.1f} /s", ""))
    for k, v in ld.items():
        rows.append((f"loader {k}", f"{v['samples_per_s']:.0f} /s", ""))
        rows.append((f"  {k} / step consumption", f"{res['loader_vs_step'][k]:.1f}x", ">= 5x" if k == "ours" else ""))
    m = res["mfu"]
    rows.append(("MFU (bf16 fwd+bwd, full model)", "skipped" if "skipped" in m else
                 f"{(m['mfu'] or 0) * 100:.1f} %", ">= 40% (H100)"))
    for name, val, goal in rows:
        print(f"{name:60s} {val:>10s}  {goal}")
    _write(args.out, res)
    return 0


def _write(out: str, res: dict) -> None:
    from mobilewam.runtime.files import atomic_write_json

    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    atomic_write_json(out, res)
    print(f"wrote {out}")


if __name__ == "__main__":
    sys.exit(main())
