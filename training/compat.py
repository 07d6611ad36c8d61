"""Does this dataset fit this model? Checked before the first step, by ``training.run.prepare_run`` (the driver)
and again by every rank (``training.loop``), with one error that names both sides.

The model side: the world expert's input channels and text width (``TrainConfig.model.world``), the 16x / 4x
compression the token layout assumes (``mobilewam.frames``), and, for a pretrained world expert
(``TrainConfig.init_world``), the VAE it was trained with (``mobilewam.weights.expected_vae``: the folder's own
``vae/``, else the official Wan2.2 VAE) and a real (not debug) text encoder. The data side: the manifest's
identities (``pipeline.manifest.data_identity``; old manifests derive them from their specs).

Refused: other latent channels or compression, another text width, augmentation asked for (``data.augment_p``)
on a dataset without augmented copies, and - for a pretrained world expert - latents of another VAE (the debug
VAE above all) or embeddings of the debug text encoder. ``TrainConfig.allow_encoder_mismatch`` accepts the last two
for experiments: the run logs it and records it in its checkpoints.
"""
from __future__ import annotations

import dataclasses
import os
import sys

from mobilewam.frames import VAE_STRIDE, VAE_TEMPORAL
from training.config import TrainConfig


def init_record(cfg: TrainConfig) -> dict | None:
    """What a fresh run's world expert starts from: the init folder's record (``mobilewam.weights.folder_record``)
    after checking its config equals ``cfg.model.world``; None for a random world expert."""
    if not cfg.init_world:
        return None
    from mobilewam.weights import folder_record, read_world_config

    folder = read_world_config(cfg.init_world)
    model = cfg.model.world
    diff = [f.name for f in dataclasses.fields(model) if getattr(folder, f.name) != getattr(model, f.name)]
    if diff:
        show = lambda w: ", ".join(f"{k}={getattr(w, k)}" for k in diff)  # noqa: E731
        raise ValueError(f"init_world {cfg.init_world}: its world expert ({show(folder)}) does not match model "
                         f"preset {cfg.model.name!r} ({show(model)}); choose the preset of that model (e.g. "
                         f"--config paper for Wan2.2-TI2V-5B) or --set model.world.KEY=VALUE to match the folder")
    _check_world_tensors(cfg)
    return {**folder_record(cfg.init_world), "route": cfg.parallel.init, "seed": cfg.seed}


def _check_world_tensors(cfg: TrainConfig) -> None:
    """The folder's tensors (safetensors headers only) have the keys and shapes of the model's world expert: a
    config.json that does not describe its own weights is refused here, on the driver, on every init route."""
    import torch

    from mobilewam.model.init_rule import check_source
    from mobilewam.model.mobilewam import MobileWAM
    from mobilewam.weights import WanFolder

    with torch.device("meta"):
        model = MobileWAM(cfg.model)
    try:
        check_source(model, WanFolder(cfg.init_world))
    except ValueError as e:
        raise ValueError(f"init_world {cfg.init_world}: {e}") from None


def _vae_fits(data: dict, expects: dict) -> bool:
    if data.get("kind") in ("debug", "unknown", None):
        return False
    if expects.get("config_sha256"):
        return data.get("config_sha256") == expects["config_sha256"]
    return data.get("kind") == expects.get("kind")


def describe_data(info, ident: dict) -> str:
    from mobilewam.vae import describe_vae

    lat, text = ident["latent"], ident["text"]
    old = ", identities derived from an old manifest's specs" if ident.get("legacy") else ""
    return (f"data {os.path.join(info.root, 'manifest.json')} ({describe_vae(ident['vae'])}, {lat['channels']}-channel "
            f"latents at {lat['spatial']}x/{lat['temporal']}x, text encoder {text.get('spec')!r} "
            f"({text.get('kind', '?')}) width {text.get('dim')}{old})")


def describe_model(cfg: TrainConfig, init: dict | None) -> str:
    w = cfg.model.world
    src = f"world expert initialised from {init['path']}" if init else "randomly initialised world expert"
    exp = f", expects {init['expects_vae']['source']}" if init else ""
    return (f"model preset {cfg.model.name!r} ({src}{exp}; {w.in_channels} latent channels at "
            f"{VAE_STRIDE}x/{VAE_TEMPORAL}x, text width {w.text_dim})")


def check_data(cfg: TrainConfig, info, init: dict | None) -> list[str]:
    """Raise ``ValueError`` (one line naming the data and the model) when the dataset does not fit; returns the
    mismatches accepted by ``allow_encoder_mismatch`` (already warned about on stderr)."""
    from mobilewam.vae import describe_vae
    from pipeline.manifest import data_identity

    ident = data_identity(info.manifest)
    w, lat, text = cfg.model.world, ident["latent"], ident["text"]
    hard, soft = [], []
    if lat["channels"] != w.in_channels:
        hard.append(f"{lat['channels']}-channel latents for a world expert taking {w.in_channels} channels")
    if (lat["spatial"], lat["temporal"]) != (VAE_STRIDE, VAE_TEMPORAL):
        hard.append(f"latents compressed {lat['spatial']}x/{lat['temporal']}x, the token layout needs "
                    f"{VAE_STRIDE}x/{VAE_TEMPORAL}x")
    if text.get("dim") != w.text_dim:
        hard.append(f"text embeddings of width {text.get('dim')} for world.text_dim {w.text_dim}")
    if cfg.data.augment_p > 0 and not (ident.get("augment") or {}).get("copies"):
        hard.append(f"data.augment_p={cfg.data.augment_p} but the dataset has no augmented copies (rebuild it "
                    f"with augmentation, or --set data.augment_p=0)")
    if init:
        if not _vae_fits(ident["vae"], init["expects_vae"]):
            soft.append(f"the latents come from {describe_vae(ident['vae'])}, not {init['expects_vae']['source']}")
        if text.get("kind") in ("debug", "unknown", None):
            soft.append(f"the instructions are embedded by the {text.get('kind')} text encoder "
                        f"{text.get('spec')!r}, not a real UMT5")
    problems = hard + ([] if cfg.allow_encoder_mismatch else soft)
    if problems:
        hint = " (allow_encoder_mismatch=true accepts the VAE / text-encoder mismatch for experiments)" \
            if soft and not hard else ""
        raise ValueError(f"{describe_data(info, ident)} does not fit {describe_model(cfg, init)}: "
                         + "; ".join(problems) + hint)
    for s in soft:
        print(f"[mobilewam] WARNING (allow_encoder_mismatch): {s}", file=sys.stderr, flush=True)
    return soft
