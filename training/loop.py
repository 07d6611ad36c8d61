"""The per-worker training loop: a plain function, run by Ray Train workers, by ``spawn_local`` ranks, or alone.

``train_loop(config)`` with ``config = Job(...).to_dict()``:
  1. context: inside Ray Train (``launcher="ray"``) the process group exists already; otherwise an existing
     process group (``spawn_local``, torchrun) is used, or the loop runs as one process without one;
  2. the run's resolved model config (``TrainConfig.model``, prepared with the dataset by ``training.run``) is
     checked against the dataset -> model: FSDP2-sharded (``mobilewam.parallelize``) when a process group
     exists, else a plain module;
  3. AdamW + warmup/cosine schedule; resume from the newest checkpoint (Ray's after a worker failure, or the
     newest complete ``RUN/step_*`` when ``resume``): weights, optimiser, scheduler, data position, RNG;
  4. steps of ``grad_accum`` micro-batches (noise seeded per global sample), grad clipping, metrics averaged over
     ranks, logs (rank 0), checkpoints every ``checkpoint_every`` steps and at the end;
  5. the loss-curve PNG and the deployment export (consolidated safetensors without CoF).
Ray touch points are marked ``# RAY:``; nothing else here knows about Ray.
"""
from __future__ import annotations

import dataclasses
import math
import os
import shutil
import tempfile
import time
import warnings
from dataclasses import dataclass, field
from typing import Any

import torch
import torch.distributed as dist

from mobilewam.config import ModelConfig
from mobilewam.runtime.storage import is_local, join_url
from training import run_folder
from training.compat import check_data
from training.config import TrainConfig
from training.train_checkpoint import (export_deploy, is_complete, load_state, read_trainer_state, save_local,
                                       save_state, step_dir_name)
from training.data import (DatasetInfo, check_position, data_position, make_loader, open_dataset,
                           resolve_model_config, sample_seeds, to_batch)
from training.metrics import MetricsLogger, forward_flops, peak_flops, plot_loss_curves, router_stats

NO_DECAY = ("bias", "scale_shift_table", "pos_embed", "norm")


@dataclass
class Job:
    train: dict  # TrainConfig.to_dict()
    data_dir: str
    run_dir: str
    resume: bool = False
    resume_from: str | None = None  # start from this checkpoint folder (e.g. another run's), if RUN has none newer
    launcher: str = "local"  # local | ray
    torch_threads: int | None = None
    stop_at: int | None = None  # stop (with a checkpoint) after this step, as a preemption would; 0: the init
    init: dict | None = None  # where the weights start (training.compat.init_record; None: random world expert)
    save_checkpoints: bool = True  # False: no checkpoints at all (benchmarks, one-step smoke runs)
    write_logs: bool = True  # False: no JSONL / TensorBoard / PNG / progress bar

    def __post_init__(self):
        if self.launcher not in ("local", "ray"):
            raise ValueError(f"launcher must be 'local' or 'ray', got {self.launcher!r}")
        TrainConfig.from_dict(self.train)  # validates

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass
class Context:
    rank: int = 0
    world_size: int = 1
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))
    distributed: bool = False


def _context(job: Job, cfg: TrainConfig) -> Context:
    want_cuda = cfg.parallel.device == "cuda" or (cfg.parallel.device == "auto" and torch.cuda.is_available())
    if want_cuda and not torch.cuda.is_available():
        raise RuntimeError("parallel.device is 'cuda' but no CUDA device is visible to this worker")
    if job.launcher == "ray":  # RAY: the worker group's rank, world size and device
        import ray.train
        import ray.train.torch

        rc = ray.train.get_context()
        dev = ray.train.torch.get_device() if want_cuda else torch.device("cpu")
        return Context(rc.get_world_rank(), rc.get_world_size(), dev, dist.is_initialized())
    if dist.is_available() and dist.is_initialized():
        rank, world = dist.get_rank(), dist.get_world_size()
        local = int(os.environ.get("LOCAL_RANK", rank))
        dev = torch.device("cuda", local) if want_cuda else torch.device("cpu")
        if want_cuda:
            torch.cuda.set_device(dev)
        return Context(rank, world, dev, True)
    return Context(0, 1, torch.device("cuda", 0) if want_cuda else torch.device("cpu"), False)


