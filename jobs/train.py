"""Training: ``mobilewam train`` / ``mobilewam export-deploy`` and the ``ray job submit`` entry point.

    mobilewam train --config debug --data DATA --out runs/exp1 [--workers 2] [--resume] [--max-steps N]
                    [--ablation NAME] [--set optim.lr=1e-4 ...] [--launcher auto|local|ray] [--gpu]
                    [--init-world /models/Wan2.2-TI2V-5B-Diffusers]
    mobilewam export-deploy --checkpoint runs/exp1/step_00000020 --out runs/exp1/deploy
    ray job submit --working-dir . --runtime-env jobs/runtime_env.yaml -- \\
        python -m jobs.train --config debug --data /shared/data/sim --out /shared/runs/exp1 --workers 2

``--init-world DIR`` (= ``--set init_world=DIR``) starts the world expert from a local diffusers folder (the pipeline
root or its transformer/); ``--stop-at 0`` writes just the initialised weights as checkpoint step 0.
Launchers: ``local`` runs one process (``--workers 1``) or spawns local ranks over gloo/NCCL (no Ray); ``ray`` runs
a Ray Train ``TorchTrainer`` (fault tolerant: ``--max-failures``); ``auto`` = local for one worker, Ray for more.
``python -m jobs.train`` always uses Ray. ``--out`` must be a shared filesystem path visible to every worker
(checkpoints, logs and the deployment export are written there); ``--data`` may be a URL (downloaded to the
driver's disk, so for several nodes give a shared path instead). Reported outputs: ``checkpoint`` (the deployment
checkpoint RUN/deploy), ``run``, ``train_checkpoint`` (the newest DCP training checkpoint).
"""
from __future__ import annotations

import argparse
import os
import sys

from jobs.common import add_common_args, fail, report_outputs, storage_arg


