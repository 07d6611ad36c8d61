"""Building blocks shared by the world expert, the action expert and Chain-of-Foresight.

Parameter names follow diffusers (`linear_1`, `to_q`, `to_out.0`, `net.0.proj`, ...) so that the world
expert's state dict equals `WanTransformer3DModel`'s. The math mirrors diffusers' Wan code: LayerNorm and
modulation in fp32, RMSNorm across heads on q/k, GELU-tanh FFN, interleaved (adjacent-pair) RoPE.
"""
from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F


def timestep_sinusoid(t: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    """diffusers `Timesteps(dim, flip_sin_to_cos=True, downscale_freq_shift=0)`: (N,) -> (N, dim) [cos | sin]."""
    half = dim // 2
    exponent = -math.log(max_period) * torch.arange(half, dtype=torch.float32, device=t.device) / half
    args = t.float()[:, None] * torch.exp(exponent)[None, :]
    emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
    if dim % 2:
        emb = F.pad(emb, (0, 1))
    return emb


class FP32LayerNorm(nn.LayerNorm):
    """LayerNorm computed in fp32, output cast back (diffusers `FP32LayerNorm`)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        w = self.weight.float() if self.weight is not None else None
        b = self.bias.float() if self.bias is not None else None
        return F.layer_norm(x.float(), self.normalized_shape, w, b, self.eps).to(x.dtype)


class TimestepEmbedding(nn.Module):
    def __init__(self, in_dim: int, dim: int):
        super().__init__()
        self.linear_1 = nn.Linear(in_dim, dim)
        self.act = nn.SiLU()
        self.linear_2 = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.linear_2(self.act(self.linear_1(x)))


class TextProjection(nn.Module):
    """diffusers `PixArtAlphaTextProjection(act_fn="gelu_tanh")`."""

    def __init__(self, in_dim: int, dim: int):
        super().__init__()
        self.linear_1 = nn.Linear(in_dim, dim)
        self.act_1 = nn.GELU(approximate="tanh")
        self.linear_2 = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.linear_2(self.act_1(self.linear_1(x)))


class GELUProj(nn.Module):
    def __init__(self, dim_in: int, dim_out: int):
        super().__init__()
        self.proj = nn.Linear(dim_in, dim_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.gelu(self.proj(x), approximate="tanh")


class FeedForward(nn.Module):
    """diffusers `FeedForward(activation_fn="gelu-approximate")`: keys `net.0.proj`, `net.2`."""

    def __init__(self, dim: int, inner_dim: int):
        super().__init__()
        self.net = nn.ModuleList([GELUProj(dim, inner_dim), nn.Dropout(0.0), nn.Linear(inner_dim, dim)])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for layer in self.net:
            x = layer(x)
        return x


class Attention(nn.Module):
    """Projections of one attention layer (keys as diffusers `WanAttention`).

    `query_dim` is the width of the tokens that ask, `kv_dim` the width of the tokens that answer
    (the context for cross-attention), `inner_dim` = heads x head_dim is the shared head space.
    """

    def __init__(self, query_dim: int, kv_dim: int, inner_dim: int, heads: int, eps: float):
        super().__init__()
        self.heads = heads
        self.to_q = nn.Linear(query_dim, inner_dim)
        self.to_k = nn.Linear(kv_dim, inner_dim)
        self.to_v = nn.Linear(kv_dim, inner_dim)
        self.to_out = nn.ModuleList([nn.Linear(inner_dim, query_dim), nn.Dropout(0.0)])
        self.norm_q = nn.RMSNorm(inner_dim, eps=eps, elementwise_affine=True)
        self.norm_k = nn.RMSNorm(inner_dim, eps=eps, elementwise_affine=True)

    def split_heads(self, x: torch.Tensor) -> torch.Tensor:  # (B, L, H*d) -> (B, H, L, d)
        return x.unflatten(2, (self.heads, -1)).transpose(1, 2)

    def q(self, x: torch.Tensor, rope=None) -> torch.Tensor:
        q = self.split_heads(self.norm_q(self.to_q(x)))
        return apply_rope(q, rope) if rope is not None else q

    def kv(self, x: torch.Tensor, rope=None) -> tuple[torch.Tensor, torch.Tensor]:
        k = self.split_heads(self.norm_k(self.to_k(x)))
        v = self.split_heads(self.to_v(x))
        return (apply_rope(k, rope) if rope is not None else k), v

    def out(self, o: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:  # (B, H, L, d) -> (B, L, query_dim)
        return self.to_out[0](o.transpose(1, 2).flatten(2).to(dtype))


def attend(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Unmasked scaled-dot-product attention over (B, H, L, d) tensors."""
    return F.scaled_dot_product_attention(q, k, v)


def apply_rope(x: torch.Tensor, rope: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
    """Interleaved rotary embedding. x (B, H, L, d); cos/sin (L, d) with each frequency repeated twice."""
    cos, sin = rope
    x1, x2 = x.unflatten(-1, (-1, 2)).unbind(-1)  # (B, H, L, d/2) each
    c, s = cos[..., 0::2], sin[..., 1::2]
    out = torch.stack([x1 * c - x2 * s, x1 * s + x2 * c], dim=-1).flatten(-2)
    return out.type_as(x)


class WanRope(nn.Module):
    """3D RoPE tables of Wan (t/h/w split of the head dim), as non-persistent buffers."""

    def __init__(self, head_dim: int, max_seq_len: int, theta: float = 10000.0):
        super().__init__()
        self.h_dim = self.w_dim = 2 * (head_dim // 6)
        self.t_dim = head_dim - 2 * self.h_dim
        self.max_seq_len, self.theta = max_seq_len, theta
        cos, sin = self._tables(None)  # default device: meta inside `with torch.device("meta")`
        self.register_buffer("freqs_cos", cos, persistent=False)
        self.register_buffer("freqs_sin", sin, persistent=False)

    def _tables(self, device) -> tuple[torch.Tensor, torch.Tensor]:
        coss, sins = [], []
        pos = torch.arange(self.max_seq_len, dtype=torch.float64, device=device)
        for dim in (self.t_dim, self.h_dim, self.w_dim):
            freqs = 1.0 / (self.theta ** (torch.arange(0, dim, 2, dtype=torch.float64, device=device)[: dim // 2] / dim))
            ang = torch.outer(pos, freqs)  # (S, dim/2)
            coss.append(ang.cos().repeat_interleave(2, dim=1).float())
            sins.append(ang.sin().repeat_interleave(2, dim=1).float())
        return torch.cat(coss, dim=1), torch.cat(sins, dim=1)

    def reset_buffers(self) -> None:
        """Recompute the tables in place (after `to_empty` from the meta device)."""
        cos, sin = self._tables(self.freqs_cos.device)
        self.freqs_cos, self.freqs_sin = cos, sin

    def grid(self, frames: torch.Tensor | range, h: int, w: int) -> tuple[torch.Tensor, torch.Tensor]:
        """RoPE for tokens of latent frames `frames` (frame indices) on an h x w patch grid -> (F*h*w, d)."""
        fidx = torch.as_tensor(list(frames), device=self.freqs_cos.device)
        out = []
        for table in (self.freqs_cos, self.freqs_sin):
            t_tab, h_tab, w_tab = table.split([self.t_dim, self.h_dim, self.w_dim], dim=1)
            nf = len(fidx)
            ft = t_tab[fidx].view(nf, 1, 1, -1).expand(nf, h, w, -1)
            fh = h_tab[:h].view(1, h, 1, -1).expand(nf, h, w, -1)
            fw = w_tab[:w].view(1, 1, w, -1).expand(nf, h, w, -1)
            out.append(torch.cat([ft, fh, fw], dim=-1).reshape(nf * h * w, -1))
        return out[0], out[1]


def modulation(table: torch.Tensor, proj: torch.Tensor, n: int) -> list[torch.Tensor]:
    """Split `table (1, n, D) + proj (B, L|1, n, D)` (fp32) into n tensors of shape (B, L|1, D)."""
    return list((table.unsqueeze(0).float() + proj.float()).unbind(dim=2))
