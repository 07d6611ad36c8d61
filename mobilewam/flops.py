"""Parameter and FLOP accounting, on the meta device (no memory, no weights): `mobilewam model info`."""
from __future__ import annotations

import torch
from torch.utils.flop_counter import FlopCounterMode

from mobilewam.config import ModelConfig
from mobilewam.model.mobilewam import MobileWAM, count_params


def param_table(cfg: ModelConfig) -> dict[str, int]:
    with torch.device("meta"):
        m = MobileWAM(cfg)
    w = m.world
    rows = {
        "world expert (Wan DiT)": count_params(w),
        "  of which blocks": count_params(w.blocks),
        "action expert(s)": count_params(m.action_experts),
        "  of which MoE FFNs": sum(count_params(b.ffn) for ae in m.action_experts for b in ae.blocks),
        "proprio projection": count_params(m.state_proj),
        "Chain-of-Foresight (training only)": count_params(m.cof) if m.cof is not None else 0,
        "total (training)": count_params(m),
    }
    with torch.device("meta"):
        d = MobileWAM(cfg, deploy=True)
    rows["total (deployed)"] = count_params(d)
    return rows


def _inputs(cfg: ModelConfig, B: int = 1):
    h, w = cfg.latent_hw
    return dict(cur=torch.randn(B, cfg.world.in_channels, 1, h, w),
                fut=torch.randn(B, cfg.world.in_channels, max(cfg.n_future, 1), h, w),
                text=torch.randn(B, cfg.text_len, cfg.world.text_dim), state=torch.randn(B, cfg.action.state_dim),
                x_a=torch.randn(B, cfg.action_tokens, cfg.action.action_dim), tau=torch.rand(B))


def _count(fn) -> int:
    with FlopCounterMode(display=False) as fc:
        fn()
    return int(fc.get_total_flops())


@torch.no_grad()
def cycle_flops(cfg: ModelConfig, steps: int | None = None) -> dict[str, int]:
    """FLOPs of one deployment cycle (model only; the VAE encode is separate) per inference mode."""
    steps = steps or cfg.denoise_steps
    with torch.device("meta"):
        m = MobileWAM(cfg)
        x = _inputs(cfg)
        tc = m.text_cache(x["text"])
        out = {"text_cache (once per instruction)": _count(lambda: m.text_cache(x["text"])),
               "backbone prefill": _count(lambda: m.prefill(x["cur"], tc, x["state"]))}
        cache = m.prefill(x["cur"], tc, x["state"])
        out["action step"] = _count(lambda: m.action_velocity(cache, x["x_a"], x["tau"]))
        out["cached cycle"] = out["backbone prefill"] + steps * out["action step"]
        joint = _count(lambda: m.forward_joint(x["cur"], None, None, x["x_a"], x["tau"], x["text"], x["state"]))
        out["uncached cycle"] = steps * joint
        imag = _count(lambda: m.forward_joint(x["cur"], x["fut"], x["tau"], x["x_a"], x["tau"], x["text"], x["state"]))
        out["imagine-then-act cycle"] = steps * imag
    return out


# Wan2.2-TI2V-5B VAE architecture (hub config; latents_mean/std do not change FLOPs)
WAN22_VAE = dict(base_dim=160, decoder_base_dim=256, z_dim=48, dim_mult=[1, 2, 4, 4], num_res_blocks=2,
                 temperal_downsample=[False, True, True], is_residual=True, in_channels=12, out_channels=12,
                 patch_size=2, scale_factor_spatial=16, scale_factor_temporal=4,
                 latents_mean=[0.0] * 48, latents_std=[1.0] * 48)


def vae_encode_flops(hw: tuple[int, int]) -> int:
    """FLOPs of encoding one composited frame with the full Wan2.2 VAE (meta device)."""
    from diffusers import AutoencoderKLWan

    with torch.device("meta"):
        vae = AutoencoderKLWan(**WAN22_VAE)
        x = torch.randn(1, 3, 1, *hw)
        return _count(lambda: vae.encode(x))
