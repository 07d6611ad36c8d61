"""Ray job entry point: ``ray job submit -- python -m jobs.convert_bags BAG... --robot P --out DIR``.

Same arguments as ``mobilewam data convert-bags``. Connects to the cluster (``ray.init(address="auto")``) when
RAY_ADDRESS is set (as ``ray job submit`` does), else starts a local one; always runs the Ray actor pool.
"""
from __future__ import annotations

import argparse
import json
import os
import sys


def main(argv: list[str] | None = None) -> int:
    import ray

    from pipeline import cli_bags
    from pipeline.bags.parallel import ConvertSettings, convert_bags

    parser = argparse.ArgumentParser(prog="jobs.convert_bags", description=__doc__)
    sub = parser.add_subparsers(dest="cmd")
    cli_bags.register(sub)
    args = parser.parse_args(["convert-bags", *(sys.argv[1:] if argv is None else argv)])
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    started = not ray.is_initialized()  # a caller's session (tests) is used as is and left running
    if started and os.environ.get("RAY_ADDRESS"):
        ray.init(address="auto")
    elif started:
        ray.init(num_cpus=max(args.workers, 1), include_dashboard=False)
    s = ConvertSettings(out_dir=os.path.abspath(args.out), profile=args.robot, vae=args.vae,
                        text_encoder=args.text_encoder, preset=args.preset, image_hw=args.image_hw,
                        stride=args.stride, maxcount=args.maxcount, instruction=args.instruction,
                        salvage=not args.no_salvage)
    try:
        out = convert_bags([os.path.abspath(b) for b in args.bags], s, workers=max(args.workers, 1),
                           overwrite=args.overwrite, use_ray=True, progress=not args.quiet)
    finally:
        if started:
            ray.shutdown()
    m = out["manifest"]
    print(json.dumps({"out": s.out_dir, "manifest": os.path.join(s.out_dir, "manifest.json"),
                      "counts": m["counts"], "skipped": m["skipped"]}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
