"""Ray job entry point: a LeRobotDataset folder -> WebDataset shards.

    ray job submit --working-dir . --runtime-env jobs/runtime_env.yaml -- \
        python -m jobs.convert_lerobot /data/so100_pick --robot my_robot.yaml --out /data/shards --workers 4

Same options as ``mobilewam data convert-lerobot``. Joins the cluster when RAY_ADDRESS is set (as ``ray job
submit`` does), else a local Ray; always runs the Ray actor pool (one episode per task), and reports where its
outputs went. Exit 1 when no episode was converted, 2 when the folder or the mapping is unusable.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

from jobs.common import connect_ray, report_outputs


def build_parser() -> argparse.ArgumentParser:
    from pipeline.lerobot import cli

    parser = argparse.ArgumentParser(prog="python -m jobs.convert_lerobot", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="cmd")
    cli.register(sub)
    p = sub.choices["convert-lerobot"]
    p.prog = parser.prog
    p.add_argument("--ray-address", default=None, help="Ray cluster address (default: RAY_ADDRESS or local)")
    return p


def main(argv: list[str] | None = None) -> int:
    from pipeline.lerobot.cli import settings_from_args
    from pipeline.lerobot.convert import convert_lerobot
    from pipeline.lerobot.format import LeRobotFormatError
    from pipeline.lerobot.profile import MappingError

    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    s = settings_from_args(args)
    connect_ray(max(args.workers, 1), address=args.ray_address)
    try:
        out = convert_lerobot(args.dir, s, workers=max(args.workers, 1), overwrite=args.overwrite, use_ray=True,
                              progress=not args.quiet)
    except (LeRobotFormatError, MappingError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    m = out["manifest"]
    print(out["mapping"].mapping.describe())
    print(json.dumps({"out": s.out_dir, "counts": m["counts"], "skipped": m["skipped"]}, indent=1))
    report_outputs({"shards": s.out_dir, "manifest": os.path.join(s.out_dir, "manifest.json")})
    return 0 if m["counts"]["episodes"] else 1


if __name__ == "__main__":
    sys.exit(main())