def model_config(cfg: TrainConfig, info: DatasetInfo) -> ModelConfig:
    """The run's model config, checked against the dataset: ``cfg.model`` as ``training.run.prepare_run`` resolved
    it (a config that was not resolved against this dataset gets its action / state dims from it here)."""
    return resolve_model_config(cfg.model, info)


def _build_model(mcfg: ModelConfig, cfg: TrainConfig, ctx: Context, fresh: bool = True):
    """The run's model, initialised by ``parallel.init``'s route and rule (``mobilewam.parallelize``), the world
    expert from ``cfg.init_world`` on a fresh start. A resumed run (``fresh=False``) never reads the folder: its
    checkpoint overwrites every weight (the sharded route does not even initialise)."""
    from mobilewam.model.mobilewam import build_model
    from mobilewam.parallelize import checkpoint_blocks, init_rule_of

    p = cfg.parallel
    world = cfg.init_world if fresh else None
    if not (ctx.distributed and p.fsdp):
        if ctx.world_size > 1:
            raise ValueError("parallel.fsdp=False with several ranks is not supported (use FSDP)")
        from mobilewam.weights import WanFolder

        rule = init_rule_of(p.init)
        if rule == "keyed" and not fresh:
            rule = "none"
        # fp32 master weights; bf16 compute (param_dtype) comes from autocast in the step (see _autocast)
        model = build_model(mcfg, device=ctx.device, seed=cfg.seed, rule=rule,
                            world_source=WanFolder(world) if world else None)
        if p.activation_checkpointing:  # as the sharded route does (parallelize), so one process costs the same
            checkpoint_blocks(model)
        return model, False
    from torch.distributed.device_mesh import init_device_mesh

    from mobilewam.parallelize import build_sharded_model

    mesh = init_device_mesh(ctx.device.type, (ctx.world_size,), mesh_dim_names=("dp",))
    model = build_sharded_model(mcfg, mesh, seed=cfg.seed, init=p.init, world=world, fill=fresh,
                                param_dtype=p.param_dtype, reduce_dtype=p.reduce_dtype,
                                activation_checkpointing=p.activation_checkpointing, cpu_offload=p.cpu_offload,
                                reshard_after_forward=p.reshard_after_forward, shard_blocks=p.shard_blocks,
                                prefetch=p.prefetch)
    return model, True


def _autocast(cfg: TrainConfig, ctx: Context, sharded: bool):
    """bf16 compute for the unsharded module (FSDP2 casts its all-gathered params itself)."""
    on = cfg.parallel.param_dtype == "bf16" and not sharded
    return torch.autocast(ctx.device.type, dtype=torch.bfloat16, enabled=on)


