"""``mobilewam train`` and ``mobilewam export-deploy`` (thin edges over ``training.loop`` / ``training.ray_trainer``).

    mobilewam train --config debug --data DATA --out runs/exp1 [--workers 2] [--resume] [--max-steps N]
                    [--ablation NAME] [--set optim.lr=1e-4 ...] [--launcher auto|local|ray] [--gpu]
    mobilewam export-deploy --checkpoint runs/exp1/step_00000020 --out runs/exp1/deploy

Launchers: ``local`` runs one process (``--workers 1``) or spawns local ranks over gloo/NCCL (no Ray);
``ray`` runs a Ray Train ``TorchTrainer`` (fault tolerant: ``--max-failures``). ``auto`` = local for one
worker, Ray for more. Imports are lazy so ``mobilewam --help`` stays fast.
"""
from __future__ import annotations

import argparse
import json
import os
import sys


def add_train_args(p: argparse.ArgumentParser, data_type=str) -> argparse.ArgumentParser:
    p.add_argument("--config", default="debug", help="train preset: debug | quickstart | small | paper")
    p.add_argument("--data", required=True, type=data_type,
                   help="dataset folder written by pipeline.shards (manifest.json)")
    p.add_argument("--out", required=True, help="run folder RUN (checkpoints, logs, deploy/); its name names the run")
    p.add_argument("--workers", type=int, default=1, help="data-parallel ranks (FSDP2 shards over them)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its newest checkpoint")
    p.add_argument("--max-steps", type=int, default=None, help="override the preset's max_steps")
    p.add_argument("--resume-from", default=None, metavar="CKPT",
                   help="start from this checkpoint folder (e.g. RUN/step_XXXXXXXX of another run)")
    p.add_argument("--stop-at", type=int, default=None, help="stop with a checkpoint after this step")
    p.add_argument("--ablation", default=None, help="model ablation (mobilewam.config.ABLATIONS)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="dotted train-config override, repeatable (e.g. optim.lr=1e-4, data.micro_batch=2)")
    p.add_argument("--launcher", choices=("auto", "local", "ray"), default="auto")
    p.add_argument("--gpu", action="store_true", help="one GPU per worker (NCCL); default CPU (gloo)")
    p.add_argument("--cpus-per-worker", type=float, default=0.5, help="Ray CPUs per worker (CPU training)")
    p.add_argument("--max-failures", type=int, default=1, help="Ray restarts after a worker failure")
    p.add_argument("--threads", type=int, default=None, help="torch threads per rank")
    return p


def build_job(args: argparse.Namespace):
    """Preset + overrides -> (Job, launcher); validates the dataset and the run folder before any launch."""
    from training.config import get_train_preset, parse_override
    from training.data import open_dataset
    from training.loop import Job, check_run_dir, model_config

    over = dict(parse_override(s) for s in args.set)
    if args.max_steps is not None:
        over["max_steps"] = args.max_steps
    if args.ablation is not None:
        over["ablation"] = args.ablation
    if args.gpu:
        over.setdefault("parallel.device", "cuda")
    cfg = get_train_preset(args.config, **over)
    args.gpu = args.gpu or cfg.parallel.device == "cuda"  # a GPU preset (paper) asks Ray for GPUs
    cfg.grad_accum(args.workers)
    model_config(cfg, open_dataset(args.data))  # dataset / model mismatch -> clear error now
    launcher = args.launcher if args.launcher != "auto" else ("ray" if args.workers > 1 else "local")
    job = Job(cfg.to_dict(), os.path.abspath(args.data), os.path.abspath(args.out), resume=args.resume,
              launcher="ray" if launcher == "ray" else "local", torch_threads=args.threads, stop_at=args.stop_at,
              resume_from=os.path.abspath(args.resume_from) if args.resume_from else None)
    check_run_dir(job)
    return job, launcher


def write_run_config(job) -> None:
    from training.checkpoint import atomic_json

    os.makedirs(job.run_dir, exist_ok=True)
    atomic_json(os.path.join(job.run_dir, "config.json"), job.to_dict())


def launch(job, launcher: str, args: argparse.Namespace) -> dict:
    if launcher == "ray":
        from jobs.common import connect_ray
        from training.ray_trainer import run_ray

        connect_ray(getattr(args, "num_cpus", None), address=getattr(args, "ray_address", None))
        return run_ray(job, args.workers, use_gpu=args.gpu, cpus_per_worker=args.cpus_per_worker,
                       max_failures=args.max_failures)
    if args.workers == 1:
        from training.loop import train_loop

        s = train_loop(job.to_dict())
    else:
        from training.loop import spawn_local

        s = spawn_local([job.to_dict()], args.workers)[0][0]
    from training.checkpoint import latest_checkpoint

    last = s["history"][-1] if s["history"] else {}
    return {"run_dir": job.run_dir, "steps": s["steps"], "metrics": last, "deploy": s.get("deploy"),
            "checkpoint": latest_checkpoint(job.run_dir)}


def _train(args: argparse.Namespace) -> int:
    try:
        job, launcher = build_job(args)
    except (FileNotFoundError, FileExistsError, ValueError, KeyError) as e:  # bad input: say what, exit 2
        print(f"mobilewam train: error: {e}", file=sys.stderr)
        return 2
    write_run_config(job)
    out = launch(job, launcher, args)
    m = out.get("metrics") or {}
    nan = float("nan")
    print(f"[mobilewam] run {job.run_dir}: step {m.get('step', out.get('steps'))}, loss {m.get('loss', nan):.4f} "
          f"(action {m.get('loss_action', nan):.4f})")
    print(json.dumps({"run_dir": job.run_dir, "checkpoint": out.get("checkpoint"), "deploy": out.get("deploy")}))
    return 0


def _export(args: argparse.Namespace) -> int:
    from training.checkpoint import export_from_checkpoint

    print(export_from_checkpoint(args.checkpoint, args.out))
    return 0


def register(sub) -> None:
    p = sub.add_parser("train", help="train MobileWAM (FSDP2, locally or on Ray Train)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_train_args(p)
    p.add_argument("--ray-address", default=None, help="Ray cluster to join (default: RAY_ADDRESS or a local Ray)")
    p.add_argument("--num-cpus", type=int, default=None, help="CPUs of a private local Ray")
    p.set_defaults(func=_train)
    e = sub.add_parser("export-deploy", help="training checkpoint -> deployment checkpoint (safetensors, no CoF)")
    e.add_argument("--checkpoint", required=True, help="a RUN/step_XXXXXXXX folder")
    e.add_argument("--out", required=True, help="deployment folder to write")
    e.set_defaults(func=_export)
