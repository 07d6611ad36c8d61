"""Loading official Wan2.2 weights (diffusers format) into the world expert.

A diffusers folder holds `config.json` and either `diffusion_pytorch_model.safetensors` or shards listed in
`diffusion_pytorch_model.safetensors.index.json` (optionally under a `transformer/` subfolder, as in a full
pipeline folder). Keys are used unchanged: the world expert's parameter names equal diffusers'.

  * ``load_world_state(path)``: every tensor at once (the replicated / rank-0 routes);
  * ``WanFolder(path)``: tensors by rows of dim 0 (``safe_open(...).get_slice``, the file opened per read, so only
    the rows asked for are ever resident): what the sharded streaming init reads, each rank its own rows;
  * ``folder_record(path)``: what a run records about its init folder (config hash, files, the VAE its world
    expert expects: the folder's ``vae/`` when it has one, else the official Wan2.2 VAE);
  * ``write_random_wan(path, world)``: a random folder in the official layout (tests, benchmarks).
"""
from __future__ import annotations

import hashlib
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
    from mobilewam.runtime.files import read_json_file

    d = transformer_dir(path)
    cfg = read_json_file(d / "config.json")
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


class WanFolder:
    """Row-slice access to the world-expert tensors of a diffusers folder (an ``init_rule.RowSource``)."""

    def __init__(self, path: str | os.PathLike):
        self.path = transformer_dir(path)
        self._where: dict[str, Path] = {}
        self._shapes: dict[str, tuple[int, ...]] = {}
        for f in weight_files(path):
            with safe_open(str(f), framework="pt") as fh:
                for k in fh.keys():
                    if any(ig in k for ig in IGNORED_KEYS):
                        continue
                    if k in self._where:
                        raise ValueError(f"{f}: tensor {k!r} is also in {self._where[k]}")
                    self._where[k], self._shapes[k] = f, tuple(fh.get_slice(k).get_shape())

    def shapes(self) -> dict[str, tuple[int, ...]]:
        return dict(self._shapes)

    def rows(self, key: str, start: int, end: int) -> torch.Tensor:
        """Rows [start, end) of dim 0 of tensor `key`, in the file's dtype. The file is opened (memory-mapped)
        for this read only: unmapping it afterwards keeps the pages already read out of this process's RSS."""
        with safe_open(str(self._where[key]), framework="pt") as fh:
            return fh.get_slice(key)[start:end]


def expected_vae(path: str | os.PathLike) -> dict:
    """The VAE whose latents the folder's world expert was trained on: the identity of its pipeline's ``vae/``
    (beside ``transformer/``), else the official Wan2.2 VAE (``kind`` "wan2.2", by its layout and statistics)."""
    from mobilewam.vae import WAN22_ARCH, vae_identity

    p = Path(path)
    for root in (p, p.parent if p.name == "transformer" else None):
        if root is not None and (root / "vae" / "config.json").is_file():
            ident = vae_identity(str(root))
            return {**ident, "source": f"the VAE of {(root / 'vae').resolve()} (config {ident['config_sha256'][:12]})"}
    return {"kind": "wan2.2", "source": "the official Wan2.2 VAE (no vae/ beside the transformer)",
            "z_dim": WAN22_ARCH["z_dim"], "spatial": WAN22_ARCH["scale_factor_spatial"],
            "temporal": WAN22_ARCH["scale_factor_temporal"]}


def folder_record(path: str | os.PathLike) -> dict:
    """What a run records about its init folder: paths, config hash, weight files (names, bytes), expected VAE."""
    from mobilewam.vae import config_sha256

    from mobilewam.runtime.files import read_json_file

    d = transformer_dir(path)
    cfg = read_json_file(d / "config.json")
    files = [{"name": f.name, "bytes": f.stat().st_size} for f in weight_files(path)]
    index = d / INDEX_NAME
    return {"path": str(Path(path).resolve()), "transformer": str(d.resolve()), "config_sha256": config_sha256(cfg),
            "index_sha256": hashlib.sha256(index.read_bytes()).hexdigest() if index.is_file() else None,
            "files": files, "expects_vae": expected_vae(path)}


def write_random_wan(path: str | os.PathLike, world: WorldConfig, *, dtype: torch.dtype = torch.float32,
                     max_shard_size: str | int = "5GB", seed: int = 0, std: float = 0.02) -> Path:
    """A random ``WanTransformer3DModel`` folder with `world`'s config (config.json + sharded safetensors +
    index, diffusers' names), written one tensor at a time from the meta model's shapes: for folders too big
    to build as a real module here (benchmarks). Tiny folders in tests use ``save_pretrained`` itself."""
    from diffusers import WanTransformer3DModel
    from huggingface_hub import save_torch_state_dict

    kw = {k: (list(v) if isinstance(v, tuple) else v) for k, v in world.__dict__.items()}
    with torch.device("meta"):
        meta = WanTransformer3DModel(**kw)
    out = Path(path)
    out.mkdir(parents=True, exist_ok=True)
    g, bound = torch.Generator().manual_seed(seed), std * 3 ** 0.5  # uniform with standard deviation `std`
    state = {k: torch.empty(v.shape, dtype=dtype).uniform_(-bound, bound, generator=g)
             for k, v in meta.state_dict().items()}
    save_torch_state_dict(state, out, filename_pattern="diffusion_pytorch_model{suffix}.safetensors",
                          max_shard_size=max_shard_size)
    meta.save_config(out)
    return out
