"""Training job for ``ray job submit`` (the same code path as ``mobilewam train --launcher ray``)::

    ray job submit --working-dir . --runtime-env jobs/runtime_env.yaml -- \
        python -m jobs.train --config debug --data /shared/data/sim --out /shared/runs/exp1 --workers 2

``--out`` must be a shared filesystem path visible to every worker (Ray storage, logs and the deployment
export are written there); ``--data`` may be a URL (downloaded to the driver's disk, so for several nodes give
a shared path instead). Reported outputs: ``checkpoint`` (the deployment checkpoint RUN/deploy), ``run``,
``train_checkpoint`` (the newest DCP training checkpoint).
"""
from __future__ import annotations

import argparse
import os
import sys

from jobs.common import add_common_args, connect_ray, is_local, local_input, report_outputs, storage_arg


def build_parser() -> argparse.ArgumentParser:
    from training.cli import add_train_args

    p = argparse.ArgumentParser(prog="python -m jobs.train", description=__doc__.splitlines()[0])
    add_train_args(p, data_type=storage_arg)
    add_common_args(p)
    p.set_defaults(launcher="ray")
    return p


def main(argv: list[str] | None = None) -> int:
    from training.cli import build_job, launch, write_run_config

    args = build_parser().parse_args(argv)
    if not is_local(args.out):
        raise SystemExit(f"--out {args.out!r}: training writes checkpoints and logs to a shared filesystem "
                         f"path, not a URL")
    connect_ray(args.num_cpus, address=args.ray_address)
    with local_input(args.data) as data:
        args.data = data
        job, _ = build_job(args)
        write_run_config(job)
        out = launch(job, "ray", args)
    deploy = os.path.join(job.run_dir, "deploy")
    if args.stop_at is None and not os.path.isfile(os.path.join(deploy, "model.safetensors")):
        raise SystemExit(f"training finished but wrote no deployment checkpoint at {deploy}")
    # "checkpoint" = the deployment checkpoint (what jobs.evaluate / jobs.sweep consume)
    report_outputs({"checkpoint": deploy, "run": job.run_dir, "train_checkpoint": out.get("checkpoint") or ""})
    return 0


if __name__ == "__main__":
    sys.exit(main())
