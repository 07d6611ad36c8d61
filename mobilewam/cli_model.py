"""`mobilewam model info --preset P`: parameter counts per part and FLOPs per deployment cycle."""
from __future__ import annotations

import json


def info(args) -> int:
    from mobilewam.checkpoint import image_hw_for
    from mobilewam.config import apply_ablation, get_preset
    from mobilewam.flops import cycle_flops, param_table, vae_encode_flops

    cfg = get_preset(args.preset)
    if args.ablation:
        cfg = apply_ablation(cfg, args.ablation)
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


def register(sub) -> None:
    p = sub.add_parser("info", help="parameter counts per part and FLOPs per deployment cycle")
    p.add_argument("--preset", default="wan2.2-ti2v-5b")
    p.add_argument("--ablation", default=None, help="an ablation name from mobilewam.config.ABLATIONS")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=info)
