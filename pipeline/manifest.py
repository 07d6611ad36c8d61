"""Manifest, verification and the minimal read side of the dataset written by ``pipeline.shards``.

``manifest.json`` (deterministic: no timestamps, sorted keys):
  schema_version, counts {episodes, samples, shards, skipped}, shards [{name, sha256, bytes, samples, episode}],
  episodes [{episode, samples, steps, windows_dropped, instruction_key, shards, report}],
  skipped [{episode, reason, ...}], stats {actions, state: {mean, std, q01, q99, count}} over every step of
  the kept episodes, window (WindowSpec), vae, z_dim, text_encoder {spec, dim, kind, config_sha256}, robot,
  source, profile, action_dim, state_dim, instructions {file, sha256, count},
  vae_identity {spec, kind, config_sha256, z_dim, spatial, temporal, latents_mean, latents_std},
  latent {channels, spatial, temporal}, augment (``pipeline.augment.AugmentSpec`` dict, or null).
Manifests written before the identities were recorded (no ``vae_identity``) still load: ``data_identity``
derives them from the ``vae`` / ``text_encoder`` specs (the debug VAE's identity is known; a real VAE's is read
from its folder if it still exists, else its kind is "unknown"), with channels from ``z_dim`` and the 16x / 4x
compression of the only VAE layout the writer ever produced.

Read side for training (keep it simple; the loader builds on it):
  * ``load_manifest(out_dir)``, ``shard_paths(out_dir)`` (sorted), ``load_instructions(out_dir)`` ->
    ``{instruction_key: (L, dim) float32}`` (cut to real length; zero-pad to text_len at collate time);
  * ``iter_samples(out_dir)`` -> dicts ``{key, latents (48, 1+n, h, w) fp16, actions (A, d_a) f32,
    action_mask (A,) u8, state (d_s,) f32, meta}``. The shards are plain webdataset tars, so
    ``webdataset.WebDataset(shard_paths(out_dir))`` reads them too (keys have no dots).
"""
from __future__ import annotations

import glob
import hashlib
import io
import json
import os
import tarfile
from typing import Any, Iterator

import numpy as np

from mobilewam.runtime.files import atomic_write_bytes, atomic_write_json
from mobilewam.types import SAMPLE_KEYS, SCHEMA_VERSION, member_key

META_FIELDS = {"instruction_key", "episode", "step", "source", "robot", "frame_index"}
IDENTITY_KEYS = ("vae_identity", "text_identity", "latent", "augment")  # recorded since issue 17


# -------------------------------------------------------------------------------------------- small helpers
def instruction_key(text: str) -> str:
    from mobilewam.text import clean_prompt

    return "i" + hashlib.sha256(clean_prompt(text).encode()).hexdigest()[:15]


