"""Serving latency: one policy cycle in-process vs end-to-end over loopback websockets, and requests/s with
several concurrent clients. Prints a table and writes JSON.

    python benchmarks/bench_serving.py                        # small preset, CPU, random weights
    python benchmarks/bench_serving.py --preset wan2.2-ti2v-5b --device cuda --checkpoint CKPT   # GPU cycle

Overhead of serving = client round trip - the policy's own cycle time reported by the server for the same
request (client encode + transport + server decode + queue + reply decode). Measured per request, so it is
robust to the CPU being shared; the goal is overhead <= 10% of the in-process cycle. In-process and loopback
cycles are interleaved so that both see the same machine load.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

GOAL_OVERHEAD_PCT = 10.0


def stats(xs: list[float]) -> dict:
    xs = [float(x) for x in xs]
    return {"median": statistics.median(xs), "mean": statistics.fmean(xs), "min": min(xs), "max": max(xs),
            "n": len(xs), "all": xs}


def run_interleaved(policy, clients: dict, obs, cycles: int) -> dict:
    """Per cycle: one in-process call, then one request per client (raw, jpeg), same seed."""
    inproc, rows = [], {name: [] for name in clients}
    for i in tqdm(range(cycles), desc="cycles", unit="cycle"):
        t = time.perf_counter()
        ref = policy.infer(obs, seed=i)
        inproc.append((time.perf_counter() - t) * 1e3)
        for name, client in clients.items():
            res = client.infer_obs(obs, seed=i)
            if name == "raw" and not np.array_equal(res.actions, ref.actions):
                raise AssertionError(f"cycle {i}: loopback actions differ from in-process actions")
            rows[name].append(res)
    out = {"in_process_ms": stats(inproc)}
    for name, results in rows.items():
        out[f"loopback_{name}"] = {
            "roundtrip_ms": stats([r.roundtrip_ms for r in results]),
            "policy_ms": stats([r.timing_ms["policy_total"] for r in results]),
            "overhead_ms": stats([r.overhead_ms for r in results]),
            "server_decode_ms": stats([r.timing_ms["decode"] for r in results]),
            "transport_ms": stats([r.roundtrip_ms - r.timing_ms["server_total"] for r in results]),
        }
    return out


def run_concurrent(url: str, obs, n_clients: int, per_client: int, image_format: str) -> dict:
    from mobilewam.serving.client import PolicyClient

    clients = [PolicyClient(url, image_format=image_format) for _ in range(n_clients)]
    lat, errors, barrier = [], [], threading.Barrier(n_clients + 1)

    def work(c, k):
        barrier.wait()
        try:
            for j in range(per_client):
                lat.append(c.infer_obs(obs, seed=1000 * k + j).roundtrip_ms)
        except Exception as e:  # re-raised below
            errors.append(e)

    threads = [threading.Thread(target=work, args=(c, k)) for k, c in enumerate(clients)]
    for t in threads:
        t.start()
    barrier.wait()
    t0 = time.perf_counter()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    for c in clients:
        c.close()
    if errors:
        raise errors[0]
    n = n_clients * per_client
    return {"clients": n_clients, "requests": n, "wall_s": wall, "requests_per_s": n / wall,
            "latency_ms": stats(lat)}


def request_bytes(obs, fmt: str) -> int:
    from mobilewam.serving import protocol as P

    return len(P.encode_infer_request(obs, seed=0, image_format=fmt))


def print_table(r: dict) -> None:
    ip = r["in_process_ms"]["median"]
    print(f"\nserving benchmark: preset {r['preset']}, device {r['device']}, {r['cycles']} cycles "
          f"(medians, ms)")
    print(f"{'path':<16}{'cycle/rtt':>11}{'policy':>10}{'overhead':>10}{'% cycle':>9}{'transport':>11}"
          f"{'decode':>9}{'req KB':>9}")
    print(f"{'in-process':<16}{ip:>11.1f}{ip:>10.1f}{0:>10.1f}{0:>9.2f}{'-':>11}{'-':>9}{'-':>9}")
    for fmt in ("raw", "jpeg"):
        x = r[f"loopback_{fmt}"]
        print(f"{'loopback ' + fmt:<16}{x['roundtrip_ms']['median']:>11.1f}{x['policy_ms']['median']:>10.1f}"
              f"{x['overhead_ms']['median']:>10.2f}{x['overhead_pct']:>9.2f}{x['transport_ms']['median']:>11.2f}"
              f"{x['server_decode_ms']['median']:>9.2f}{x['request_bytes'] / 1024:>9.0f}")
    c = r["concurrent"]
    print(f"\n{c['clients']} concurrent clients ({c['image_format']}): {c['requests_per_s']:.3f} req/s over "
          f"{c['requests']} requests (one policy, serialised: ideal {1e3 / ip:.3f} req/s); latency median "
          f"{c['latency_ms']['median']:.0f} ms, max {c['latency_ms']['max']:.0f} ms")
    print(f"goal: overhead <= {GOAL_OVERHEAD_PCT:.0f}% of the cycle -> "
          f"{'met' if r['overhead_goal_met'] else 'NOT met'}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--preset", default="small")
    p.add_argument("--checkpoint", type=Path, default=None, help="existing deploy checkpoint (default: random)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--dtype", default=None, choices=["float32", "bfloat16", "float16"])
    p.add_argument("--cycles", type=int, default=5)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--clients", type=int, default=4)
    p.add_argument("--requests-per-client", type=int, default=3)
    p.add_argument("--concurrent-format", default="jpeg", choices=["raw", "jpeg"])
    p.add_argument("--out", type=Path, default=ROOT / "runs" / "benchmarks" / "serving.json")
    args = p.parse_args(argv)

    import torch

    from mobilewam.deploy_checkpoint import write_random_checkpoint
    from mobilewam.policy import load_policy
    from mobilewam.serving.client import PolicyClient
    from mobilewam.serving.server import PolicyServer, ServerThread, dummy_observation, warmup

    with tempfile.TemporaryDirectory() as tmp:
        ckpt = args.checkpoint or write_random_checkpoint(Path(tmp) / "ckpt", preset=args.preset, seed=0)
        policy = load_policy(Path(ckpt), args.device, args.dtype)
    warm = warmup(policy, args.warmup)
    obs = dummy_observation(policy.metadata, seed=0)
    with ServerThread(PolicyServer(policy, "127.0.0.1", 0)) as st:
        clients = {fmt: PolicyClient(st.url, image_format=fmt) for fmt in ("raw", "jpeg")}
        result = run_interleaved(policy, clients, obs, args.cycles)
        for c in clients.values():
            c.close()
        result["concurrent"] = run_concurrent(st.url, obs, args.clients, args.requests_per_client,
                                              args.concurrent_format)
        result["concurrent"]["image_format"] = args.concurrent_format
    ip = result["in_process_ms"]["median"]
    for fmt in ("raw", "jpeg"):
        x = result[f"loopback_{fmt}"]
        x["overhead_pct"] = 100.0 * x["overhead_ms"]["median"] / ip
        x["request_bytes"] = request_bytes(obs, fmt)
        x["e2e_minus_in_process_pct"] = 100.0 * (x["roundtrip_ms"]["median"] - ip) / ip
    result.update({
        "preset": policy.metadata.get("preset"), "device": args.device, "dtype": str(policy.dtype),
        "cycles": args.cycles, "warmup_ms": warm, "image_hw": policy.metadata.get("image_hw"),
        "view_hw": list(obs.head_rgb.shape[:2]), "torch_threads": torch.get_num_threads(),
        "cpu_count": os.cpu_count(), "load_avg": os.getloadavg(), "platform": platform.platform(),
        "gpu": torch.cuda.get_device_name() if torch.cuda.is_available() else None,
        "goal_overhead_pct": GOAL_OVERHEAD_PCT,
        "overhead_goal_met": all(result[f"loopback_{f}"]["overhead_pct"] <= GOAL_OVERHEAD_PCT
                                 for f in ("raw", "jpeg")),
        "timestamp": time.strftime("%Y-%m-%dT%H:%M:%S"),
    })
    print_table(result)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp_out = args.out.with_name(args.out.name + ".tmp")
    tmp_out.write_text(json.dumps(result, indent=1))
    os.replace(tmp_out, args.out)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
