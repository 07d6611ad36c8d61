"""Chain-of-Foresight (training only).

  h_0 = g([H^(l1); ...; H^(ln)])                          fusion MLP over tapped current-frame hidden states
  (v_k, h_k) = F_k(h_{k-1}, z_k^tau ; text, proprio, o_t)  k = 1..K, each F_k its own weights

F_k (transformer style) is `blocks_per_module` Wan blocks at backbone width over the sequence
[belief h_{k-1} | noisy future latent z_k] under a block-causal mask (the belief block sees itself, the latent
block sees the belief and itself), cross-attending to text + proprio + current-observation tokens; its blocks
are cloned cyclically from the final backbone blocks. The new belief h_k is the latent block's output.
`parallel` feeds h_0 to every step (no chain); `mlp` replaces F_k by a per-token two-layer MLP.
The module is discarded at deployment: the deployed policy never builds it.
"""
from __future__ import annotations

import torch
import torch.nn as nn

from mobilewam.config import CoFConfig, WorldConfig
from mobilewam.model.layers import FP32LayerNorm
from mobilewam.model.wan import WanBlock, WanWorldExpert


class ForesightHead(nn.Module):
    """Velocity read-out (same layout as the world expert's head)."""

    def __init__(self, dim: int, out_dim: int, eps: float):
        super().__init__()
        self.norm_out = FP32LayerNorm(dim, eps, elementwise_affine=False)
        self.proj_out = nn.Linear(dim, out_dim)
        self.scale_shift_table = nn.Parameter(torch.randn(1, 2, dim) / dim**0.5)

    def forward(self, x: torch.Tensor, temb: torch.Tensor) -> torch.Tensor:
        shift, scale = (self.scale_shift_table.unsqueeze(0) + temb.unsqueeze(2)).unbind(dim=2)
        return self.proj_out((self.norm_out(x.float()) * (1 + scale) + shift).type_as(x))


class TransformerStep(nn.Module):
    def __init__(self, wcfg: WorldConfig, n_blocks: int, out_dim: int):
        super().__init__()
        D = wcfg.dim
        self.blocks = nn.ModuleList(
            [WanBlock(D, wcfg.ffn_dim, wcfg.num_attention_heads, wcfg.eps, wcfg.cross_attn_norm)
             for _ in range(n_blocks)])
        self.head = ForesightHead(D, out_dim, wcfg.eps)

    def forward(self, h, z, proj_h, proj_z, temb_z, rope_h, rope_z, ctx):
        """h, z (B, Lc, D) -> (velocity tokens (B, Lc, out), new belief (B, Lc, D))."""
        for blk in self.blocks:
            # block-causal: the belief block sees itself, the latent block sees the belief and itself
            (h, z), _ = blk([h, z], ctx, [proj_h, proj_z], [rope_h, rope_z], [[0], [0, 1]])
        return self.head(z, temb_z), z


class MLPStep(nn.Module):
    def __init__(self, dim: int, out_dim: int, eps: float):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(2 * dim, 2 * dim), nn.GELU(approximate="tanh"), nn.Linear(2 * dim, 2 * dim))
        self.head = ForesightHead(dim, out_dim, eps)

    def forward(self, h, z, proj_h, proj_z, temb_z, rope_h, rope_z, ctx):
        out = self.net(torch.cat([h, z + temb_z], dim=-1))
        v_tok, h_new = out.chunk(2, dim=-1)
        return self.head(v_tok, temb_z), h_new


class ChainOfForesight(nn.Module):
    def __init__(self, cfg: CoFConfig, wcfg: WorldConfig, taps: tuple[int, ...]):
        super().__init__()
        self.cfg, self.taps = cfg, taps
        D = wcfg.dim
        out_dim = wcfg.out_channels * wcfg.patch_size[0] * wcfg.patch_size[1] * wcfg.patch_size[2]
        self.fusion = nn.Sequential(nn.Linear(len(taps) * D, D), nn.GELU(approximate="tanh"), nn.Linear(D, D))
        if cfg.style == "mlp":
            self.steps = nn.ModuleList([MLPStep(D, out_dim, wcfg.eps) for _ in range(cfg.depth)])
        else:
            self.steps = nn.ModuleList(
                [TransformerStep(wcfg, cfg.blocks_per_module, out_dim) for _ in range(cfg.depth)])

    @torch.no_grad()
    def init_from_backbone(self, world: WanWorldExpert) -> None:
        """Fresh fusion MLP; F_k blocks cloned cyclically from the final backbone blocks; heads from its head."""
        for m in self.fusion:
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)
        L = len(world.blocks)
        for step in self.steps:
            if isinstance(step, TransformerStep):
                n = len(step.blocks)
                for j, blk in enumerate(step.blocks):
                    blk.load_state_dict(world.blocks[L - n + j].state_dict())
            else:
                for m in step.net:
                    if isinstance(m, nn.Linear):
                        nn.init.xavier_uniform_(m.weight)
                        nn.init.zeros_(m.bias)
            step.head.norm_out.reset_parameters()
            step.head.proj_out.load_state_dict(world.proj_out.state_dict())
            step.head.scale_shift_table.copy_(world.scale_shift_table)

    def forward(self, world: WanWorldExpert, taps: list[torch.Tensor], z_noisy: torch.Tensor,
                tau: torch.Tensor, ctx: torch.Tensor, obs_tok: torch.Tensor, grid_hw: tuple[int, int]) -> list:
        """Run the chain.

        taps: list of (B, Lc, D) current-frame hidden states at the tap layers.
        z_noisy: (B, C, K, h, w) noised future latents z_1..z_K; tau: (B, K) noise levels in [0, 1].
        ctx: (B, Lctx, D) text + proprio context; obs_tok: (B, Lc, D) current-observation tokens.
        Returns the K velocity predictions, each (B, C, 1, h, w).
        """
        B, K = tau.shape
        gh, gw = grid_hw
        h0 = self.fusion(torch.cat(taps, dim=-1))  # (B, Lc, D)
        h = h0
        ctx_all = torch.cat([ctx, obs_tok], dim=1)
        zero = torch.zeros(B, 1, device=h.device)
        _, proj_h = world.condition_embedder.time(zero, h.dtype)
        rope_h = world.rope.grid([0], gh, gw)
        outs = []
        for k, step in enumerate(self.steps):
            z_tok = world.patchify(z_noisy[:, :, k:k + 1])  # (B, Lc, D)
            temb_z, proj_z = world.condition_embedder.time(tau[:, k:k + 1] * 1000.0, h.dtype)
            rope_z = world.rope.grid([k + 1], gh, gw)
            h_in = h0 if self.cfg.style == "parallel" else h
            v_tok, h = step(h_in, z_tok, proj_h, proj_z, temb_z, rope_h, rope_z, ctx_all)
            outs.append(world.unpatchify(v_tok, 1, gh, gw))
        return outs
