"""What the build-time image augmentation (pipeline.augment) costs when a dataset is written, and what the
alternative (encoding augmented pixels on the GPU in the loader) would cost per training step.

    nice -n 10 python benchmarks/bench_augment.py [--episodes 4] [--steps 24] [--image-hw 64x128]
                                                  [--json out/bench_augment.json]

* Dataset build (CPU, the debug VAE, the quickstart's composite size 64x128, 13-frame clips; every control step a
  window as in the quickstart): the same synthetic episodes written with 0 and with 1 augmented copy, interleaved
  twice in this process; wall and CPU time per sample, and the augmentation ops alone (no encode) per sample.
* Training: with copies on disk, ``data.augment_p`` only changes which latents entry a sample reads: no extra
  step time. Loader-side GPU encoding instead: the Wan2.2 VAE encode FLOPs of one 13-frame 384x640 clip
  (``mobilewam.flops.vae_encode_flops``) per augmented sample vs the paper model's training FLOPs per sample
  (3x the counted forward of ``forward_joint`` + CoF at 4 latent frames), and the bytes a sample would need on
  disk as raw pixels vs as latents.
Prints a table and writes JSON.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import shutil
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


def build(out: str, episodes, spec, copies: int) -> dict:
    from mobilewam.text import load_text_encoder
    from mobilewam.vae import load_vae
    from pipeline.augment import AugmentSpec
    from pipeline.shards import DatasetWriter

    vae, text = load_vae("debug"), load_text_encoder("debug")
    t0, c0 = time.perf_counter(), time.process_time()
    with DatasetWriter(out, spec, vae, text, robot="fetch", source="sim", overwrite=True,
                       augment=AugmentSpec(copies=copies) if copies else None) as w:
        n = sum(w.add_episode(ep) for ep in episodes)
    return {"samples": n, "wall_s": time.perf_counter() - t0, "cpu_s": time.process_time() - c0}


def ops_only(episodes, spec, reps: int = 2) -> float:
    """CPU seconds per sample of the augmentation ops alone (the clips of the first episode)."""
    import numpy as np

    from mobilewam.frames import composite
    from pipeline.augment import AugmentSpec, augment_clip

    ep = episodes[0]
    frames = np.stack([composite(ep.head_rgb[t], ep.wrist_rgb[t], spec.image_hw) for t in range(ep.length)])
    clips = [frames[[min(s + i, ep.length - 1) for i in range(spec.clip_len)]] for s in range(ep.length)]
    c0 = time.process_time()
    for r in range(reps):
        for i, c in enumerate(clips):
            augment_clip(c, AugmentSpec(), f"k{i}", r)
    return (time.process_time() - c0) / (reps * len(clips))


def gpu_alternative() -> dict:
    import torch

    from mobilewam.config import get_preset
    from mobilewam.flops import vae_encode_flops
    from mobilewam.model.mobilewam import MobileWAM
    from training.metrics import forward_flops
    from mobilewam.types import Batch

    cfg = get_preset("wan2.2-ti2v-5b")
    clip = 1 + 4 * cfg.n_future
    vae = clip * vae_encode_flops((384, 640))  # the VAE encodes frame by frame (causal): ~linear in frames
    with torch.device("meta"):
        m = MobileWAM(cfg)
        h, w = cfg.latent_hw
        b = Batch(torch.zeros(1, 48, 1 + cfg.n_future, h, w), torch.zeros(1, cfg.action_tokens, 13),
                  torch.ones(1, cfg.action_tokens), torch.zeros(1, cfg.action.state_dim),
                  torch.zeros(1, cfg.text_len, cfg.world.text_dim))
        fwd = forward_flops(lambda: m(b, seeds=[0]))
    train = 3 * fwd
    lat_bytes = 48 * (1 + cfg.n_future) * h * w * 2
    return {"vae_encode_flops_per_clip": vae, "train_flops_per_sample": train, "extra_at_p05": 0.5 * vae / train,
            "pixels_bytes_per_sample": clip * 384 * 640 * 3, "latents_bytes_per_sample": lat_bytes}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--steps", type=int, default=24)
    p.add_argument("--image-hw", default="64x128")
    p.add_argument("--json", default="out/bench_augment.json")
    p.add_argument("--skip-gpu-estimate", action="store_true")
    args = p.parse_args(argv)
    import torch

    from mobilewam.config import get_preset
    from pipeline.shards import WindowSpec
    from training.data import synthetic_episodes

    torch.set_num_threads(1)
    hw = tuple(int(v) for v in args.image_hw.split("x"))
    spec = dataclasses.replace(WindowSpec.from_model(get_preset("debug"), stride=1), image_hw=hw)
    episodes = synthetic_episodes(args.episodes, args.steps, seed=0)
    tmp = tempfile.mkdtemp(prefix="mobilewam-bench-aug-")
    runs = {0: [], 1: []}
    try:
        for _ in range(2):
            for copies in (0, 1):
                runs[copies].append(build(os.path.join(tmp, f"c{copies}"), episodes, spec, copies))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    best = {c: min(r, key=lambda x: x["cpu_s"]) for c, r in runs.items()}
    per = {c: {k: best[c][k] / best[c]["samples"] for k in ("wall_s", "cpu_s")} for c in best}
    ops = ops_only(episodes, spec)
    with open("/proc/loadavg") as f:
        load = float(f.read().split()[0])
    print(f"dataset build, debug VAE, {hw[0]}x{hw[1]} composites, {spec.clip_len}-frame clips "
          f"({best[0]['samples']} samples, load {load:.1f}):")
    for c in (0, 1):
        print(f"  {c} augmented copies: {per[c]['wall_s'] * 1e3:7.1f} ms wall, "
              f"{per[c]['cpu_s'] * 1e3:7.1f} ms CPU per sample")
    ratio = per[1]["cpu_s"] / per[0]["cpu_s"]
    print(f"  CPU time ratio 1 copy / none: {ratio:.2f}x; augmentation ops alone {ops * 1e3:.2f} ms CPU per sample")
    out = {"per_sample": per, "cpu_ratio": ratio, "ops_cpu_s_per_sample": ops, "load": load, "runs": runs}
    if not args.skip_gpu_estimate:
        g = gpu_alternative()
        out["gpu_loader_alternative"] = g
        print(f"GPU encoding in the loader instead (paper model, 384x640): VAE "
              f"{g['vae_encode_flops_per_clip'] / 1e12:.1f} TFLOP per clip vs {g['train_flops_per_sample'] / 1e12:.1f} "
              f"TFLOP training per sample: +{100 * g['extra_at_p05']:.0f} % compute at p = 0.5; pixels "
              f"{g['pixels_bytes_per_sample'] / 1e6:.1f} MB vs latents {g['latents_bytes_per_sample'] / 1e6:.2f} MB "
              f"per sample on disk")
    from mobilewam.runtime.files import atomic_write_json

    os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
    atomic_write_json(args.json, out)
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
