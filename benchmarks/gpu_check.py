"""GPU check: the figures one GPU machine gives in a few minutes, written to one JSON (``benchmarks/gpu_check.sh``).

    python benchmarks/gpu_check.py --out runs/benchmarks/gpu_check.json      # on a machine with one H100 / H200
    python benchmarks/gpu_check.py --tiny --out /tmp/gpu_check.json          # the same code paths on the CPU

Sections (each runs on its own; a failing one is recorded with its error and the script exits 1 at the end):
  cycle     the deployed full preset (``wan2.2-ti2v-5b``, random weights) in bf16: one cached cycle = backbone
            prefill + 20 Euler steps of the action expert; the denoising loop captured as one CUDA graph by the
            policy (``MobileWAMPolicy.denoise``), eager and with the step compiled (torch.compile, Inductor).
            Goal: <= 25 ms per cycle on one H100.
  train     one FSDP2 training step of the ``paper`` train preset (random full-size model: world expert, action
            expert, CoF; bf16 params / fp32 reduce; activation checkpointing; AdamW) as rank 0 of an 8-GPU job:
            a fake process group of world size 8 (collectives are no-ops), so this GPU holds exactly one rank's
            shards, all-gather buffers and activations. Peak memory (``max_memory_allocated``) vs the plan's
            prediction (``training.plan``), tokens/s and MFU per GPU (3 x forward FLOPs / step time / dense bf16
            peak; communication not included).
  vae       the Wan2.2 VAE (real config, random weights) encoding one 384x640 frame, bf16.
  equality  the ``small`` preset in bf16: cached sampling (prefill + K/V cache) vs uncached sampling (backbone
            recomputed every step), the same noise; max |diff| relative to the actions' scale.
``--tiny``: the ``debug`` presets on the CPU, fake world size 2, no CUDA graphs (what tests/unit/test_gpu_check.py
runs, so the script's CPU-side code stays correct without a GPU).
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
import traceback

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import torch  # noqa: E402


def _sync(dev: torch.device) -> None:
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)


def _median_ms(fn, dev: torch.device, reps: int, warmup: int = 2) -> float:
    from mobilewam.inference_bench import timeit

    return statistics.median(timeit(fn, reps, dev, warmup=warmup))


def _random_inputs(cfg, dev, dt, B: int = 1, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    h, w = cfg.latent_hw
    cur = torch.randn(B, cfg.world.in_channels, 1, h, w, generator=g).to(dev, dt)
    text = torch.randn(B, cfg.text_len, cfg.world.text_dim, generator=g).to(dev, dt)
    state = torch.randn(B, cfg.action.state_dim, generator=g).to(dev, dt)
    noise = torch.randn(B, cfg.action_tokens, cfg.action.action_dim, generator=g).to(dev, dt)
    return cur, text, state, noise


def _deployed(preset: str, dev, dt, seed: int = 0):
    from mobilewam.config import get_preset
    from mobilewam.model.mobilewam import build_model

    cfg = get_preset(preset)
    model = build_model(cfg, device=dev, dtype=dt, deploy=True, seed=seed).eval()
    with torch.no_grad():
        for ae in model.action_experts:  # a non-zero head, as after training
            torch.nn.init.normal_(ae.proj_out.weight, std=0.02)
    return cfg, model


# ------------------------------------------------------------------------------------------------- cycle
def check_cycle(preset: str, dev: torch.device, dt: torch.dtype, reps: int, compile_step: bool) -> dict:
    """Cached cycle (prefill + denoising) through the deployment policy's own denoiser (CUDA graph on GPUs)."""
    from mobilewam.flops import cycle_flops
    from mobilewam.normalize import Normalizer, Stats
    from mobilewam.policy import MobileWAMPolicy

    cfg, model = _deployed(preset, dev, dt)
    cur, text, state, noise = _random_inputs(cfg, dev, dt)
    norm = Normalizer(Stats.identity(cfg.action.action_dim), Stats.identity(cfg.action.state_dim))
    out = {"preset": preset, "dtype": str(dt), "steps": cfg.denoise_steps}
    tc = model.text_cache(text)
    flops = cycle_flops(cfg)
    for mode in ("eager", "compiled") if compile_step else ("eager",):
        if mode == "compiled":
            model.action_velocity = torch.compile(model.action_velocity, dynamic=False)
        policy = MobileWAMPolicy(model, norm, None, None, (cfg.latent_hw[0] * 16, cfg.latent_hw[1] * 16), dev)
        t0 = time.perf_counter()
        with torch.no_grad():
            ref = policy.denoise(model.prefill(cur, tc, state), noise)  # captures the graph / compiles
            _sync(dev)
            setup = time.perf_counter() - t0

            def cycle():
                return policy.denoise(model.prefill(cur, tc, state), noise)

            ms = _median_ms(cycle, dev, reps)
            pre = _median_ms(lambda: model.prefill(cur, tc, state), dev, reps)
            again = cycle()
        out[mode] = {"cycle_ms": ms, "prefill_ms": pre, "denoise_ms": ms - pre, "setup_s": setup,
                     "cuda_graph": policy.cuda_graphs, "flop_per_s": flops["cached cycle"] / (ms / 1e3),
                     "repeatable_max_abs_diff": (again.float() - ref.float()).abs().max().item()}
    out["goal_ms"] = 25.0
    out["best_cycle_ms"] = min(out[m]["cycle_ms"] for m in ("eager", "compiled") if m in out)
    return out


