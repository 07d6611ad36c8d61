"""Model tools: ``mobilewam model info`` (parameter counts per part, FLOPs per deployment cycle) and ``mobilewam
bench inference`` (cached vs uncached vs imagine-then-act cycle; the other benchmarks live in ``benchmarks/``)."""
from __future__ import annotations

import json


def model_overrides(items: list[str]) -> dict:
    """``--set`` items as dotted model-config overrides: ``world.num_layers=2``, or ``model.world.num_layers=2``
    as ``mobilewam train`` spells the same key."""
    from mobilewam.settings import parse_override

    out = {}
    for item in items or []:
        key, value = parse_override(item)
        out[key[len("model."):] if key.startswith("model.") else key] = value
    return out


def info(args) -> int:
    from mobilewam.deploy_checkpoint import image_hw_for
    from mobilewam.config import apply_ablation, get_preset
    from mobilewam.flops import cycle_flops, param_table, vae_encode_flops

    from jobs.common import fail

    try:
        cfg = get_preset(args.preset, **model_overrides(args.set))
        if args.ablation:
            cfg = apply_ablation(cfg, args.ablation)
    except (KeyError, ValueError) as e:
        return fail("mobilewam model info", e)
    params = param_table(cfg)
    flops = cycle_flops(cfg)
    hw = image_hw_for(cfg)
    flops[f"VAE encode of one {hw[0]}x{hw[1]} frame (Wan2.2 VAE)"] = vae_encode_flops(hw)
    if args.json:
        print(json.dumps({"preset": cfg.name, "params": params, "flops": flops}, indent=1))
        return 0
    print(f"preset {cfg.name}: world {cfg.world.num_layers}x{cfg.world.dim} (ffn {cfg.world.ffn_dim}), action "
          f"{cfg.action.dim} (ffn {cfg.action.ffn_dim}, moe={cfg.action.moe}), {cfg.tokens_per_frame} tokens/frame, "
          f"{cfg.action_tokens} action tokens, {cfg.denoise_steps} denoising steps")
    print("\n| part | parameters |\n|---|---:|")
    for k, v in params.items():
        print(f"| {k} | {v:,} |")
    print("\n| per deployment cycle | GFLOP |\n|---|---:|")
    for k, v in flops.items():
        print(f"| {k} | {v / 1e9:,.2f} |")
    return 0


def inference(args) -> int:
    from mobilewam.inference_bench import format_table, run

    if args.threads:
        import torch

        torch.set_num_threads(args.threads)

    r = run(preset=args.preset, device=args.device, dtype=args.dtype, reps=args.reps, steps=args.steps,
            compare_diffusers=not args.no_diffusers, json_out=args.json, step_threads=args.step_threads,
            overrides=model_overrides(args.set))
    print(format_table(r))
    if args.json:
        print(f"wrote {args.json}")
    return 0


def register_model(sub) -> None:
    """``mobilewam model info``."""
    p = sub.add_parser("info", help="parameter counts per part and FLOPs per deployment cycle")
    p.add_argument("--preset", default="wan2.2-ti2v-5b")
    p.add_argument("--ablation", default=None, help="an ablation name from mobilewam.config.ABLATIONS")
    p.add_argument("--json", action="store_true")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="model-config override (repeatable), e.g. world.num_layers=2 (or model.world.num_layers=2)")
    p.set_defaults(func=info)


def register_bench(sub) -> None:
    """``mobilewam bench inference``."""
    p = sub.add_parser("inference", help="cached vs uncached vs imagine-then-act deployment cycle")
    p.add_argument("--preset", default="small")
    p.add_argument("--device", default="cpu")
    p.add_argument("--dtype", default="float32", choices=["float32", "bfloat16", "float16"])
    p.add_argument("--reps", type=int, default=5)
    p.add_argument("--steps", type=int, default=None)
    p.add_argument("--no-diffusers", action="store_true", help="skip the diffusers world-expert comparison")
    p.add_argument("--threads", type=int, default=None, help="torch intra-op threads of the whole benchmark")
    p.add_argument("--step-threads", type=int, default=None,
                   help="intra-op threads of the cached cycle's denoising steps (default: 1 on the CPU)")
    p.add_argument("--json", default=None, help="write the figures to this JSON file")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="model-config override (repeatable), e.g. world.num_layers=2 (or model.world.num_layers=2)")
    p.set_defaults(func=inference)
