"""Self-test job: proves the `ray job submit` path and the runtime helpers end to end.

It joins the cluster (``mobilewam.runtime``), runs ``--tasks`` small Ray tasks (placed with ``pool_resources("cpu")``), writes
``hello.json`` (task results, cluster resources, the Ray version) through ``local_staging`` and reports it::

    ray job submit --working-dir . --runtime-env jobs/runtime_env.yaml -- \
        python -m jobs.hello --output /tmp/mobilewam-hello --tasks 4
"""
from __future__ import annotations

import argparse
import os
import socket
import sys

from jobs.common import add_common_args, report_outputs, storage_arg
from mobilewam.runtime.cluster import connect_ray, pool_resources
from mobilewam.runtime.files import atomic_write_json
from mobilewam.runtime.storage import join_url, local_staging


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m jobs.hello", description=__doc__.splitlines()[0])
    p.add_argument("--output", type=storage_arg, required=True, help="directory or URL for hello.json")
    p.add_argument("--tasks", type=int, default=4, help="number of Ray tasks to run (>= 1)")
    add_common_args(p)
    return p


def _square(i: int) -> dict:
    return {"i": i, "square": i * i, "host": socket.gethostname(), "pid": os.getpid()}


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.tasks < 1:
        raise SystemExit(f"--tasks must be >= 1, got {args.tasks}")
    connect_ray(args.num_cpus, address=args.ray_address)
    import ray

    square = ray.remote(num_cpus=0.5)(_square).options(resources=pool_resources("cpu"))
    results = ray.get([square.remote(i) for i in range(args.tasks)])  # (tasks,) dicts
    if [r["square"] for r in results] != [i * i for i in range(args.tasks)]:
        raise RuntimeError(f"Ray tasks returned wrong results: {results}")
    with local_staging(args.output) as out:
        atomic_write_json(os.path.join(out, "hello.json"), {
            "tasks": results,
            "cluster_resources": ray.cluster_resources(),
            "ray_version": ray.__version__,
            "job_id": ray.get_runtime_context().get_job_id(),
        })
    report_outputs({"hello": join_url(args.output, "hello.json")}, report=args.report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
