"""Deployment policy: observation -> action chunk, behind a small `BasePolicy.infer` interface.

One cycle: composite head | wrist -> frozen VAE encodes the current frame (1 latent frame) -> one backbone
pass fills the per-layer K/V cache (instruction K/V cached across cycles) -> `denoise_steps` Euler steps of the
action expert against the cache -> un-normalise -> the first H actions. CoF and future video never exist here.
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from mobilewam.deploy_checkpoint import load_deploy_model
from mobilewam.frames import VAE_STRIDE
from mobilewam.model.flow import euler_sample
from mobilewam.model.action import KVBuffer
from mobilewam.model.mobilewam import KVCache, MobileWAM, TextCache
from mobilewam.normalize import Normalizer
from mobilewam.types import Observation


@dataclass
class PolicyOutput:
    actions: np.ndarray  # (H, d_a) float32, robot units: the chunk to execute
    timing_ms: dict[str, float] = field(default_factory=dict)
    extra: dict = field(default_factory=dict)


class BasePolicy:
    metadata: dict = {}

    def infer(self, obs: Observation, *, seed: int | None = None) -> PolicyOutput:
        raise NotImplementedError

    def infer_batch(self, obs: list[Observation], *, seeds: list[int | None] | None = None) -> list[PolicyOutput]:
        seeds = seeds or [None] * len(obs)
        return [self.infer(o, seed=s) for o, s in zip(obs, seeds)]


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


class MobileWAMPolicy(BasePolicy):
    def __init__(self, model: MobileWAM, norm: Normalizer, vae, text_encoder, image_hw: tuple[int, int],
                 device="cpu", text_cache_size: int = 64, cuda_graphs: bool = True):
        self.model, self.norm, self.vae, self.text_encoder = model.eval(), norm, vae, text_encoder
        self.cfg = model.cfg
        self.image_hw = tuple(image_hw)
        self.device = torch.device(device)
        self.dtype = model.world.patch_embedding.weight.dtype
        self._text: dict[str, TextCache] = {}
        self._text_cache_size = text_cache_size
        # CUDA: the 20-step denoising loop is captured once per batch size as one graph (~10k launches -> 1)
        self.cuda_graphs = cuda_graphs and self.device.type == "cuda"
        self._graphs: dict[int, _GraphedDenoiser] = {}
        a = self.cfg.action
        self.metadata = {"action_dim": a.action_dim, "state_dim": a.state_dim, "horizon": a.horizon,
                         "image_hw": list(self.image_hw), "preset": self.cfg.name,
                         "denoise_steps": self.cfg.denoise_steps, "action_tokens": self.cfg.action_tokens}

    @classmethod
    def from_checkpoint(cls, path, device="cpu", dtype: torch.dtype | None = None,
                        cuda_graphs: bool = True, compile: bool = False) -> "MobileWAMPolicy":
        """`compile=True` wraps the action-expert step in torch.compile (Inductor) before any graph capture."""
        from mobilewam.text import load_text_encoder
        from mobilewam.vae import load_vae

        dtype = dtype or torch.float32
        model, meta = load_deploy_model(path, device=device, dtype=dtype)
        vae = load_vae(meta["vae"], device=device)
        # encode the whole prompt (as the dataset writers do), then cut to text_len in text_embedding: cutting the
        # tokens first would change every embedding of a bidirectional encoder (a train / deploy mismatch)
        text = load_text_encoder(meta["text_encoder"], device=device)
        if text.dim != model.cfg.world.text_dim:
            raise ValueError(f"{path}: text encoder {meta['text_encoder']} gives dim {text.dim}, the model "
                             f"expects {model.cfg.world.text_dim}")
        if vae.z_dim != model.cfg.world.in_channels or vae.spatial != VAE_STRIDE:
            raise ValueError(f"{path}: VAE {meta['vae']} gives {vae.z_dim} latent channels at {vae.spatial}x "
                             f"compression, the model expects {model.cfg.world.in_channels} at {VAE_STRIDE}x")
        if compile:
            model.action_velocity = torch.compile(model.action_velocity, dynamic=False)
        policy = cls(model, Normalizer.from_dict(meta["norm"]), vae, text, meta["image_hw"], device,
                     cuda_graphs=cuda_graphs)
        policy.metadata["state_layout"] = (meta.get("profile") or {}).get("state_layout")  # None: not recorded
        return policy

    # ---- pieces ---------------------------------------------------------------------------------------
    def text_embedding(self, instruction: str) -> torch.Tensor:
        """(1, text_len, text_dim): encoder output cut to its real length, zero padded (Wan convention)."""
        emb = self.text_encoder.encode([instruction])[0][: self.cfg.text_len]
        out = torch.zeros(1, self.cfg.text_len, self.cfg.world.text_dim, dtype=self.dtype, device=self.device)
        out[0, : len(emb)] = torch.as_tensor(emb, dtype=self.dtype, device=self.device)
        return out

    def text_cache(self, instruction: str) -> TextCache:
        tc = self._text.get(instruction)
        if tc is None:
            if len(self._text) >= self._text_cache_size:
                self._text.pop(next(iter(self._text)))
            tc = self._text[instruction] = self.model.text_cache(self.text_embedding(instruction))
        return tc

    def encode_frames(self, obs: list[Observation]) -> torch.Tensor:
        from mobilewam.frames import composite

        frames = np.stack([composite(o.head_rgb, o.wrist_rgb, self.image_hw) for o in obs])[:, None]
        lat = self.vae.encode(frames)  # (B, 48, 1, h, w)
        return torch.as_tensor(lat, dtype=self.dtype, device=self.device)

    def _check(self, o: Observation) -> None:
        if o.state.shape != (self.cfg.action.state_dim,):
            raise ValueError(f"state has shape {o.state.shape}, the policy expects ({self.cfg.action.state_dim},)")

    # ---- inference ------------------------------------------------------------------------------------
    @torch.no_grad()
    def infer_batch(self, obs: list[Observation], *, seeds: list[int | None] | None = None) -> list[PolicyOutput]:
        """Batched cycle (observations may carry different instructions)."""
        for o in obs:
            self._check(o)
        B, cfg = len(obs), self.cfg
        seeds = seeds or [None] * B
        t0 = time.perf_counter()
        cur = self.encode_frames(obs)
        _sync(self.device)
        t1 = time.perf_counter()
        tcs = [self.text_cache(o.instruction) for o in obs]
        tc = tcs[0] if B == 1 else TextCache(
            torch.cat([t.text for t in tcs]),
            [tuple(torch.cat([t.world_kv[l][i] for t in tcs]) for i in (0, 1)) for l in range(len(tcs[0].world_kv))],
            [[tuple(torch.cat([t.action_kv[g][l][i] for t in tcs]) for i in (0, 1))
              for l in range(len(tcs[0].action_kv[g]))] for g in range(len(tcs[0].action_kv))])
        state = torch.as_tensor(np.stack([self.norm.norm_state(o.state) for o in obs]), device=self.device)
        cache = self.model.prefill(cur, tc, state)
        _sync(self.device)
        t2 = time.perf_counter()
        noise = torch.stack([
            torch.randn(cfg.action_tokens, cfg.action.action_dim,
                        generator=torch.Generator().manual_seed(int(s)) if s is not None else None)
            for s in seeds]).to(self.device, self.dtype) * cfg.sample_temperature
        x = self.denoise(cache, noise)
        _sync(self.device)
        t3 = time.perf_counter()
        acts = self.norm.unnorm_actions(x.float().cpu().numpy())[:, : cfg.action.horizon]  # first chunk
        timing = {"encode": (t1 - t0) * 1e3, "backbone": (t2 - t1) * 1e3, "denoise": (t3 - t2) * 1e3,
                  "total": (time.perf_counter() - t0) * 1e3}
        return [PolicyOutput(acts[b], dict(timing)) for b in range(B)]

    def infer(self, obs: Observation, *, seed: int | None = None) -> PolicyOutput:
        return self.infer_batch([obs], seeds=[seed])[0]

    def denoise(self, cache: KVCache, noise: torch.Tensor) -> torch.Tensor:
        """`denoise_steps` Euler steps of the action expert against the cache (a CUDA graph on GPUs)."""
        if self.cuda_graphs:
            B = noise.shape[0]
            if B not in self._graphs:
                self._graphs[B] = _GraphedDenoiser(self, cache, noise)
            return self._graphs[B](cache, noise)
        cfg = self.cfg
        return euler_sample(lambda x, t: self.model.action_velocity(cache, x, t), noise, cfg.denoise_steps,
                            cfg.sample_shift)


class _GraphedDenoiser:
    """The whole denoising loop captured as one CUDA graph over static cache / noise buffers."""

    def __init__(self, policy: MobileWAMPolicy, cache: KVCache, noise: torch.Tensor):
        model, cfg = policy.model, policy.cfg
        def clone(kv):
            return kv.clone() if isinstance(kv, KVBuffer) else tuple(t.clone() for t in kv)

        self.cache = KVCache([clone(kv) for kv in cache.video_kv], [[clone(kv) for kv in g] for g in cache.ctx_kv],
                             None if cache.state is None else cache.state.clone())
        self.noise = noise.clone()

        def loop():
            return euler_sample(lambda x, t: model.action_velocity(self.cache, x, t), self.noise,
                                cfg.denoise_steps, cfg.sample_shift)

        side = torch.cuda.Stream()
        side.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(side), torch.no_grad():
            for _ in range(2):  # warm-up outside the graph (allocator, lazy inits)
                loop()
        torch.cuda.current_stream().wait_stream(side)
        self.graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(self.graph), torch.no_grad():
            self.out = loop()

    def __call__(self, cache: KVCache, noise: torch.Tensor) -> torch.Tensor:
        for dst, src in zip(self.cache.video_kv, cache.video_kv):
            dst[0].copy_(src[0])  # the video part (a view into the buffer for KVBuffer)
            dst[1].copy_(src[1])
        for gd, gs in zip(self.cache.ctx_kv, cache.ctx_kv):
            for dst, src in zip(gd, gs):
                dst[0].copy_(src[0])
                dst[1].copy_(src[1])
        if cache.state is not None:
            self.cache.state.copy_(cache.state)
        self.noise.copy_(noise)
        self.graph.replay()
        return self.out.clone()


def load_policy(checkpoint: str | os.PathLike, device: str = "cpu", dtype: str | None = None, compile: bool = False):
    """MobileWAMPolicy.from_checkpoint with the server's fast-path flags (clear errors for bad paths)."""
    if not os.path.exists(checkpoint):
        raise FileNotFoundError(f"checkpoint {checkpoint} does not exist")
    if dtype is None and str(device).startswith("cuda"):
        dtype = "bfloat16"  # the GPU fast path; CPU keeps the policy's default (float32)
    return MobileWAMPolicy.from_checkpoint(checkpoint, device=device, dtype=getattr(torch, dtype) if dtype else None,
                                           compile=compile)