# ------------------------------------------------------------------------------------------------- train
def _fake_world(world: int, dev: torch.device):
    import torch.distributed as dist
    from torch.distributed.device_mesh import init_device_mesh
    from torch.testing._internal.distributed.fake_pg import FakeStore

    if not dist.is_initialized():
        dist.init_process_group("fake", store=FakeStore(), rank=0, world_size=world)
    return init_device_mesh(dev.type, (world,), mesh_dim_names=("dp",))


def check_train(train_preset: str, world: int, dev: torch.device, steps: int, micro_batch: int | None) -> dict:
    """One rank of a `world`-way FSDP2 job (fake process group): one training step's memory and speed."""
    from mobilewam.model.mobilewam import MobileWAM
    from mobilewam.parallelize import local_numel, parallelize
    from training.config import get_train_preset
    from training.loop import make_optimizer
    from training.memory_probe import random_batch
    from training.metrics import forward_flops, peak_flops
    from training.plan import PlanInput, make_plan, tokens

    over = {"data.micro_batch": micro_batch} if micro_batch else {}
    cfg = get_train_preset(train_preset, **over)
    p, m = cfg.parallel, cfg.model
    if dev.type == "cpu":  # CPU dry run: fp32 (what the CPU computes well); the code path is the same
        cfg = cfg.replace(**{"parallel.param_dtype": "fp32"})
        p = cfg.parallel
    mesh = _fake_world(world, dev)
    with torch.device("meta"):
        model = MobileWAM(m)
    parallelize(model, mesh, param_dtype=p.param_dtype, reduce_dtype=p.reduce_dtype,
                activation_checkpointing=p.activation_checkpointing, reshard_after_forward=p.reshard_after_forward,
                shard_blocks=p.shard_blocks)
    model.to_empty(device=dev)
    with torch.no_grad():  # random full-size model: every local shard drawn (the weights' values do not matter)
        for name, prm in model.named_parameters():
            local = prm.to_local()
            local.zero_() if name.endswith("bias") else local.normal_(0, 0.02)
        model.world.rope.reset_buffers()
    model.train()
    opt = make_optimizer(model, cfg)
    mb = cfg.data.micro_batch
    batch = random_batch(m, mb, torch.float32).to(dev)
    seeds = list(range(mb))
    flops = 3 * forward_flops(lambda: model(batch, seeds=seeds))
    times = []
    if dev.type == "cuda":
        torch.cuda.reset_peak_memory_stats(dev)
    for i in range(steps + 1):  # step 0 allocates the optimiser state; the peak is read over all steps
        _sync(dev)
        t = time.perf_counter()
        loss, _ = model(batch, seeds=seeds)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.optim.clip_grad, foreach=cfg.optim.foreach)
        opt.step()
        opt.zero_grad(set_to_none=True)
        _sync(dev)
        if i:
            times.append(time.perf_counter() - t)
    dt = statistics.median(times)
    plan = make_plan(PlanInput.from_train_config(cfg, workers=world,
                                                 gpu_mem_gib=_device_gib(dev)))
    predicted = sum(plan.rows.values())  # tensor bytes (no reserve, no fragmentation)
    tok = tokens(m)
    per_sample = tok["video"] + tok["actions"]
    peak = peak_flops(dev)
    local, total = local_numel(model)
    out = {"train_preset": train_preset, "fake_world_size": world, "micro_batch": mb, "params": total,
           "local_params": local, "param_dtype": p.param_dtype, "activation_checkpointing": p.activation_checkpointing,
           "step_s": dt, "tokens_per_s": mb * per_sample / dt, "samples_per_s": mb / dt,
           "train_flops_per_step": flops, "tflops_per_s": flops / dt / 1e12,
           "mfu": flops / dt / peak if peak else None, "plan_rows_gib": {k: v / 2**30 for k, v in plan.rows.items()},
           "plan_predicted_gib": predicted / 2**30, "plan_max_micro_batch": plan.max_micro_batch}
    if dev.type == "cuda":
        measured = torch.cuda.max_memory_allocated(dev)
        out.update(peak_allocated_gib=measured / 2**30,
                   peak_reserved_gib=torch.cuda.max_memory_reserved(dev) / 2**30,
                   measured_over_plan=measured / predicted)
    return out


def _device_gib(dev: torch.device) -> float:
    if dev.type == "cuda":
        return torch.cuda.get_device_properties(dev).total_memory / 2**30
    return 80.0