def sha256_file(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def norm_stats(x: np.ndarray) -> dict:
    """(N, d) -> {mean, std, q01, q99, count} per dimension (float64 math, lists of floats)."""
    x = np.asarray(x, np.float64)
    return {"mean": x.mean(0).tolist(), "std": x.std(0).tolist(), "q01": np.quantile(x, 0.01, axis=0).tolist(),
            "q99": np.quantile(x, 0.99, axis=0).tolist(), "count": int(len(x))}


# --------------------------------------------------------------------------------------------- manifest
def _records(out_dir: str) -> list[dict]:
    recs = []
    for path in sorted(glob.glob(os.path.join(out_dir, "episodes", "*.json"))):
        with open(path) as f:
            recs.append(json.load(f))
    return recs


def _store_instructions(out_dir: str, texts: dict[str, str], text_encoder) -> dict:
    from safetensors.numpy import save

    inst_dir = os.path.join(out_dir, "instructions")
    missing = [k for k in sorted(texts) if not os.path.exists(os.path.join(inst_dir, f"{k}.npy"))]
    if missing:
        if text_encoder is None or isinstance(text_encoder, str):
            raise RuntimeError(f"{out_dir}: {len(missing)} instruction(s) have no stored embedding and this writer "
                               f"has only the text encoder spec {text_encoder!r}, not the encoder")
        for k, emb in zip(missing, text_encoder.encode([texts[k] for k in missing])):
            buf = io.BytesIO()
            np.save(buf, emb.astype(np.float32), allow_pickle=False)
            atomic_write_bytes(os.path.join(inst_dir, f"{k}.npy"), buf.getvalue())
    embs = {k: np.load(os.path.join(inst_dir, f"{k}.npy"), allow_pickle=False) for k in sorted(texts)}
    dims = {e.shape[1] for e in embs.values()}
    if len(dims) > 1:
        raise ValueError(f"{out_dir}: stored instruction embeddings have different widths {sorted(dims)}")
    path = os.path.join(out_dir, "instructions.safetensors")
    atomic_write_bytes(path, save(embs) if embs else save({}))
    atomic_write_json(os.path.join(out_dir, "instructions.json"),
                      {k: {"text": texts[k], "tokens": int(embs[k].shape[0])} for k in sorted(texts)})
    return {"file": "instructions.safetensors", "sha256": sha256_file(path), "count": len(embs),
            "dim": dims.pop() if dims else None}


def build_manifest(out_dir: str, settings: dict, text_encoder) -> dict:
    from safetensors.numpy import load_file

    recs = _records(out_dir)
    ok = [r for r in recs if r["status"] == "ok"]
    skipped = [r for r in recs if r["status"] == "skipped"]
    shard_dir = os.path.join(out_dir, "shards")
    for r in ok:
        for s in r["shards"]:
            if not os.path.exists(os.path.join(shard_dir, s["name"])):
                raise FileNotFoundError(f"{out_dir}: episode {r['episode']} lists shard {s['name']}, not on disk")
    for key in ("action_dim", "state_dim"):
        dims = {r[key] for r in ok}
        if len(dims) > 1:
            by = {d: [r["episode"] for r in ok if r[key] == d][:3] for d in dims}
            raise ValueError(f"{out_dir}: episodes disagree on {key}: {by} (profile or shape mismatch)")
    texts = {r["instruction_key"]: r["instruction"] for r in ok}
    inst = _store_instructions(out_dir, texts, text_encoder)
    stats = None
    if ok:
        arrays = [load_file(os.path.join(out_dir, "episodes", f"{r['episode']}.safetensors")) for r in ok]
        stats = {k: norm_stats(np.concatenate([a[k] for a in arrays])) for k in ("actions", "state")}
    shards = [{**s, "episode": r["episode"]} for r in ok for s in r["shards"]]
    shards.sort(key=lambda s: s["name"])
    text_dim = getattr(text_encoder, "dim", None) if not isinstance(text_encoder, str) else None
    text_id = settings.get("text_identity") or {}
    manifest = {
        **{k: settings[k] for k in ("schema_version", "window", "vae", "z_dim", "robot", "source", "profile")},
        **{k: settings.get(k) for k in ("vae_identity", "latent", "augment")},
        "text_encoder": {"spec": settings["text_encoder"], "dim": inst["dim"] or text_dim or text_id.get("dim"),
                         "kind": text_id.get("kind"), "config_sha256": text_id.get("config_sha256")},
        "action_dim": ok[0]["action_dim"] if ok else settings["action_dim"],
        "state_dim": ok[0]["state_dim"] if ok else settings["state_dim"],
        "counts": {"episodes": len(ok), "samples": sum(r["samples"] for r in ok), "shards": len(shards),
                   "skipped": len(skipped)},
        "shards": shards,
        "episodes": [{k: r[k] for k in ("episode", "samples", "steps", "windows_dropped", "instruction_key",
                                          "report")} | {"shards": [s["name"] for s in r["shards"]]} for r in ok],
        "skipped": [{k: v for k, v in r.items() if k != "status"} for r in skipped],
        "stats": stats,
        "instructions": inst,
    }
    atomic_write_json(os.path.join(out_dir, "manifest.json"), manifest)
    return manifest


# ------------------------------------------------------------------------------------------------ reading
def load_manifest(out_dir: str) -> dict:
    path = os.path.join(out_dir, "manifest.json")
    if not os.path.exists(path):
        raise FileNotFoundError(f"{out_dir}: no manifest.json (not a dataset, or the conversion never finished)")
    with open(path) as f:
        try:
            m = json.load(f)
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}: not valid JSON ({e}); a dataset's manifest is written last, by the "
                             f"converter: re-run it") from None
    if not isinstance(m, dict):
        raise ValueError(f"{path}: expected a JSON object, got {type(m).__name__}")
    if m.get("schema_version") != SCHEMA_VERSION:
        raise ValueError(f"{path}: schema_version {m.get('schema_version')} != supported {SCHEMA_VERSION}")
    missing = [k for k in ("window", "counts", "shards", "episodes") if k not in m]
    if missing:
        raise ValueError(f"{path}: lacks {missing} (not a complete dataset manifest)")
    return m


