"""Loading official Wan2.2 weights (diffusers format) into the world expert.

A diffusers folder holds `config.json` and either `diffusion_pytorch_model.safetensors` or shards listed in
`diffusion_pytorch_model.safetensors.index.json` (optionally under a `transformer/` subfolder, as in a full
pipeline folder). Keys are used unchanged: the world expert's parameter names equal diffusers'.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import torch
from safetensors import safe_open

from mobilewam.config import ModelConfig, WorldConfig

WEIGHTS_NAME = "diffusion_pytorch_model.safetensors"
INDEX_NAME = WEIGHTS_NAME + ".index.json"
IGNORED_KEYS = ("norm_added_q",)  # diffusers ignores these on load too


def transformer_dir(path: str | os.PathLike) -> Path:
    p = Path(path)
    if (p / "transformer" / "config.json").is_file():
        return p / "transformer"
    if (p / "config.json").is_file():
        return p
    raise FileNotFoundError(f"{p}: no config.json (expected a diffusers WanTransformer3DModel folder or a "
                            f"pipeline folder with transformer/)")


def read_world_config(path: str | os.PathLike) -> WorldConfig:
    d = transformer_dir(path)
    try:
        cfg = json.loads((d / "config.json").read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{d / 'config.json'}: invalid JSON ({e})") from None
    cls = cfg.get("_class_name")
    if cls not in (None, "WanTransformer3DModel"):
        raise ValueError(f"{d / 'config.json'}: _class_name is {cls!r}, expected 'WanTransformer3DModel'")
    return WorldConfig.from_diffusers(cfg)


def weight_files(path: str | os.PathLike) -> list[Path]:
    d = transformer_dir(path)
    if (d / INDEX_NAME).is_file():
        index = json.loads((d / INDEX_NAME).read_text())
        files = sorted(set(index["weight_map"].values()))
        missing = [f for f in files if not (d / f).is_file()]
        if missing:
            raise FileNotFoundError(f"{d}: shards listed in {INDEX_NAME} are missing: {missing[:3]}")
        return [d / f for f in files]
    if (d / WEIGHTS_NAME).is_file():
        return [d / WEIGHTS_NAME]
    raise FileNotFoundError(f"{d}: neither {WEIGHTS_NAME} nor {INDEX_NAME}")


def load_world_state(path: str | os.PathLike, device="cpu", dtype: torch.dtype | None = None) -> dict:
    """All world-expert tensors of a diffusers folder (keys unchanged, ignored keys dropped)."""
    state = {}
    for f in weight_files(path):
        with safe_open(str(f), framework="pt", device=str(device)) as fh:
            for k in fh.keys():
                if any(ig in k for ig in IGNORED_KEYS):
                    continue
                t = fh.get_tensor(k)
                state[k] = t.to(dtype) if dtype is not None else t
    return state


def model_config_from_wan(path: str | os.PathLike, base: ModelConfig) -> ModelConfig:
    """`base` with its world expert replaced by the folder's config."""
    d = base.to_dict()
    d["world"] = read_world_config(path).__dict__
    return ModelConfig.from_dict(d)


def build_from_wan(path: str | os.PathLike, base: ModelConfig, device="cpu", dtype=torch.float32, seed: int = 0):
    """MobileWAM whose world expert holds the official weights (action expert and CoF freshly initialised)."""
    from mobilewam.model.mobilewam import build_model

    cfg = model_config_from_wan(path, base)
    return build_model(cfg, device=device, dtype=dtype, world_state=load_world_state(path, device), seed=seed)
