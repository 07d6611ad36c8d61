"""Typed contracts shared by data, training, evaluation and serving (one definition each).

* ``Observation``  - what a robot or simulator hands the policy at one control step.
* ``Episode``      - one demonstration (sim or real) after alignment, before encoding.
* ``SAMPLE_KEYS``  - the members of one WebDataset record (the on-disk training sample).
* ``Batch``        - a collated, normalised training batch (torch), what ``MobileWAM.loss`` takes.

Array shapes are in the field comments. WebDataset keys contain no dots (webdataset splits on the first one).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

SCHEMA_VERSION = 1

# WebDataset record keys (extension -> meaning). Latents fp16; actions/state float32.
SAMPLE_KEYS = {
    "latents.npy": "(48, 1 + n_future, h, w) float16, normalised VAE latents; frame 0 = current observation",
    "actions.npy": "(action_chunks * H, d_a) float32, robot units (normalised at load time)",
    "action_mask.npy": "(action_chunks * H,) uint8, 1 where the target exists (episode not yet ended)",
    "state.npy": "(d_s,) float32, proprio at the current step, robot units",
    "meta.json": "{instruction_key, episode, step, source, robot, frame_index}",
}


def member_key(name: str) -> tuple[str, str]:
    """A tar member's name -> (sample key, entry), as ``webdataset`` splits it: the key is the path up to the
    first dot of the file name (folders kept, so ``a/x.npy`` and ``b/x.npy`` are two samples), the entry the rest."""
    folder, _, base = name.rpartition("/")
    key, _, ext = base.partition(".")
    return (f"{folder}/{key}" if folder else key), ext


@dataclass
class Observation:
    head_rgb: np.ndarray  # (H, W, 3) uint8
    wrist_rgb: np.ndarray  # (H, W, 3) uint8
    state: np.ndarray  # (d_s,) float32, robot units
    instruction: str

    def __post_init__(self):
        for name in ("head_rgb", "wrist_rgb"):
            img = getattr(self, name)
            if not isinstance(img, np.ndarray) or img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
                raise ValueError(f"Observation.{name} must be a (H, W, 3) uint8 array, got "
                                 f"{getattr(img, 'dtype', type(img))} {getattr(img, 'shape', '')}")
        self.state = np.asarray(self.state, dtype=np.float32)
        if self.state.ndim != 1:
            raise ValueError(f"Observation.state must be 1-D, got shape {self.state.shape}")
        if not np.all(np.isfinite(self.state)):
            raise ValueError("Observation.state contains NaN or inf")
        if not isinstance(self.instruction, str):
            raise ValueError("Observation.instruction must be a string")


@dataclass
class Episode:
    """One aligned demonstration at the control rate; T control steps."""

    episode_id: str  # unique, no dots
    head_rgb: np.ndarray  # (T, H, W, 3) uint8
    wrist_rgb: np.ndarray  # (T, H, W, 3) uint8
    actions: np.ndarray  # (T, d_a) float32, robot units
    state: np.ndarray  # (T, d_s) float32
    instruction: str
    source: str = "sim"  # sim | real
    robot: str = "fetch"
    frame_valid: np.ndarray | None = None  # (T,) bool: False where a camera frame was missing / masked
    events: dict[str, Any] = field(default_factory=dict)  # labels / events (sim), alignment report (real)
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        if "." in self.episode_id or "/" in self.episode_id:
            raise ValueError(f"episode_id {self.episode_id!r} must not contain '.' or '/' (webdataset keys)")
        T = len(self.actions)
        for name in ("head_rgb", "wrist_rgb", "state"):
            if len(getattr(self, name)) != T:
                raise ValueError(f"episode {self.episode_id}: {name} has {len(getattr(self, name))} steps, "
                                 f"actions has {T}")
        if self.head_rgb.dtype != np.uint8 or self.wrist_rgb.dtype != np.uint8:
            raise ValueError(f"episode {self.episode_id}: images must be uint8")
        self.actions = np.asarray(self.actions, np.float32)
        self.state = np.asarray(self.state, np.float32)
        if not (np.all(np.isfinite(self.actions)) and np.all(np.isfinite(self.state))):
            raise ValueError(f"episode {self.episode_id}: NaN or inf in actions/state")
        if self.frame_valid is None:
            self.frame_valid = np.ones(T, dtype=bool)

    @property
    def length(self) -> int:
        return len(self.actions)


@dataclass
class Batch:
    """Collated, normalised training batch (torch tensors). B = batch size."""

    latents: Any  # (B, C, 1 + n_future, h, w) float
    actions: Any  # (B, action_tokens, d_a) float, normalised
    action_mask: Any  # (B, action_tokens) float {0, 1}
    state: Any  # (B, d_s) float, normalised
    text: Any  # (B, text_len, text_dim) float, zero padded (Wan convention)

    def to(self, device=None, dtype=None) -> "Batch":
        def mv(x, floating=True):
            return x.to(device=device, dtype=dtype if (floating and dtype is not None) else None)
        return Batch(mv(self.latents), mv(self.actions), mv(self.action_mask), mv(self.state), mv(self.text))

    @property
    def size(self) -> int:
        return self.latents.shape[0]
