"""Action expert: a light transformer (width 1024 in the paper) that runs in lockstep with the world expert.

Its q/k/v are projected into the world expert's head space (heads x head_dim), so at every layer its action
tokens join the video tokens in one attention (mixture-of-transformers). Every FFN is the mobile MoE: three
experts (shared, locomotion, manipulation) cloned from one dense FFN, softly routed by a zero-initialised
router on the mean-pooled noisy-action embedding.
"""
from __future__ import annotations

import torch
import torch.nn as nn

from mobilewam.config import ActionConfig, WorldConfig
from mobilewam.model.layers import Attention, FeedForward, FP32LayerNorm, attend, modulation
from mobilewam.model.wan import ConditionEmbedder, Mod

EXPERT_NAMES = ("shared", "locomotion", "manipulation")


class KVBuffer(tuple):
    """(K, V) of the current frame with room for the action tokens behind it: (B, H, Lc + Na, d) each.

    Deployment writes each step's action K/V into the tail in place instead of concatenating a new
    (B, H, Lc + Na, d) tensor per layer and step. Indexing [0] / [1] gives only the video part.
    """

    def __new__(cls, k: torch.Tensor, v: torch.Tensor, n_actions: int):
        B, H, Lc, d = k.shape
        kb = torch.empty(B, H, Lc + n_actions, d, dtype=k.dtype, device=k.device)
        vb = torch.empty_like(kb)
        kb[:, :, :Lc], vb[:, :, :Lc] = k, v
        self = super().__new__(cls, (kb[:, :, :Lc], vb[:, :, :Lc]))
        self.kb, self.vb, self.n_video = kb, vb, Lc
        return self

    def clone(self) -> "KVBuffer":
        return KVBuffer(self[0], self[1], self.kb.shape[2] - self.n_video)

    def append(self, k: torch.Tensor, v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        n = self.n_video + k.shape[2]
        self.kb[:, :, self.n_video:n] = k
        self.vb[:, :, self.n_video:n] = v
        return self.kb[:, :, :n], self.vb[:, :, :n]


class MobileMoE(nn.Module):
    def __init__(self, dim: int, ffn_dim: int, num_experts: int = 3, temperature: float = 1.0):
        super().__init__()
        self.experts = nn.ModuleList([FeedForward(dim, ffn_dim) for _ in range(num_experts)])
        self.router = nn.Linear(dim, num_experts)
        self.temperature = temperature

    def weights(self, pooled: torch.Tensor, noise: torch.Tensor | None = None) -> torch.Tensor:
        """pooled (B, D) mean noisy-action embedding -> convex weights (B, E); `noise` (B, E) is added to the
        logits (training-time noisy gating)."""
        logits = self.router(pooled).float()
        if noise is not None:
            logits = logits + noise.to(logits)
        return torch.softmax(logits / self.temperature, dim=-1)

    def forward(self, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        out = 0
        for e, expert in enumerate(self.experts):
            out = out + w[:, e, None, None].to(x.dtype) * expert(x)
        return out

    @torch.no_grad()
    def init_from_dense(self, dense: FeedForward, perturb: float = 0.0,
                        generator: torch.Generator | None = None) -> None:
        """Every expert a clone of the dense FFN; the router zero, so the MoE equals the dense FFN.

        `perturb` > 0 (``action.expert_perturb``) then adds a zero-sum perturbation to the experts' output
        projections: W2_e += D_e, b2_e += d_e with sum_e D_e = 0, sum_e d_e = 0, std `perturb` x std(W2). The
        input projections stay identical, so every expert computes the same hidden h and the zero router's
        uniform mix is (1/E) sum_e (W2 + D_e) h = W2 h: the MoE still equals the dense FFN (up to round-off).
        But the experts are no longer interchangeable: their input projections get different gradients
        (through W2 + D_e) and the router a non-zero one (the experts' outputs differ), so training leaves
        the symmetric fixed point deterministically, without noise on the routing. The draws come from
        `generator` (not the global RNG), so every other initialised weight is the same as without them."""
        for expert in self.experts:
            expert.load_state_dict(dense.state_dict())
        nn.init.zeros_(self.router.weight)
        nn.init.zeros_(self.router.bias)
        if perturb > 0:
            outs = [e.net[2] for e in self.experts]
            scale = perturb * float(outs[0].weight.std())
            for name in ("weight", "bias"):
                d = torch.randn((len(outs),) + tuple(getattr(outs[0], name).shape), generator=generator) * scale
                d = d - d.mean(dim=0, keepdim=True)  # zero-sum over the experts
                for lin, de in zip(outs, d):
                    getattr(lin, name).add_(de.to(getattr(lin, name)))


class ActionBlock(nn.Module):
    def __init__(self, acfg: ActionConfig, wcfg: WorldConfig):
        super().__init__()
        D, inner, heads, eps = acfg.dim, wcfg.dim, wcfg.num_attention_heads, wcfg.eps
        self.norm1 = FP32LayerNorm(D, eps, elementwise_affine=False)
        self.attn1 = Attention(D, D, inner, heads, eps)  # joint self-attention in the world head space
        self.norm2 = FP32LayerNorm(D, eps, elementwise_affine=True)
        self.attn2 = Attention(D, inner, inner, heads, eps)  # cross-attention to text + proprio context
        self.ffn = MobileMoE(D, acfg.ffn_dim, acfg.num_experts, acfg.router_temperature) if acfg.moe \
            else FeedForward(D, acfg.ffn_dim)
        self.norm3 = FP32LayerNorm(D, eps, elementwise_affine=False)
        self.scale_shift_table = nn.Parameter(torch.randn(1, 6, D) / D**0.5)

    def mod(self, proj: torch.Tensor) -> Mod:
        return modulation(self.scale_shift_table, proj, 6)

    def self_qkv(self, x: torch.Tensor, mod: Mod):
        h = (self.norm1(x.float()) * (1 + mod[1]) + mod[0]).type_as(x)
        q = self.attn1.q(h)
        k, v = self.attn1.kv(h)
        return q, k, v

    def context_kv(self, ctx: torch.Tensor):
        return self.attn2.kv(ctx)

    def finish(self, x, attn_o, mod: Mod, ctx_kv, route_w: torch.Tensor | None) -> torch.Tensor:
        x = (x.float() + self.attn1.out(attn_o, x.dtype) * mod[2]).type_as(x)
        h = self.norm2(x.float()).type_as(x)
        x = x + self.attn2.out(attend(self.attn2.q(h), *ctx_kv), x.dtype)
        h = (self.norm3(x.float()) * (1 + mod[4]) + mod[3]).type_as(x)
        f = self.ffn(h, route_w) if isinstance(self.ffn, MobileMoE) else self.ffn(h)
        return (x.float() + f.float() * mod[5]).type_as(x)

    def forward(self, x: torch.Tensor, proj: torch.Tensor, vid_kv, ctx, pooled: torch.Tensor,
                stage: str = "full", qkv=None, extra_kv=(), route_noise: torch.Tensor | None = None):
        """One layer of the action expert (a single call, so FSDP's per-block hooks see it).

        x (B, Na, Da) action tokens; proj (B, 1, 6, Da) time modulation; vid_kv = (K, V) of the current
        frame at this layer (B, H, Lc, d); ctx = context (B, Lctx, Dw) or its (K, V); pooled (B, Da) router
        input. stage "qkv" returns (q, k, v) only; "finish" takes them back with `extra_kv` (the other action
        expert's K/V in the two-expert ablation); route_noise (B, E) noisy-gating logit noise (training). Returns (new tokens, routing weights (B, E) or None).
        """
        mod = self.mod(proj)
        q, k, v = qkv if qkv is not None else self.self_qkv(x, mod)
        if stage == "qkv":
            return q, k, v
        if isinstance(vid_kv, KVBuffer) and not extra_kv:  # deployment: write into the preallocated cache
            ks, vs = vid_kv.append(k, v)
        else:
            ks = torch.cat([vid_kv[0], k] + [e[0] for e in extra_kv], 2)
            vs = torch.cat([vid_kv[1], v] + [e[1] for e in extra_kv], 2)
        w = self.ffn.weights(pooled, route_noise) if isinstance(self.ffn, MobileMoE) else None
        ctx_kv = ctx if isinstance(ctx, tuple) else self.context_kv(ctx)
        return self.finish(x, attend(q, ks, vs), mod, ctx_kv, w), w


class ActionExpert(nn.Module):
    """Embeds noisy action tokens, holds the per-layer blocks, and reads out a velocity per token.

    `dims` are the action dimensions this expert denoises (all 13 for the single expert; locomotion or
    manipulation dims in the two-expert ablation).
    """

    def __init__(self, acfg: ActionConfig, wcfg: WorldConfig, n_tokens: int, dims: tuple[int, ...]):
        super().__init__()
        D = acfg.dim
        self.dims = tuple(dims)
        self.use_moe = acfg.moe
        self.expert_perturb = acfg.expert_perturb
        self.action_embed = nn.Linear(len(dims), D)
        self.pos_embed = nn.Parameter(torch.randn(1, n_tokens, D) * 0.02)
        self.condition_embedder = ConditionEmbedder(D, wcfg.freq_dim, None)
        # optional FiLM path for the proprio state: (B, d_s) -> (B, D) added to the timestep embedding
        self.state_embed = nn.Sequential(nn.Linear(acfg.state_dim, D), nn.SiLU(), nn.Linear(D, D)) \
            if acfg.state_film else None
        self.blocks = nn.ModuleList([ActionBlock(acfg, wcfg) for _ in range(wcfg.num_layers)])
        self.norm_out = FP32LayerNorm(D, wcfg.eps, elementwise_affine=False)
        self.proj_out = nn.Linear(D, len(dims))
        self.scale_shift_table = nn.Parameter(torch.randn(1, 2, D) / D**0.5)

    def embed(self, actions: torch.Tensor) -> torch.Tensor:
        """actions (B, N, d_all) noisy, normalised -> tokens (B, N, D)."""
        return self.action_embed(actions[..., list(self.dims)]) + self.pos_embed

    def condition(self, tau: torch.Tensor, state: torch.Tensor, dtype) -> tuple[torch.Tensor, torch.Tensor]:
        """tau (B,) in [0, 1], state (B, d_s) normalised -> temb (B, 1, D), adaLN projection (B, 1, 6, D)."""
        film = None if self.state_embed is None else self.state_embed(state.to(dtype))[:, None]  # (B, 1, D)
        return self.condition_embedder.time(tau.view(-1, 1) * 1000.0, dtype, add=film)

    def head(self, x: torch.Tensor, temb: torch.Tensor) -> torch.Tensor:
        shift, scale = (self.scale_shift_table.unsqueeze(0) + temb.unsqueeze(2)).unbind(dim=2)
        x = (self.norm_out(x.float()) * (1 + scale) + shift).type_as(x)
        return self.proj_out(x)

    @torch.no_grad()
    def init_weights(self) -> None:
        """Fresh init (the action expert is not pretrained); MoE experts cloned from one dense FFN."""
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)
        nn.init.normal_(self.pos_embed, std=0.02)
        D = self.scale_shift_table.shape[-1]
        # the experts' perturbation (action.expert_perturb) from its own stream, seeded by the model seed
        g = torch.Generator().manual_seed(torch.initial_seed() + 0x5EED)
        for blk in self.blocks:
            blk.scale_shift_table.normal_(0, D**-0.5)
            if isinstance(blk.ffn, MobileMoE):
                blk.ffn.init_from_dense(blk.ffn.experts[0], self.expert_perturb, g)
        self.scale_shift_table.normal_(0, D**-0.5)
        nn.init.zeros_(self.proj_out.weight)  # velocity starts at zero, as DiT heads do
