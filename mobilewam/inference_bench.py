"""Inference benchmark (`mobilewam bench inference`): cached decoupled vs uncached vs imagine-then-act.

Per mode: median ms per deployment cycle (model only: the VAE encode of the current frame is common to all
modes and timed on its own), FLOPs per cycle (counted with torch.utils.flop_counter on the meta device, over
the same code path), achieved FLOP/s, and the machine's measured matmul FLOP/s. Also the world expert's video
forward against diffusers' `WanTransformer3DModel` on the same config and weights.
"""
from __future__ import annotations

import json
import os
import statistics
import time
from pathlib import Path

import torch

from mobilewam.config import get_preset
from mobilewam.flops import cycle_flops
from mobilewam.model.mobilewam import build_model


def _sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timeit(fn, reps: int, device, warmup: int = 1) -> list[float]:
    for _ in range(warmup):
        fn()
    _sync(device)
    out = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        _sync(device)
        out.append((time.perf_counter() - t0) * 1e3)
    return out


def matmul_peak(device, dtype=torch.float32, n: int = 2048, reps: int = 10) -> float:
    """Measured FLOP/s of a large square matmul (the machine's practical peak for this dtype)."""
    a = torch.randn(n, n, device=device, dtype=dtype)
    b = torch.randn(n, n, device=device, dtype=dtype)
    ms = statistics.median(timeit(lambda: a @ b, reps, device, warmup=2))
    return 2 * n**3 / (ms / 1e3)


def timed_cycle(fn, device) -> tuple[float, float]:
    """(wall ms, process CPU ms) of one call."""
    _sync(device)
    t0, c0 = time.perf_counter(), time.process_time()
    fn()
    _sync(device)
    return (time.perf_counter() - t0) * 1e3, (time.process_time() - c0) * 1e3