def add_train_args(p: argparse.ArgumentParser, data_type=str) -> argparse.ArgumentParser:
    p.add_argument("--config", default="debug", help="train preset: debug | quickstart | small | paper")
    p.add_argument("--data", required=True, type=data_type,
                   help="dataset folder written by pipeline.shards (manifest.json)")
    p.add_argument("--out", required=True, help="run folder RUN (checkpoints, logs, deploy/); its name names the run")
    p.add_argument("--workers", type=int, default=1,
                   help="data-parallel ranks (FSDP2 shards over them); = --set parallel.workers=N")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its newest checkpoint")
    p.add_argument("--auto-resume", action="store_true",
                   help="continue the run in --out if it holds a checkpoint, else start it (a retried RayJob runs "
                        "the same command again: with this it resumes instead of refusing the folder)")
    p.add_argument("--max-steps", type=int, default=None, help="override the preset's max_steps")
    p.add_argument("--resume-from", default=None, metavar="CKPT",
                   help="start from this checkpoint folder (e.g. RUN/step_XXXXXXXX of another run)")
    p.add_argument("--stop-at", type=int, default=None,
                   help="stop with a checkpoint after this step (0: the initialised weights as step 0)")
    p.add_argument("--init-world", default=None, metavar="DIR",
                   help="initialise the world expert from this local diffusers folder (Wan2.2-TI2V-5B-Diffusers "
                        "root or its transformer/); = --set init_world=DIR")
    p.add_argument("--ablation", default=None, help="model ablation (mobilewam.config.ABLATIONS)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="dotted train-config override, repeatable (e.g. optim.lr=1e-4, data.micro_batch=2, "
                        "model.action.dim=128)")
    p.add_argument("--launcher", choices=("auto", "local", "ray"), default="auto")
    p.add_argument("--gpu", action="store_true", help="one GPU per worker (NCCL); default CPU (gloo)")
    p.add_argument("--cpus-per-worker", type=float, default=0.5, help="Ray CPUs per worker (CPU training)")
    p.add_argument("--max-failures", type=int, default=1, help="Ray restarts after a worker failure")
    p.add_argument("--threads", type=int, default=None, help="torch threads per rank")
    return p


def request_from_args(args: argparse.Namespace):
    """Arguments -> ``training.run.RunRequest``: preset + ``--set`` overrides (``mobilewam.settings``, the one
    override mechanism) + the flags that are sugar for settings (``--workers`` = ``parallel.workers``,
    ``--max-steps`` = ``max_steps``, ``--gpu`` = ``parallel.device=cuda``, ``--init-world`` = ``init_world``) +
    ``--ablation``."""
    from mobilewam.settings import parse_override
    from training.config import get_train_preset
    from training.run import RunRequest

    over = dict(parse_override(s) for s in args.set)
    over["parallel.workers"] = args.workers
    if args.max_steps is not None:
        over["max_steps"] = args.max_steps
    if args.init_world is not None:
        over["init_world"] = args.init_world
    if args.gpu:
        over.setdefault("parallel.device", "cuda")
    cfg = get_train_preset(args.config, **over)
    if args.ablation is not None:
        cfg = cfg.with_ablation(args.ablation)
    from training.train_checkpoint import latest_checkpoint

    resume = args.resume or (args.auto_resume and os.path.isdir(args.out) and latest_checkpoint(args.out) is not None)
    return RunRequest(cfg, args.data, args.out, launcher=args.launcher, resume=resume,
                      resume_from=args.resume_from, stop_at=args.stop_at, torch_threads=args.threads,
                      cpus_per_worker=args.cpus_per_worker, max_failures=args.max_failures)


def _connect(req, args: argparse.Namespace) -> None:
    if req.resolved_launcher == "ray":
        from mobilewam.runtime.cluster import connect_ray

        connect_ray(args.num_cpus, address=args.ray_address)


def _train(args: argparse.Namespace) -> int:
    from training.run import launch, prepare_run

    try:
        req = request_from_args(args)
        job = prepare_run(req)
    except (FileNotFoundError, FileExistsError, ValueError, KeyError) as e:  # bad input: say what, exit 2
        return fail("mobilewam train", e)
    _connect(req, args)
    out = launch(job, req)
    m, nan = out.metrics, float("nan")
    print(f"[mobilewam] run {job.run_dir}: step {m.get('step', out.steps)}, loss {m.get('loss', nan):.4f} "
          f"(action {m.get('loss_action', nan):.4f})")
    report_outputs({"run": job.run_dir, "checkpoint": out.deploy or "", "train_checkpoint": out.checkpoint or ""},
                   report=args.report)
    return 0


def _export(args: argparse.Namespace) -> int:
    from training.train_checkpoint import export_from_checkpoint

    print(export_from_checkpoint(args.checkpoint, args.out))
    return 0


def register(sub) -> None:
    p = sub.add_parser("train", help="train MobileWAM (FSDP2, locally or on Ray Train)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_train_args(p)
    add_common_args(p)
    p.set_defaults(func=_train)
    e = sub.add_parser("export-deploy", help="training checkpoint -> deployment checkpoint (safetensors, no CoF)")
    e.add_argument("--checkpoint", required=True, help="a RUN/step_XXXXXXXX folder")
    e.add_argument("--out", required=True, help="deployment folder to write")
    e.set_defaults(func=_export)


# ------------------------------------------------------------------------------------- ray job submit entry
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m jobs.train", description=__doc__.splitlines()[0])
    add_train_args(p, data_type=storage_arg)
    add_common_args(p)
    p.set_defaults(launcher="ray")
    return p


def main(argv: list[str] | None = None) -> int:
    from mobilewam.runtime.storage import is_local, local_input
    from training.run import launch, prepare_run

    args = build_parser().parse_args(argv)
    if not is_local(args.out):
        raise SystemExit(f"--out {args.out!r}: training writes checkpoints and logs to a shared filesystem "
                         f"path, not a URL")
    with local_input(args.data) as data:
        args.data = data
        try:
            req = request_from_args(args)
            job = prepare_run(req)
        except (FileNotFoundError, FileExistsError, ValueError, KeyError) as e:
            return fail("python -m jobs.train", e)
        _connect(req, args)
        out = launch(job, req)
    if args.stop_at is None and not out.deploy:
        raise SystemExit(f"training finished but wrote no deployment checkpoint in {job.run_dir}/deploy")
    # "checkpoint" = the deployment checkpoint (what jobs.evaluate / jobs.ablation_sweep consume)
    report_outputs({"checkpoint": out.deploy or "", "run": job.run_dir, "train_checkpoint": out.checkpoint or ""},
                   report=args.report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
