"""Simulation demonstrations: expert success / keep rates per subtask, and episodes per minute on 1 and 2 workers.

    python benchmarks/bench_gensim.py --seeds 10 --episodes 8 --json /tmp/bench_gensim.json

Part 1 (rates): each of the 7 procedural subtasks, ``--seeds`` seeds, scripted expert without rendering (the
cameras do not affect physics): success (``success_once``), MS-HAB label, kept by the default keep rules,
episode length. Part 2 (throughput): the same ``--episodes`` episodes (a round-robin mix of subtasks) generated
as a local-Ray job with 1 and then 2 workers, cameras at ``--obs-hw``, trajectories written (shards with
``--shards``). Episodes per minute are counted from the moment the actors are ready (envs built, renderer
warm) to the last episode; the start-up time is reported beside it. Prints tables and writes JSON.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from collections import Counter

sys.path.insert(0, os.path.abspath(os.path.join(os.path.dirname(__file__), "..")))


def rates(subtasks: list[str], seeds: int, seed0: int) -> dict:
    from tqdm import tqdm

    from pipeline.sim import envs as E
    from pipeline.sim.experts import scripted_expert
    from pipeline.sim.expert_rollout import run_episode

    out = {}
    for sub in subtasks:
        env = E.make_env(sub)
        rows = []
        for seed in tqdm(range(seed0, seed0 + seeds), desc=sub, unit="ep", leave=False):
            r = run_episode(env, scripted_expert(sub), sub, seed, render=False)
            rows.append(r.summary())
        env.close()
        steps = [r["steps"] for r in rows]
        out[sub] = {"episodes": len(rows), "success": sum(r["success_once"] for r in rows),
                    "kept": sum(r["kept"] for r in rows), "success_rate": sum(r["success_once"] for r in rows) / len(rows),
                    "keep_rate": sum(r["kept"] for r in rows) / len(rows), "mean_steps": sum(steps) / len(steps),
                    "max_steps": max(steps), "labels": dict(Counter(r["label"] for r in rows)),
                    "mean_cumulative_force": sum(r["cumulative_force"] for r in rows) / len(rows),
                    "failures": [r for r in rows if not r["kept"]]}
    return out


def throughput(subtasks: list[str], episodes: int, obs_hw, shards: bool, configs: list[tuple[int, int]]) -> dict:
    """``configs``: (workers, render threads per worker; 0 = lavapipe's default, all cores)."""
    import ray

    from pipeline.sim.generate import GenSettings, generate

    per = -(-episodes // len(subtasks))
    out = {}
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    ray.init(num_cpus=max(w for w, _ in configs), include_dashboard=False)
    try:
        for w, rt in configs:
            tmp = tempfile.mkdtemp(prefix=f"bench_gensim_w{w}_")
            try:
                s = GenSettings(out_dir=tmp, subtasks=subtasks, episodes=per, seed=1000, obs_hw=obs_hw, shards=shards,
                                image_hw=(64, 128), render_threads=rt)
                load0 = os.getloadavg()[0]
                rep = generate(s, workers=w, use_ray=True, progress=False)
                t = rep["timing"]
                t["loadavg_1min"] = [round(load0, 2), round(os.getloadavg()[0], 2)]
                out[f"{w}w_rt{rt}"] = {**t, "render_threads": rt, "kept": rep["summary"]["kept"],
                                       "episodes": rep["summary"]["episodes"],
                                       "steps_per_second": round(t["steps_run"] / t["run_seconds"], 2)
                                       if t["run_seconds"] else 0}
            finally:
                shutil.rmtree(tmp, ignore_errors=True)
    finally:
        ray.shutdown()
    return out


def main() -> int:
    from pipeline.sim.envs import SUBTASKS

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=10, help="seeds per subtask for the rates")
    p.add_argument("--seed0", type=int, default=0)
    p.add_argument("--episodes", type=int, default=8, help="episodes for each throughput run")
    p.add_argument("--obs-hw", type=int, nargs=2, default=(128, 128))
    p.add_argument("--shards", action="store_true", help="also write shards (debug VAE) during throughput")
    p.add_argument("--subtasks", default="all")
    p.add_argument("--skip-rates", action="store_true")
    p.add_argument("--skip-throughput", action="store_true")
    p.add_argument("--json", default="bench_gensim.json")
    a = p.parse_args()
    subtasks = list(SUBTASKS) if a.subtasks == "all" else a.subtasks.split(",")
    res: dict = {"machine": {"cpus": os.cpu_count(), "loadavg_start": os.getloadavg()}, "args": vars(a)}
    if not a.skip_rates:
        t0 = time.perf_counter()
        res["rates"] = rates(subtasks, a.seeds, a.seed0)
        res["rates_seconds"] = round(time.perf_counter() - t0, 1)
        print(f"\nexpert success and keep rates ({a.seeds} seeds per subtask, no rendering)")
        print(f"{'subtask':<14}{'success':>9}{'kept':>7}{'mean steps':>12}{'max steps':>11}  labels")
        for sub, r in res["rates"].items():
            print(f"{sub:<14}{r['success']:>4}/{r['episodes']:<4}{r['kept']:>3}/{r['episodes']:<3}"
                  f"{r['mean_steps']:>12.1f}{r['max_steps']:>11}  {r['labels']}")
        tot = sum(r["success"] for r in res["rates"].values()), sum(r["kept"] for r in res["rates"].values())
        n = sum(r["episodes"] for r in res["rates"].values())
        print(f"{'all':<14}{tot[0]:>4}/{n:<4}{tot[1]:>3}/{n}")
    if not a.skip_throughput:
        res["throughput"] = tp = throughput(subtasks, a.episodes, tuple(a.obs_hw), a.shards,
                                            [(1, 1), (1, 0), (2, 1)])
        best1 = max(tp["1w_rt1"]["episodes_per_minute"], tp["1w_rt0"]["episodes_per_minute"])
        res["speedup_2_workers"] = round(tp["2w_rt1"]["episodes_per_minute"] / best1, 3)
        print(f"\nthroughput ({a.episodes} episodes, cameras {a.obs_hw[0]}x{a.obs_hw[1]}, shards={a.shards})")
        print(f"{'config':>9}{'ep/min':>9}{'ep/min incl. start':>20}{'start s':>9}{'run s':>8}{'steps/s':>9}"
              f"{'cpu s/ep':>10}{'load 1m':>14}")
        for name, t in tp.items():
            print(f"{name:>9}{t['episodes_per_minute']:>9.2f}{t['episodes_per_minute_with_startup']:>20.2f}"
                  f"{t['startup_seconds']:>9.1f}{t['run_seconds']:>8.1f}{t['steps_per_second']:>9.1f}"
                  f"{t['cpu_seconds_per_episode']:>10.2f}{str(t['loadavg_1min']):>14}")
        print("(config: workers, rt = render threads per worker, rt0 = lavapipe default = all cores; cpu s/ep = "
              "process CPU time per episode in the worker; load 1m = load average before / after, other tenants)")
        print(f"speedup with 2 workers over the best 1-worker config: {res['speedup_2_workers']:.2f}x (goal >= 1.7x)")
    res["machine"]["loadavg_end"] = os.getloadavg()
    with open(a.json, "w") as f:
        json.dump(res, f, indent=1, default=str)
    print(f"wrote {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
