"""Ray job entry point: teleop bags -> WebDataset shards.

    ray job submit --working-dir . --runtime-env jobs/runtime_env.yaml -- \
        python -m jobs.convert_bags BAGS_DIR_OR_FILES... --robot arx_lift2 --out /data/shards --workers 4

Same options as ``mobilewam data convert-bags``. A directory argument expands to the bags inside it (``.bag``
and ``.mcap`` files, ROS2 bag folders, i.e. folders holding ``metadata.yaml``), sorted by name, so a RayJob needs
no shell glob. Joins the cluster when RAY_ADDRESS is set (as ``ray job submit`` does), else a local Ray; always
runs the Ray actor pool, and reports where its outputs went.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from jobs.common import connect_ray, report_outputs


def build_parser() -> argparse.ArgumentParser:
    from pipeline import cli_bags

    parser = argparse.ArgumentParser(prog="python -m jobs.convert_bags", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="cmd")
    cli_bags.register(sub)
    p = sub.choices["convert-bags"]
    p.prog = parser.prog
    p.add_argument("--ray-address", default=None, help="Ray cluster address (default: RAY_ADDRESS or local)")
    return p


def expand_bags(paths: list[str]) -> list[str]:
    """Files and ROS2 folders as given; a plain directory -> every bag inside it (sorted)."""
    out = []
    for raw in paths:
        p = Path(raw).resolve()
        if p.is_dir() and not (p / "metadata.yaml").is_file():
            found = sorted(c for c in p.iterdir()
                           if c.suffix in (".bag", ".mcap") or (c.is_dir() and (c / "metadata.yaml").is_file()))
            if not found:
                raise FileNotFoundError(f"{p}: no .bag / .mcap files or ROS2 bag folders inside")
            out += [str(c) for c in found]
        elif p.exists():
            out.append(str(p))
        else:
            raise FileNotFoundError(f"{p}: no such bag")
    return out


def main(argv: list[str] | None = None) -> int:
    from pipeline.bags.parallel import ConvertSettings, convert_bags

    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    bags = expand_bags(args.bags)
    connect_ray(max(args.workers, 1), address=args.ray_address)
    s = ConvertSettings(out_dir=os.path.abspath(args.out), profile=args.robot, vae=args.vae,
                        text_encoder=args.text_encoder, preset=args.preset, image_hw=args.image_hw,
                        stride=args.stride, maxcount=args.maxcount, instruction=args.instruction,
                        salvage=not args.no_salvage)
    out = convert_bags(bags, s, workers=max(args.workers, 1), overwrite=args.overwrite, use_ray=True,
                       progress=not args.quiet)
    m = out["manifest"]
    print(json.dumps({"out": s.out_dir, "counts": m["counts"], "skipped": m["skipped"]}, indent=1))
    report_outputs({"shards": s.out_dir, "manifest": os.path.join(s.out_dir, "manifest.json")})
    return 0


if __name__ == "__main__":
    sys.exit(main())
