"""Frozen Wan2.2 VAE (diffusers ``AutoencoderKLWan``): uint8 RGB clips <-> normalised 48-channel latents.

``load_vae(spec)``:
  * ``"debug"``  - a tiny random VAE, seeded and deterministic, with the Wan2.2 layout (is_residual, 12 in/out
    channels = 3 RGB x 2x2 patch, z_dim 48, 16x spatial / 4x temporal compression, 48-long latents_mean/std),
    so shapes equal the real one's. Built under a forked RNG (the caller's global RNG is untouched).
  * a local diffusers folder (the Wan2.2-TI2V-5B-Diffusers root with a ``vae/`` subfolder, or the vae folder
    itself) - loaded with ``local_files_only=True``; the hub is never reached.

Conventions (as the Wan pipelines use them):
  * pixels uint8 [0, 255] -> float [-1, 1]; clips are ``1 + 4k`` frames -> ``1 + k`` latent frames. The VAE is
    causal: latent 0 depends on frame 0 only, so encoding a window's clip with the current frame first gives
    exactly the current-frame latent that deployment computes from one frame.
  * latents are normalised ``(mode - latents_mean) / latents_std`` (the posterior mode, no sampling).

Identity (``vae_identity(spec)``, ``WanVAE.identity()``): what a dataset records about the VAE its latents come
from, read from the config alone (no weights): kind (``debug`` | ``wan2.2`` = the official Wan2.2 layout and
latent statistics | ``other``), a sha256 of the config, z_dim, spatial / temporal compression, latents_mean/std.
Training compares it with what the world expert expects (``training.compat``).
"""
from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, dataclass

import numpy as np
import torch

Z_DIM = 48

# The official Wan2.2 (TI2V-5B) VAE: latent statistics of Wan2.2-TI2V-5B-Diffusers/vae/config.json (the same 48
# numbers appear in the Wan2.2 reference code and every port of it) and its architecture fields.
WAN22_LATENTS_MEAN = (
    -0.2289, -0.0052, -0.1323, -0.2339, -0.2799, 0.0174, 0.1838, 0.1557,
    -0.1382, 0.0542, 0.2813, 0.0891, 0.1570, -0.0098, 0.0375, -0.1825,
    -0.2246, -0.1207, -0.0698, 0.5109, 0.2665, -0.2108, -0.2158, 0.2502,
    -0.2055, -0.0322, 0.1109, 0.1567, -0.0729, 0.0899, -0.2799, -0.1230,
    -0.0313, -0.1649, 0.0117, 0.0723, -0.2839, -0.2083, -0.0520, 0.3748,
    0.0152, 0.1957, 0.1433, -0.2944, 0.3573, -0.0548, -0.1681, -0.0667,
)
WAN22_LATENTS_STD = (
    0.4765, 1.0364, 0.4514, 1.1677, 0.5313, 0.4990, 0.4818, 0.5013,
    0.8158, 1.0344, 0.5894, 1.0901, 0.6885, 0.6165, 0.8454, 0.4978,
    0.5759, 0.3523, 0.7135, 0.6804, 0.5833, 1.4146, 0.8986, 0.5659,
    0.7069, 0.5338, 0.4889, 0.4917, 0.4069, 0.4999, 0.6866, 0.4093,
    0.5709, 0.6065, 0.6415, 0.4944, 0.5726, 1.2042, 0.5458, 1.6887,
    0.3971, 1.0600, 0.3943, 0.5537, 0.5444, 0.4089, 0.7468, 0.7744,
)
WAN22_ARCH = {"z_dim": 48, "base_dim": 160, "is_residual": True, "patch_size": 2, "scale_factor_spatial": 16,
              "scale_factor_temporal": 4}


@dataclass
class DebugVAEConfig:
    base_dim: int = 8
    num_res_blocks: int = 1
    seed: int = 0

    def __post_init__(self):
        if self.base_dim < 4 or self.base_dim % 4:
            raise ValueError(f"debug VAE base_dim must be a multiple of 4 and >= 4, got {self.base_dim}")
        if self.num_res_blocks < 1:
            raise ValueError("debug VAE num_res_blocks must be >= 1")


