"""Serving overhead and memory, before / after, paired in one run. Prints a table and writes JSON.

    python benchmarks/bench_serving.py --baseline-tree /tmp/serving-before     # a checkout of the old code

* Overhead = client round trip - the policy's own time reported by the server for the same request (client
  encode + transport + server decode / validation + queue + reply decode), per request: robust to a shared
  CPU. Raw and JPEG frames, camera views of 384x640 and 1280x720 (each request carries two views). Each tree
  (the baseline and this one) runs its own `mobilewam serve` process and its own client code (a worker process
  with that tree on sys.path); the two are interleaved in blocks of ``--block`` requests, so both see the same
  machine load. The servers run the `debug` preset: its cycle is short, so the samples are many; nothing in
  the overhead depends on the model (the policy's own resize of the views is policy time on either side).
* The goal's denominator, the CPU `small` preset cycle, is measured in-process in the same run.
* Peak RSS under the worst case: ``--attack-clients`` connections each send ``--attack-frames`` frames of
  ~16 MiB (two raw 1920x1200 views + padding: the largest valid frame) back to back; the server's peak RSS
  (VmHWM, reset after warm-up) minus its idle RSS, against ServerConfig.worst_case_bytes().
"""
from __future__ import annotations

import argparse
import json
import os
import select
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
GOAL_MS, GOAL_PCT = 5.0, 10.0
VIEWS = {"384x640": (384, 640), "1280x720": (720, 1280)}
FORMATS = ("raw", "jpeg")


