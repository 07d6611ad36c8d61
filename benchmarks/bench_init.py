"""Model initialisation from a pretrained folder on W ranks: per-rank peak host memory and time of the three
routes of ``mobilewam.parallelize.build_sharded_model`` (replicated, rank0, sharded streaming).

    nice -n 10 python benchmarks/bench_init.py [--size 1b] [--workers 2] [--routes replicated,rank0,sharded]
                                               [--folder-dtype bf16] [--json out/bench_init.json] [--keep-folder]

* A random diffusers ``WanTransformer3DModel`` folder of the chosen size (``SIZES``: the ``small`` preset widened;
  sharded safetensors, bf16 by default: the official folder's dtype) is written once to a temp folder (deleted at
  the end unless --keep-folder), then, per route, W fresh CPU processes (gloo) build MobileWAM with the world
  expert from it. Each rank measures, around the build only: the growth of its peak RSS (``VmHWM`` reset with
  /proc/self/clear_refs after imports and process-group start), wall and CPU time, and its parameter shard.
* ``replicated`` ranks build one after another (rank r starts when rank r - 1 has finished): the per-rank figures
  are the same as concurrently (each rank builds the whole model), but the machine's memory is not needed W
  times at once; its wall time is measured with the other ranks idle, i.e. favourably. ``rank0`` is collective
  (a broadcast) and runs concurrently. A route whose estimated peak (all ranks) does not fit in the memory
  available now (MemAvailable minus a 3 GiB margin) or exceeds --max-gib (12) is skipped and reported as such.
* Projection to the paper's model (Wan2.2-TI2V-5B world expert + action expert + CoF, counted on the meta device)
  on 8 ranks: per-rank bytes = the measured growth per byte of the bench model's reference (full fp32 model for
  replicated / rank 0; its 1/W shard for sharded) x the same reference of the paper model. On GPUs the sharded
  route materialises the shards on the device: host memory is then one tensor's rows (<= 56.6M elements, the
  largest parameter, 0.23 GB fp32), device memory the fp32 shard.
Prints a table and writes JSON. The peak-memory test (tests/distributed/test_init_memory.py) runs this script.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

GIB = 1 << 30
# bench model sizes: dotted overrides of the `small` preset (world expert from the folder)
SIZES = {
    "300m": {"world.num_layers": 18},  # world 312M, full model 464M parameters
    "1b": {"world.num_attention_heads": 16, "world.attention_head_dim": 128, "world.ffn_dim": 8192,
           "world.num_layers": 15, "cof.depth": 1, "n_future": 1},  # world 1.04B, full model 1.33B
}
ROUTES = ("replicated", "rank0", "sharded")


def _cfg(size: str):
    from mobilewam.config import get_preset

    return get_preset("small", **SIZES[size])


def _counts(cfg) -> dict:
    import torch

    from mobilewam.model.mobilewam import MobileWAM

    with torch.device("meta"):
        m = MobileWAM(cfg)
    return {"world": sum(p.numel() for p in m.world.parameters()), "full": sum(p.numel() for p in m.parameters()),
            "largest": max(p.numel() for p in m.parameters())}


def _rank(rank: int, world: int, store: str, route: str, folder: str, size: str, out: str) -> None:
    import torch
    import torch.distributed as dist
    from torch.distributed.device_mesh import init_device_mesh

    from mobilewam.parallelize import build_sharded_model, local_numel
    from mobilewam.runtime.memory import peak_rss_bytes, reset_peak, rss_bytes

    torch.set_num_threads(1)
    dist.init_process_group("gloo", store=dist.FileStore(store, world), rank=rank, world_size=world)
    mesh = init_device_mesh("cpu", (world,), mesh_dim_names=("dp",))
    cfg = _cfg(size)
    stagger = route == "replicated"
    for _ in range(rank if stagger else 0):  # wait for the ranks before this one
        dist.barrier()
    base = rss_bytes()
    reset_peak()
    t0, c0 = time.perf_counter(), time.process_time()
    model = build_sharded_model(cfg, mesh, seed=0, init=route, world=folder)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    peak = peak_rss_bytes()
    local, total = local_numel(model)
    for _ in range(world - rank if stagger else 1):
        dist.barrier()
    with open(out, "w") as f:
        json.dump({"rank": rank, "base_bytes": base, "peak_bytes": peak, "growth_bytes": peak - base,
                   "wall_s": wall, "cpu_s": cpu, "local_params": local, "total_params": total}, f)
    dist.destroy_process_group()


def run_route(route: str, folder: str, size: str, workers: int, tmp: str) -> list[dict]:
    import torch.multiprocessing as mp

    ctx = mp.get_context("spawn")
    outs = [os.path.join(tmp, f"{route}_r{r}.json") for r in range(workers)]
    store = os.path.join(tmp, f"store_{route}")
    procs = [ctx.Process(target=_rank, args=(r, workers, store, route, folder, size, outs[r]))
             for r in range(workers)]
    for p in procs:
        p.start()
    for p in procs:
        p.join()
    if any(p.exitcode for p in procs):
        raise RuntimeError(f"route {route}: ranks exited with {[p.exitcode for p in procs]}")
    from mobilewam.runtime.files import read_json_file

    return [read_json_file(o) for o in outs]


def mem_available() -> int:
    with open("/proc/meminfo") as f:
        for line in f:
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    return 0


def estimate(route: str, counts: dict, folder_bytes: int, workers: int) -> int:
    """Peak bytes of all ranks at once (to skip a route that would not fit here), from the per-rank growth
    measured at the 300m size (x full fp32 model): replicated 1.03 + folder, rank 0 of rank0 1.2 + folder, its
    other ranks and every sharded rank 0.55 x W / 2."""
    full, shard = counts["full"] * 4, 1.1 * counts["full"] * 4 / workers
    if route == "replicated":  # staggered: one rank builds while the earlier ones hold their shards
        return int(1.03 * full + folder_bytes + (workers - 1) * shard)
    if route == "rank0":
        return int(1.2 * full + folder_bytes + (workers - 1) * shard)
    return int(workers * shard)


def projection(results: dict, counts: dict, workers: int, target_workers: int = 8) -> dict:
    from mobilewam.config import get_preset

    paper = _counts(get_preset("wan2.2-ti2v-5b"))
    out = {"paper_params": paper, "workers": target_workers}
    for route, ranks in results.items():
        if not isinstance(ranks, list):
            continue
        peak = max(r["growth_bytes"] for r in ranks)
        if route == "sharded":  # per byte of the rank's fp32 shard
            per = peak / (counts["full"] * 4 / workers)
            out[route] = {"per_rank_gb": per * paper["full"] * 4 / target_workers / 1e9, "factor": per}
        else:  # per byte of the full fp32 model (rank 0 for rank0)
            per = peak / (counts["full"] * 4)
            out[route] = {"per_rank_gb": per * paper["full"] * 4 / 1e9, "factor": per}
    out["sharded_gpu_host_gb"] = paper["largest"] * 4 / 1e9
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--size", choices=sorted(SIZES), default="1b")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--routes", default=",".join(ROUTES))
    p.add_argument("--folder-dtype", choices=("bf16", "fp32"), default="bf16")
    p.add_argument("--json", default="out/bench_init.json")
    p.add_argument("--keep-folder", action="store_true")
    p.add_argument("--tmp", default=None, help="where the random folder goes (default: a temp folder)")
    p.add_argument("--max-gib", type=float, default=12.0, help="skip a route whose ranks would need more than this")
    args = p.parse_args(argv)
    import torch

    from mobilewam.weights import write_random_wan

    routes = [r for r in args.routes.split(",") if r]
    bad = sorted(set(routes) - set(ROUTES))
    if bad:
        raise SystemExit(f"unknown routes {bad}; choose from {ROUTES}")
    cfg = _cfg(args.size)
    counts = _counts(cfg)
    tmp = tempfile.mkdtemp(prefix="mobilewam-bench-init-", dir=args.tmp)
    folder = os.path.join(tmp, "wan")
    try:
        t0 = time.perf_counter()
        write_random_wan(folder, cfg.world, dtype=torch.bfloat16 if args.folder_dtype == "bf16" else torch.float32,
                         max_shard_size="1GB")
        folder_bytes = sum(os.path.getsize(os.path.join(folder, f)) for f in os.listdir(folder)
                           if f.endswith(".safetensors"))
        print(f"folder: {counts['world'] / 1e6:.0f}M parameters, {folder_bytes / GIB:.2f} GiB ({args.folder_dtype}), "
              f"written in {time.perf_counter() - t0:.0f} s; full model {counts['full'] / 1e6:.0f}M parameters = "
              f"{counts['full'] * 4 / GIB:.2f} GiB fp32")
        results: dict = {}
        for route in routes:
            need, avail = estimate(route, counts, folder_bytes, args.workers), mem_available()
            if need > min(avail - 3 * GIB, args.max_gib * GIB):
                results[route] = f"skipped: needs ~{need / GIB:.1f} GiB, {avail / GIB:.1f} GiB available"
                print(f"{route}: {results[route]}")
                continue
            results[route] = run_route(route, folder, args.size, args.workers, tmp)
            with open("/proc/loadavg") as f:
                load = f.read().split()[0]
            for r in results[route]:
                r["load"] = float(load)
    finally:
        if not args.keep_folder:
            shutil.rmtree(tmp, ignore_errors=True)
    full_bytes = counts["full"] * 4
    print(f"\n{'route':<11} {'rank':>4} {'peak RSS growth':>16} {'x full fp32':>11} {'wall s':>7} {'cpu s':>7} "
          f"{'shard':>6} {'load':>5}")
    for route, ranks in results.items():
        if not isinstance(ranks, list):
            continue
        for r in ranks:
            print(f"{route:<11} {r['rank']:>4} {r['growth_bytes'] / GIB:>12.2f} GiB "
                  f"{r['growth_bytes'] / full_bytes:>11.3f} "
                  f"{r['wall_s']:>7.1f} {r['cpu_s']:>7.1f} {r['local_params'] / r['total_params']:>6.2f} "
                  f"{r['load']:>5.1f}")
    summary = {}
    if isinstance(results.get("sharded"), list) and isinstance(results.get("replicated"), list):
        sh, rep = results["sharded"], results["replicated"]
        summary = {"sharded_over_replicated_peak": max(r["growth_bytes"] for r in sh) /
                   max(r["growth_bytes"] for r in rep),
                   "sharded_over_replicated_wall": max(r["wall_s"] for r in sh) / max(r["wall_s"] for r in rep),
                   "sharded_over_replicated_cpu": max(r["cpu_s"] for r in sh) / max(r["cpu_s"] for r in rep)}
        print("sharded / replicated per rank: peak {sharded_over_replicated_peak:.3f}, wall "
              "{sharded_over_replicated_wall:.3f}, cpu {sharded_over_replicated_cpu:.3f}".format(**summary))
    proj = projection(results, counts, args.workers)
    for route in ROUTES:
        if route in proj:
            print(f"projected, paper model ({proj['paper_params']['full'] / 1e9:.2f}B parameters) on 8 ranks, "
                  f"{route}: {proj[route]['per_rank_gb']:.1f} GB host per rank")
    print(f"projected, sharded on GPUs: host {proj['sharded_gpu_host_gb']:.2f} GB per rank (one tensor), device "
          f"{proj['paper_params']['full'] * 4 / 8 / 1e9:.1f} GB fp32 shard per GPU")
    out = {"size": args.size, "workers": args.workers, "folder_dtype": args.folder_dtype, "counts": counts,
           "folder_bytes": folder_bytes, "full_fp32_bytes": full_bytes, "results": results, "summary": summary,
           "projection": proj}
    from mobilewam.runtime.files import atomic_write_json

    os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
    atomic_write_json(args.json, out)
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
