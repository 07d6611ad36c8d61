"""Evaluation sweep job: several checkpoints / ablations under one protocol in one Ray job, one comparison table.

    ray job submit --working-dir . --runtime-env jobs/runtime_env.yaml -- \\
        python -m jobs.eval_sweep --output /mnt/shared/eval/table2 \\
        --entry wam_only=/mnt/shared/runs/wam_only/deploy --entry full=/mnt/shared/runs/full/deploy

or with a YAML file (``yaml.safe_load``)::

    entries: {wam_only: /mnt/shared/runs/wam_only/deploy, full: /mnt/shared/runs/full/deploy}

Entries share the env actors and the episode seeds (a paired comparison); the reference policies are added
as columns unless ``--references ''``. Outputs as ``jobs.evaluate`` (``table.md`` holds every entry).
"""
from __future__ import annotations

import argparse
import sys

from jobs.common import add_common_args, fail, storage_arg
from jobs.evaluate import add_eval_args, check_request, request_from_args, run


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m jobs.eval_sweep", description=__doc__.splitlines()[0])
    p.add_argument("--entry", action="append", default=[], metavar="NAME=PATH",
                   help="one checkpoint column (repeat); PATH may be 'random' or 'expert'")
    p.add_argument("--sweep-file", default=None, help="YAML with 'entries: {NAME: PATH}' (added to --entry)")
    add_eval_args(p, checkpoint_required=False)
    p.add_argument("--output", type=storage_arg, required=True, help="output directory or URL")
    add_common_args(p)
    return p


def load_sweep_file(path: str) -> list[str]:
    import yaml

    with open(path) as f:
        try:
            doc = yaml.safe_load(f)
        except yaml.YAMLError as e:
            raise ValueError(f"{path}: invalid YAML ({e})") from None
    entries = doc.get("entries") if isinstance(doc, dict) else None
    if not isinstance(entries, dict) or not entries:
        raise ValueError(f"{path}: expected a mapping 'entries: {{NAME: PATH}}' with at least one entry")
    bad = [k for k, v in entries.items() if not isinstance(v, str) or not v]
    if bad:
        raise ValueError(f"{path}: entries {bad} need a checkpoint path string")
    return [f"{k}={v}" for k, v in entries.items()]


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        args.checkpoint = list(args.checkpoint or []) + list(args.entry) + (
            load_sweep_file(args.sweep_file) if args.sweep_file else [])
        if not args.checkpoint:
            raise ValueError("give --entry NAME=PATH (repeat) or --sweep-file")
        req = request_from_args(args)
        check_request(req, args.output)  # what run() checks first: here, to exit 2 with one line
    except (ValueError, KeyError, FileNotFoundError) as e:
        return fail("python -m jobs.eval_sweep", e)
    run(req, args.output, num_cpus=args.num_cpus, ray_address=args.ray_address, report=args.report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
