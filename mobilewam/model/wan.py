"""World expert: the Wan2.2 TI2V video DiT, written as our own blocks.

State-dict keys equal diffusers' `WanTransformer3DModel`, so an official diffusers checkpoint folder loads
unchanged (see `mobilewam/weights.py`), and `WanWorldExpert.forward` reproduces diffusers' video forward.
A block is split into `self_qkv` (modulated norm -> q, k, v with RoPE) and `finish` (gated output projection,
cross-attention, gated FFN), so the joint model can run self-attention over its own token groups and masks.
"""
from __future__ import annotations

import math

import torch
import torch.nn as nn

from mobilewam.config import WorldConfig
from mobilewam.model.layers import (
    Attention, FeedForward, FP32LayerNorm, TextProjection, TimestepEmbedding, WanRope, attend, modulation,
    timestep_sinusoid,
)

Mod = list[torch.Tensor]  # 6 tensors (B, L|1, D): shift, scale, gate (self-attn), shift, scale, gate (FFN)


class ConditionEmbedder(nn.Module):
    """Timestep (and, for the world expert, text) embedding. Keys as `WanTimeTextImageEmbedding`."""

    def __init__(self, dim: int, freq_dim: int, text_dim: int | None):
        super().__init__()
        self.freq_dim = freq_dim
        self.time_embedder = TimestepEmbedding(freq_dim, dim)
        self.act_fn = nn.SiLU()
        self.time_proj = nn.Linear(dim, 6 * dim)
        self.text_embedder = TextProjection(text_dim, dim) if text_dim else None

    def time(self, t: torch.Tensor, dtype: torch.dtype,
             add: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """t (B, L) in [0, 1000] -> temb (B, L, D), proj (B, L, 6, D); `add` (B, L, D) joins temb before the
        projection (the action expert's optional state FiLM path)."""
        B, L = t.shape
        f = timestep_sinusoid(t.flatten(), self.freq_dim).unflatten(0, (B, L))
        f = f.to(self.time_embedder.linear_1.weight.dtype)
        temb = self.time_embedder(f).to(dtype)
        if add is not None:
            temb = temb + add.to(dtype)
        proj = self.time_proj(self.act_fn(temb)).unflatten(2, (6, -1))
        return temb, proj


class WanBlock(nn.Module):
    def __init__(self, dim: int, ffn_dim: int, heads: int, eps: float, cross_attn_norm: bool = True):
        super().__init__()
        self.norm1 = FP32LayerNorm(dim, eps, elementwise_affine=False)
        self.attn1 = Attention(dim, dim, dim, heads, eps)
        self.attn2 = Attention(dim, dim, dim, heads, eps)
        self.norm2 = FP32LayerNorm(dim, eps, elementwise_affine=True) if cross_attn_norm else nn.Identity()
        self.ffn = FeedForward(dim, ffn_dim)
        self.norm3 = FP32LayerNorm(dim, eps, elementwise_affine=False)
        self.scale_shift_table = nn.Parameter(torch.randn(1, 6, dim) / dim**0.5)

    def mod(self, proj: torch.Tensor) -> Mod:
        return modulation(self.scale_shift_table, proj, 6)

    def self_qkv(self, x: torch.Tensor, mod: Mod, rope) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        h = (self.norm1(x.float()) * (1 + mod[1]) + mod[0]).type_as(x)  # (B, L, D)
        q = self.attn1.q(h, rope)
        k, v = self.attn1.kv(h, rope)
        return q, k, v  # (B, H, L, d) each

    def context_kv(self, ctx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.attn2.kv(ctx)

    def finish(self, x: torch.Tensor, attn_o: torch.Tensor, mod: Mod, ctx_kv) -> torch.Tensor:
        x = (x.float() + self.attn1.out(attn_o, x.dtype) * mod[2]).type_as(x)
        h = self.norm2(x.float()).type_as(x)
        x = x + self.attn2.out(attend(self.attn2.q(h), *ctx_kv), x.dtype)
        h = (self.norm3(x.float()) * (1 + mod[4]) + mod[3]).type_as(x)
        return (x.float() + self.ffn(h).float() * mod[5]).type_as(x)

    def forward(self, xs: list[torch.Tensor], ctx: torch.Tensor | tuple, projs: list[torch.Tensor], ropes: list,
                visible: list[list[int]] | None = None, finish: bool = True):
        """Self-attention over token segments under a block mask, then cross-attention and FFN per segment.

        xs[i] (B, L_i, D) with its own time modulation projs[i] (B, L_i|1, 6, D) and RoPE ropes[i];
        segment i attends to the segments listed in visible[i] (default: all). `ctx` is the context
        (B, Lctx, D) or its precomputed (K, V). Returns (new segments, per-segment (K, V) of self-attention).
        With a single segment and no mask this is diffusers' `WanTransformerBlock`.
        """
        visible = visible or [list(range(len(xs)))] * len(xs)
        mods = [self.mod(p) for p in projs]
        qkv = [self.self_qkv(x, m, r) for x, m, r in zip(xs, mods, ropes)]
        kvs = [(k, v) for _, k, v in qkv]
        if not finish:
            return xs, kvs
        ctx_kv = ctx if isinstance(ctx, tuple) else self.context_kv(ctx)
        out = []
        for i, (x, m) in enumerate(zip(xs, mods)):
            ks = torch.cat([qkv[j][1] for j in visible[i]], 2) if len(visible[i]) > 1 else qkv[visible[i][0]][1]
            vs = torch.cat([qkv[j][2] for j in visible[i]], 2) if len(visible[i]) > 1 else qkv[visible[i][0]][2]
            out.append(self.finish(x, attend(qkv[i][0], ks, vs), m, ctx_kv))
        return out, kvs


class WanWorldExpert(nn.Module):
    def __init__(self, cfg: WorldConfig):
        super().__init__()
        self.cfg = cfg
        D = cfg.dim
        self.rope = WanRope(cfg.attention_head_dim, cfg.rope_max_seq_len)
        self.patch_embedding = nn.Conv3d(cfg.in_channels, D, kernel_size=cfg.patch_size, stride=cfg.patch_size)
        self.condition_embedder = ConditionEmbedder(D, cfg.freq_dim, cfg.text_dim)
        self.blocks = nn.ModuleList(
            [WanBlock(D, cfg.ffn_dim, cfg.num_attention_heads, cfg.eps, cfg.cross_attn_norm)
             for _ in range(cfg.num_layers)])
        self.norm_out = FP32LayerNorm(D, cfg.eps, elementwise_affine=False)
        self.proj_out = nn.Linear(D, cfg.out_channels * math.prod(cfg.patch_size))
        self.scale_shift_table = nn.Parameter(torch.randn(1, 2, D) / D**0.5)

    # ---- pieces the joint model composes -------------------------------------------------------------
    def patchify(self, latents: torch.Tensor) -> torch.Tensor:
        """(B, C, F, H, W) -> (B, F*h*w, D) tokens, frame-major (each latent frame is patched on its own)."""
        return self.patch_embedding(latents).flatten(2).transpose(1, 2).contiguous()

    def grid(self, latents_shape) -> tuple[int, int, int]:
        pt, ph, pw = self.cfg.patch_size
        _, _, F, H, W = latents_shape
        return F // pt, H // ph, W // pw

    def unpatchify(self, x: torch.Tensor, F: int, h: int, w: int) -> torch.Tensor:
        """(B, F*h*w, C*pt*ph*pw) -> (B, C, F*pt, h*ph, w*pw)."""
        pt, ph, pw = self.cfg.patch_size
        B = x.shape[0]
        x = x.reshape(B, F, h, w, pt, ph, pw, -1).permute(0, 7, 1, 4, 2, 5, 3, 6)
        return x.flatten(6, 7).flatten(4, 5).flatten(2, 3)

    def head(self, x: torch.Tensor, temb: torch.Tensor) -> torch.Tensor:
        """Final modulated norm + projection. x (B, L, D), temb (B, L|1, D) -> (B, L, C*prod(patch))."""
        shift, scale = (self.scale_shift_table.unsqueeze(0) + temb.unsqueeze(2)).unbind(dim=2)
        x = (self.norm_out(x.float()) * (1 + scale) + shift).type_as(x)
        return self.proj_out(x)

    # ---- diffusers-equivalent video forward ---------------------------------------------------------
    def forward(self, hidden_states: torch.Tensor, timestep: torch.Tensor,
                encoder_hidden_states: torch.Tensor) -> torch.Tensor:
        """Video-only forward = `WanTransformer3DModel.forward(...).sample`.

        hidden_states (B, C, F, H, W); timestep (B,) or per-token (B, L); encoder_hidden_states (B, Lt, text_dim).
        """
        B = hidden_states.shape[0]
        F, h, w = self.grid(hidden_states.shape)
        rope = self.rope.grid(range(F), h, w)
        x = self.patchify(hidden_states)  # (B, L, D)
        t = timestep.view(B, -1).to(x.device)  # (B, 1) or (B, L)
        temb, proj = self.condition_embedder.time(t, encoder_hidden_states.dtype)
        ctx = self.condition_embedder.text_embedder(encoder_hidden_states)
        for block in self.blocks:
            (x,), _ = block([x], ctx, [proj], [rope])
        return self.unpatchify(self.head(x, temb), F, h, w)
