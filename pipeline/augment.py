"""Image augmentation of the paper's appendix ("color jitter and mild corruption augmentation with probability 0.5"),
applied where the pixels exist: when a dataset is built.

Training reads pre-encoded VAE latents, so pixels cannot be jittered in the training loop. The dataset writer
(``pipeline.shards``) therefore encodes, besides each window's clip, ``copies`` augmented versions of it and stores
them as ``latents_aug{k}.npy`` beside ``latents.npy``; the loader (``training.data``) takes one of them instead of
the clean latents with probability ``data.augment_p`` (the paper: 0.5), drawn from (train seed, global sample
index), so the choice is reproducible and differs between epochs. ``augment_p = 0`` reads ``latents.npy`` only:
exactly the unaugmented data. (The alternative, storing pixels and encoding on the GPU in the loader, would make
every epoch's augmentation fresh but costs a VAE encode per sample and step; README "Training": the measurement.)

One augmented copy of a clip (frames T x H x W x 3, uint8): the same colour jitter on every frame (brightness,
contrast, saturation factors in [1 - a, 1 + a], a hue shift), then one mild corruption drawn from (Gaussian noise,
Gaussian blur, JPEG re-compression) with its strength drawn from a mild range. Every draw comes from a generator
seeded by (spec.seed, k, sample key): the same dataset settings give byte-identical shards.
"""
from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass

import cv2
import numpy as np

CORRUPTIONS = ("noise", "blur", "jpeg")


@dataclass
class AugmentSpec:
    copies: int = 1  # augmented copies encoded per sample (0: none)
    seed: int = 0
    brightness: float = 0.2
    contrast: float = 0.2
    saturation: float = 0.2
    hue: float = 0.02  # fraction of the hue circle
    noise_std: tuple[float, float] = (0.01, 0.04)  # fraction of 255
    blur_sigma: tuple[float, float] = (0.3, 1.0)  # pixels
    jpeg_quality: tuple[int, int] = (40, 85)

    def __post_init__(self):
        self.noise_std, self.blur_sigma = tuple(self.noise_std), tuple(self.blur_sigma)
        self.jpeg_quality = tuple(int(q) for q in self.jpeg_quality)
        if self.copies < 0:
            raise ValueError(f"augment copies must be >= 0, got {self.copies}")
        if not all(0.0 <= v < 1.0 for v in (self.brightness, self.contrast, self.saturation)) or \
                not 0.0 <= self.hue <= 0.5:
            raise ValueError("augment brightness/contrast/saturation must be in [0, 1), hue in [0, 0.5]")
        for name, (lo, hi), top in (("noise_std", self.noise_std, 1.0), ("blur_sigma", self.blur_sigma, 10.0),
                                    ("jpeg_quality", self.jpeg_quality, 100)):
            if not 0 <= lo <= hi <= top:
                raise ValueError(f"augment {name} must be a range 0 <= lo <= hi <= {top}, got {(lo, hi)}")

    def to_dict(self) -> dict:
        d = asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}


def from_copies(copies: int) -> AugmentSpec | str | None:
    """The data CLIs' ``--augment-copies N``: -1 = "auto" (one copy for a real VAE, none for the debug VAE)."""
    if copies < -1:
        raise ValueError(f"augment copies must be >= 0, or -1 for auto, got {copies}")
    return "auto" if copies == -1 else (AugmentSpec(copies=copies) if copies else None)


def latents_key(k: int) -> str:
    """Record entry of augmented copy k (webdataset extension, no dot in the key part)."""
    return f"latents_aug{k}.npy"


def _rng(spec: AugmentSpec, key: str, k: int) -> np.random.Generator:
    h = int.from_bytes(hashlib.sha256(f"{spec.seed}:{k}:{key}".encode()).digest()[:8], "little")
    return np.random.default_rng(h)


def draw_params(spec: AugmentSpec, key: str, k: int) -> dict:
    """The parameters of copy k of sample `key` (what ``augment_clip`` applies)."""
    r = _rng(spec, key, k)
    p = {"brightness": r.uniform(1 - spec.brightness, 1 + spec.brightness),
         "contrast": r.uniform(1 - spec.contrast, 1 + spec.contrast),
         "saturation": r.uniform(1 - spec.saturation, 1 + spec.saturation),
         "hue": r.uniform(-spec.hue, spec.hue), "corruption": CORRUPTIONS[int(r.integers(len(CORRUPTIONS)))]}
    p["strength"] = {"noise": r.uniform(*spec.noise_std), "blur": r.uniform(*spec.blur_sigma),
                     "jpeg": int(r.integers(spec.jpeg_quality[0], spec.jpeg_quality[1] + 1))}[p["corruption"]]
    p["noise_seed"] = int(r.integers(1 << 62))
    return p


def _jitter(frame: np.ndarray, p: dict) -> np.ndarray:
    x = frame.astype(np.float32) * p["brightness"]
    gray = x @ np.array([0.299, 0.587, 0.114], np.float32)  # (H, W)
    x = (x - gray.mean()) * p["contrast"] + gray.mean()
    gray = (x @ np.array([0.299, 0.587, 0.114], np.float32))[..., None]
    x = gray + (x - gray) * p["saturation"]
    out = np.clip(np.rint(x), 0, 255).astype(np.uint8)
    shift = int(round(p["hue"] * 180))  # OpenCV's 8-bit hue is [0, 180)
    if shift:
        hsv = cv2.cvtColor(out, cv2.COLOR_RGB2HSV)
        hsv[..., 0] = ((hsv[..., 0].astype(np.int16) + shift) % 180).astype(np.uint8)
        out = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    return out


def _corrupt(frame: np.ndarray, p: dict, rng: np.random.Generator) -> np.ndarray:
    kind, s = p["corruption"], p["strength"]
    if kind == "noise":
        noisy = frame.astype(np.float32) + rng.normal(0.0, s * 255.0, frame.shape).astype(np.float32)
        return np.clip(np.rint(noisy), 0, 255).astype(np.uint8)
    if kind == "blur":
        return cv2.GaussianBlur(frame, (0, 0), sigmaX=float(s), sigmaY=float(s))
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(frame, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(s)])
    if not ok:
        raise RuntimeError("OpenCV could not JPEG-encode an augmented frame")
    return cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def augment_clip(clip: np.ndarray, spec: AugmentSpec, key: str, k: int) -> np.ndarray:
    """Copy k of `clip` (T, H, W, 3) uint8 for sample `key`: same jitter on every frame, then one corruption."""
    clip = np.asarray(clip)
    if clip.dtype != np.uint8 or clip.ndim != 4 or clip.shape[-1] != 3:
        raise ValueError(f"augment_clip wants uint8 (T, H, W, 3), got {clip.dtype} {clip.shape}")
    p = draw_params(spec, key, k)
    rng = np.random.default_rng(p["noise_seed"])
    return np.stack([_corrupt(_jitter(f, p), p, rng) for f in clip])