def make_optimizer(model: torch.nn.Module, cfg: TrainConfig) -> torch.optim.Optimizer:
    """AdamW; weight decay on matrices only."""
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        if p.requires_grad:
            leaf = name.replace("_checkpoint_wrapped_module.", "")
            (no_decay if p.ndim < 2 or any(t in leaf for t in NO_DECAY) else decay).append(p)
    o = cfg.optim
    groups = [{"params": decay, "weight_decay": o.weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    return torch.optim.AdamW(groups, lr=o.lr, betas=o.betas, eps=o.eps, foreach=o.foreach)


class LRSchedule:
    """Linear warmup to 1 over `warmup` steps, then cosine (or constant) to `min_ratio` at `total`."""

    def __init__(self, warmup: int, total: int, kind: str, min_ratio: float):
        self.warmup, self.total, self.kind, self.min_ratio = warmup, total, kind, min_ratio

    def __call__(self, step: int) -> float:
        if step < self.warmup:
            return (step + 1) / (self.warmup + 1)
        if self.kind == "constant":
            return 1.0
        frac = min(1.0, (step - self.warmup) / max(1, self.total - self.warmup))
        return self.min_ratio + (1 - self.min_ratio) * 0.5 * (1 + math.cos(math.pi * frac))


def make_scheduler(opt: torch.optim.Optimizer, cfg: TrainConfig) -> torch.optim.lr_scheduler.LambdaLR:
    sched = LRSchedule(cfg.warmup_steps, cfg.max_steps, cfg.optim.schedule, cfg.optim.min_lr_ratio)
    return torch.optim.lr_scheduler.LambdaLR(opt, sched)


def _restore_schedule(sched, state: dict, cfg: TrainConfig) -> None:
    """Scheduler position from the checkpoint; the schedule's shape from the current config (a resumed run may
    extend max_steps); the optimiser's lr recomputed for that position."""
    sched.load_state_dict(state)
    fresh = LRSchedule(cfg.warmup_steps, cfg.max_steps, cfg.optim.schedule, cfg.optim.min_lr_ratio)
    sched.lr_lambdas = [fresh] * len(sched.optimizer.param_groups)
    for g, base in zip(sched.optimizer.param_groups, sched.base_lrs):
        g["lr"] = base * fresh(sched.last_epoch)


STOPPED_FILE = "stopped.json"  # RUN/stopped.json: why the ranks of a Ray run stopped themselves (run_ray reads it)


class TrainingStopped(RuntimeError):
    """The run stopped itself before an optimiser step that would have broken the weights (non-finite gradients)."""


def _scalar(x) -> float:
    return float(x.full_tensor() if hasattr(x, "full_tensor") else x)


def _mean_over_ranks(metrics: dict[str, float], ctx: Context) -> dict[str, float]:
    if not ctx.distributed or ctx.world_size == 1:
        return metrics
    keys = sorted(metrics)
    t = torch.tensor([metrics[k] for k in keys], dtype=torch.float64, device=ctx.device)
    dist.all_reduce(t)
    return {k: v / ctx.world_size for k, v in zip(keys, t.tolist())}


def _find_resume(job: Job) -> str | None:
    """Newest checkpoint to start from: Ray's (restart after a failure / same run name) or RUN/step_*.

    Under Ray the run folder is always scanned too: a worker can die after every rank wrote and uploaded a
    checkpoint but before Ray's controller registered it, and that complete checkpoint is newer than Ray's.
    (The launchers refuse to start a fresh run in a folder that already holds checkpoints, so whatever is
    found there belongs to this run.)"""
    found = []
    if job.launcher == "ray":  # RAY: the checkpoint Ray restored for this (re)started worker group
        import pyarrow.fs
        import ray.train

        ck = ray.train.get_checkpoint()
        if ck is not None:  # a shared path: read in place; a URL: downloaded into this rank's scratch
            local = isinstance(ck.filesystem, pyarrow.fs.LocalFileSystem)
            path = ck.path if local else ck.to_directory(tempfile.mkdtemp(prefix="mobilewam-resume-"))
            if is_complete(path):
                found.append(path)
            else:  # Ray registered it, but a file of it is gone: the newest complete one of the run folder
                warnings.warn(f"{ck.path}: Ray's checkpoint of this run is incomplete; resuming from the newest "
                              f"complete checkpoint in {job.run_dir} instead")
                if not local:
                    shutil.rmtree(path, ignore_errors=True)
    if job.resume or job.launcher == "ray" or job.resume_from:
        found.append(run_folder.latest_checkpoint(job.run_dir))
    if job.resume_from:
        if not os.path.isdir(job.resume_from):
            raise FileNotFoundError(f"resume_from {job.resume_from}: no such checkpoint folder")
        found.append(job.resume_from)
    found = [f for f in found if f]
    return max(found, key=lambda p: os.path.basename(p.rstrip("/"))) if found else None


def check_run_dir(job: Job) -> str | None:
    """Driver-side guard: a fresh run must not start in a folder with checkpoints; a resume needs one.
    Returns the checkpoint a resume will start from."""
    if not is_local(job.run_dir) and job.launcher != "ray":
        raise ValueError(f"run folder {job.run_dir}: a URL run folder needs the Ray launcher (--launcher ray)")
    latest = run_folder.latest_checkpoint(job.run_dir)
    if latest and not job.resume:
        raise FileExistsError(f"{job.run_dir} already holds checkpoints (newest {os.path.basename(latest)}); "
                              f"pass --resume to continue that run, or choose another --out")
    if job.resume and not latest and not job.resume_from:
        raise FileNotFoundError(f"--resume: {job.run_dir} holds no complete checkpoint to resume from")
    return latest


def _save(job: Job, ctx: Context, step: int, model, opt, state: dict, metrics: dict, keep: int) -> None:
    if job.launcher != "ray":
        save_local(job.run_dir, step, model, opt, state, ctx.rank, keep)
        return
    import ray.train  # RAY: each rank writes a private folder; report uploads and merges them

    tmp = tempfile.mkdtemp(prefix=f"mobilewam-ckpt-r{ctx.rank}-")
    try:
        save_state(tmp, model, opt, state, ctx.rank)
        ray.train.report(metrics, checkpoint=ray.train.Checkpoint.from_directory(tmp),
                         checkpoint_dir_name=step_dir_name(step))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _resume(ckpt: str | None, local: str | None, cfg: TrainConfig, info: DatasetInfo, model, opt, sched,
            rank: int):
    """-> (step, samples_seen, checkpoint path or URL or None), restoring from `ckpt` (``_find_resume``) if any,
    read from `local` (``_local_copy``). A copy in this rank's scratch is removed after loading."""
    if not ckpt:
        return 0, 0, None
    try:
        st = load_state(local, model, opt, rank)
    finally:
        if not is_local(ckpt) or os.path.basename(ckpt).startswith("mobilewam-resume-"):  # our scratch copies only
            shutil.rmtree(local, ignore_errors=True)
    _restore_schedule(sched, st["scheduler"], cfg)
    return int(st["step"]), check_position(st["data"], info, cfg.seed, cfg.data.shuffle_shards, ckpt), ckpt


def _local_copy(ckpt: str | None) -> str | None:
    """`ckpt` as a local folder: itself, or (a URL) downloaded into this rank's scratch (``run_folder.fetch``)."""
    return run_folder.fetch(ckpt) if ckpt else None


def _compile_step(model) -> None:
    """``TrainConfig.compile``: the tensor part of the loss (``MobileWAM.loss_terms``: joint forward, losses;
    their backward through AOTAutograd) compiled by Inductor as one graph (``fullgraph``: a graph break is an
    error, not a silent slow path), static shapes. The per-sample noise draws (``draw_noise``) stay eager, and
    FSDP2's hooks stay outside the graph (they run around ``model.forward``).

    Measured (``benchmarks/bench_compile.py``, the quickstart model, micro-batch 64, 1 thread, eager and
    compiled steps interleaved in one process, load ~14): 0.283 -> 0.192 CPU-s per step (1.47x; wall 1.57x);
    the first compiled step costs ~404 CPU-s cold (dynamo + Inductor + g++), ~14 CPU-s from a warm Inductor
    cache: it pays after ~4500 steps cold, ~155 warm. Numerics: losses agree to 4.9e-7 relative over 24 steps
    (the tolerance of tests/numerics/test_compiled_step.py: 1e-5 relative)."""
    if not torch.cuda.is_available() and not any(shutil.which(c) for c in ("g++", "c++", "clang++")):
        raise RuntimeError("TrainConfig.compile needs a C++ compiler for Inductor's CPU backend (none of g++, c++, "
                           "clang++ is on PATH): install one (apt-get install g++) or train with --set compile=false")
    model.loss_terms = torch.compile(model.loss_terms, dynamic=False, fullgraph=True)


class _eager:
    """Context: the model's uncompiled ``loss_terms`` for one call (the FLOP probe's dispatch mode)."""

    def __init__(self, model):
        self.model, self.saved = model, model.__dict__.get("loss_terms")

    def __enter__(self):
        if self.saved is not None:
            del self.model.loss_terms  # the class's method shows through

    def __exit__(self, *exc):
        if self.saved is not None:
            self.model.loss_terms = self.saved


def _init_record(job: Job, cfg: TrainConfig, ckpt: str | None) -> dict | None:
    """Where the weights started: the resumed checkpoint's record, else the job's (``training.run``), else
    (a Job built by hand) the folder's own record."""
    if ckpt:
        return read_trainer_state(ckpt).get("init")
    if job.init is not None or not cfg.init_world:
        return job.init
    from training.compat import init_record

    return init_record(cfg)


def _accumulate(model, it, cfg: TrainConfig, ctx: Context, accum: int, sharded: bool, probe: list):
    """Forward/backward of `accum` micro-batches (gradients averaged) -> (mean metrics, seconds waiting on data).
    `probe` holds the training FLOPs per sample, counted once on the first micro-batch (eagerly)."""
    sums, wait = {}, 0.0
    for a in range(accum):
        tw = time.perf_counter()
        mb = next(it)
        wait += time.perf_counter() - tw
        batch, seeds = to_batch(mb, ctx.device), sample_seeds(mb["sample_ids"], cfg.seed)
        if not probe:  # forward FLOPs of a micro-batch; training ~ 3x forward
            with _eager(model):
                probe.append(3 * forward_flops(lambda: model(batch, seeds=seeds)) / batch.size)
        if sharded:  # reduce-scatter gradients only after the last micro-batch
            model.set_requires_gradient_sync(a == accum - 1)
        with _autocast(cfg, ctx, sharded):
            loss, metrics = model(batch, seeds=seeds)
        (loss / accum).backward()
        for k, v in metrics.items():
            sums[k] = sums.get(k, 0.0) + float(v) / accum
    return sums, wait


def _trainer_state(step, samples_seen, info, cfg, sched, ctx, accum, mcfg, dataset_meta, metrics, init) -> dict:
    return {"step": step, "data": data_position(samples_seen, info, cfg.seed, cfg.data.shuffle_shards),
            "scheduler": sched.state_dict(), "world_size": ctx.world_size, "grad_accum": accum,
            "train_config": cfg.to_dict(), "model_config": mcfg.to_dict(), "dataset": dataset_meta,
            "metrics": metrics, "init": init}


def train_loop(config: dict) -> dict:
    """Run (or resume) training as one rank; returns a summary (per-step metrics history included).

    The dataset is read where it is (a path every worker sees) or, for a URL, downloaded into this rank's own
    scratch (``mobilewam.runtime.storage.local_input``): no rank reads another node's disk."""
    from mobilewam.runtime.storage import local_input

    job = Job(**config)
    with local_input(job.data_dir) as data_dir:
        return _train(job, data_dir)


def _train(job: Job, data_dir: str) -> dict:
    cfg = TrainConfig.from_dict(job.train)
    if job.torch_threads:
        torch.set_num_threads(job.torch_threads)
    ctx = _context(job, cfg)
    torch.manual_seed(cfg.seed + ctx.rank)
    info = open_dataset(data_dir)
    ckpt = _find_resume(job)
    local_ckpt = _local_copy(ckpt)
    init = _init_record(job, cfg, local_ckpt)
    accepted = check_data(cfg, info, init)  # before any weight is built: the data must fit the model
    mcfg = model_config(cfg, info)
    model, sharded = _build_model(mcfg, cfg, ctx, fresh=ckpt is None)
    if cfg.compile:
        _compile_step(model)
    opt, accum = make_optimizer(model, cfg), cfg.grad_accum(ctx.world_size)
    sched = make_scheduler(opt, cfg)
    step, samples_seen, resumed_from = _resume(ckpt, local_ckpt, cfg, info, model, opt, sched, ctx.rank)
    out = run_folder.Mirror(job.run_dir, enabled=ctx.rank == 0)  # rank 0's files: RUN, or a copy synced to it
    loader = make_loader(info, mcfg, micro_batch=cfg.data.micro_batch, rank=ctx.rank, world_size=ctx.world_size,
                         start_sample=samples_seen, seed=cfg.seed, shuffle_shards=cfg.data.shuffle_shards,
                         num_workers=cfg.data.num_workers, prefetch_factor=cfg.data.prefetch_factor,
                         augment_p=cfg.data.augment_p, cache_mb=cfg.data.cache_mb)
    log = MetricsLogger(out.root, enabled=ctx.rank == 0 and job.write_logs, start_step=step,
                        max_steps=cfg.max_steps, log_every=cfg.log_every)
    if resumed_from:
        log.note(f"[mobilewam] resumed from {resumed_from} at step {step} ({samples_seen} samples seen)")
    elif init:
        log.note(f"[mobilewam] world expert initialised from {init['path']} (config {init['config_sha256'][:12]}, "
                 f"{cfg.parallel.init} init)")
    if init is not None:
        init = {**init, "accepted_mismatches": accepted or init.get("accepted_mismatches", [])}
    dataset_meta = {"root": info.root if is_local(job.data_dir) else job.data_dir, "stats": info.manifest["stats"],
                    "vae": info.manifest["vae"],
                    "text_encoder": info.manifest["text_encoder"]["spec"], "profile": info.manifest.get("profile")}
    tokens = (1 + mcfg.n_future) * mcfg.tokens_per_frame + mcfg.action_tokens  # video + action tokens / sample
    peak, probe, history = peak_flops(ctx.device), [], []
    it, end = iter(loader), min(cfg.max_steps, cfg.max_steps if job.stop_at is None else job.stop_at)
    if step == end == 0 and job.save_checkpoints:  # stop_at=0: the initialised weights as checkpoint step 0
        _save(job, ctx, 0, model, None, _trainer_state(0, 0, info, cfg, sched, ctx, accum, mcfg, dataset_meta,
                                                      {"step": 0}, init), {"step": 0}, cfg.keep_checkpoints)
    try:
        while step < end:
            t0, c0 = time.perf_counter(), time.process_time()
            sums, wait = _accumulate(model, it, cfg, ctx, accum, sharded, probe)
            gn = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.optim.clip_grad or float("inf"),
                                                foreach=cfg.optim.foreach)
            if not math.isfinite(_scalar(gn)):  # the norm is global: every rank stops here, at the same step
                raise TrainingStopped(
                    f"step {step + 1}: the gradient norm is {_scalar(gn)} (this rank's loss {sums.get('loss')}): "
                    f"a non-finite value in the batch (`mobilewam data verify {info.root}` finds them) or a diverged "
                    f"run; stopped before the optimiser step: no weight changed, the newest checkpoint in "
                    f"{job.run_dir} is intact")
            lr = opt.param_groups[0]["lr"]
            opt.step()
            sched.step()
            opt.zero_grad(set_to_none=True)
            step, samples_seen = step + 1, samples_seen + cfg.data.global_batch
            dt, cpu = time.perf_counter() - t0, time.process_time() - c0
            m = _mean_over_ranks({**sums, "data_wait_s": wait, "cpu_time_s": cpu}, ctx)
            sps = cfg.data.global_batch / dt
            m.update(grad_norm=_scalar(gn), lr=lr, samples_seen=samples_seen, epoch=samples_seen / info.num_samples,
                     step_time_s=dt, samples_per_s=sps, tokens_per_s=sps * tokens, tflops=sps * probe[0] / 1e12,
                     **router_stats(m))
            if peak:
                m["mfu"] = sps * probe[0] / (peak * ctx.world_size)
            history.append({"step": step, **m})
            log.log(step, m)
            if job.save_checkpoints and (step % cfg.checkpoint_every == 0 or step == end):
                state = _trainer_state(step, samples_seen, info, cfg, sched, ctx, accum, mcfg, dataset_meta,
                                       {"step": step, **m}, init)
                _save(job, ctx, step, model, opt, state, {"step": step, **m}, cfg.keep_checkpoints)
                out.push("logs")
    except TrainingStopped as e:
        log.close()
        if job.launcher != "ray":
            raise
        # RAY: every rank stops at this same step (the norm is global) and returns normally, so Ray Train does
        # not restart the group to replay the same batch; rank 0 leaves the reason where the driver looks
        # (run_ray; a metrics-only report does not reach the driver's result)
        if ctx.rank == 0:
            from mobilewam.runtime.storage import write_json

            write_json(join_url(job.run_dir, STOPPED_FILE), {"step": step, "reason": str(e)})
        return {"rank": ctx.rank, "stopped": str(e), "steps": step}
    except BaseException:
        log.close()  # the progress bar ends its line (an error then prints on its own), metrics flushed
        raise
    del it  # stops the loader workers
    log.close()
    from mobilewam.parallelize import local_numel

    local, total = local_numel(model)
    summary = {"rank": ctx.rank, "world_size": ctx.world_size, "steps": step, "resumed_from": resumed_from,
               "history": history, "grad_accum": accum, "local_params": local, "total_params": total}
    if cfg.compile:  # what dynamo made of it in this process (a graph break would mean eager fallbacks)
        from torch._dynamo.utils import counters

        summary["compile"] = {"graphs": int(counters["stats"]["unique_graphs"]),
                              "graph_breaks": int(sum(counters["graph_break"].values()))}
    jsonl = out.path("logs", "metrics.jsonl")
    if ctx.rank == 0 and job.write_logs and step > 0 and os.path.exists(jsonl):  # step 0: nothing to plot
        plot_loss_curves(jsonl, out.path("loss_curves.png"))
        out.push("logs", "loss_curves.png")
        summary["loss_png"] = join_url(job.run_dir, "loss_curves.png")
    if cfg.export_deploy and step == cfg.max_steps:
        path = export_deploy(model, out.path("deploy"), mcfg, dataset_meta, ctx.rank,
                             extra={"step": step, "run": job.run_dir})
        out.push("deploy")
        summary["deploy"] = join_url(job.run_dir, "deploy") if path else None
    out.close()
    return summary


# -------------------------------------------------------------------------- local multi-process launcher
def _portable(e: BaseException) -> BaseException | None:
    """``e`` when the parent can rebuild it from a pickle (its class and message), else None."""
    import pickle

    try:
        pickle.loads(pickle.dumps(e))
        return e
    except Exception:  # noqa: BLE001 - exceptions whose __init__ takes other arguments
        return None


def _spawn_entry(rank: int, world: int, store: str, configs: list[dict], queue, backend: str) -> None:
    import traceback

    try:
        if world > 1:  # one process runs without a process group: the plain, unsharded module
            dist.init_process_group(backend, store=dist.FileStore(store, world), rank=rank, world_size=world)
        out = [train_loop(c) for c in configs]
        queue.put((rank, out, None))
    except BaseException as e:
        queue.put((rank, None, (_portable(e), traceback.format_exc())))
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()


def spawn_local(configs: list[dict], world_size: int, timeout_s: float = 900) -> list[list[dict]]:
    """Run `configs` one after another on `world_size` local processes (gloo, FileStore rendezvous).

    Returns, per config, the per-rank summaries (rank order). A failing rank raises with its traceback."""
    import queue as queue_mod

    import torch.multiprocessing as mp

    backend = "nccl" if any(TrainConfig.from_dict(c["train"]).parallel.device == "cuda" for c in configs) else "gloo"
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    store = tempfile.mktemp(prefix="mobilewam-store-")
    procs = [ctx.Process(target=_spawn_entry, args=(r, world_size, store, configs, q, backend))
             for r in range(world_size)]
    for p in procs:
        p.start()
    results: dict[int, Any] = {}
    try:
        deadline = time.time() + timeout_s
        while len(results) < world_size:
            try:
                rank, out, err = q.get(timeout=2.0)
            except queue_mod.Empty:
                dead = [r for r, p in enumerate(procs) if p.exitcode is not None and r not in results]
                if dead or time.time() > deadline:
                    raise RuntimeError(f"spawn_local: ranks {dead or 'all'} gave no result "
                                       f"({'exited' if dead else f'timeout {timeout_s:.0f} s'}; exit codes "
                                       f"{[p.exitcode for p in procs]})") from None
                continue
            if err:
                exc, tb = err
                if exc is not None:  # the rank's own exception (a bad sample's ValueError stays one), its traceback
                    exc.add_note(f"spawn_local: rank {rank} failed:\n{tb}")  # as a note for what prints them
                    raise exc
                raise RuntimeError(f"spawn_local: rank {rank} failed:\n{tb}")
            results[rank] = out
    finally:
        for p in procs:
            p.join(timeout=30)
            if p.is_alive():
                p.kill()
        if os.path.exists(store):
            os.remove(store)
    return [[results[r][i] for r in range(world_size)] for i in range(len(configs))]
