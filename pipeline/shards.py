"""THE dataset writer shared by teleop bags and simulation: episodes -> WebDataset tar shards + manifest.

Windowing rule (one sample per window; T control steps, one camera frame per step):
  * sample starts ``t = 0, stride, 2 * stride, ...`` (``stride`` defaults to H = ``horizon``), every ``t < T``;
  * its clip is frames ``t, t+1, ..., t + 4 * n_future`` (1 + 4n frames, current frame FIRST): the causal VAE
    gives 1 + n latents, latent 0 = the current frame alone = exactly what deployment computes from one frame;
    frames past the episode end repeat the last frame;
  * ``actions = actions[t : t + action_chunks * H]``, ``action_mask`` 0 past the episode end (rows zero);
  * ``state = state[t]``;
  * a window whose clip touches an invalid frame (``frame_valid`` False: a dropped / masked / corrupt frame) is
    not written (counted in the episode record as ``windows_dropped``).

On-disk layout of ``out_dir`` (all files written atomically: temp name, then ``os.replace``):
  dataset.json              settings fixed at creation (window spec, VAE / text specs, robot, source, profile)
  shards/{episode}-{k:04d}.tar   one episode's samples (split every ``maxcount``), webdataset records with
                            the keys of ``mobilewam.types.SAMPLE_KEYS``; tar mtime 0 -> byte-identical re-runs
                            (+ ``latents_aug{k}.npy``: augmented copies, when the dataset has ``augment``)
  episodes/{episode}.json   the commit record of a written (or skipped) episode; written LAST, so a killed
                            run leaves either a complete episode or nothing that counts
  episodes/{episode}.safetensors   its raw actions / state (T, d) for the normalisation statistics
  instructions/{key}.npy    embedding of one unique instruction, written once
  instructions.safetensors + instructions.json   all embeddings (key -> (L, dim) float32) and key -> text
  manifest.json             see ``pipeline.manifest``

Episodes are independent files, so several processes (Ray actors) may write episodes into one ``out_dir``
at once; the driver's ``close()`` encodes missing instructions and writes the manifest.

What the latents are: ``dataset.json`` / the manifest record the VAE's identity (``mobilewam.vae.vae_identity``:
debug or the real folder's config hash and latent mean/std), the latent channels and compression, the text
encoder's identity and width, and the augmentation (``pipeline.augment``). Every writer says on stderr which VAE
it encodes with (loudly for the debug VAE: its latents can only train a randomly initialised world expert).
Augmented copies: ``augment="auto"`` (the default) encodes one for a real VAE and none for the debug VAE.
"""
from __future__ import annotations

import hashlib
import io
import json
import os
import shutil
import sys
from dataclasses import asdict, dataclass
from typing import Any, Iterable, Iterator

import numpy as np

from mobilewam.frames import VAE_STRIDE, VAE_TEMPORAL, check_out_hw, composite
from mobilewam.runtime.files import atomic_write_bytes, atomic_write_json, clean_stale_tmp, jsonable
from mobilewam.types import SAMPLE_KEYS, SCHEMA_VERSION, Episode
from pipeline.augment import AugmentSpec, augment_clip, latents_key
from pipeline.manifest import IDENTITY_KEYS, build_manifest, instruction_key

_ANNOUNCED: set[str] = set()  # datasets this process has announced its VAE for


