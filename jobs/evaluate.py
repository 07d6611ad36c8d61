"""Evaluation job: closed-loop success of one checkpoint (plus the reference policies) on Ray env actors.

    ray job submit --working-dir . --runtime-env jobs/runtime_env.yaml -- \
        python -m jobs.evaluate --checkpoint /mnt/shared/runs/full/deploy --output s3://bucket/eval/full \
        --episodes 50 --runs 3

Writes (locally, then uploaded by ``local_staging``) what ``mobilewam eval`` writes: ``results.json``
(schema 1, ``jobs/sweep_report.py``), ``table.md`` (Table 1 layout), ``taxonomy.md``, ``comparison.json``,
and per entry ``episodes.json`` / ``summary.json``; it reports ``results`` (what ``jobs.sweep`` reads), ``table``
and ``taxonomy``. Same options as ``mobilewam eval`` (``pipeline.evaluate.cli.add_eval_args``).
"""
from __future__ import annotations

import argparse
import sys


def build_parser() -> argparse.ArgumentParser:
    from jobs.common import add_common_args, storage_arg
    from pipeline.evaluate.cli import add_eval_args

    p = argparse.ArgumentParser(prog="python -m jobs.evaluate", description=__doc__.splitlines()[0])
    add_eval_args(p)
    p.add_argument("--output", type=storage_arg, required=True, help="output directory or URL")
    add_common_args(p)
    return p


def run(args: argparse.Namespace) -> int:
    """Check, connect, evaluate into a local staging folder that lands at ``--output``, report (also the sweep's)."""
    from jobs.common import connect_ray, join_url, local_staging, report_outputs
    from pipeline.evaluate.cli import check_args, run_from_args

    check_args(args)  # a bad protocol or checkpoint fails before Ray starts
    connect_ray(args.num_cpus, address=args.ray_address)
    with local_staging(args.output, download_existing=not args.no_resume) as out:
        local = run_from_args(args, out)
    prefix = len(out.rstrip("/")) + 1
    report_outputs({k: join_url(args.output, v[prefix:]) for k, v in local.items()})
    return 0


def main(argv: list[str] | None = None) -> int:
    return run(build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