def run(preset: str = "small", device: str = "cpu", dtype: str = "float32", reps: int = 5, steps: int | None = None,
        compare_diffusers: bool = True, json_out: str | None = None, seed: int = 0,
        step_threads: int | None = None, overrides: dict | None = None) -> dict:
    """step_threads: intra-op threads of the cached cycle's denoising steps (default: 1 on the CPU, unchanged on
    a GPU); "cached_all_threads" times the same cycle with the steps on every thread, for comparison."""
    dev, dt = torch.device(device), getattr(torch, dtype)
    if step_threads is None and dev.type == "cpu":
        step_threads = 1
    torch.manual_seed(seed)
    cfg = get_preset(preset, **(overrides or {}))
    steps = steps or cfg.denoise_steps
    model = build_model(cfg, device=dev, dtype=dt, seed=seed).eval()
    with torch.no_grad():
        for ae in model.action_experts:  # a non-zero head, as after training (timing is unaffected)
            torch.nn.init.normal_(ae.proj_out.weight, std=0.02)
    g = torch.Generator().manual_seed(seed)
    h, w = cfg.latent_hw
    C = cfg.world.in_channels
    cur = torch.randn(1, C, 1, h, w, generator=g).to(dev, dt)
    fut = torch.randn(1, C, cfg.n_future, h, w, generator=g).to(dev, dt)
    text = torch.randn(1, cfg.text_len, cfg.world.text_dim, generator=g).to(dev, dt)
    state = torch.randn(1, cfg.action.state_dim, generator=g).to(dev, dt)
    noise = torch.randn(1, cfg.action_tokens, cfg.action.action_dim, generator=g).to(dev, dt)
    tc = model.text_cache(text)  # per instruction, reused across cycles

    flops = cycle_flops(cfg, steps)
    peak = matmul_peak(dev, dt)
    modes = {
        "cached": (lambda: model.sample_actions(cur, tc, state, noise, steps, step_threads=step_threads), reps),
        "cached_all_threads": (lambda: model.sample_actions(cur, tc, state, noise, steps), reps),
        "uncached": (lambda: model.sample_actions_uncached(cur, text, state, noise, steps), max(1, reps // 3)),
        "imagine_then_act": (lambda: model.imagine_then_act(cur, text, state, noise, fut, steps), 1),
    }
    flop_key = {"cached": "cached cycle", "cached_all_threads": "cached cycle", "uncached": "uncached cycle",
                "imagine_then_act": "imagine-then-act cycle"}
    results = {}
    with torch.no_grad():
        for name in ("cached", "cached_all_threads"):  # warm-up (lazy inits, allocator)
            modes[name][0]()
        times = {name: [] for name in modes}
        for r in range(reps):  # interleaved, so load changes on a shared machine hit every mode alike
            for name, (fn, n) in modes.items():
                if r < n:
                    times[name].append(timed_cycle(fn, dev))
        for name, (fn, n) in modes.items():
            ms = statistics.median(t[0] for t in times[name])
            cpu = statistics.median(t[1] for t in times[name])
            f = flops[flop_key[name]]
            results[name] = {"ms_per_cycle": ms, "cpu_ms_per_cycle": cpu, "flops": f, "flop_per_s": f / (ms / 1e3),
                             "fraction_of_matmul_peak": f / (ms / 1e3) / peak, "reps": n}
        # breakdown of the cached cycle
        pre = statistics.median(timeit(lambda: model.prefill(cur, tc, state), reps, dev))
        cache = model.prefill(cur, tc, state)
        tau = torch.full((1,), 0.5, device=dev)
        from mobilewam.model.mobilewam import intra_op_threads

        with intra_op_threads(step_threads):
            step = statistics.median(timeit(lambda: model.action_velocity(cache, noise, tau), reps * 4, dev))
        peak_after = matmul_peak(dev, dt)
    out = {
        "preset": preset, "device": str(dev), "dtype": dtype, "steps": steps, "threads": torch.get_num_threads(),
        "step_threads": step_threads, "matmul_peak_flop_per_s": peak, "matmul_peak_after_flop_per_s": peak_after,
        "load_avg": list(os.getloadavg()), "modes": results,
        "cached_breakdown_ms": {"prefill": pre, "action_step": step, "prefill_flops": flops["backbone prefill"],
                                "action_step_flops": flops["action step"],
                                "text_cache_flops_once": flops["text_cache (once per instruction)"]},
        "speedup": {"cached_vs_uncached": results["uncached"]["ms_per_cycle"] / results["cached"]["ms_per_cycle"],
                    "cached_vs_imagine":
                        results["imagine_then_act"]["ms_per_cycle"] / results["cached"]["ms_per_cycle"]},
    }
    if compare_diffusers:
        out["world_vs_diffusers"] = compare_world_expert(cfg, dev, dt, reps)
    if json_out:
        Path(json_out).parent.mkdir(parents=True, exist_ok=True)
        Path(json_out).write_text(json.dumps(out, indent=1))
    return out


def compare_world_expert(cfg, dev, dt, reps: int) -> dict:
    """Time our video forward against diffusers' on identical weights and inputs (also checks equality)."""
    from diffusers import WanTransformer3DModel

    from mobilewam.model.wan import WanWorldExpert

    wc = cfg.world
    ref = WanTransformer3DModel(patch_size=wc.patch_size, num_attention_heads=wc.num_attention_heads,
                                attention_head_dim=wc.attention_head_dim, in_channels=wc.in_channels,
                                out_channels=wc.out_channels, text_dim=wc.text_dim, freq_dim=wc.freq_dim,
                                ffn_dim=wc.ffn_dim, num_layers=wc.num_layers, cross_attn_norm=wc.cross_attn_norm,
                                eps=wc.eps, rope_max_seq_len=wc.rope_max_seq_len).to(dev, dt).eval()
    ours = WanWorldExpert(wc).to(dev, dt).eval()
    ours.load_state_dict(ref.state_dict(), strict=True)
    g = torch.Generator().manual_seed(1)
    h, w = cfg.latent_hw
    x = torch.randn(1, wc.in_channels, 1 + cfg.n_future, h, w, generator=g).to(dev, dt)
    t = torch.tensor([500.0], device=dev)
    ctx = torch.randn(1, cfg.text_len, wc.text_dim, generator=g).to(dev, dt)
    with torch.no_grad():
        diff = (ref(x, t, ctx).sample.float() - ours(x, t, ctx).float()).abs().max().item()
        t_ref, t_ours = [], []
        for _ in range(reps):  # interleaved, so load changes on a shared machine hit both alike
            t_ref += timeit(lambda: ref(x, t, ctx), 1, dev)
            t_ours += timeit(lambda: ours(x, t, ctx), 1, dev)
        t_ref, t_ours = statistics.median(t_ref), statistics.median(t_ours)
    return {"diffusers_ms": t_ref, "ours_ms": t_ours, "ratio_ours_over_diffusers": t_ours / t_ref,
            "max_abs_diff": diff, "tokens": (1 + cfg.n_future) * cfg.tokens_per_frame}


def format_table(r: dict) -> str:
    lines = [f"MobileWAM inference, preset={r['preset']} device={r['device']} dtype={r['dtype']} "
             f"steps={r['steps']} threads={r['threads']} (denoising steps on {r['step_threads'] or r['threads']}), "
             f"load average {' '.join(f'{x:.1f}' for x in r['load_avg'])}",
             f"measured matmul peak: {r['matmul_peak_flop_per_s'] / 1e9:.1f} GFLOP/s (after the run: "
             f"{r['matmul_peak_after_flop_per_s'] / 1e9:.1f})", "",
             "| mode | ms / cycle | CPU ms / cycle | GFLOP / cycle | GFLOP/s | of matmul peak |",
             "|---|---:|---:|---:|---:|---:|"]
    for name, m in r["modes"].items():
        lines.append(f"| {name} | {m['ms_per_cycle']:.1f} | {m['cpu_ms_per_cycle']:.1f} | {m['flops'] / 1e9:.2f} | "
                     f"{m['flop_per_s'] / 1e9:.1f} | {m['fraction_of_matmul_peak']:.2f} |")
    s, b = r["speedup"], r["cached_breakdown_ms"]
    lines += ["", f"cached vs uncached: {s['cached_vs_uncached']:.1f}x   cached vs imagine-then-act: "
                  f"{s['cached_vs_imagine']:.1f}x",
              f"cached breakdown: prefill {b['prefill']:.1f} ms, action step {b['action_step']:.2f} ms"]
    if "world_vs_diffusers" in r:
        c = r["world_vs_diffusers"]
        lines.append(f"world expert video forward ({c['tokens']} tokens): ours {c['ours_ms']:.1f} ms vs diffusers "
                     f"{c['diffusers_ms']:.1f} ms = {c['ratio_ours_over_diffusers']:.2f}x (max |diff| "
                     f"{c['max_abs_diff']:.1e})")
    return "\n".join(lines)