@dataclass
class WindowSpec:
    """How a dataset cuts episodes into training samples. The sample layout (future latent frames, action chunks
    of ``horizon`` steps, composite size) is the model's: build it with ``from_model(cfg)`` (the fields have no
    defaults of their own, so they cannot drift from ``ModelConfig``); ``stride`` is the dataset's own choice."""

    n_future: int
    action_chunks: int
    horizon: int
    image_hw: tuple[int, int]
    stride: int = 0  # control steps between samples; 0 -> horizon

    def __post_init__(self):
        self.image_hw = check_out_hw(tuple(self.image_hw))
        if self.stride == 0:
            self.stride = self.horizon
        if self.n_future < 0 or self.action_chunks < 1 or self.horizon < 1 or self.stride < 1:
            raise ValueError(f"WindowSpec needs n_future >= 0, action_chunks, horizon, stride >= 1: {self}")
        if self.image_hw[0] % VAE_STRIDE or self.image_hw[1] % VAE_STRIDE:
            raise ValueError(f"WindowSpec.image_hw {self.image_hw} must be multiples of {VAE_STRIDE} (VAE)")

    @classmethod
    def from_model(cls, cfg, stride: int | None = None) -> "WindowSpec":
        """From a ``mobilewam.config.ModelConfig``: image_hw = latent_hw * 16."""
        h, w = cfg.latent_hw
        return cls(n_future=cfg.n_future, action_chunks=cfg.action_chunks, horizon=cfg.action.horizon,
                   stride=stride or cfg.action.horizon, image_hw=(h * VAE_STRIDE, w * VAE_STRIDE))

    @property
    def clip_len(self) -> int:
        return 1 + VAE_TEMPORAL * self.n_future

    @property
    def action_len(self) -> int:
        return self.action_chunks * self.horizon

    @property
    def latent_shape(self) -> tuple[int, int, int]:
        return (1 + self.n_future, self.image_hw[0] // VAE_STRIDE, self.image_hw[1] // VAE_STRIDE)

    def starts(self, T: int) -> list[int]:
        return list(range(0, T, self.stride))

    def to_dict(self) -> dict:
        return jsonable(asdict(self))


def _npy(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(a), allow_pickle=False)
    return buf.getvalue()


class _HashingFile:
    """Write-only file wrapper computing sha256 and size of what passes through."""

    def __init__(self, path: str):
        self.f, self.sha, self.size = open(path, "wb"), hashlib.sha256(), 0

    def write(self, b) -> int:
        self.sha.update(b)
        self.size += len(b)
        return self.f.write(b)

    def close(self) -> None:
        self.f.flush()
        os.fsync(self.f.fileno())
        self.f.close()


class _ShardSet:
    """Temp tar files of one episode, split every ``maxcount`` samples; renamed only by ``commit``."""

    def __init__(self, shard_dir: str, episode_id: str, maxcount: int):
        import webdataset as wds  # heavy import (torch); only where shards are written

        self._wds, self.dir, self.episode, self.maxcount = wds, shard_dir, episode_id, maxcount
        self.done: list[dict] = []
        self._file = self._tar = None
        self._count = 0

    def _open(self) -> None:
        name = f"{self.episode}-{len(self.done):04d}.tar"
        self._name, self._tmp = name, os.path.join(self.dir, f".{name}.tmp{os.getpid()}")
        self._file = _HashingFile(self._tmp)
        self._tar = self._wds.TarWriter(self._file, encoder=False, mtime=0.0, user="mobilewam", group="mobilewam")
        self._count = 0

    def _finish(self) -> None:
        self._tar.close()  # closes the tarfile stream only
        self._file.close()
        self.done.append({"name": self._name, "tmp": self._tmp, "sha256": self._file.sha.hexdigest(),
                          "bytes": self._file.size, "samples": self._count})
        self._file = self._tar = None

    def write(self, record: dict) -> None:
        if self._tar is None:
            self._open()
        self._tar.write(record)
        self._count += 1
        if self._count >= self.maxcount:
            self._finish()

    def commit(self) -> list[dict]:
        if self._tar is not None:
            self._finish()
        for s in self.done:
            os.replace(s.pop("tmp"), os.path.join(self.dir, s["name"]))
        return self.done

    def abort(self) -> None:
        if self._tar is not None:
            try:
                self._tar.close()
            finally:
                self._file.close()
            self.done.append({"tmp": self._tmp})
        for s in self.done:
            if "tmp" in s and os.path.exists(s["tmp"]):
                os.remove(s["tmp"])


class DatasetWriter:
    """Write episodes as samples; resumable (``has_episode``), idempotent, atomic per episode.

    ``vae``: a ``mobilewam.vae.WanVAE`` (needed by ``add_episode``) or just its spec string (a driver that only
    finalises). ``text_encoder``: a ``mobilewam.text.TextEncoder`` (``close`` encodes missing instructions with
    it) or its spec string (a worker that only writes episodes). ``augment``: an ``AugmentSpec`` (or its dict),
    None (no augmented copies) or "auto" (one copy for a real VAE, none for the debug VAE).
    """

    def __init__(self, out_dir: str, spec: WindowSpec, vae: Any, text_encoder: Any, *, robot: str, source: str,
                 overwrite: bool = False, maxcount: int = 1000, profile: dict | None = None,
                 encode_batch: int = 4, action_dim: int | None = None, state_dim: int | None = None,
                 augment: AugmentSpec | dict | str | None = "auto"):
        if maxcount < 1 or encode_batch < 1:
            raise ValueError("maxcount and encode_batch must be >= 1")
        if source not in ("sim", "real"):
            raise ValueError(f"source must be 'sim' or 'real', got {source!r}")
        self.out_dir, self.spec, self.vae, self.text_encoder = os.path.abspath(out_dir), spec, vae, text_encoder
        self.robot, self.source, self.maxcount, self.encode_batch = robot, source, maxcount, encode_batch
        self.dirs = {k: os.path.join(self.out_dir, k) for k in ("shards", "episodes", "instructions")}
        if overwrite:
            self._wipe()
        for d in self.dirs.values():
            os.makedirs(d, exist_ok=True)
        vae_spec = vae if isinstance(vae, str) else getattr(vae, "spec", None)
        text_spec = text_encoder if isinstance(text_encoder, str) else getattr(text_encoder, "spec", None)
        if vae_spec is None or text_spec is None:
            raise ValueError("DatasetWriter needs a VAE and a text encoder (objects or their spec strings)")
        vae_id, text_id = _vae_identity(vae, vae_spec), _text_identity(text_encoder, text_spec)
        self.augment = _augment_spec(augment, vae_id)
        self.settings = jsonable({
            "schema_version": SCHEMA_VERSION, "window": spec.to_dict(), "vae": vae_spec, "z_dim": vae_id["z_dim"],
            "text_encoder": text_spec, "robot": robot, "source": source, "maxcount": maxcount,
            "action_dim": action_dim, "state_dim": state_dim, "profile": profile,
            "vae_identity": vae_id, "text_identity": text_id,
            "latent": {"channels": vae_id["z_dim"], "spatial": vae_id["spatial"], "temporal": vae_id["temporal"]},
            "augment": self.augment.to_dict() if self.augment else None,
        })
        self._open_settings()
        clean_stale_tmp(self.out_dir)
        self._announce()

    # ------------------------------------------------------------------------------------------ bookkeeping
    def _wipe(self) -> None:
        for d in self.dirs.values():
            shutil.rmtree(d, ignore_errors=False) if os.path.isdir(d) else None
        for f in ("manifest.json", "dataset.json", "instructions.safetensors", "instructions.json"):
            p = os.path.join(self.out_dir, f)
            if os.path.exists(p):
                os.remove(p)

    def _open_settings(self) -> None:
        path = os.path.join(self.out_dir, "dataset.json")
        if os.path.exists(path):
            with open(path) as f:
                old = json.load(f)
            # datasets begun before identities were recorded lack those keys: the spec strings still must agree
            diff = sorted(k for k in set(old) | set(self.settings) if old.get(k) != self.settings.get(k)
                          and not (k in IDENTITY_KEYS and k not in old))
            if diff:
                raise ValueError(f"{self.out_dir} was built with other settings ({', '.join(diff)} differ); "
                                 f"use overwrite (--overwrite) to rebuild it or choose another --out")
        else:
            atomic_write_json(path, self.settings)

    def _announce(self) -> None:
        """Say on stderr which VAE this dataset is encoded with (once per process and dataset)."""
        if self.out_dir in _ANNOUNCED:
            return
        _ANNOUNCED.add(self.out_dir)
        vae = self.settings["vae_identity"]
        aug = self.augment.copies if self.augment else 0
        if vae["kind"] == "debug":
            msg = (f"[mobilewam] WARNING: {self.out_dir} is encoded with the DEBUG VAE (tiny, random weights): these "
                   f"latents can train only a randomly initialised world expert, never a pretrained Wan2.2 one. "
                   f"For real training pass --vae /path/to/Wan2.2-TI2V-5B-Diffusers.")
        else:
            msg = (f"[mobilewam] {self.out_dir}: VAE {vae['spec']} (kind {vae['kind']}, config "
                   f"{vae['config_sha256'][:12]}, {vae['z_dim']} channels, {vae['spatial']}x/{vae['temporal']}x)")
        print(f"{msg} Augmented copies per sample: {aug}.", file=sys.stderr, flush=True)

    def _record_path(self, episode_id: str) -> str:
        return os.path.join(self.dirs["episodes"], f"{episode_id}.json")

    def record(self, episode_id: str) -> dict | None:
        path = self._record_path(episode_id)
        if not os.path.exists(path):
            return None
        with open(path) as f:
            return json.load(f)

    def has_episode(self, episode_id: str) -> bool:
        """True when the episode was committed (all its shards present) or recorded as skipped."""
        rec = self.record(episode_id)
        if rec is None:
            return False
        if rec["status"] == "skipped":
            return True
        return all(os.path.exists(os.path.join(self.dirs["shards"], s["name"])) for s in rec["shards"])

    def is_written(self, episode_id: str) -> bool:
        """True when the episode was committed with all its shards present (a skipped one is not: converters of
        inputs a user can fix - bags, LeRobot datasets - retry those on a re-run)."""
        rec = self.record(episode_id)
        return rec is not None and rec["status"] == "ok" and self.has_episode(episode_id)

    def forget_skipped(self, episode_id: str) -> None:
        """Drop the quarantine record of an episode (an input that now converts under other episode ids)."""
        rec = self.record(episode_id)
        if rec is not None and rec["status"] == "skipped":
            os.remove(self._record_path(episode_id))

    def skip_episode(self, episode_id: str, reason: str, **info) -> None:
        """Quarantine an episode: recorded in the manifest's ``skipped`` list with its reason; no shard."""
        rec = self.record(episode_id)
        if rec is not None and rec["status"] == "ok":
            raise ValueError(f"episode {episode_id} is already written; cannot mark it skipped")
        atomic_write_json(self._record_path(episode_id),
                          jsonable({"episode": episode_id, "status": "skipped", "reason": str(reason), **info}))

    # ---------------------------------------------------------------------------------------------- writing
    def add_episode(self, ep: Episode) -> int:
        """Composite (if needed), window, encode and commit one in-memory ``Episode``; returns samples written."""
        H, W = self.spec.image_hw
        if ep.source != self.source or ep.robot != self.robot:
            raise ValueError(f"episode {ep.episode_id}: source/robot {ep.source}/{ep.robot} differ from the "
                             f"dataset's {self.source}/{self.robot}")

        def frames() -> Iterator[tuple[np.ndarray, bool]]:
            for t in range(ep.length):
                yield composite(ep.head_rgb[t], ep.wrist_rgb[t], (H, W)), bool(ep.frame_valid[t])

        report = {"events": ep.events, "meta": ep.meta}
        return self.add_stream(ep.episode_id, ep.actions, ep.state, frames(), ep.instruction, report=report)

    def add_stream(self, episode_id: str, actions: np.ndarray, state: np.ndarray,
                   frames: Iterable[tuple[np.ndarray, bool]], instruction: str, *, report: dict | None = None) -> int:
        """Streaming form (bounded memory): ``frames`` yields T ``(composited (H, W, 3) uint8, valid)`` pairs in
        step order. Any exception aborts the episode (temp files removed) and propagates."""
        if self.vae is None or isinstance(self.vae, str):
            raise RuntimeError("this DatasetWriter has no VAE object (spec only): it cannot encode episodes")
        if "." in episode_id or "/" in episode_id or not episode_id:
            raise ValueError(f"episode id {episode_id!r} must be non-empty without '.' or '/'")
        if self.has_episode(episode_id) and self.record(episode_id)["status"] == "ok":
            raise ValueError(f"episode {episode_id} is already in {self.out_dir}")
        actions, state = np.asarray(actions, np.float32), np.asarray(state, np.float32)
        self._check_arrays(episode_id, actions, state)
        key = instruction_key(instruction)
        shards = _ShardSet(self.dirs["shards"], episode_id, self.maxcount)
        try:
            n, dropped = self._write_windows(episode_id, actions, state, frames, key, shards)
            if n == 0:
                raise ValueError(f"episode {episode_id}: no valid window (all {dropped} touch invalid frames)")
            done = shards.commit()
        except BaseException:
            shards.abort()
            raise
        self._store_stats(episode_id, actions, state)
        atomic_write_json(self._record_path(episode_id), jsonable({
            "episode": episode_id, "status": "ok", "samples": n, "steps": len(actions), "windows_dropped": dropped,
            "shards": done, "instruction_key": key, "instruction": instruction, "source": self.source,
            "robot": self.robot, "action_dim": actions.shape[1], "state_dim": state.shape[1],
            "report": report or {},
        }))
        return n

    def _check_arrays(self, episode_id: str, actions: np.ndarray, state: np.ndarray) -> None:
        if actions.ndim != 2 or state.ndim != 2 or len(actions) != len(state) or len(actions) == 0:
            raise ValueError(f"episode {episode_id}: actions {actions.shape} / state {state.shape} must be "
                             f"(T, d) with the same T > 0")
        for name, arr in (("actions", actions), ("state", state)):
            bad = np.argwhere(~np.isfinite(arr))
            if len(bad):
                raise ValueError(f"episode {episode_id}: NaN or inf in {name} at step {int(bad[0][0])}, dimension "
                                 f"{int(bad[0][1])} ({len(bad)} values)")
        for name, arr, want in (("action", actions, self.settings["action_dim"]),
                                ("state", state, self.settings["state_dim"])):
            if want is not None and arr.shape[1] != want:
                raise ValueError(f"episode {episode_id}: {name} dim {arr.shape[1]} != dataset's {want}")

    def _write_windows(self, episode_id, actions, state, frames, key, shards) -> tuple[int, int]:
        spec, T = self.spec, len(actions)
        starts = spec.starts(T)
        ring: dict[int, tuple[np.ndarray, bool]] = {}
        pending: list[tuple[int, np.ndarray]] = []  # (start, clip (clip_len, H, W, 3))
        n = dropped = nxt = 0
        got = 0
        for t, (img, valid) in enumerate(frames):
            if t >= T:
                raise ValueError(f"episode {episode_id}: more frames than the {T} action steps")
            if img.shape != (*spec.image_hw, 3) or img.dtype != np.uint8:
                raise ValueError(f"episode {episode_id} step {t}: frame {img.dtype} {img.shape} != composite "
                                 f"{(*spec.image_hw, 3)} uint8")
            ring[t], got = (img, bool(valid)), t + 1
            while nxt < len(starts) and min(starts[nxt] + spec.clip_len - 1, T - 1) <= t:
                s = starts[nxt]
                idx = [min(s + i, T - 1) for i in range(spec.clip_len)]
                if all(ring[i][1] for i in idx):
                    pending.append((s, np.stack([ring[i][0] for i in idx])))
                else:
                    dropped += 1
                nxt += 1
                for old in [k for k in ring if k < (starts[nxt] if nxt < len(starts) else T - 1)]:
                    del ring[old]
                if len(pending) >= self.encode_batch:
                    n += self._flush(episode_id, pending, actions, state, key, shards)
        if got != T:
            raise ValueError(f"episode {episode_id}: {got} frames for {T} action steps")
        n += self._flush(episode_id, pending, actions, state, key, shards)
        return n, dropped

    def _flush(self, episode_id, pending, actions, state, key, shards) -> int:
        if not pending:
            return 0
        spec, z_dim = self.spec, self.settings["z_dim"]
        lat = self.vae.encode(np.stack([clip for _, clip in pending]))  # (B, z, 1 + n, h, w) float32
        if lat.shape[1:] != (z_dim, *spec.latent_shape):
            raise ValueError(f"VAE gave latents {lat.shape[1:]}, window spec wants {(z_dim, *spec.latent_shape)}")
        keys = [f"{episode_id}_{s:06d}" for s, _ in pending]
        augs = [self.vae.encode(np.stack([augment_clip(clip, self.augment, key, k) for key, (_, clip)
                                          in zip(keys, pending)])) for k in range(self._copies)]
        T, L = len(actions), spec.action_len
        for i, ((s, _), z) in enumerate(zip(pending, lat)):
            act = np.zeros((L, actions.shape[1]), np.float32)
            m = min(L, T - s)
            act[:m] = actions[s:s + m]
            mask = np.zeros(L, np.uint8)
            mask[:m] = 1
            meta = {"instruction_key": key, "episode": episode_id, "step": s, "source": self.source,
                    "robot": self.robot, "frame_index": s}
            rec = {"__key__": keys[i], "latents.npy": _npy(z.astype(np.float16)),
                   "actions.npy": _npy(act), "action_mask.npy": _npy(mask),
                   "state.npy": _npy(state[s].astype(np.float32)),
                   "meta.json": json.dumps(meta, sort_keys=True).encode()}
            assert set(rec) - {"__key__"} == set(SAMPLE_KEYS)
            for k, aug in enumerate(augs):
                rec[latents_key(k)] = _npy(aug[i].astype(np.float16))
            shards.write(rec)
        n = len(pending)
        pending.clear()
        return n

    def _store_stats(self, episode_id: str, actions: np.ndarray, state: np.ndarray) -> None:
        from safetensors.numpy import save

        data = save({"actions": np.ascontiguousarray(actions), "state": np.ascontiguousarray(state)})
        atomic_write_bytes(os.path.join(self.dirs["episodes"], f"{episode_id}.safetensors"), data)

    @property
    def _copies(self) -> int:
        return self.augment.copies if self.augment else 0

    # -------------------------------------------------------------------------------------------- finalise
    def close(self) -> dict:
        """Encode instructions not yet stored, then write ``instructions.*`` and ``manifest.json``."""
        return build_manifest(self.out_dir, self.settings, self.text_encoder)

    def __enter__(self) -> "DatasetWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()


def _vae_identity(vae: Any, spec: str) -> dict:
    from mobilewam.vae import vae_identity

    return vae.identity() if hasattr(vae, "identity") else vae_identity(spec)


def _text_identity(text_encoder: Any, spec: str) -> dict:
    from mobilewam.text import text_identity

    return text_encoder.identity() if hasattr(text_encoder, "identity") else text_identity(spec)


def _augment_spec(augment: AugmentSpec | dict | str | None, vae_id: dict) -> AugmentSpec | None:
    if augment == "auto":
        return AugmentSpec() if vae_id["kind"] != "debug" else None
    if isinstance(augment, dict):
        augment = AugmentSpec(**augment)
    if augment is not None and not isinstance(augment, AugmentSpec):
        raise ValueError(f"augment must be an AugmentSpec, its dict, 'auto' or None, got {augment!r}")
    return augment if augment is not None and augment.copies > 0 else None
