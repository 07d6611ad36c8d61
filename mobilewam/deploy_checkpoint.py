"""Deployment checkpoints: one folder, written atomically.

  model.safetensors  the deployed weights (world expert without its video head, proprio projection, action
                     expert(s)); no Chain-of-Foresight and no future-video parameters
  config.json        {"format": "mobilewam-deploy", "version", "model": ModelConfig, "norm": Normalizer,
                      "vae": spec, "text_encoder": spec, "image_hw": [H, W], "profile": {...} | null,
                      "extra": {...}}
                     ``profile`` is the training dataset's robot profile (what the action / state vectors hold,
                     e.g. ``state_layout``), so a client builds the observations the policy was trained on
"""
from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from mobilewam.config import ModelConfig, get_preset
from mobilewam.frames import VAE_STRIDE
from mobilewam.normalize import Normalizer, Stats

FORMAT, VERSION = "mobilewam-deploy", 1


def image_hw_for(cfg: ModelConfig) -> tuple[int, int]:
    """Composite frame size the VAE turns into the model's latent grid (16x spatial compression)."""
    return cfg.latent_hw[0] * VAE_STRIDE, cfg.latent_hw[1] * VAE_STRIDE


DEPLOY_FILES = {"config.json", "model.safetensors"}


def check_replaceable(out: Path) -> None:
    """``out`` may be (re)written: absent, an empty folder, or a deployment checkpoint (which it replaces whole);
    anything else - a run folder, a folder of other files - is refused before a byte is written."""
    if not out.exists():
        return
    if not out.is_dir():
        raise FileExistsError(f"{out} exists and is a file, not a deployment checkpoint folder")
    names = {p.name for p in out.iterdir()}
    if not names:
        return
    ours = names <= DEPLOY_FILES and "config.json" in names
    if ours:
        try:
            ours = json.loads((out / "config.json").read_text()).get("format") == FORMAT
        except (OSError, ValueError, AttributeError):
            ours = False
    if not ours:
        shown = ", ".join(sorted(names)[:5]) + (", ..." if len(names) > 5 else "")
        raise FileExistsError(f"{out} exists and is not a deployment checkpoint (it holds {shown}): refusing to "
                              f"replace it; give a new or empty folder")


def save_deploy(out_dir: str | os.PathLike, state: dict[str, torch.Tensor], cfg: ModelConfig, norm: Normalizer,
                vae: str, text_encoder: str, extra: dict | None = None, profile: dict | None = None) -> Path:
    out = Path(out_dir)
    check_replaceable(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    bad = [k for k in state if k.startswith(("cof.", "world.proj_out.", "world.scale_shift_table"))]
    if bad:
        raise ValueError(f"deployment state dict must not hold training-only parameters: {bad[:3]}")
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        save_file({k: v.detach().contiguous().cpu() for k, v in state.items()}, str(tmp / "model.safetensors"))
        meta = {"format": FORMAT, "version": VERSION, "model": cfg.to_dict(), "norm": norm.to_dict(),
                "vae": vae, "text_encoder": text_encoder, "image_hw": list(image_hw_for(cfg)),
                "profile": profile, "extra": extra or {}}
        (tmp / "config.json").write_text(json.dumps(meta, indent=1))
        if out.exists():
            shutil.rmtree(out)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def load_deploy_meta(path: str | os.PathLike) -> dict:
    p = Path(path)
    cfg_file = p / "config.json"
    if not cfg_file.is_file():
        raise FileNotFoundError(f"{p}: not a MobileWAM deployment checkpoint (no config.json)")
    try:
        meta = json.loads(cfg_file.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{cfg_file}: invalid JSON ({e})") from None
    if meta.get("format") != FORMAT:
        raise ValueError(f"{cfg_file}: format is {meta.get('format')!r}, expected {FORMAT!r}")
    if meta.get("version") != VERSION:
        raise ValueError(f"{cfg_file}: version {meta.get('version')} not supported (expected {VERSION})")
    if not (p / "model.safetensors").is_file():
        raise FileNotFoundError(f"{p}: model.safetensors missing")
    return meta


def _meta_model(path: str | os.PathLike, meta: dict):
    """The checkpoint's model built on the meta device (no memory) from its config.json."""
    from mobilewam.model.mobilewam import MobileWAM

    try:
        cfg = ModelConfig.from_dict(meta["model"])
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{Path(path) / 'config.json'}: its model config is invalid ({e})") from None
    with torch.device("meta"):
        return MobileWAM(cfg, deploy=True)


def _check_weights(path: str | os.PathLike, model) -> None:
    """model.safetensors against ``model``, from the file's header alone (no tensor is read): readable, the
    same keys, the same shapes; else one ValueError naming the file."""
    from safetensors import safe_open

    weights = Path(path) / "model.safetensors"
    want = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    try:
        with safe_open(str(weights), framework="pt") as f:
            have = {k: tuple(f.get_slice(k).get_shape()) for k in f.keys()}
    except Exception as e:  # safetensors' own errors (a truncated or foreign file)
        raise ValueError(f"{weights}: unreadable ({type(e).__name__}: {str(e)[:120]})") from None
    missing, unexpected = sorted(set(want) - set(have)), sorted(set(have) - set(want))
    if missing or unexpected:
        raise ValueError(f"{weights}: its tensors do not match config.json's model: missing {missing[:3]}, "
                         f"unexpected {unexpected[:3]}")
    wrong = [k for k in want if want[k] != have[k]]
    if wrong:
        raise ValueError(f"{weights}: {len(wrong)} tensors of other shapes than config.json's model gives (e.g. "
                         f"{wrong[0]} {list(have[wrong[0]])} vs {list(want[wrong[0]])})")


def check_deploy(path: str | os.PathLike) -> dict:
    """``load_deploy_meta`` + the weights checked against config.json without loading them (``_check_weights``
    on the model built on the meta device). Returns the meta."""
    meta = load_deploy_meta(path)
    _check_weights(path, _meta_model(path, meta))
    return meta


def load_deploy_model(path: str | os.PathLike, device="cpu", dtype=torch.float32):
    """-> (deployed MobileWAM, meta). The model holds exactly the checkpoint's keys (strict)."""
    meta = load_deploy_meta(path)
    model = _meta_model(path, meta)
    _check_weights(path, model)
    state = load_file(str(Path(path) / "model.safetensors"), device=str(device))
    model.load_state_dict(state, strict=True, assign=True)
    model.world.rope.freqs_cos = torch.empty(model.world.rope.freqs_cos.shape, device=device)
    model.world.rope.freqs_sin = torch.empty(model.world.rope.freqs_sin.shape, device=device)
    model.world.rope.reset_buffers()
    return model.to(device=device, dtype=dtype).eval(), meta


def write_random_checkpoint(out_dir, preset: str = "debug", seed: int = 0, **overrides) -> Path:
    """A randomly initialised deployment checkpoint (identity normalisation, debug VAE / text encoder)."""
    from mobilewam.model.mobilewam import build_model

    cfg = get_preset(preset, **overrides)
    model = build_model(cfg, seed=seed)
    norm = Normalizer(Stats.identity(cfg.action.action_dim), Stats.identity(cfg.action.state_dim))
    text = "debug" if cfg.world.text_dim == 32 else f"debug:{cfg.world.text_dim}"
    return save_deploy(out_dir, model.deploy_state_dict(), cfg, norm, vae="debug", text_encoder=text,
                       extra={"random": True, "seed": seed})
