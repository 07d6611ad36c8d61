"""Training data: the WebDataset shards of ``pipeline.shards`` streamed to every rank as normalised micro-batches.

Order (deterministic, independent of the number of ranks and loader workers):
  * epoch e of the N samples is a permutation drawn from ``(seed, e)``: shards are shuffled, cut into groups of
    ``shuffle_shards`` shards (0: one group = the whole dataset) and the samples of each group are shuffled;
  * epochs are concatenated into one endless stream; global sample g is sample ``g % N`` of epoch ``g // N``;
  * micro-batch j holds samples ``[j*m, (j+1)*m)``; rank r of W takes micro-batches j = r, r + W, r + 2W, ...
    and its loader worker k of K takes every K-th of those (PyTorch's DataLoader returns them round-robin, so
    the order a rank sees does not depend on K).
Augmentation (``data.augment_p``, ``pipeline.augment``): sample g's latents are read from one of its augmented
copies (``latents_aug{k}.npy``, encoded when the dataset was built) with probability p, the draw and k from a
generator seeded by (seed, g): the same in every run, another in every epoch, independent of W and K; p = 0 reads
``latents.npy`` only. Actions, state and text are never augmented.
The data position saved in a checkpoint is therefore one number, ``samples_seen`` (= steps x global batch),
plus the dataset fingerprint; a resume on any worker count continues with the next unseen samples, and the
noise of sample g is seeded from g (``sample_seeds``), so losses do not depend on the data-parallel split.

Reader: each shard's tar headers are indexed once per process (key -> member offsets) and a sample is read by
seeking to its members, so a rank (and a loader worker) reads and decodes only the samples of its own
micro-batches, from the shards of the current shuffle group. Same tars and keys as ``webdataset`` reads; local
or shared filesystems (seekable files) are assumed. With ``data.cache_mb`` each process also keeps the samples it has
decoded (read-only, until the budget is full), so later epochs of a dataset that fits are served from memory.

Reader choice, measured with ``benchmarks/bench_train.py`` on the shared 2-core CPU machine (debug latents
48x4x4x8 fp16; 4 synthetic 200-step episodes = 4 shards of 50 samples; load average 4-9 from other work):
  * this reader, 1 process, decoded + normalised + collated:   1495 samples/s (3675/s at load ~5, tiny shards);
  * a plain ``webdataset.WebDataset`` pipeline, decode only:   1105 samples/s (1709/s);
  * Ray Data ``read_webdataset`` (one block per shard), rows:   105 samples/s (81/s), after a 13 s ``ray.init``.
One rank's debug training step consumes 20-35 samples/s, so this reader covers it 74x (Ray Data 5x). Beyond
speed, ``webdataset``'s rank/worker splitters tie the sample order to W and K and cannot start mid-shard, and
Ray Data's order is not reproducible at sample granularity across worker counts (and it needs <= 0.5 CPU per
train worker on 2 cores, field notes): neither gives "resume on another worker count with the same losses",
hence plain tar reading with a sample index.
"""
from __future__ import annotations

import hashlib
import io
import json
import os
import tarfile
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any, Iterator

import numpy as np
import torch
from torch.utils.data import DataLoader, IterableDataset

from mobilewam.config import ModelConfig
from mobilewam.frames import VAE_STRIDE
from mobilewam.normalize import Normalizer
from mobilewam.types import SAMPLE_KEYS, Batch, member_key

RECORD_EXTS = tuple(SAMPLE_KEYS)  # latents.npy, actions.npy, action_mask.npy, state.npy, meta.json


# ------------------------------------------------------------------------------------------ dataset info
@dataclass
class DatasetInfo:
    root: str
    manifest: dict
    shards: list[str]  # absolute tar paths, manifest order
    counts: list[int]  # samples per shard
    normalizer: Normalizer
    instructions: dict[str, np.ndarray]  # key -> (L, text_dim) float32

    @property
    def num_samples(self) -> int:
        return int(sum(self.counts))

    @property
    def fingerprint(self) -> str:
        """Identifies the sample set: shard names, sizes and checksums."""
        h = hashlib.sha256()
        for s in self.manifest["shards"]:
            h.update(f"{s['name']}:{s['samples']}:{s.get('sha256', '')};".encode())
        return h.hexdigest()[:16]