def _debug_kwargs(cfg: DebugVAEConfig) -> dict:
    """Constructor arguments of the debug VAE (its latent statistics drawn from a private generator)."""
    g = torch.Generator().manual_seed(cfg.seed + 1)
    mean = (torch.randn(Z_DIM, generator=g) * 0.05).tolist()
    std = (0.1 + 0.1 * torch.rand(Z_DIM, generator=g)).tolist()  # tiny random VAE latents have std ~0.15
    return dict(base_dim=cfg.base_dim, decoder_base_dim=cfg.base_dim, z_dim=Z_DIM, dim_mult=[1, 2, 4, 4],
                num_res_blocks=cfg.num_res_blocks, temperal_downsample=[False, True, True], is_residual=True,
                in_channels=12, out_channels=12, patch_size=2, scale_factor_spatial=16, scale_factor_temporal=4,
                latents_mean=mean, latents_std=std)


def _debug_model(cfg: DebugVAEConfig):
    from diffusers import AutoencoderKLWan

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)
        model = AutoencoderKLWan(**_debug_kwargs(cfg))
    return model


def config_sha256(cfg: dict) -> str:
    """sha256 of a config dict without its bookkeeping keys (``_class_name``, ``_diffusers_version``, ...)."""
    clean = {k: v for k, v in cfg.items() if not k.startswith("_")}
    return hashlib.sha256(json.dumps(clean, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def vae_config_file(path: str) -> str:
    """The VAE config.json of a local folder (the pipeline root with vae/, or the vae folder itself)."""
    sub = os.path.join(path, "vae", "config.json")
    return sub if os.path.isfile(sub) else os.path.join(path, "config.json")


def _is_wan22(cfg: dict) -> bool:
    if any(cfg.get(k) != v for k, v in WAN22_ARCH.items()):
        return False
    return [round(float(x), 4) for x in cfg.get("latents_mean") or []] == list(WAN22_LATENTS_MEAN) and \
        [round(float(x), 4) for x in cfg.get("latents_std") or []] == list(WAN22_LATENTS_STD)


def identity_from_config(cfg: dict, spec: str, kind: str | None = None) -> dict:
    """The identity record of a VAE config (see the module docstring)."""
    return {"spec": spec, "kind": kind or ("wan2.2" if _is_wan22(cfg) else "other"),
            "config_sha256": config_sha256(cfg), "z_dim": int(cfg["z_dim"]),
            "spatial": int(cfg.get("scale_factor_spatial") or 8),
            "temporal": int(cfg.get("scale_factor_temporal") or 4),
            "latents_mean": [float(x) for x in cfg["latents_mean"]],
            "latents_std": [float(x) for x in cfg["latents_std"]]}


def vae_identity(spec: str, debug: DebugVAEConfig | None = None) -> dict:
    """Identity of the VAE ``load_vae(spec)`` would load, from its config only (no weights are read)."""
    if spec == "debug":
        cfg = debug or DebugVAEConfig()
        ident = identity_from_config(_debug_kwargs(cfg), "debug", kind="debug")
        ident["debug_config"] = asdict(cfg)
        return ident
    path = vae_config_file(spec)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"VAE spec {spec!r}: expected 'debug' or a local diffusers folder; no {path}")
    from mobilewam.runtime.files import read_json_file

    return identity_from_config(read_json_file(path), os.path.abspath(spec))


def describe_vae(ident: dict) -> str:
    """One phrase for messages: 'debug VAE' / 'Wan2.2 VAE /path (config 1a2b3c4d)'."""
    if ident.get("kind") == "debug":
        return "the debug VAE (random weights)"
    name = {"wan2.2": "Wan2.2 VAE", "other": "VAE"}.get(ident.get("kind"), "VAE of unknown identity")
    sha = ident.get("config_sha256")
    return f"{name} {ident.get('spec', '?')}" + (f" (config {sha[:12]})" if sha else "")


def _pretrained_model(path: str, dtype: torch.dtype):
    from diffusers import AutoencoderKLWan

    if not os.path.isdir(path):
        raise FileNotFoundError(f"VAE spec {path!r}: expected 'debug' or a local diffusers folder; no such folder")
    sub = "vae" if os.path.isdir(os.path.join(path, "vae")) else None
    cfg_file = os.path.join(path, sub or "", "config.json")
    if not os.path.isfile(cfg_file):
        raise FileNotFoundError(f"VAE folder {path!r} has no {'vae/' if sub else ''}config.json")
    return AutoencoderKLWan.from_pretrained(path, subfolder=sub, local_files_only=True, torch_dtype=dtype)


class WanVAE:
    """Frozen, eval-mode wrapper. ``encode``/``decode`` take and give numpy arrays (batch first)."""

    def __init__(self, model, spec: str, device: str | torch.device = "cpu", dtype: torch.dtype = torch.float32,
                 debug: DebugVAEConfig | None = None):
        if model.dtype != dtype:
            model = model.to(dtype=dtype)
        self.model = model.to(device=device).eval().requires_grad_(False)
        self.spec, self.device, self.dtype = spec, torch.device(device), dtype
        self.debug_cfg = debug or (DebugVAEConfig() if spec == "debug" else None)
        cfg = model.config
        self.z_dim = int(cfg.z_dim)
        self.spatial = int(cfg.scale_factor_spatial or 8)
        self.temporal = int(cfg.scale_factor_temporal or 4)
        if len(cfg.latents_mean) != self.z_dim or len(cfg.latents_std) != self.z_dim:
            raise ValueError(f"VAE {spec}: latents_mean/std must have z_dim={self.z_dim} entries")
        shape = (1, self.z_dim, 1, 1, 1)
        self._mean = torch.tensor(cfg.latents_mean, dtype=torch.float32, device=self.device).view(shape)
        self._std = torch.tensor(cfg.latents_std, dtype=torch.float32, device=self.device).view(shape)

    def identity(self) -> dict:
        """What a dataset records about this VAE (``vae_identity``)."""
        return vae_identity(self.spec, self.debug_cfg)

    def latent_shape(self, t: int, h: int, w: int) -> tuple[int, int, int, int]:
        self._check(t, h, w)
        return (self.z_dim, 1 + (t - 1) // self.temporal, h // self.spatial, w // self.spatial)

    def _check(self, t: int, h: int, w: int) -> None:
        if t < 1 or (t - 1) % self.temporal:
            raise ValueError(f"VAE clip must have 1 + {self.temporal}k frames, got T={t} "
                             f"(the VAE would silently drop the extra frames)")
        if h % self.spatial or w % self.spatial:
            raise ValueError(f"VAE frame size {h}x{w} must be a multiple of {self.spatial} in both dimensions")

    @torch.no_grad()
    def encode(self, frames: np.ndarray) -> np.ndarray:
        """frames uint8 (B, T, H, W, 3), T = 1 + 4k -> normalised latents float32 (B, 48, 1 + k, H/16, W/16)."""
        frames = np.asarray(frames)
        if frames.dtype != np.uint8 or frames.ndim != 5 or frames.shape[-1] != 3:
            raise ValueError(f"VAE.encode wants uint8 (B, T, H, W, 3), got {frames.dtype} {frames.shape}")
        _, t, h, w, _ = frames.shape
        self._check(t, h, w)
        x = torch.from_numpy(np.ascontiguousarray(frames)).to(self.device)
        x = x.permute(0, 4, 1, 2, 3).to(self.dtype) / 127.5 - 1.0  # (B, 3, T, H, W) in [-1, 1]
        mode = self.model.encode(x).latent_dist.mode().float()  # (B, z, 1 + k, h, w)
        return ((mode - self._mean) / self._std).cpu().numpy()

    @torch.no_grad()
    def decode(self, latents: np.ndarray) -> np.ndarray:
        """normalised latents (B, 48, t, h, w) -> uint8 frames (B, 1 + 4(t - 1), 16h, 16w, 3)."""
        z = torch.as_tensor(np.asarray(latents), dtype=torch.float32, device=self.device)
        if z.ndim != 5 or z.shape[1] != self.z_dim:
            raise ValueError(f"VAE.decode wants (B, {self.z_dim}, t, h, w) latents, got {tuple(z.shape)}")
        z = (z * self._std + self._mean).to(self.dtype)
        x = self.model.decode(z).sample.float()  # (B, 3, T, H, W) in [-1, 1]
        x = ((x.clamp(-1, 1) + 1.0) * 127.5).round().to(torch.uint8)
        return x.permute(0, 2, 3, 4, 1).cpu().numpy()

    def __repr__(self) -> str:
        return f"WanVAE(spec={self.spec!r}, z_dim={self.z_dim}, device={self.device}, dtype={self.dtype})"


def load_vae(spec: str, *, device: str | torch.device = "cpu", dtype: torch.dtype = torch.float32,
             debug: DebugVAEConfig | None = None) -> WanVAE:
    """``"debug"`` (tiny random seeded) or a local diffusers folder path; see the module docstring."""
    if not isinstance(spec, str) or not spec:
        raise ValueError(f"VAE spec must be 'debug' or a local folder path, got {spec!r}")
    if spec == "debug":
        debug = debug or DebugVAEConfig()
        return WanVAE(_debug_model(debug), "debug", device, dtype, debug=debug)
    return WanVAE(_pretrained_model(spec, dtype), os.path.abspath(spec), device, dtype)
