"""Training: ``mobilewam train`` / ``mobilewam export-deploy`` and the ``ray job submit`` entry point.

    mobilewam train --config debug --data DATA --out runs/exp1 [--workers 2] [--resume] [--max-steps N]
                    [--ablation NAME] [--set optim.lr=1e-4 ...] [--launcher auto|local|ray] [--gpu]
                    [--init-world /models/Wan2.2-TI2V-5B-Diffusers] [--auto-resume]
    mobilewam train --plan --config paper --workers 8 [--gpu-mem 80] [--set data.micro_batch=8 ...]
    mobilewam export-deploy --checkpoint runs/exp1/step_00000020 --out runs/exp1/deploy
    ray job submit --working-dir . --runtime-env jobs/runtime_env.yaml -- \\
        python -m jobs.train --config debug --data /shared/data/sim --out /shared/runs/exp1 --workers 2

``--init-world DIR`` (= ``--set init_world=DIR``) starts the world expert from a local diffusers folder (the pipeline
root or its transformer/); ``--stop-at 0`` writes just the initialised weights as checkpoint step 0.
Launchers: ``local`` runs one process (``--workers 1``) or spawns local ranks over gloo/NCCL (no Ray); ``ray`` runs
a Ray Train ``TorchTrainer`` (fault tolerant: ``--max-failures``); ``auto`` = local for one worker, Ray for more.
``python -m jobs.train`` always uses Ray. ``--out`` must be a path every node mounts (a shared filesystem) or an
fsspec URL (checkpoints, logs and the deployment export are written there; jobs/README.md "Training on several
nodes"); ``--data`` may be a URL (every training worker downloads it into its own node's scratch). Reported
outputs: ``checkpoint`` (the deployment checkpoint RUN/deploy), ``run``, ``train_checkpoint`` (the newest DCP
training checkpoint).
``--plan`` prints the per-GPU memory plan of the run instead (``training.plan``: no data, no run folder, no Ray).
"""
from __future__ import annotations

import argparse
import os
import sys

from jobs.common import add_common_args, fail, report_outputs, storage_arg


def add_train_args(p: argparse.ArgumentParser, data_type=str) -> argparse.ArgumentParser:
    from training.config import TRAIN_PRESETS  # torch-free

    p.add_argument("--config", default="debug", help=f"train preset: {' | '.join(TRAIN_PRESETS.names())}")
    p.add_argument("--data", default=None, type=data_type,
                   help="dataset folder written by pipeline.shards (manifest.json); required unless --plan")
    p.add_argument("--out", default=None,
                   help="run folder RUN (checkpoints, logs, deploy/); its name names the run; required unless --plan")
    p.add_argument("--workers", type=int, default=None,
                   help="data-parallel ranks (FSDP2 shards over them; default 1); = --set parallel.workers=N")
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
    p.add_argument("--plan", action="store_true",
                   help="print the per-GPU memory plan of this config on --workers GPUs and exit (training.plan)")
    p.add_argument("--gpu-mem", type=float, default=80.0, metavar="GIB", help="GPU memory for --plan (GiB)")
    return p


def _plan(args: argparse.Namespace, prog: str) -> int:
    """``--plan``: the memory plan of the configured run (``training.plan``); exit 1 when it does not fit."""
    from training.plan import PlanInput, format_plan, make_plan

    try:
        cfg = request_from_args(args, need_paths=False).config
        plan = make_plan(PlanInput.from_train_config(cfg, gpu_mem_gib=args.gpu_mem))
    except (ValueError, KeyError) as e:
        return fail(prog, e)
    print(format_plan(plan))
    return 0 if plan.fits else 1


def _dataset_dims(data: str | None) -> dict:
    """The dataset's action / state dims as the first overrides (``--set`` ones win): the run resolves them from the
    dataset anyway (``training.data.resolve_model_config``), and settings that depend on them (the two-expert
    ablations' ``model.action.loco_dims`` / ``manip_dims``) then validate against the robot's action, not the
    preset's 13-D Fetch one. Nothing when the manifest cannot be read here (``prepare_run`` reports that)."""
    if not data:
        return {}
    from mobilewam.runtime.storage import join_url, read_json

    try:
        m = read_json(join_url(data, "manifest.json"))
        return {"model.action.action_dim": int(m["action_dim"]), "model.action.state_dim": int(m["state_dim"])}
    except Exception:  # noqa: BLE001 - missing / unreadable manifests are prepare_run's to report, with its message
        return {}


def request_from_args(args: argparse.Namespace, need_paths: bool = True):
    """Arguments -> ``training.run.RunRequest``: preset + ``--set`` overrides (``mobilewam.settings``, the one
    override mechanism) + the flags that are sugar for settings (``--workers`` = ``parallel.workers``,
    ``--max-steps`` = ``max_steps``, ``--gpu`` = ``parallel.device=cuda``, ``--init-world`` = ``init_world``) +
    ``--ablation``."""
    from mobilewam.settings import parse_override
    from training.config import get_train_preset
    from training.run import RunRequest

    sets = dict(parse_override(s) for s in args.set)
    if args.workers is not None:  # --workers N is --set parallel.workers=N: both given must agree
        if "parallel.workers" in sets and sets["parallel.workers"] != args.workers:
            raise ValueError(f"--workers {args.workers} and --set parallel.workers={sets['parallel.workers']} "
                             f"disagree; give one")
        sets["parallel.workers"] = args.workers
    over = {**_dataset_dims(args.data), **sets}
    if args.max_steps is not None:
        over["max_steps"] = args.max_steps
    if args.init_world is not None:
        over["init_world"] = args.init_world
    if args.gpu:
        over.setdefault("parallel.device", "cuda")
    cfg = get_train_preset(args.config, **over)
    if args.ablation is not None:
        cfg = cfg.with_ablation(args.ablation)
    if need_paths and (args.data is None or args.out is None):
        raise ValueError("--data and --out are required (only --plan runs without them)")
    from training.run_folder import latest_checkpoint  # RUN a path or an fsspec URL (None when it does not exist)

    resume = args.resume or (args.auto_resume and latest_checkpoint(args.out) is not None)
    return RunRequest(cfg, args.data, args.out, launcher=args.launcher, resume=resume,
                      resume_from=args.resume_from, stop_at=args.stop_at, torch_threads=args.threads,
                      cpus_per_worker=args.cpus_per_worker, max_failures=args.max_failures)


