"""``convert_bags``: the whole conversion (driver + Ray actor pool, or in-process), used by the CLI and the job."""
from __future__ import annotations

import dataclasses
import os
import time
from dataclasses import asdict, dataclass

from pipeline.bags.convert import convert_bag, episode_id_for
from pipeline.bags.profiles import load_profile
from pipeline.shards import DatasetWriter, WindowSpec


@dataclass
class ConvertSettings:
    out_dir: str
    profile: str = "arx_lift2"
    vae: str = "debug"
    text_encoder: str = ""  # "" -> same as vae (debug, or the Wan folder holding text_encoder/ + tokenizer/)
    preset: str = ""  # model preset for the window spec; "" -> debug for the debug VAE, else wan2.2-ti2v-5b
    image_hw: tuple[int, int] | None = None  # overrides the preset's composite size
    stride: int = 0
    maxcount: int = 1000
    augment_copies: int = -1  # augmented copies per sample (pipeline.augment); -1: 1 for a real VAE, 0 for debug
    instruction: str | None = None
    salvage: bool = True
    temporal_check: bool = True
    encode_batch: int = 4
    torch_threads: int = 1  # per worker on CPU: >1 thread per process spin-waits badly on busy cores (30x seen)
    cv_threads: int = 1  # OpenCV's own pool per worker: frames already decode in a pool of ours; its threads
    # only spin against them (resize CPU +50 % seen with 2 on 2 cores); 0 = leave OpenCV's setting alone

    def __post_init__(self):
        if self.augment_copies < -1:
            raise ValueError(f"augment_copies must be >= 0 (or -1: auto), got {self.augment_copies}")
        if not self.text_encoder:
            self.text_encoder = self.vae
        if not self.preset:
            self.preset = "debug" if self.vae == "debug" else "wan2.2-ti2v-5b"

    def window(self) -> WindowSpec:
        from mobilewam.config import get_preset

        spec = WindowSpec.from_model(get_preset(self.preset), stride=self.stride or None)
        if self.image_hw:
            spec = dataclasses.replace(spec, image_hw=tuple(self.image_hw))
        return spec


def _writer(s: ConvertSettings, vae, text, overwrite: bool = False) -> DatasetWriter:
    from pipeline.augment import from_copies

    prof = load_profile(s.profile)
    return DatasetWriter(s.out_dir, s.window(), vae, text, robot=prof.name, source="real", overwrite=overwrite,
                         maxcount=s.maxcount, profile=prof.to_dict(), encode_batch=s.encode_batch,
                         action_dim=prof.action_dim, state_dim=prof.state_dim, augment=from_copies(s.augment_copies))


class BagWorker:
    """Holds one VAE and a writer into the shared out_dir; converts bags one by one."""

    def __init__(self, settings: dict):
        import torch

        from mobilewam.vae import load_vae

        self.s = ConvertSettings(**settings)
        device = "cuda" if torch.cuda.is_available() else "cpu"
        if device == "cpu" and self.s.torch_threads:
            torch.set_num_threads(self.s.torch_threads)
        if self.s.cv_threads:
            import cv2

            cv2.setNumThreads(self.s.cv_threads)
        self.profile = load_profile(self.s.profile)
        self.writer = _writer(self.s, load_vae(self.s.vae, device=device), self.s.text_encoder)

    def convert(self, path: str) -> list[dict]:
        t0 = time.perf_counter()
        res = convert_bag(path, self.profile, self.writer, instruction=self.s.instruction, salvage=self.s.salvage,
                          temporal_check=self.s.temporal_check)
        for r in res:
            r["bag"], r["seconds"], r["worker_pid"] = path, round(time.perf_counter() - t0, 3), os.getpid()
        return res


def convert_bags(bags: list[str], settings: ConvertSettings, *, workers: int = 1, overwrite: bool = False,
                 use_ray: bool | None = None, progress: bool = True) -> dict:
    """Convert ``bags`` into ``settings.out_dir``; returns ``{"manifest": ..., "results": [...]}``."""
    from mobilewam.text import load_text_encoder
    from pipeline.actor_pool import run_pool

    ids = [episode_id_for(b) for b in bags]
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        raise ValueError(f"bags map to the same episode id(s) {dup}: rename them (ids come from file names)")
    for b in bags:
        if not os.path.exists(b):
            raise FileNotFoundError(f"bag {b} does not exist")
    text = load_text_encoder(settings.text_encoder)
    driver = _writer(settings, settings.vae, text, overwrite=overwrite)  # creates / checks the dataset
    sdict = asdict(settings)
    results = run_pool(BagWorker, sdict, list(bags), "convert", workers=max(workers, 1), use_ray=use_ray,
                       desc="convert-bags", unit="bag", progress=progress)
    manifest = driver.close()
    results.sort(key=lambda r: r["episode"])
    return {"manifest": manifest, "results": results}
