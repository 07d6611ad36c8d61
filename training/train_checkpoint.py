"""Training checkpoints: torch distributed checkpoint (DCP) of model + optimiser shards, plus scheduler, data
position and RNG; resume by run name, also on another number of workers; consolidated deployment export.

One checkpoint = one folder ``RUN/step_XXXXXXXX/``:
  .metadata, __R_0.distcp     DCP: {"model": sharded state dict, "optim": sharded optimiser state} (each rank
                              writes its own shard file; rank 0 the metadata)
  trainer_state.json          rank 0: step, data position, scheduler state, world size, configs, dataset specs
  rng_rankR.pt                each rank's torch RNG state (restored where the rank exists on resume)
A step-0 checkpoint (``stop_at=0``: the initialised weights, e.g. from a pretrained folder) holds the model only
(``optimizer_saved`` false): DCP would otherwise initialise the AdamW state by a zero-lr step, whose step counter
would change the first real update; resuming from it starts with a fresh optimiser, as a straight run does.
Atomicity: without Ray, every rank writes into ``RUN/.staging-step_X`` and rank 0 renames it to
``RUN/step_X`` after a barrier (``os.replace``); with Ray, every rank writes a private temp folder and
``ray.train.report`` uploads and registers them as one checkpoint (Ray merges the ranks' files). A folder
only counts as a checkpoint when its DCP metadata, every file that metadata names, and trainer_state.json
exist (``is_complete``), so a half-written one is never resumed from.
Resharding: DCP stores tensors with their global shapes, so a checkpoint written by W ranks loads on any
W' (or into a plain unsharded module).
"""
from __future__ import annotations

import contextlib
import glob
import json
import os
import shutil
import warnings

import torch
import torch.distributed as dist
import torch.distributed.checkpoint as dcp
from torch.distributed.checkpoint.state_dict import (StateDictOptions, get_model_state_dict, get_state_dict,
                                                     set_model_state_dict, set_state_dict)

from mobilewam.runtime.files import atomic_write_text

FORMAT, VERSION = "mobilewam-train", 1
STATE_FILE = "trainer_state.json"
PREFIX = "step_"


def step_dir_name(step: int) -> str:
    return f"{PREFIX}{step:08d}"


def _distributed() -> bool:
    return dist.is_available() and dist.is_initialized()