def camera_image(h: int, w: int, seed: int) -> np.ndarray:
    """A deterministic, camera-like (smooth, with edges and mild noise) (h, w, 3) uint8 image: JPEG of pure
    noise would be unrealistically large and slow."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    img = np.stack([128 + 100 * np.sin(x / (40 + 10 * c) + y / 70 + c) for c in range(3)], -1)
    for _ in range(12):  # boxes: edges, like objects on a counter
        y0, x0 = rng.integers(0, h - h // 8), rng.integers(0, w - w // 8)
        img[y0: y0 + h // 8, x0: x0 + w // 8] = rng.integers(0, 256, 3)
    img += rng.normal(0, 4, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


# ------------------------------------------------------------------------------------------ worker side
def worker(tree: Path, checkpoint: Path, log: Path, serve_args: list[str]) -> None:
    """Runs with ``tree`` first on sys.path: its server process, its client. Commands: one JSON line each."""
    sys.path.insert(0, str(tree))
    from mobilewam.serving.client import PolicyClient
    from mobilewam.types import Observation

    env = {**os.environ, "PYTHONPATH": str(tree), "OMP_NUM_THREADS": "1"}
    with open(log, "ab") as err:
        proc = subprocess.Popen([sys.executable, "-m", "jobs.cli", "serve", "--checkpoint", str(checkpoint),
                                 "--port", "0", "--warmup", "2", *serve_args], stdout=subprocess.PIPE,
                                stderr=err, env=env, text=True, cwd=tree)
    url = None
    while url is None and proc.poll() is None:
        if select.select([proc.stdout], [], [], 1.0)[0]:
            line = proc.stdout.readline()
            url = line.split()[1] if line.startswith("ready: ") else None
    if url is None:
        raise RuntimeError(f"{tree}: server did not start, see {log}")
    status = Path(f"/proc/{proc.pid}/status")
    mem = lambda key: int(next(ln for ln in status.read_text().splitlines() if ln.startswith(key)).split()[1]) * 1024  # noqa: E731
    clients, obs_cache = {}, {}
    idle_at_start = mem("VmRSS")  # warmed up, before any request
    print(json.dumps({"ready": url}), flush=True)
    try:
        for line in sys.stdin:
            cmd = json.loads(line)
            if cmd["cmd"] == "overhead":
                fmt, view = cmd["fmt"], cmd["view"]
                if fmt not in clients:
                    clients[fmt] = PolicyClient(url, image_format=fmt, timeout=120)
                key = tuple(view)
                if key not in obs_cache:
                    h, w = view
                    obs_cache[key] = Observation(camera_image(h, w, 0), camera_image(h, w, 1),
                                                 np.zeros(int(clients[fmt].metadata["state_dim"]), np.float32),
                                                 "pick up the apple from the counter")
                c0, s0 = time.process_time(), thread_cpu_ns(proc.pid)
                rows = [clients[fmt].infer_obs(obs_cache[key], seed=cmd["seed"] + i) for i in range(cmd["n"])]
                c1, s1 = time.process_time(), thread_cpu_ns(proc.pid)
                print(json.dumps({"overhead": [r.overhead_ms for r in rows], "roundtrip": [r.roundtrip_ms for r in rows],
                                  "policy": [r.timing_ms["policy_total"] for r in rows],
                                  "decode": [r.timing_ms["decode"] for r in rows],
                                  "client_cpu_ms": [(c1 - c0) * 1e3], "server_cpu_ms": [serving_cpu_ms(s0, s1)]}),
                      flush=True)
            elif cmd["cmd"] == "attack":
                for c in clients.values():
                    c.close()
                clients.clear()
                got = attack(url, proc.pid, mem, cmd["clients"], cmd["frames"])
                print(json.dumps({**got, "idle_rss_at_start": idle_at_start}), flush=True)
            else:
                break
    finally:
        for c in clients.values():
            c.close()
        proc.terminate()
        proc.wait(60)


def thread_cpu_ns(pid: int) -> dict[str, int]:
    """CPU time of each thread of ``pid`` in ns (schedstat: ns resolution)."""
    out = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            out[task.name] = int((task / "schedstat").read_text().split()[0])
        except (FileNotFoundError, ProcessLookupError):  # a thread that just ended
            continue
    return out


def serving_cpu_ms(before: dict[str, int], after: dict[str, int]) -> float:
    """The server's CPU time outside the policy between two ``thread_cpu_ns`` snapshots: every thread but the
    busiest, which is the policy thread (OMP_NUM_THREADS=1 keeps torch in it; it spends ~20x more than any
    other; Python does not name OS threads, so it is found by its use)."""
    d = sorted(after[t] - before.get(t, 0) for t in after)
    return sum(d[:-1]) / 1e6


def attack(url: str, pid: int, mem, n_clients: int, n_frames: int) -> dict:
    """n_clients connections, each sending n_frames ~16 MiB frames back to back, then reading every reply."""
    import inspect

    import msgpack
    from websockets.sync.client import connect

    LEGACY = {"legacy": True} if "legacy" in inspect.signature(connect).parameters else {}  # noqa: N806

    h, w = 1200, 1920
    img = {"format": "raw", "dtype": "uint8", "shape": [h, w, 3], "data": camera_image(h, w, 2).tobytes()}
    pad = 16 * 2**20 - 2 * len(img["data"]) - 4096
    frames = []
    for k in range(n_frames):
        frames.append(msgpack.packb({"v": 1, "type": "infer", "id": k + 1, "seed": k, "pad": b"\x00" * pad, "obs": {
            "head_rgb": img, "wrist_rgb": img, "instruction": "x",
            "state": {"dtype": "float32", "shape": [18], "data": bytes(72)}}}, use_bin_type=True))
    Path(f"/proc/{pid}/clear_refs").write_text("5")  # VmHWM := VmRSS
    base = mem("VmRSS")
    conns = []
    for _ in range(n_clients):
        try:
            ws = connect(url, max_size=2**24, open_timeout=30, **LEGACY)
            ws.recv(timeout=60)  # hello
            conns.append(ws)
        except Exception as e:  # a refused connection is an outcome, not a failure
            conns.append(repr(e)[:80])
    t0 = time.perf_counter()
    for ws in conns:
        if not isinstance(ws, str):
            for fr in frames:
                ws.send(fr)
    replies = {}
    for ws in conns:
        if isinstance(ws, str):
            replies["refused"] = replies.get("refused", 0) + 1
            continue
        for _ in frames:
            try:
                r = msgpack.unpackb(ws.recv(timeout=600))
                kind = r.get("code") or r.get("type")
            except Exception as e:  # closed / timed out: counted
                kind = type(e).__name__
            replies[kind] = replies.get(kind, 0) + 1
        ws.close()
    return {"base_rss": base, "peak_rss": mem("VmHWM"), "frame_bytes": len(frames[0]), "replies": replies,
            "seconds": time.perf_counter() - t0}


# ------------------------------------------------------------------------------------------ coordinator
class Worker:
    def __init__(self, name: str, tree: Path, ckpt: Path, log: Path, serve_args: list[str]):
        self.name = name
        self.proc = subprocess.Popen([sys.executable, __file__, "--worker", str(tree), "--checkpoint", str(ckpt),
                                      "--log", str(log), "--serve-args", json.dumps(serve_args)],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                                     env={**os.environ, "PYTHONPATH": str(tree), "OMP_NUM_THREADS": "1"})
        self.url = self.ask(None)["ready"]

    def ask(self, cmd: dict | None) -> dict:
        if cmd is not None:
            self.proc.stdin.write(json.dumps(cmd) + "\n")
            self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"worker {self.name} died")
        return json.loads(line)

    def close(self) -> None:
        try:
            self.proc.stdin.write(json.dumps({"cmd": "quit"}) + "\n")
            self.proc.stdin.close()
        except BrokenPipeError:
            pass
        self.proc.wait(120)


def pct(xs, q):
    return float(np.percentile(np.asarray(xs, np.float64), q))


def small_cycle_ms(cycles: int) -> list[float]:
    import torch

    from mobilewam.deploy_checkpoint import write_random_checkpoint
    from mobilewam.policy import load_policy
    from mobilewam.serving.server import warmup

    torch.set_num_threads(1)  # as the servers (OMP_NUM_THREADS=1): one core each on a shared machine
    with tempfile.TemporaryDirectory() as tmp:
        policy = load_policy(write_random_checkpoint(Path(tmp) / "small", preset="small", seed=0))
    warmup(policy, 1)
    return warmup(policy, cycles)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--worker", type=Path, default=None, help=argparse.SUPPRESS)
    p.add_argument("--checkpoint", type=Path, default=None, help=argparse.SUPPRESS)
    p.add_argument("--log", type=Path, default=None, help=argparse.SUPPRESS)
    p.add_argument("--serve-args", default="[]", help=argparse.SUPPRESS)
    p.add_argument("--baseline-tree", type=Path, default=None,
                   help="checkout of the code to compare against (e.g. `git archive main mobilewam jobs`)")
    p.add_argument("--requests", type=int, default=40, help="requests per tree, format and view size")
    p.add_argument("--block", type=int, default=10, help="requests per tree before switching (pairing)")
    p.add_argument("--small-cycles", type=int, default=3)
    p.add_argument("--attack", default="8x3,16x4",
                   help="memory attacks, CLIENTSxFRAMES each: 8x3 = the documented worst case at the defaults "
                        "(8 connections, 2 in flight + 1 more each); 16x4 goes past every limit")
    p.add_argument("--out", type=Path, default=ROOT / "runs" / "benchmarks" / "serving.json")
    args = p.parse_args(argv)
    if args.worker is not None:
        worker(args.worker, args.checkpoint, args.log, json.loads(args.serve_args))
        return 0

    sys.path.insert(0, str(ROOT))
    from mobilewam.deploy_checkpoint import write_random_checkpoint
    from mobilewam.runtime.files import atomic_write_json
    from mobilewam.serving.server import ServerConfig

    trees = {"after": ROOT}
    if args.baseline_tree is not None:
        trees = {"before": args.baseline_tree.resolve(), **trees}
    # random weights act like N(0, 1) noise: this tree's guard would withhold ~13 % of chunks at its default
    serve_args = {"before": [], "after": ["--action-margin", "4"]}
    result = {"load_start": os.getloadavg(), "cpu_count": os.cpu_count(), "requests": args.requests,
              "timestamp": time.strftime("%Y-%m-%dT%H:%M:%S"), "trees": {k: str(v) for k, v in trees.items()}}
    with tempfile.TemporaryDirectory() as tmp:
        ckpt = write_random_checkpoint(Path(tmp) / "debug", preset="debug", seed=0)
        workers = {k: Worker(k, v, ckpt, Path(tmp) / f"serve-{k}.log", serve_args[k]) for k, v in trees.items()}
        try:
            rows = {(k, f, v): {"overhead": [], "roundtrip": [], "policy": [], "decode": [],
                                "client_cpu_ms": [], "server_cpu_ms": []}
                    for k in trees for f in FORMATS for v in VIEWS}
            for start in range(0, args.requests, args.block):
                n = min(args.block, args.requests - start)
                for view in VIEWS:
                    for fmt in FORMATS:
                        for k, wk in workers.items():
                            got = wk.ask({"cmd": "overhead", "fmt": fmt, "view": VIEWS[view], "n": n, "seed": start})
                            for key, xs in got.items():
                                rows[(k, fmt, view)][key].extend(xs)
                print(f"{start + n}/{args.requests} requests per cell, load {os.getloadavg()[0]:.1f}", flush=True)
            result["load_after_overhead"] = os.getloadavg()
            result["small_cycle_ms"] = small_cycle_ms(args.small_cycles) if args.small_cycles else [float("nan")]
            result["load_after_small"] = os.getloadavg()
            result["attack"] = {}
            for spec in args.attack.split(","):
                n_clients, n_frames = (int(v) for v in spec.lower().split("x"))
                for k, wk in workers.items():
                    result["attack"][f"{k} {spec}"] = wk.ask({"cmd": "attack", "clients": n_clients,
                                                              "frames": n_frames})
            result["load_end"] = os.getloadavg()
        finally:
            for wk in workers.values():
                wk.close()
    small = float(np.median(result["small_cycle_ms"]))
    result["cells"] = []
    for (k, fmt, view), r in rows.items():
        if not r["overhead"]:  # --requests 0: memory only
            continue
        med = float(np.median(r["overhead"]))
        result["cells"].append({"tree": k, "format": fmt, "view": view, "n": len(r["overhead"]),
                                "overhead_median_ms": med, "overhead_p99_ms": pct(r["overhead"], 99),
                                "server_decode_median_ms": float(np.median(r["decode"])),
                                "policy_median_ms": float(np.median(r["policy"])),
                                "overhead_pct_of_small_cycle": 100 * med / small,
                                "cpu_overhead_ms": (sum(r["client_cpu_ms"]) + sum(r["server_cpu_ms"])) / len(r["overhead"]),
                                "client_cpu_ms": sum(r["client_cpu_ms"]) / len(r["overhead"]),
                                "server_cpu_ms": sum(r["server_cpu_ms"]) / len(r["overhead"]),
                                "goal_met": med <= GOAL_MS and 100 * med / small <= GOAL_PCT})
    bound = ServerConfig().worst_case_bytes()
    for k, a in result["attack"].items():  # from the server's idle RSS at start: glibc keeps freed memory, so
        a["peak_growth_mib"] = (a["peak_rss"] - a["idle_rss_at_start"]) / 2**20  # RSS right before an attack
        a["growth_over_pre_attack_mib"] = (a["peak_rss"] - a["base_rss"]) / 2**20  # can be above it
    result["worst_case_bound_mib"] = bound / 2**20
    print_table(result, small)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.out, result)
    print(f"wrote {args.out}")
    return 0


def print_table(r: dict, small: float) -> None:
    print(f"\nserving overhead (ms; client round trip - policy time), {r['requests']} requests per cell; CPU small "
          f"cycle {small:.0f} ms; load {r['load_start'][0]:.1f} -> {r['load_after_overhead'][0]:.1f}")
    print("wall: median / p99 of the overhead; decode: server decode stage (wall); CPU: client + server (all but "
          "the policy thread) CPU time per request")
    print(f"{'view':<10}{'format':<7}{'tree':<8}{'median':>9}{'p99':>9}{'decode':>9}{'% small':>9}{'CPU':>8}"
          f"{'client':>8}{'server':>8}  goal (wall)")
    for c in sorted(r["cells"], key=lambda c: (c["view"], c["format"], c["tree"] != "before")):
        print(f"{c['view']:<10}{c['format']:<7}{c['tree']:<8}{c['overhead_median_ms']:>9.2f}{c['overhead_p99_ms']:>9.2f}"
              f"{c['server_decode_median_ms']:>9.2f}{c['overhead_pct_of_small_cycle']:>9.3f}{c['cpu_overhead_ms']:>8.2f}"
              f"{c['client_cpu_ms']:>8.2f}{c['server_cpu_ms']:>8.2f}  {'met' if c['goal_met'] else 'NOT met'}")
    print("\npeak RSS growth of the server under CLIENTSxFRAMES frames sent back to back:")
    for k, a in r["attack"].items():
        print(f"  {k:<13} {a['peak_growth_mib']:8.0f} MiB over idle {a['idle_rss_at_start'] / 2**20:.0f} MiB "
              f"(peak {a['peak_rss'] / 2**20:.0f}, {a['growth_over_pre_attack_mib']:.0f} over the RSS right before; "
              f"{a['frame_bytes'] / 2**20:.1f} MiB frames; replies {a['replies']}; {a['seconds']:.0f} s)")
    print(f"  documented bound (this tree's defaults): {r['worst_case_bound_mib']:.0f} MiB")


if __name__ == "__main__":
    sys.exit(main())