@dataclass
class ManifestOnly:
    """What the driver knows of a dataset behind a URL: its root and manifest (every training worker downloads
    the shards to its own node). Enough for ``resolve_model_config`` and ``training.compat.check_data``."""
    root: str
    manifest: dict


def open_dataset(data_dir: str) -> DatasetInfo:
    """Read and check ``manifest.json`` (written by ``pipeline.shards``): shards, stats, instructions."""
    from pipeline.manifest import load_instructions, load_manifest

    root = os.path.abspath(data_dir)
    manifest = load_manifest(root)
    where = os.path.join(root, "manifest.json")
    shards = manifest.get("shards") or []
    if not shards:
        raise ValueError(f"{where}: the dataset has no shards (counts: {manifest.get('counts')})")
    if not manifest.get("stats"):
        raise ValueError(f"{where}: no normalisation stats (manifest 'stats' is empty)")
    paths = [os.path.join(root, "shards", s["name"]) for s in shards]
    missing = [p for p in paths if not os.path.isfile(p)]
    if missing:
        raise FileNotFoundError(f"{where} lists {len(missing)} shard(s) not on disk, e.g. {missing[0]}")
    try:
        normalizer = Normalizer.from_dict(manifest["stats"])
    except (KeyError, ValueError, TypeError) as e:
        raise ValueError(f"{where}: bad 'stats' ({e})") from None
    for part, stats in (("action", normalizer.actions), ("state", normalizer.state)):
        dim = manifest.get(f"{part}_dim")
        if dim is not None and stats.dim != int(dim):
            raise ValueError(f"{where}: 'stats' of the {part} have {stats.dim} dims, {part}_dim is {dim}")
    inst_file = os.path.join(root, "instructions.safetensors")
    if not os.path.isfile(inst_file):
        raise FileNotFoundError(f"{root}: instructions.safetensors missing (the dataset was not closed)")
    return DatasetInfo(root, manifest, paths, [int(s["samples"]) for s in shards], normalizer,
                       load_instructions(root))


def resolve_model_config(cfg: ModelConfig, info: DatasetInfo) -> ModelConfig:
    """Set action/state dims from the dataset; check text dim, latent grid, window against the model."""
    return resolve_from_manifest(cfg, info.manifest, os.path.join(info.root, "manifest.json"))