@contextlib.contextmanager
def _dcp_quiet():
    """DCP warns on every single-process save/load that it assumes a single process: here that is the intent."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="torch.distributed is disabled, unavailable or uninitialized")
        yield


def _barrier() -> None:
    if _distributed():
        dist.barrier()


# ------------------------------------------------------------------------------------------- save / load
def save_state(ckpt_dir: str, model, optimizer, trainer_state: dict, rank: int) -> str:
    """Collective: every rank writes its shards into `ckpt_dir` (shared, or private per rank under Ray).
    ``optimizer=None`` saves the model only (a step-0 checkpoint)."""
    os.makedirs(ckpt_dir, exist_ok=True)
    if optimizer is None:
        sd = {"model": get_model_state_dict(model)}
    else:
        msd, osd = get_state_dict(model, optimizer)
        sd = {"model": msd, "optim": osd}
    with _dcp_quiet():
        dcp.save(sd, checkpoint_id=ckpt_dir, no_dist=not _distributed())
    torch.save(torch.get_rng_state(), os.path.join(ckpt_dir, f"rng_rank{rank}.pt"))
    if rank == 0:
        state = {"format": FORMAT, "version": VERSION, **trainer_state,  # floats kept as floats (NaN included)
                 "optimizer_saved": optimizer is not None}
        atomic_write_text(os.path.join(ckpt_dir, STATE_FILE), json.dumps(state, indent=1, sort_keys=True))
    return ckpt_dir


def read_trainer_state(ckpt_dir: str) -> dict:
    path = os.path.join(ckpt_dir, STATE_FILE)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{ckpt_dir}: not a training checkpoint (no {STATE_FILE})")
    try:
        with open(path) as f:
            state = json.load(f)
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: invalid JSON ({e})") from None
    if state.get("format") != FORMAT or state.get("version") != VERSION:
        raise ValueError(f"{path}: format {state.get('format')!r} v{state.get('version')} is not "
                         f"{FORMAT!r} v{VERSION}")
    return state


def load_state(ckpt_dir: str, model, optimizer, rank: int) -> dict:
    """Collective: fill model + optimiser (any sharding) from `ckpt_dir`; returns trainer_state (with
    ``rng_restored``: False when this rank did not exist in the run that wrote the checkpoint)."""
    if not is_complete(ckpt_dir):
        raise ValueError(f"{ckpt_dir}: incomplete checkpoint (DCP metadata, shard files or {STATE_FILE} missing)")
    state = read_trainer_state(ckpt_dir)
    if not state.get("optimizer_saved", True):  # model only: the optimiser stays fresh
        sd = {"model": get_model_state_dict(model)}
        with _dcp_quiet():
            dcp.load(sd, checkpoint_id=ckpt_dir, no_dist=not _distributed())
        set_model_state_dict(model, sd["model"])
    else:
        msd, osd = get_state_dict(model, optimizer)
        sd = {"model": msd, "optim": osd}
        with _dcp_quiet():
            dcp.load(sd, checkpoint_id=ckpt_dir, no_dist=not _distributed())
        set_state_dict(model, optimizer, model_state_dict=sd["model"], optim_state_dict=sd["optim"])
    rng = os.path.join(ckpt_dir, f"rng_rank{rank}.pt")
    state["rng_restored"] = os.path.isfile(rng)
    if state["rng_restored"]:
        torch.set_rng_state(torch.load(rng, weights_only=True))
    return state


def is_complete(ckpt_dir: str) -> bool:
    if not (os.path.isfile(os.path.join(ckpt_dir, ".metadata")) and os.path.isfile(os.path.join(ckpt_dir, STATE_FILE))):
        return False
    try:
        meta = dcp.FileSystemReader(ckpt_dir).read_metadata()
    except Exception as e:  # a truncated metadata file (a crash mid-upload): not a usable checkpoint
        warnings.warn(f"{ckpt_dir}/.metadata: unreadable DCP metadata ({e}); ignoring this checkpoint")
        return False
    files = {info.relative_path for info in (meta.storage_data or {}).values()}
    return all(os.path.isfile(os.path.join(ckpt_dir, f)) for f in files)


def list_checkpoints(run_dir: str) -> list[tuple[int, str]]:
    """Complete checkpoints of a run, oldest first, as (step, path)."""
    out = []
    for path in glob.glob(os.path.join(run_dir, f"{PREFIX}*")):
        name = os.path.basename(path)
        if os.path.isdir(path) and name[len(PREFIX):].isdigit() and is_complete(path):
            out.append((int(name[len(PREFIX):]), path))
    return sorted(out)


def latest_checkpoint(run_dir: str) -> str | None:
    ckpts = list_checkpoints(run_dir)
    return ckpts[-1][1] if ckpts else None


# --------------------------------------------------------------------------------- local commit protocol
def save_local(run_dir: str, step: int, model, optimizer, trainer_state: dict, rank: int, keep: int) -> str:
    """Without Ray: stage, barrier, rank 0 renames into place and prunes old checkpoints, barrier."""
    final = os.path.join(run_dir, step_dir_name(step))
    staging = os.path.join(run_dir, f".staging-{step_dir_name(step)}")
    if rank == 0:
        shutil.rmtree(staging, ignore_errors=True)
        os.makedirs(staging)
    _barrier()
    save_state(staging, model, optimizer, trainer_state, rank)
    _barrier()
    if rank == 0:
        if os.path.exists(final):  # a stale checkpoint of an earlier attempt at this step
            shutil.rmtree(final)
        os.replace(staging, final)
        for _, old in list_checkpoints(run_dir)[:-keep]:
            shutil.rmtree(old)
    _barrier()
    return final


# --------------------------------------------------------------------------------------- deployment export
def export_deploy(model, out_dir: str, model_cfg, dataset: dict, rank: int, extra: dict | None = None):
    """Collective: consolidate the sharded weights (full state dict on CPU), drop CoF / video-head parameters,
    rank 0 writes the deployment folder with ``mobilewam.deploy_checkpoint.save_deploy``."""
    from mobilewam.deploy_checkpoint import save_deploy
    from mobilewam.model.mobilewam import TRAIN_ONLY_PREFIXES
    from mobilewam.normalize import Normalizer

    full = get_model_state_dict(model, options=StateDictOptions(full_state_dict=True, cpu_offload=True))
    path = None
    if rank == 0:
        state = {k: v for k, v in full.items() if not k.startswith(TRAIN_ONLY_PREFIXES)}
        path = save_deploy(out_dir, state, model_cfg, Normalizer.from_dict(dataset["stats"]), vae=dataset["vae"],
                           text_encoder=dataset["text_encoder"], extra=extra, profile=dataset.get("profile"))
    _barrier()
    return path


def export_from_checkpoint(ckpt_dir: str, out_dir: str) -> str:
    """Offline, one process: load a (sharded) training checkpoint into a plain model and export it."""
    from pathlib import Path

    from mobilewam.config import ModelConfig
    from mobilewam.deploy_checkpoint import check_replaceable
    from mobilewam.model.mobilewam import build_model

    check_replaceable(Path(out_dir))  # before the load: a run folder or other files given as --out stay untouched
    state = read_trainer_state(ckpt_dir)
    cfg = ModelConfig.from_dict(state["model_config"])
    model = build_model(cfg, rule="none")  # every weight comes from the checkpoint: no init
    sd = {"model": get_model_state_dict(model)}
    with _dcp_quiet():
        dcp.load(sd, checkpoint_id=ckpt_dir, no_dist=True)
    model.load_state_dict(sd["model"], strict=True)
    return str(export_deploy(model, out_dir, cfg, state["dataset"], rank=0,
                             extra={"step": state["step"], "source_checkpoint": os.path.abspath(ckpt_dir)}))