def data_identity(m: dict) -> dict:
    """{vae, text, latent, augment, legacy}: what the dataset's latents and embeddings are (see module docstring)."""
    from mobilewam.frames import VAE_STRIDE, VAE_TEMPORAL
    from mobilewam.text import text_identity
    from mobilewam.vae import vae_identity

    te = m.get("text_encoder") or {}
    if m.get("vae_identity"):
        return {"vae": m["vae_identity"], "text": te, "latent": m["latent"], "augment": m.get("augment"),
                "legacy": False}
    spec = m.get("vae")
    try:
        vae = vae_identity(spec)
    except (FileNotFoundError, ValueError, TypeError):
        vae = {"spec": spec, "kind": "unknown"}
    text = dict(te)
    if te.get("spec"):
        try:
            text = {**text_identity(te["spec"]), "dim": te.get("dim")}
        except (FileNotFoundError, ValueError):
            text["kind"] = "unknown"
    return {"vae": vae, "text": text, "legacy": True, "augment": None,
            "latent": {"channels": int(m.get("z_dim", 48)), "spatial": VAE_STRIDE, "temporal": VAE_TEMPORAL}}


def shard_paths(out_dir: str) -> list[str]:
    return [os.path.join(out_dir, "shards", s["name"]) for s in load_manifest(out_dir)["shards"]]


def load_instructions(out_dir: str) -> dict[str, np.ndarray]:
    from safetensors.numpy import load_file

    return dict(load_file(os.path.join(out_dir, "instructions.safetensors")))


def _decode(ext: str, data: bytes, where: str) -> Any:
    if ext.endswith(".npy"):
        return np.load(io.BytesIO(data), allow_pickle=False)
    if ext.endswith(".json"):
        return json.loads(data)
    raise ValueError(f"{where}: unexpected record entry .{ext}")


def iter_shard(path: str, decode: bool = True) -> Iterator[dict]:
    """Samples of one tar in order: ``{"key": ..., "latents.npy": ..., ...}`` (decoded when ``decode``)."""
    cur: dict | None = None
    with tarfile.open(path, "r|") as tar:
        for member in tar:
            if not member.isfile():
                raise ValueError(f"{path}: tar entry {member.name!r} is not a regular file")
            key, ext = member_key(member.name)
            data = tar.extractfile(member).read()
            if cur is not None and cur["key"] != key:
                yield cur
                cur = None
            if cur is None:
                cur = {"key": key}
            if ext in cur:
                raise ValueError(f"{path}: sample {key} has .{ext} twice")
            cur[ext] = _decode(ext, data, f"{path}:{member.name}") if decode else data
    if cur is not None:
        yield cur


def iter_samples(out_dir: str, shards: list[str] | None = None) -> Iterator[dict]:
    """Decoded samples of the dataset (all shards in manifest order, or the given shard paths)."""
    for path in shards or shard_paths(out_dir):
        for s in iter_shard(path):
            yield {"key": s["key"], "latents": s["latents.npy"], "actions": s["actions.npy"],
                   "action_mask": s["action_mask.npy"], "state": s["state.npy"], "meta": s["meta.json"]}


