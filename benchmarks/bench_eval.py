"""Evaluation throughput: episodes/minute with 1 vs 2 env actors, and the shared policy actor's batching gain.

    python benchmarks/bench_eval.py [--out runs/bench_eval.json] [--episodes 8] [--max-steps 40] [--repeats 2]

* scaling: one warm pool of 2 env actors (policy inside each actor, debug checkpoint, 128x128 head + wrist
  cameras rendered at every policy call); the same episodes are run on 1 actor and on 2, alternating the
  order, ``--repeats`` times (the CPU is shared with other work: best of the repeats is reported, all are kept).
  Start-up (actor processes, the ~10-16 s first-render shader JIT, checkpoint load) is excluded: the goal is
  the steady state, >= 1.7x with 2 actors on 2 cores. The same is measured for the scripted expert
  (privileged state, no rendering, no learned policy) as the simulation-only reference.
* batching: (a) in-process ``infer_batch`` of the debug checkpoint, ms per observation at batch 1 / 2 / 4 / 8
  (1 torch thread, as inside an actor); (b) end to end with 2 env actors: policy inside each actor ("local")
  vs one shared batching ``PolicyActor`` ("shared", ``max_batch`` = 2, 2 torch threads, for each batching
  window of ``--max-wait-ms``).
Prints a table and writes JSON. Each measurement also records the CPU seconds our actor processes used per
episode and how many cores other work on the machine kept busy meanwhile (``others_cores``): on a shared
2-core machine wall-clock scaling is bounded by the free cores, while constant CPU s / episode from 1 to 2
actors shows the evaluator itself adds no per-episode cost when it parallelises.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


def _protocol(subtask: str, episodes: int, max_steps: int, block: int):
    """Fresh evaluation seeds per measurement block, so no episode is timed twice."""
    from pipeline.evaluate.eval_protocol import EpisodeSpec, eval_seed

    return [EpisodeSpec(0, subtask, e, eval_seed(9, 0, 1000 * block + e), max_steps) for e in range(episodes)]


def _cpu_s(pids: list[int]) -> float:
    """User + system CPU seconds of the given processes (and their threads) so far."""
    import psutil

    return sum(sum(psutil.Process(p).cpu_times()[:2]) for p in pids)


QUIET = {"max_other_cores": 0.5, "wait_s": 0.0}  # set from the command line


def _wait_quiet() -> float:
    """Before a timed block (our actors idle): wait up to QUIET['wait_s'] for other work to drop below
    QUIET['max_other_cores'] busy cores; returns the busy cores seen last."""
    import psutil

    deadline = time.perf_counter() + QUIET["wait_s"]
    while True:
        busy = psutil.cpu_percent(interval=1.0) / 100.0 * psutil.cpu_count()
        if busy <= QUIET["max_other_cores"] or time.perf_counter() >= deadline:
            return busy


def _timed(pool, specs, workers: int) -> dict:
    """Wall time of the episodes, and CPU time of our actor processes / of the whole machine meanwhile
    (``others_cores``: cores busy with other work, which is what limits scaling on a shared machine)."""
    import psutil

    before = _wait_quiet()
    pids = [pool.ray.get(w.ready.remote())["pid"] for w in pool.workers.values()]
    if pool.policy_actor is not None:
        pids.append(pool.ray.get(pool.policy_actor.pid.remote()))
    c0, m0, t0 = _cpu_s(pids), psutil.cpu_times(), time.perf_counter()
    res = pool.run_episodes(specs, progress=None, use_workers=workers)
    dt = time.perf_counter() - t0
    ours, m1 = _cpu_s(pids), psutil.cpu_times()
    busy = (m1.user + m1.system + m1.nice) - (m0.user + m0.system + m0.nice)
    steps = sum(r["length"] for r in res.values())
    return {"workers": workers, "episodes": len(res), "wall_s": dt, "episodes_per_min": 60.0 * len(res) / dt,
            "steps_per_s": steps / dt, "actor_cpu_s_per_episode": (ours - c0) / len(res),
            "actor_cores": (ours - c0) / dt, "machine_busy_cores": busy / dt,
            "others_cores": max(0.0, busy - (ours - c0)) / dt, "busy_cores_before": before}


def scaling(pool, policy: str, subtask: str, episodes: int, max_steps: int, repeats: int, run0: int) -> dict:
    pool.set_policy(policy, policy)
    pool.run_episodes(_protocol(subtask, 2, max_steps, run0), progress=None)  # warm: env, shaders, policy
    rows = {1: [], 2: []}
    for rep in range(repeats):  # the same episodes on 1 and on 2 actors (episode lengths differ by seed)
        specs = _protocol(subtask, episodes, max_steps, run0 + 1 + rep)
        for w in ((1, 2) if rep % 2 == 0 else (2, 1)):
            rows[w].append(_timed(pool, specs, w))
    best = {w: max(r["episodes_per_min"] for r in rows[w]) for w in rows}
    return {"policy": policy, "subtask": subtask, "episodes": episodes, "max_steps": max_steps,
            "runs": rows, "best_episodes_per_min": best, "speedup": best[2] / best[1]}


def batching_micro(ckpt: str, sizes=(1, 2, 4, 8), repeats: int = 3) -> dict:
    import numpy as np
    import torch

    from mobilewam.policy import MobileWAMPolicy
    from mobilewam.types import Observation

    torch.set_num_threads(1)
    policy = MobileWAMPolicy.from_checkpoint(ckpt)
    rng = np.random.default_rng(0)
    obs = [Observation(rng.integers(0, 255, (128, 128, 3), dtype=np.uint8),
                       rng.integers(0, 255, (128, 128, 3), dtype=np.uint8),
                       rng.normal(size=18).astype(np.float32), "open the counter drawer") for _ in range(max(sizes))]
    policy.infer_batch(obs[:2], seeds=[0, 1])  # warm
    out = {}
    for b in sizes:
        _wait_quiet()
        best = min(_wall(lambda: policy.infer_batch(obs[:b], seeds=list(range(b)))) for _ in range(repeats))
        out[b] = {"ms_per_obs": 1e3 * best / b, "ms_per_batch": 1e3 * best}
    for b in sizes:
        out[b]["gain_vs_b1"] = out[1]["ms_per_obs"] / out[b]["ms_per_obs"]
    return out


def _wall(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def shared_vs_local(pool, ckpt: str, subtask: str, episodes: int, max_steps: int, repeats: int, run0: int,
                    waits: list[float]) -> dict:
    """Policy in each env actor vs one shared batching policy actor (batching window ``waits`` ms each)."""
    modes = ["local"] + [f"shared@{w:g}ms" for w in waits]
    rows: dict[str, list] = {m: [] for m in modes}
    for rep in range(repeats):
        specs = _protocol(subtask, episodes, max_steps, run0 + 1 + rep)
        for mode in (modes if rep % 2 == 0 else modes[::-1]):
            if mode != "local":
                pool.cfg.max_wait_ms = float(mode.split("@")[1][:-2])
            pool.set_policy(ckpt, "debug", mode=mode.split("@")[0])
            pool.run_episodes(_protocol(subtask, 2, max_steps, run0), progress=None)  # warm the policy actor
            pool.stats.policy_actor = None
            r = _timed(pool, specs, 2)
            if mode != "local":
                r["policy_actor"] = pool.ray.get(pool.policy_actor.stats.remote())
            rows[mode].append(r)
    best = {m: max(r["episodes_per_min"] for r in rows[m]) for m in rows}
    return {"runs": rows, "best_episodes_per_min": best, "max_steps": max_steps,
            "shared_over_local": {m: best[m] / best["local"] for m in modes[1:]}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=os.path.join(ROOT, "runs", "bench_eval.json"))
    ap.add_argument("--subtask", default="open_drawer")
    ap.add_argument("--episodes", type=int, default=8, help="episodes per timed measurement")
    ap.add_argument("--max-steps", type=int, default=40)
    ap.add_argument("--expert-steps", type=int, default=150)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--max-wait-ms", default="20,150", help="shared policy actor's batching windows to measure")
    ap.add_argument("--parts", default="scaling,shared,micro", help="comma-separated subset to run")
    ap.add_argument("--quiet-wait", type=float, default=120.0,
                    help="seconds to wait before each timed block for other work to fall below --quiet-cores")
    ap.add_argument("--quiet-cores", type=float, default=0.5)
    args = ap.parse_args(argv)
    parts = set(args.parts.split(","))
    if parts - {"scaling", "shared", "micro"} or not parts:
        ap.error(f"--parts takes scaling, shared, micro; got {args.parts!r}")
    QUIET.update(max_other_cores=args.quiet_cores, wait_s=args.quiet_wait)
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    import ray

    from mobilewam.deploy_checkpoint import write_random_checkpoint
    from pipeline.evaluate.actors import PoolConfig, WorkerPool

    load0 = os.getloadavg()
    tmp = tempfile.mkdtemp(prefix="bench-eval-")
    ckpt = str(write_random_checkpoint(os.path.join(tmp, "ck"), preset="debug", seed=0))
    ray.init(num_cpus=2, include_dashboard=False)
    report: dict = {"machine": {"cpus": os.cpu_count(), "loadavg_before": load0}}
    try:
        pool = WorkerPool("procedural", PoolConfig(workers=2))
        if "scaling" in parts:
            report["scaling_checkpoint"] = scaling(pool, ckpt, args.subtask, args.episodes, args.max_steps,
                                                   args.repeats, run0=0)
            report["scaling_expert"] = scaling(pool, "expert", args.subtask, args.episodes, args.expert_steps,
                                               args.repeats, run0=20)
        if "shared" in parts:
            report["shared_vs_local"] = shared_vs_local(pool, ckpt, args.subtask, args.episodes, args.max_steps,
                                                        args.repeats, run0=40,
                                                        waits=[float(w) for w in args.max_wait_ms.split(",")])
        pool.shutdown()
    finally:
        ray.shutdown()
    if "micro" in parts:
        report["batching_micro"] = batching_micro(ckpt)
    report["machine"]["loadavg_after"] = os.getloadavg()
    _print(report)
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    tmp_out = args.out + f".tmp{os.getpid()}"
    with open(tmp_out, "w") as f:
        json.dump(report, f, indent=1, default=str)
    os.replace(tmp_out, args.out)
    print(f"wrote {args.out}")
    return 0


def _print(r: dict) -> None:
    print(f"\nload average before {r['machine']['loadavg_before']}, after {r['machine']['loadavg_after']} "
          f"({r['machine']['cpus']} CPUs)")
    print(f"{'workload':<34}{'1 actor ep/min':>16}{'2 actors ep/min':>17}{'speedup':>9}"
          f"{'CPU s/ep 1 | 2':>18}{'other load':>12}")
    for key in ("scaling_checkpoint", "scaling_expert"):
        if key not in r:
            continue
        s = r[key]
        name = ("debug checkpoint (local)" if key == "scaling_checkpoint" else "scripted expert") + \
            f", {s['max_steps']} steps"
        b = s["best_episodes_per_min"]
        cpu = {w: min(x["actor_cpu_s_per_episode"] for x in s["runs"][w]) for w in (1, 2)}
        other = max(x["others_cores"] for w in (1, 2) for x in s["runs"][w])
        print(f"{name:<34}{b[1]:>16.1f}{b[2]:>17.1f}{s['speedup']:>8.2f}x{cpu[1]:>9.2f} | {cpu[2]:<6.2f}"
              f"{other:>9.2f} cores")
    if "shared_vs_local" in r:
        s = r["shared_vs_local"]
        b = s["best_episodes_per_min"]
        print(f"\n2 actors, debug checkpoint, {s['max_steps']} steps: policy in each actor {b['local']:.1f} ep/min")
        for m, gain in s["shared_over_local"].items():
            pa = s["runs"][m][-1].get("policy_actor", {})
            print(f"  {m:<16} {b[m]:6.1f} ep/min  ({gain:.2f}x local; mean batch {pa.get('mean_batch', 0):.2f})")
    print(f"\n{'infer_batch B':<16}{'ms / obs':>10}{'ms / batch':>12}{'gain vs B=1':>13}")
    for b, v in r.get("batching_micro", {}).items():
        print(f"{b:<16}{v['ms_per_obs']:>10.1f}{v['ms_per_batch']:>12.1f}{v['gain_vs_b1']:>12.2f}x")


if __name__ == "__main__":
    sys.exit(main())