# --------------------------------------------------------------------------------------------------- vae
def check_vae(dev: torch.device, dt: torch.dtype, hw: tuple[int, int], tiny: bool, reps: int) -> dict:
    import numpy as np
    from diffusers import AutoencoderKLWan

    from mobilewam.flops import WAN22_VAE
    from mobilewam.vae import WanVAE, load_vae

    torch.manual_seed(0)
    vae = load_vae("debug", device=dev, dtype=dt) if tiny else \
        WanVAE(AutoencoderKLWan(**WAN22_VAE), "random wan2.2 (hub config)", dev, dt)
    model = vae.model
    frame = np.random.default_rng(0).integers(0, 256, (1, 1, *hw, 3), dtype=np.uint8)
    with torch.no_grad():
        lat = vae.encode(frame)
        ms = _median_ms(lambda: vae.encode(frame), dev, reps, warmup=1)
    return {"hw": list(hw), "dtype": str(dt), "encode_ms": ms, "latent_shape": list(lat.shape),
            "params": sum(p.numel() for p in model.parameters()),
            "finite": bool(np.isfinite(lat).all())}


# ---------------------------------------------------------------------------------------------- equality
def check_equality(preset: str, dev: torch.device, dt: torch.dtype, tol: float) -> dict:
    from mobilewam.config import get_preset
    from mobilewam.model.mobilewam import build_model

    cfg = get_preset(preset)
    model = build_model(cfg, device=dev, dtype=torch.float32, seed=1)
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():  # move every weight off its initialisation (zero heads, cloned experts), as after training
        for prm in model.parameters():
            prm.add_(torch.randn(prm.shape, generator=g).to(dev) * 0.05)
    model = model.to(dt).eval()
    cur, text, state, noise = _random_inputs(cfg, dev, dt, B=2, seed=3)
    with torch.no_grad():
        cached = model.sample_actions(cur, model.text_cache(text), state, noise).float()
        uncached = model.sample_actions_uncached(cur, text, state, noise).float()
    diff = (cached - uncached).abs().max().item()
    scale = uncached.abs().max().item()
    return {"preset": preset, "dtype": str(dt), "max_abs_diff": diff, "actions_max_abs": scale,
            "relative": diff / max(scale, 1e-12), "tolerance_relative": tol, "equal": diff <= tol * scale,
            "moved": (uncached - noise.float()).abs().mean().item()}


# --------------------------------------------------------------------------------------------------- main
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=os.path.join(ROOT, "runs", "benchmarks", "gpu_check.json"))
    ap.add_argument("--tiny", action="store_true", help="debug presets on the CPU (a dry run of every section)")
    ap.add_argument("--sections", default="cycle,train,vae,equality")
    ap.add_argument("--reps", type=int, default=20)
    ap.add_argument("--train-steps", type=int, default=2)
    ap.add_argument("--micro-batch", type=int, default=None, help="training micro-batch (default: the preset's)")
    ap.add_argument("--no-compile", action="store_true", help="skip the compiled-step variant of the cycle")
    args = ap.parse_args(argv)

    cuda = torch.cuda.is_available() and not args.tiny
    if not cuda and not args.tiny:
        print("gpu_check: no CUDA device visible; run with --tiny for the CPU dry run", file=sys.stderr)
        return 2
    dev = torch.device("cuda", 0) if cuda else torch.device("cpu")
    if cuda:
        torch.cuda.set_device(dev)
    bf16 = torch.bfloat16 if cuda else torch.float32
    res: dict = {"device": torch.cuda.get_device_name(dev) if cuda else "cpu (tiny dry run)",
                 "torch": torch.__version__, "tiny": args.tiny, "started": time.strftime("%Y-%m-%d %H:%M:%S")}
    sections = {
        "cycle": lambda: check_cycle("debug" if args.tiny else "wan2.2-ti2v-5b", dev, bf16, args.reps,
                                     compile_step=not args.no_compile and cuda),
        "train": lambda: check_train("debug" if args.tiny else "paper", 2 if args.tiny else 8, dev,
                                     args.train_steps, args.micro_batch),
        "vae": lambda: check_vae(dev, bf16, (64, 128) if args.tiny else (384, 640), args.tiny, max(3, args.reps // 4)),
        "equality": lambda: check_equality("debug" if args.tiny else "small", dev, bf16, 0.05 if cuda else 1e-4),
    }
    failed = []
    for name in args.sections.split(","):
        t = time.perf_counter()
        try:
            res[name] = sections[name]()
        except Exception as e:  # recorded in the JSON and in the exit code, never hidden
            res[name] = {"error": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc()}
            failed.append(name)
        res[name]["section_s"] = time.perf_counter() - t
        print(f"[gpu_check] {name}: {json.dumps(res[name], default=str)[:600]}", flush=True)
        if cuda:
            torch.cuda.empty_cache()
    if "equality" in res and not res["equality"].get("equal", True):
        failed.append("equality (cached != uncached)")
    res["failed"] = failed
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    from mobilewam.runtime.files import atomic_write_json

    atomic_write_json(args.out, json.loads(json.dumps(res, default=str)))  # torch dtypes / devices as text
    print(f"wrote {args.out}" + (f"; FAILED: {failed}" if failed else ""))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
