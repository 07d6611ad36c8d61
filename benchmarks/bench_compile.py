"""Training step: eager vs ``TrainConfig.compile`` (Inductor), paired in one process, plus the compile cost.

    python benchmarks/bench_compile.py [--preset quickstart] [--micro-batch 64] [--steps 20] [--threads 1]
                                       [--json out/bench_compile.json]

* compile cost: the first compiled step (dynamo + AOTAutograd + Inductor + the C++ compiler, whose CPU time
  is counted through the children's rusage) in a fresh process with an empty Inductor cache (cold), then again
  in a second fresh process on that cache (warm: what a second rank, a resumed run or a re-run pays);
* steady state: in the warm process, an eager and a compiled model built from the same seed take the same
  micro-batches, steps interleaved (eager, compiled, eager, ...) so both see the same machine load; per-step
  wall and process-CPU medians (forward, backward, grad clipping and AdamW, as ``training.loop`` runs them);
* numerics: the two models' losses at every step (max relative difference).
The model is the train preset's (default: the quickstart's), on a synthetic batch of the dataset's shapes (debug
latent grid, 13-D actions, 30-D state): timings depend on shapes, not values. Prints a table, writes JSON.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


def _cpu_s() -> tuple[float, float]:
    """(this process, its finished children) user + system CPU seconds."""
    a, b = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return a.ru_utime + a.ru_stime, b.ru_utime + b.ru_stime


def _setup(preset: str, micro: int, state_dim: int):
    import torch

    from mobilewam.types import Batch
    from training.config import get_train_preset

    cfg = get_train_preset(preset)
    mcfg = cfg.model.replace(**{"action.state_dim": state_dim})
    g = torch.Generator().manual_seed(0)
    h, w = mcfg.latent_hw
    batch = Batch(torch.randn(micro, mcfg.world.in_channels, 1 + mcfg.n_future, h, w, generator=g),
                  torch.randn(micro, mcfg.action_tokens, mcfg.action.action_dim, generator=g),
                  torch.ones(micro, mcfg.action_tokens), torch.randn(micro, state_dim, generator=g),
                  torch.randn(micro, mcfg.text_len, mcfg.world.text_dim, generator=g))
    return cfg, mcfg, batch


def _model(cfg, mcfg, compiled: bool):
    from mobilewam.model.mobilewam import build_model
    from training.loop import _compile_step, make_optimizer

    model = build_model(mcfg, seed=cfg.seed).train()
    if compiled:
        _compile_step(model)
    return model, make_optimizer(model, cfg)


def _step(model, opt, batch, i: int, clip: float) -> float:
    import torch

    B = batch.latents.shape[0]
    loss, _ = model(batch, seeds=list(range(i * B, (i + 1) * B)))
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), clip, foreach=True)
    opt.step()
    opt.zero_grad(set_to_none=True)
    return float(loss.detach())


def worker(args) -> dict:
    """One fresh process: the first compiled step's cost, then (``--paired``) the interleaved steady state."""
    import torch

    torch.set_num_threads(args.threads)
    cfg, mcfg, batch = _setup(args.preset, args.micro_batch, args.state_dim)
    comp = _model(cfg, mcfg, True)
    c0, w0 = _cpu_s(), time.perf_counter()
    first = _step(*comp, batch, 0, cfg.optim.clip_grad)
    c1 = _cpu_s()
    out = {"first_step_wall_s": time.perf_counter() - w0, "first_step_cpu_s": c1[0] - c0[0],
           "first_step_children_cpu_s": c1[1] - c0[1]}
    if not args.paired:
        return out
    eager = _model(cfg, mcfg, False)
    losses = {"eager": [_step(*eager, batch, 0, cfg.optim.clip_grad)], "compiled": [first]}
    times = {k: {"wall": [], "cpu": []} for k in losses}
    for i in range(1, args.warmup + args.steps + 1):
        for name, (m, o) in (("eager", eager), ("compiled", comp)):
            t, c = time.perf_counter(), time.process_time()
            losses[name].append(_step(m, o, batch, i, cfg.optim.clip_grad))
            if i > args.warmup:
                times[name]["wall"].append(time.perf_counter() - t)
                times[name]["cpu"].append(time.process_time() - c)
    med = {k: {m: statistics.median(v) for m, v in d.items()} for k, d in times.items()}
    rel = max(abs(a - b) / max(abs(a), 1e-12) for a, b in zip(losses["eager"], losses["compiled"]))
    out.update(steps=args.steps, median_s=med, speedup_wall=med["eager"]["wall"] / med["compiled"]["wall"],
               speedup_cpu=med["eager"]["cpu"] / med["compiled"]["cpu"], max_rel_loss_diff=rel,
               losses=losses)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="quickstart")
    ap.add_argument("--micro-batch", type=int, default=64, help="samples per step (the quickstart's per rank)")
    ap.add_argument("--state-dim", type=int, default=30, help="proprio state size (proprio30: the sim default)")
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", default=os.path.join(ROOT, "out", "bench_compile.json"))
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--paired", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        print("RESULT " + json.dumps(worker(args)), flush=True)
        return 0
    base = [sys.executable, os.path.abspath(__file__), "--worker", "--preset", args.preset, "--micro-batch",
            str(args.micro_batch), "--state-dim", str(args.state_dim), "--steps", str(args.steps), "--warmup",
            str(args.warmup), "--threads", str(args.threads)]
    with tempfile.TemporaryDirectory(prefix="inductor-cache-") as cache:
        env = {**os.environ, "TORCHINDUCTOR_CACHE_DIR": cache, "PYTHONPATH": ROOT}
        res = {}
        for name, extra in (("cold", []), ("warm", ["--paired"])):
            p = subprocess.run(base + extra, env=env, capture_output=True, text=True)
            lines = [ln for ln in p.stdout.splitlines() if ln.startswith("RESULT ")]
            if p.returncode or not lines:
                print(f"bench_compile: the {name} worker failed:\n{p.stderr[-3000:]}", file=sys.stderr)
                return 1
            res[name] = json.loads(lines[-1][7:])
    load = os.getloadavg()
    w = res["warm"]
    report = {"preset": args.preset, "micro_batch": args.micro_batch, "threads": args.threads,
              "loadavg": load, "compile_cold": {k: v for k, v in res["cold"].items()},
              "compile_warm": {k: w[k] for k in ("first_step_wall_s", "first_step_cpu_s", "first_step_children_cpu_s")},
              "paired": {k: w[k] for k in ("steps", "median_s", "speedup_wall", "speedup_cpu", "max_rel_loss_diff")},
              "losses": w["losses"]}
    m = w["median_s"]
    cold = res["cold"]["first_step_cpu_s"] + res["cold"]["first_step_children_cpu_s"]
    warm = w["first_step_cpu_s"] + w["first_step_children_cpu_s"]
    saved = m["eager"]["cpu"] - m["compiled"]["cpu"]
    report["break_even_steps"] = {"cold": cold / saved if saved > 0 else None, "warm": warm / saved if saved > 0 else None}
    print(f"training step, preset {args.preset}, micro-batch {args.micro_batch}, {args.threads} thread(s), "
          f"load {load[0]:.1f}")
    print(f"| | wall s/step | CPU s/step |\n|---|---:|---:|")
    for k in ("eager", "compiled"):
        print(f"| {k} | {m[k]['wall']:.3f} | {m[k]['cpu']:.3f} |")
    print(f"speed-up: wall {w['speedup_wall']:.2f}x, CPU {w['speedup_cpu']:.2f}x; losses agree to "
          f"{w['max_rel_loss_diff']:.1e} relative over {args.warmup + args.steps + 1} steps")
    print(f"first compiled step: cold {cold:.0f} CPU-s ({res['cold']['first_step_wall_s']:.0f} s wall), "
          f"warm {warm:.1f} CPU-s; break-even after {report['break_even_steps']['cold'] or float('nan'):.0f} "
          f"(cold) / {report['break_even_steps']['warm'] or float('nan'):.0f} (warm) steps")
    os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
    from mobilewam.runtime.files import atomic_write_json

    atomic_write_json(args.json, report)
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