def _connect(req, args: argparse.Namespace) -> None:
    """Ray for the Ray launcher, then the GPUs a ``--gpu`` run needs: one per worker (else one line, exit 2,
    instead of torch's "no NCCL" on a CPU build or Ray Train waiting forever for GPUs a private Ray never has)."""
    private = None
    if req.resolved_launcher == "ray":
        from mobilewam.runtime.cluster import connect_ray

        private = connect_ray(args.num_cpus, address=args.ray_address)
    if not req.use_gpu:
        return
    if req.resolved_launcher != "ray":
        import torch

        n = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if n < req.workers:
            raise ValueError(f"--gpu / parallel.device=cuda with {req.workers} worker(s) on the local launcher needs "
                             f"{req.workers} CUDA device(s); this machine has {n}"
                             + (" (torch " + torch.__version__ + " is a CPU build)" if torch.version.cuda is None else ""))
        return
    import ray

    have = ray.cluster_resources().get("GPU", 0)
    if have >= req.workers:
        return
    if private:
        raise ValueError(f"--gpu with {req.workers} worker(s) needs {req.workers} GPU(s); the local Ray started "
                         f"here has {have:g} (no cluster will add any: pass --ray-address, or train on the CPU)")
    print(f"[mobilewam] waiting for {req.workers} GPU(s): the cluster has {have:g} now (an autoscaling cluster adds "
          f"GPU nodes; a fixed one never will: stop the job)", flush=True)


def _run(args: argparse.Namespace, prog: str):
    """Request -> checks -> Ray / GPUs -> the run: ``(job, TrainResult)``, or the exit code of one ``PROG: error:``
    line (2) for bad input found before the run (arguments, dataset, run folder, GPUs) or during it (a sample the
    reader refuses, a non-finite gradient, a run folder another driver holds)."""
    from training.loop import TrainingStopped
    from training.run import launch, prepare_run

    try:
        req = request_from_args(args)
        job = prepare_run(req)
        _connect(req, args)
    except (FileNotFoundError, FileExistsError, ValueError, KeyError) as e:  # bad input: say what, exit 2
        return fail(prog, e)
    try:
        return job, launch(job, req)
    except (ValueError, TrainingStopped, FileExistsError) as e:
        return fail(prog, e)


def _train(args: argparse.Namespace) -> int:
    if args.plan:
        return _plan(args, "mobilewam train")
    ran = _run(args, "mobilewam train")
    if isinstance(ran, int):
        return ran
    job, out = ran
    m, nan = out.metrics, float("nan")
    print(f"[mobilewam] run {job.run_dir}: step {m.get('step', out.steps)}, loss {m.get('loss', nan):.4f} "
          f"(action {m.get('loss_action', nan):.4f})")
    report_outputs({"run": job.run_dir, "checkpoint": out.deploy or "", "train_checkpoint": out.checkpoint or ""},
                   report=args.report)
    return 0


def _export(args: argparse.Namespace) -> int:
    from training.train_checkpoint import export_from_checkpoint, is_complete

    ck = os.path.abspath(args.checkpoint)
    if not os.path.isdir(ck) or not is_complete(ck):
        hint = " (that is a deployment checkpoint already)" if os.path.isfile(os.path.join(ck, "model.safetensors")) \
            else ""
        return fail("mobilewam export-deploy", f"--checkpoint {ck}: not a complete training checkpoint (a "
                                               f"RUN/step_XXXXXXXX folder with .metadata, trainer_state.json and its "
                                               f"shard files){hint}")
    try:
        print(export_from_checkpoint(ck, args.out))
    except FileExistsError as e:  # --out is something else (a run folder, other files): nothing was touched
        return fail("mobilewam export-deploy", e)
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
    args = build_parser().parse_args(argv)
    if args.plan:
        return _plan(args, "python -m jobs.train")
    if args.data is None or args.out is None:
        return fail("python -m jobs.train", ValueError("--data and --out are required (only --plan runs without them)"))
    # a --data URL is passed through: each training worker downloads it to its own node (training.loop)
    ran = _run(args, "python -m jobs.train")
    if isinstance(ran, int):
        return ran
    job, out = ran
    if args.stop_at is None and not out.deploy:
        raise SystemExit(f"training finished but wrote no deployment checkpoint in {job.run_dir}/deploy")
    # "checkpoint" = the deployment checkpoint (what jobs.evaluate / jobs.ablation_sweep consume)
    report_outputs({"checkpoint": out.deploy or "", "run": job.run_dir, "train_checkpoint": out.checkpoint or ""},
                   report=args.report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