# ------------------------------------------------------------------------------------------------- verify
def _check_sample(s: dict, m: dict, where: str) -> list[str]:
    from pipeline.augment import latents_key

    errs = []
    names = set(s) - {"key"}
    aug = [latents_key(k) for k in range(((m.get("augment") or {}).get("copies") or 0))]
    if names != set(SAMPLE_KEYS) | set(aug):
        return [f"{where}: entries {sorted(names)} != {sorted(set(SAMPLE_KEYS) | set(aug))}"]
    w = m["window"]
    lat = ((m["z_dim"], 1 + w["n_future"], w["image_hw"][0] // 16, w["image_hw"][1] // 16), np.float16)
    want = {
        "latents.npy": lat, **{k: lat for k in aug},
        "actions.npy": ((w["action_chunks"] * w["horizon"], m["action_dim"]), np.float32),
        "action_mask.npy": ((w["action_chunks"] * w["horizon"],), np.uint8),
        "state.npy": ((m["state_dim"],), np.float32),
    }
    for name, (shape, dtype) in want.items():
        a = s[name]
        if a.shape != tuple(shape) or a.dtype != dtype:
            errs.append(f"{where}: {name} is {a.dtype} {a.shape}, manifest implies {np.dtype(dtype)} {tuple(shape)}")
        elif a.dtype != np.uint8 and not np.isfinite(a).all():
            errs.append(f"{where}: {name} has NaN/inf")
    meta = s["meta.json"]
    if not isinstance(meta, dict) or set(meta) != META_FIELDS:
        errs.append(f"{where}: meta.json fields {sorted(meta) if isinstance(meta, dict) else meta} != "
                    f"{sorted(META_FIELDS)}")
    elif s["key"] != f"{meta['episode']}_{meta['step']:06d}":
        errs.append(f"{where}: key {s['key']} does not match meta episode/step")
    return errs


def verify(out_dir: str, *, progress: bool = False) -> dict:
    """Re-check every shard against the manifest: sha256, size, sample counts, decodable records with the
    manifest's shapes, unique keys, instruction keys present, no unlisted shard. ``ok`` False on any mismatch."""
    errors: list[str] = []
    notes: list[str] = []
    try:
        m = load_manifest(out_dir)
    except (OSError, ValueError) as e:
        return {"ok": False, "errors": [str(e)], "notes": [], "shards": 0, "samples": 0}
    errors += _check_stats(m)
    if not (m.get("counts") or {}).get("samples"):
        notes.append("the dataset holds no samples (every episode skipped: see the manifest's 'skipped')")
    shard_dir = os.path.join(out_dir, "shards")
    listed = {s["name"] for s in m["shards"]}
    on_disk = {os.path.basename(p) for p in glob.glob(os.path.join(shard_dir, "*.tar"))}
    errors += [f"shard {n} is on disk but not in the manifest" for n in sorted(on_disk - listed)]
    inst_path = os.path.join(out_dir, m["instructions"]["file"])
    inst_keys: set[str] = set()
    if not os.path.exists(inst_path):
        errors.append(f"{inst_path} missing")
    elif sha256_file(inst_path) != m["instructions"]["sha256"]:
        errors.append(f"{inst_path}: sha256 differs from the manifest")
    else:
        inst_keys = set(load_instructions(out_dir))
    keys: set[str] = set()
    n_samples = 0
    shards = m["shards"]
    if progress:
        from tqdm import tqdm
        shards = tqdm(shards, desc="verify", unit="shard")
    for s in shards:
        path = os.path.join(shard_dir, s["name"])
        if not os.path.exists(path):
            errors.append(f"shard {s['name']} listed in the manifest is missing")
            continue
        if not isinstance(s.get("samples"), int) or isinstance(s.get("samples"), bool):
            errors.append(f"shard {s['name']}: 'samples' must be an integer, got {s.get('samples')!r}")
        if "bytes" not in s or "sha256" not in s:  # a manifest written by other tools may leave them out
            notes.append(f"shard {s['name']}: no 'bytes' / 'sha256' recorded: size and checksum not checked")
        elif os.path.getsize(path) != s["bytes"] or sha256_file(path) != s["sha256"]:
            errors.append(f"shard {s['name']}: checksum/size differs from the manifest (modified or truncated)")
        count = 0
        try:
            for rec in iter_shard(path):
                count += 1
                where = f"{s['name']}:{rec['key']}"
                if rec["key"] in keys:
                    errors.append(f"{where}: duplicate sample key")
                keys.add(rec["key"])
                errs = _check_sample(rec, m, where)
                errors += errs
                if not errs and rec["meta.json"]["instruction_key"] not in inst_keys:
                    errors.append(f"{where}: instruction_key {rec['meta.json']['instruction_key']} not stored")
        except (tarfile.TarError, ValueError, OSError, EOFError) as e:
            errors.append(f"shard {s['name']}: unreadable ({type(e).__name__}: {e})")
        if count != s.get("samples"):
            errors.append(f"shard {s['name']}: {count} samples, manifest says {s.get('samples')!r}")
        n_samples += count
    if n_samples != m["counts"]["samples"]:
        errors.append(f"{n_samples} samples in shards, manifest counts {m['counts']['samples']}")
    return {"ok": not errors, "errors": errors, "notes": notes, "shards": len(m["shards"]), "samples": n_samples}


def _check_stats(m: dict) -> list[str]:
    """The normalisation stats as training reads them: finite, one length per part, that part's dims."""
    from mobilewam.normalize import Stats

    errs = []
    if not m.get("stats"):  # a dataset of only skipped episodes has no samples to take statistics of
        return [] if not (m.get("counts") or {}).get("samples") else ["manifest has no normalisation 'stats'"]
    for part, key in (("action", "actions"), ("state", "state")):
        if key not in m["stats"]:
            errs.append(f"manifest 'stats' lack the {part} ('{key}')")
            continue
        try:
            st = Stats.from_dict(m["stats"][key])
        except (KeyError, ValueError, TypeError) as e:
            errs.append(f"manifest 'stats' of the {part}: {e}")
            continue
        if st.dim != m.get(f"{part}_dim"):
            errs.append(f"manifest 'stats' of the {part} have {st.dim} dims, {part}_dim is {m.get(f'{part}_dim')}")
    return errs


# --------------------------------------------------------------------------------------- the summary (data info)
def dataset_summary(out_dir: str) -> dict:
    """What a dataset folder holds, from its manifest alone (``mobilewam data info DS``): counts, window, latent
    and text identities, per-dimension statistics, episodes and skipped ones with their reasons."""
    m = load_manifest(out_dir)
    w, ident = m.get("window") or {}, m.get("vae_identity") or {}
    hw = w.get("image_hw") or [0, 0]
    lat = m.get("latent") or {"channels": m.get("z_dim"), "spatial": 16, "temporal": 4}
    sp = lat.get("spatial") or 16
    return {"dataset": os.path.abspath(out_dir), "robot": m.get("robot"), "source": m.get("source"),
            "schema_version": m.get("schema_version"), "counts": m.get("counts") or {},
            "window": w, "latents_shape": [lat.get("channels"), 1 + int(w.get("n_future", 0)), hw[0] // sp, hw[1] // sp],
            "vae": {"spec": m.get("vae"), "kind": ident.get("kind"), "config_sha256": ident.get("config_sha256")},
            "text_encoder": {k: (m.get("text_encoder") or {}).get(k) for k in ("spec", "kind", "dim")},
            "augment_copies": int((m.get("augment") or {}).get("copies") or 0),
            "action_dim": m.get("action_dim"), "state_dim": m.get("state_dim"), "stats": m.get("stats"),
            "episodes": [{k: e.get(k) for k in ("episode", "samples", "steps", "windows_dropped", "instruction_key")}
                         for e in m.get("episodes") or []],
            "skipped": [{"episode": s.get("episode"), "reason": s.get("reason")} for s in m.get("skipped") or []],
            "instructions": m.get("instructions") or {}}


def format_dataset_summary(d: dict, max_rows: int = 20) -> str:
    """``dataset_summary`` as text: a header, a statistics table per part, episodes (first ``max_rows``), skipped."""
    c, w = d["counts"], d["window"]
    lines = [f"dataset {d['dataset']}: robot {d['robot']}, source {d['source']}, schema {d['schema_version']}",
             f"  {c.get('samples', 0)} samples in {c.get('shards', 0)} shards from {c.get('episodes', 0)} episodes "
             f"({c.get('skipped', 0)} skipped)",
             f"  window: n_future {w.get('n_future')}, action_chunks {w.get('action_chunks')}, horizon "
             f"{w.get('horizon')}, stride {w.get('stride')}, composite {w.get('image_hw')} -> latents "
             f"{tuple(d['latents_shape'])} per sample",
             f"  VAE {d['vae']['spec']} (kind {d['vae']['kind']}); text encoder {d['text_encoder']['spec']} (dim "
             f"{d['text_encoder']['dim']}); {d['instructions'].get('count', 0)} instructions; augmented copies "
             f"{d['augment_copies']}"]
    for part, key in (("action", "actions"), ("state", "state")):
        st = (d["stats"] or {}).get(key)
        lines += ["", f"| {part} dim ({d[f'{part}_dim']}) | mean | std | q01 | q99 |", "|---:|---:|---:|---:|---:|"]
        if not st:
            lines.append("| (no statistics: no samples) | | | | |")
            continue
        for i in range(len(st["mean"])):
            lines.append(f"| {i} | {st['mean'][i]:.4g} | {st['std'][i]:.4g} | {st['q01'][i]:.4g} | "
                         f"{st['q99'][i]:.4g} |")
    eps = d["episodes"]
    lines += ["", "| episode | samples | steps | windows dropped | instruction |", "|---|---:|---:|---:|---|"]
    for e in eps[:max_rows]:
        lines.append(f"| {e['episode']} | {e['samples']} | {e['steps']} | {e['windows_dropped']} | "
                     f"{e['instruction_key']} |")
    if len(eps) > max_rows:
        lines.append(f"| ... {len(eps) - max_rows} more (--json lists all) | | | | |")
    if d["skipped"]:
        lines += ["", "| skipped episode | reason |", "|---|---|"]
        lines += [f"| {s['episode']} | {s['reason']} |" for s in d["skipped"][:max_rows]]
        if len(d["skipped"]) > max_rows:
            lines.append(f"| ... {len(d['skipped']) - max_rows} more | |")
    return "\n".join(lines)
