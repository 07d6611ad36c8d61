"""Ray job entry point: simulation demonstrations -> trajectories, labels and WebDataset shards.

    ray job submit --working-dir . --runtime-env jobs/runtime_env.yaml -- \
        python -m jobs.gen_sim --suite procedural --subtask all --episodes 1000 --workers 8 --out /data/settable

Same options as ``mobilewam data gen-sim``. Joins the cluster when RAY_ADDRESS is set (as ``ray job submit``
does), else a local Ray; always runs the Ray actor pool (one env per actor), resumes an interrupted run in the
same ``--out``, and reports where its outputs went.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

from jobs.common import connect_ray, report_outputs


def build_parser() -> argparse.ArgumentParser:
    from pipeline.sim.cli import add_gen_args

    p = argparse.ArgumentParser(prog="python -m jobs.gen_sim", description=__doc__.splitlines()[0])
    add_gen_args(p)
    p.add_argument("--ray-address", default=None, help="Ray cluster address (default: RAY_ADDRESS or local)")
    return p


def main(argv: list[str] | None = None) -> int:
    from pipeline.sim.cli import settings_from_args
    from pipeline.sim.generate import generate

    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    settings = settings_from_args(args)
    connect_ray(max(args.workers, 1), address=args.ray_address)
    report = generate(settings, workers=max(args.workers, 1), use_ray=True, overwrite=args.overwrite,
                      progress=not args.quiet)
    print(json.dumps({"out": settings.out_dir, "summary": report["summary"], "timing": report["timing"],
                      "errors": report["errors"]}, indent=1))
    outputs = {"trajectories": os.path.join(settings.out_dir, "trajectories"),
               "labels": os.path.join(settings.out_dir, "labels.json")}
    if settings.shards:
        outputs["shards"] = settings.out_dir
        outputs["manifest"] = os.path.join(settings.out_dir, "manifest.json")
    report_outputs(outputs)
    return 1 if report["errors"] or report["missing"] else 0


if __name__ == "__main__":
    sys.exit(main())