def resolve_from_manifest(cfg: ModelConfig, m: dict, where: str) -> ModelConfig:
    """``resolve_model_config`` from a manifest alone (``where`` names it in errors): what a driver checks when
    the dataset is a URL that only the training workers download."""
    win = m["window"]
    lat_hw = (win["image_hw"][0] // VAE_STRIDE, win["image_hw"][1] // VAE_STRIDE)
    problems = []
    if m["text_encoder"].get("dim") != cfg.world.text_dim:
        problems.append(f"text encoder dim {m['text_encoder'].get('dim')} != model world.text_dim "
                        f"{cfg.world.text_dim}")
    if lat_hw != tuple(cfg.latent_hw):
        problems.append(f"latent grid {lat_hw} (image_hw {win['image_hw']}) != model latent_hw {cfg.latent_hw}")
    if m.get("z_dim", 48) != cfg.world.in_channels:
        problems.append(f"latent channels {m.get('z_dim')} != model in_channels {cfg.world.in_channels}")
    if win["horizon"] != cfg.action.horizon:
        problems.append(f"action horizon {win['horizon']} != model action.horizon {cfg.action.horizon}")
    if win["n_future"] < cfg.n_future:
        problems.append(f"n_future {win['n_future']} < model n_future {cfg.n_future} (more frames needed)")
    if win["action_chunks"] < cfg.action_chunks:
        problems.append(f"action_chunks {win['action_chunks']} < model action_chunks {cfg.action_chunks}")
    if problems:
        raise ValueError(f"{where} does not fit model preset {cfg.name!r}: " + "; ".join(problems))
    return cfg.replace(**{"action.action_dim": int(m["action_dim"]), "action.state_dim": int(m["state_dim"])})


# -------------------------------------------------------------------------------------------- ordering
def epoch_order(counts: list[int], epoch: int, seed: int, shuffle_shards: int) -> np.ndarray:
    """(N, 2) int64 rows (shard index, sample index in shard): the order of epoch `epoch`."""
    rng = np.random.default_rng([int(seed), int(epoch), 0x5EED])
    perm = rng.permutation(len(counts))
    group = shuffle_shards or len(counts)
    parts = []
    for g in range(0, len(perm), group):
        rows = np.concatenate([np.stack([np.full(counts[s], s), np.arange(counts[s])], 1) for s in perm[g:g + group]])
        parts.append(rows[rng.permutation(len(rows))])
    return np.concatenate(parts).astype(np.int64)


def sample_seeds(sample_ids: torch.Tensor | list[int], seed: int) -> list[int]:
    """Per-sample noise seeds from global sample indices (the model derives 8 streams from each)."""
    ids = sample_ids.tolist() if torch.is_tensor(sample_ids) else sample_ids
    return [int(seed) * (1 << 36) + int(g) for g in ids]


def data_position(samples_seen: int, info: DatasetInfo, seed: int, shuffle_shards: int) -> dict:
    n = info.num_samples
    return {"samples_seen": int(samples_seen), "epoch": int(samples_seen // n), "index": int(samples_seen % n),
            "num_samples": n, "fingerprint": info.fingerprint, "seed": int(seed), "shuffle_shards": shuffle_shards}


def check_position(pos: dict, info: DatasetInfo, seed: int, shuffle_shards: int, where: str) -> int:
    """-> samples_seen; refuses a checkpoint taken on another dataset or data order."""
    want = data_position(pos["samples_seen"], info, seed, shuffle_shards)
    diff = [k for k in ("num_samples", "fingerprint", "seed", "shuffle_shards") if pos.get(k) != want[k]]
    if diff:
        raise ValueError(f"{where}: the checkpoint's data position was taken with another dataset or order "
                         f"({', '.join(f'{k}: {pos.get(k)} vs {want[k]}' for k in diff)}); data at {info.root}")
    return int(pos["samples_seen"])


# ---------------------------------------------------------------------------------------------- reading
class ShardReader:
    """Random access to samples of tar shards: a header index per shard, a few open file handles, and optionally
    the decoded samples kept in memory (``cache_bytes``: filled until full, never evicted; arrays read-only)."""

    def __init__(self, paths: list[str], counts: list[int], max_open: int = 32, cache_bytes: int = 0,
                 required: tuple[str, ...] = RECORD_EXTS):
        self.paths, self.counts, self.max_open, self.required = paths, counts, max_open, tuple(required)
        self._index: dict[int, list[dict[str, tuple[int, int]]]] = {}
        self._files: OrderedDict[int, Any] = OrderedDict()
        self.cache_bytes, self.cached_bytes = int(cache_bytes), 0
        self._cache: dict[tuple[int, int, str], dict[str, Any]] = {}

    def _members(self, s: int) -> list[dict[str, tuple[int, int]]]:
        if s not in self._index:
            path, samples, keys = self.paths[s], [], []
            try:
                with tarfile.open(path, "r:") as tar:
                    for mem in tar:
                        if not mem.isfile():
                            continue
                        key, ext = member_key(mem.name)  # webdataset's split (folders part of the key)
                        if not keys or keys[-1] != key:
                            keys.append(key)
                            samples.append({})
                        samples[-1][ext] = (mem.offset_data, mem.size)
            except tarfile.TarError as e:
                raise ValueError(f"{path}: unreadable tar shard ({e})") from None
            if len(samples) != self.counts[s]:
                raise ValueError(f"{path}: holds {len(samples)} samples, the manifest says {self.counts[s]}")
            for key, rec in zip(keys, samples):
                lacking = [e for e in self.required if e not in rec]
                if lacking:
                    raise ValueError(f"{path}: sample {key} lacks {lacking}")
                rec["__key__"] = key  # type: ignore[assignment]
            self._index[s] = samples
        return self._index[s]

    def _file(self, s: int):
        f = self._files.pop(s, None) or open(self.paths[s], "rb")
        self._files[s] = f
        while len(self._files) > self.max_open:
            self._files.popitem(last=False)[1].close()
        return f

    def read(self, s: int, i: int, latents: str = "latents.npy") -> dict[str, Any]:
        """Sample i of shard s; `latents` names the entry returned as ``latents.npy`` (an augmented copy)."""
        if not self.cache_bytes:
            return self._read(s, i, latents)
        hit = self._cache.get((s, i, latents))
        if hit is not None:
            return hit
        out = self._read(s, i, latents)
        size = sum(v.nbytes for v in out.values() if isinstance(v, np.ndarray)) + 512  # + dict / meta overhead
        if self.cached_bytes + size <= self.cache_bytes:
            for v in out.values():
                if isinstance(v, np.ndarray):
                    v.setflags(write=False)  # shared by every later read of this sample
            self._cache[(s, i, latents)] = out
            self.cached_bytes += size
        return out

    def _read(self, s: int, i: int, latents: str) -> dict[str, Any]:
        rec = self._members(s)[i]
        f, out = self._file(s), {"key": rec["__key__"]}
        for ext in RECORD_EXTS:
            entry = latents if ext == "latents.npy" else ext
            if entry not in rec:
                raise ValueError(f"{self.paths[s]}: sample {rec['__key__']} lacks {entry}")
            off, size = rec[entry]
            f.seek(off)
            data = f.read(size)
            where = f"{self.paths[s]}:{rec['__key__']}.{entry}"
            try:
                out[ext] = json.loads(data) if ext.endswith(".json") else np.load(io.BytesIO(data), allow_pickle=False)
            except ValueError as e:
                raise ValueError(f"{where}: cannot decode ({e})") from None
        out["where"] = f"{self.paths[s]}:{rec['__key__']}"
        return out

    def close(self) -> None:
        while self._files:
            self._files.popitem()[1].close()


class Collate:
    """Raw records -> one normalised micro-batch dict of tensors (the fields of ``Batch`` + sample ids)."""

    def __init__(self, cfg: ModelConfig, info: DatasetInfo):
        self.norm, self.inst = info.normalizer, info.instructions
        self.n_lat, self.n_act = 1 + cfg.n_future, cfg.action_tokens
        self.text_len, self.text_dim = cfg.text_len, cfg.world.text_dim
        self.lat_shape = (cfg.world.in_channels, *cfg.latent_hw)
        self.d_a, self.d_s = cfg.action.action_dim, cfg.action.state_dim

    def one(self, r: dict) -> dict[str, np.ndarray]:
        where = r["where"]
        lat, act, mask, state = r["latents.npy"], r["actions.npy"], r["action_mask.npy"], r["state.npy"]
        if lat.ndim != 4 or (lat.shape[0], *lat.shape[2:]) != self.lat_shape or lat.shape[1] < self.n_lat:
            raise ValueError(f"{where}: latents {lat.shape} do not fit the model ({self.lat_shape[0]}, "
                             f">={self.n_lat}, {self.lat_shape[1]}, {self.lat_shape[2]})")
        if act.ndim != 2 or act.shape[1] != self.d_a or len(act) < self.n_act or mask.shape != (len(act),):
            raise ValueError(f"{where}: actions {act.shape} / mask {mask.shape} do not fit ({self.n_act}, {self.d_a})")
        if state.shape != (self.d_s,):
            raise ValueError(f"{where}: state {state.shape} != ({self.d_s},)")
        for name, arr in (("latents", lat), ("actions", act), ("state", state)):
            if arr.dtype.kind != "f":  # bf16 has no npy type: its bits stored as uint16 would be read as numbers
                raise ValueError(f"{where}: {name}.npy is {arr.dtype}, not a float array (float16 / float32)")
            if not np.isfinite(arr).all():
                bad = np.argwhere(~np.isfinite(arr))[0].tolist()
                raise ValueError(f"{where}: {name}.npy holds a non-finite value ({arr[tuple(bad)]} at {bad})")
        if mask.dtype != np.bool_ and not np.isin(mask, (0, 1)).all():
            raise ValueError(f"{where}: action_mask.npy must be 0 / 1 (bool), got values {np.unique(mask)[:5]}")
        key = r["meta.json"].get("instruction_key")
        if key not in self.inst:
            raise ValueError(f"{where}: instruction key {key!r} not in the dataset's instructions.safetensors")
        emb = self.inst[key][: self.text_len]
        text = np.zeros((self.text_len, self.text_dim), np.float32)  # Wan convention: zero padded
        text[: len(emb)] = emb
        m = mask[: self.n_act].astype(np.float32)
        a = self.norm.norm_actions(act[: self.n_act]) * m[:, None]  # rows past the episode end stay 0
        return {"latents": lat[:, : self.n_lat].astype(np.float32), "actions": a, "action_mask": m,
                "state": self.norm.norm_state(state), "text": text}

    def __call__(self, records: list[dict], sample_ids: list[int]) -> dict[str, torch.Tensor]:
        rows = [self.one(r) for r in records]
        out = {k: torch.from_numpy(np.stack([row[k] for row in rows])) for k in rows[0]}
        out["sample_ids"] = torch.tensor(sample_ids, dtype=torch.int64)
        return out


def to_batch(mb: dict[str, torch.Tensor], device=None) -> Batch:
    return Batch(*(mb[k] for k in ("latents", "actions", "action_mask", "state", "text"))).to(device)


# ----------------------------------------------------------------------------------------------- stream
class MicroBatchStream(IterableDataset):
    """Endless micro-batches of one rank, starting at global sample `start_sample` (see module docstring)."""

    def __init__(self, info: DatasetInfo, cfg: ModelConfig, *, micro_batch: int, rank: int, world_size: int,
                 start_sample: int, seed: int, shuffle_shards: int, augment_p: float = 0.0, cache_mb: float = 0.0):
        if start_sample % (micro_batch * world_size):
            raise ValueError(f"start sample {start_sample} is not a multiple of micro_batch x world_size "
                             f"({micro_batch} x {world_size})")
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} outside world size {world_size}")
        self.info, self.collate = info, Collate(cfg, info)
        self.m, self.rank, self.world = micro_batch, rank, world_size
        self.first = start_sample // micro_batch
        self.seed, self.shuffle_shards = seed, shuffle_shards
        self.augment_p, self.cache_bytes = augment_p, int(cache_mb * 2**20)
        self.copies = int((info.manifest.get("augment") or {}).get("copies") or 0)
        if augment_p > 0 and not self.copies:
            raise ValueError(f"{info.root}: data.augment_p={augment_p} but the dataset has no augmented copies")
        self.required = RECORD_EXTS
        if augment_p > 0:  # every copy the manifest promises, checked when a shard is indexed (not when drawn)
            from pipeline.augment import latents_key

            self.required += tuple(latents_key(k) for k in range(self.copies))
        self._orders: OrderedDict[int, np.ndarray] = OrderedDict()

    def _order(self, epoch: int) -> np.ndarray:
        if epoch not in self._orders:
            self._orders[epoch] = epoch_order(self.info.counts, epoch, self.seed, self.shuffle_shards)
            while len(self._orders) > 2:
                self._orders.popitem(last=False)
        return self._orders[epoch]

    def micro_batch_ids(self, t: int) -> list[int]:
        """Global sample indices of this rank's t-th micro-batch."""
        j = self.first + self.rank + t * self.world
        return list(range(j * self.m, (j + 1) * self.m))

    def latents_entry(self, g: int) -> str:
        """Which latents global sample g reads: an augmented copy with probability augment_p (module docstring)."""
        if self.augment_p <= 0:
            return "latents.npy"
        from pipeline.augment import latents_key

        rng = np.random.default_rng([int(self.seed), int(g), 0xA06])
        return latents_key(int(rng.integers(self.copies))) if rng.random() < self.augment_p else "latents.npy"

    def __iter__(self) -> Iterator[dict[str, torch.Tensor]]:
        w = torch.utils.data.get_worker_info()
        k, K = (w.id, w.num_workers) if w is not None else (0, 1)
        group = self.shuffle_shards or len(self.info.counts)  # shards a shuffle group reads from
        reader = ShardReader(self.info.shards, self.info.counts, max_open=min(max(32, group), 256),
                             cache_bytes=self.cache_bytes // K,  # the budget is the rank's: split over workers
                             required=self.required)
        n = self.info.num_samples
        try:
            t = k
            while True:
                ids = self.micro_batch_ids(t)
                recs = [reader.read(*self._order(g // n)[g % n], latents=self.latents_entry(g)) for g in ids]
                yield self.collate(recs, ids)
                t += K
        finally:
            reader.close()


def make_loader(info: DatasetInfo, cfg: ModelConfig, *, micro_batch: int, rank: int, world_size: int,
                start_sample: int, seed: int, shuffle_shards: int = 0, num_workers: int = 0,
                prefetch_factor: int = 2, augment_p: float = 0.0, cache_mb: float = 0.0) -> DataLoader:
    stream = MicroBatchStream(info, cfg, micro_batch=micro_batch, rank=rank, world_size=world_size,
                              start_sample=start_sample, seed=seed, shuffle_shards=shuffle_shards,
                              augment_p=augment_p, cache_mb=cache_mb)
    return DataLoader(stream, batch_size=None, num_workers=num_workers,
                      prefetch_factor=prefetch_factor if num_workers else None, persistent_workers=False)


# ------------------------------------------------------------------------------------- synthetic dataset
SYNTH_INSTRUCTIONS = ("push the block to the left", "drive to the counter", "open the drawer")


def synthetic_episodes(n: int, steps: int, seed: int = 0, action_dim: int = 13, state_dim: int = 18,
                       view_hw: tuple[int, int] = (32, 32)):
    """Episodes whose actions are a fixed linear function of the proprio state (a learnable policy).

    State follows s_{t+1} = M s_t (damped 2-D rotations, shared by all episodes), a_t = W s_t + 0.01 noise, so
    an action chunk a_t..a_{t+H-1} = W M^k s_t is determined by s_t. The head view shows a bright square at a
    position given by (s_0, s_1) and the wrist view a colour given by (s_2, s_3, s_4): the video moves with
    the state, so future frames are predictable from the present one.
    """
    from mobilewam.types import Episode

    g = np.random.default_rng([seed, 7])
    M = np.zeros((state_dim, state_dim))
    for i in range(0, state_dim - 1, 2):
        th = g.uniform(0.05, 0.3)
        M[i:i + 2, i:i + 2] = 0.995 * np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    if state_dim % 2:
        M[-1, -1] = 0.99
    W = g.normal(size=(action_dim, state_dim)) / np.sqrt(state_dim)
    h, w = view_hw
    eps = []
    for e in range(n):
        r = np.random.default_rng([seed, e])
        s = [r.normal(size=state_dim)]
        for _ in range(steps - 1):
            s.append(M @ s[-1])
        state = np.stack(s).astype(np.float32)  # (T, d_s)
        actions = (state @ W.T + 0.01 * r.normal(size=(steps, action_dim))).astype(np.float32)  # (T, d_a)
        head = np.full((steps, h, w, 3), 20, np.uint8)
        wrist = np.zeros((steps, h, w, 3), np.uint8)
        q = max(2, h // 5)
        for t in range(steps):
            y = int((np.tanh(state[t, 0] / 2) + 1) / 2 * (h - q))
            x = int((np.tanh(state[t, 1] / 2) + 1) / 2 * (w - q))
            head[t, y:y + q, x:x + q] = (230, 200, 40)
            wrist[t] = (127 + 120 * np.tanh(state[t, 2:5] / 2)).astype(np.uint8)
        text = SYNTH_INSTRUCTIONS[e % len(SYNTH_INSTRUCTIONS)]
        eps.append(Episode(f"synth{e:04d}", head, wrist, actions, state, text))
    return eps


def write_synthetic_dataset(out_dir: str, *, episodes: int = 12, steps: int = 40, n_future: int = 3,
                            action_chunks: int = 1, horizon: int = 4, image_hw: tuple[int, int] = (64, 128),
                            seed: int = 0, text_encoder: str = "debug", maxcount: int = 1000,
                            augment=None) -> dict:
    """Write (or reuse, when complete) a synthetic dataset with the real writer, debug VAE and text encoder."""
    from mobilewam.text import load_text_encoder
    from mobilewam.vae import load_vae
    from pipeline.manifest import load_manifest
    from pipeline.shards import DatasetWriter, WindowSpec

    spec = WindowSpec(n_future=n_future, action_chunks=action_chunks, horizon=horizon, image_hw=image_hw)
    if os.path.exists(os.path.join(out_dir, "manifest.json")):
        m = load_manifest(out_dir)
        aug = augment.to_dict() if hasattr(augment, "to_dict") else augment
        if m["window"] == spec.to_dict() and m["counts"]["episodes"] == episodes and m.get("augment") == aug:
            return m
    eps = synthetic_episodes(episodes, steps, seed)
    with DatasetWriter(out_dir, spec, load_vae("debug"), load_text_encoder(text_encoder), robot="fetch",
                       source="sim", overwrite=True, maxcount=maxcount, augment=augment) as w:
        for ep in eps:
            w.add_episode(ep)
    return load_manifest(out_dir)
