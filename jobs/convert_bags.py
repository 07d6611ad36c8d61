"""Teleop bags: ``mobilewam data sample-bags | convert-bags | verify`` and the ``ray job submit`` entry point.

    mobilewam data convert-bags BAGS... --robot arx_lift2 --out /data/shards [--workers 4]
    ray job submit --working-dir . --runtime-env jobs/runtime_env.yaml -- \
        python -m jobs.convert_bags BAGS_DIR_OR_FILES... --robot arx_lift2 --out /data/shards --workers 4

A directory argument expands to the bags inside it (``.bag`` and ``.mcap`` files, ROS2 bag folders, i.e. folders
holding ``metadata.yaml``), sorted by name, so a RayJob needs no shell glob. ``python -m jobs.convert_bags`` joins
the cluster when RAY_ADDRESS is set (as ``ray job submit`` does), else a local Ray; it always runs the Ray actor
pool and reports where its outputs went.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from jobs.common import add_common_args, hw_arg, report_outputs


def register(sub) -> None:
    from pipeline.bags.sample import FAULTS, FORMATS

    p = sub.add_parser("sample-bags", help="write synthetic ARX-style teleop bags (optionally with faults)")
    p.add_argument("--out", required=True, help="folder for the bags")
    p.add_argument("--format", choices=FORMATS, default="ros1")
    p.add_argument("--count", type=int, default=1, help="number of bags (seeds seed..seed+count-1)")
    p.add_argument("--duration", type=float, default=3.0, help="seconds per bag")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--image-hw", type=hw_arg, default=(240, 320), help="camera image size HxW")
    p.add_argument("--fault", action="append", default=[], choices=FAULTS, help="inject a fault (repeatable)")
    p.add_argument("--instruction", default="pick up the red cup and put it on the table")
    p.set_defaults(func=cmd_sample)

    p = sub.add_parser("convert-bags", help="teleop bags -> WebDataset shards with pre-encoded VAE latents")
    p.add_argument("bags", nargs="+", help=".bag files, ROS2 bag folders or .mcap files")
    p.add_argument("--robot", required=True, help="robot profile: arx_lift2, fetch_mshab or a YAML path")
    p.add_argument("--out", required=True, help="dataset folder")
    p.add_argument("--vae", default="debug", help="'debug' or a local Wan2.2 diffusers folder")
    p.add_argument("--text-encoder", default="", help="'debug' or a Wan folder (default: same as --vae)")
    p.add_argument("--preset", default="", help="model preset for the window spec (default: by --vae)")
    p.add_argument("--image-hw", type=hw_arg, default=None, help="composite size HxW (default: the preset's)")
    p.add_argument("--stride", type=int, default=0, help="control steps between samples (default H)")
    p.add_argument("--workers", type=int, default=1, help="parallel Ray actors (1: in-process, no Ray)")
    p.add_argument("--instruction", default=None, help="instruction for bags without one")
    p.add_argument("--maxcount", type=int, default=1000, help="samples per shard file")
    p.add_argument("--no-salvage", action="store_true", help="quarantine truncated bags instead of salvaging")
    p.add_argument("--overwrite", action="store_true", help="rebuild the dataset from scratch")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_convert)

    p = sub.add_parser("verify", help="re-check shards against the manifest; non-zero exit on any mismatch")
    p.add_argument("dir", help="dataset folder")
    p.set_defaults(func=cmd_verify)


def cmd_sample(args) -> int:
    from pipeline.bags.sample import write_sample_bag

    ext = {"ros1": ".bag", "mcap": ".mcap", "ros2-sqlite3": ""}[args.format]
    suffix = ("_" + "_".join(args.fault)) if args.fault else ""
    for i in range(args.count):
        path = os.path.join(args.out, f"sample_{args.seed + i:03d}{suffix}{ext}")
        write_sample_bag(path, args.format, duration_s=args.duration, seed=args.seed + i, image_hw=args.image_hw,
                         faults=args.fault, instruction=args.instruction, progress=args.count == 1)
        print(path)
    return 0


def settings_from_args(args):
    from pipeline.bags.parallel import ConvertSettings

    return ConvertSettings(out_dir=os.path.abspath(args.out), profile=args.robot, vae=args.vae,
                           text_encoder=args.text_encoder, preset=args.preset, image_hw=args.image_hw,
                           stride=args.stride, maxcount=args.maxcount, instruction=args.instruction,
                           salvage=not args.no_salvage)


def cmd_convert(args) -> int:
    from pipeline.bags.parallel import convert_bags

    out = convert_bags(expand_bags(args.bags), settings_from_args(args), workers=args.workers,
                       overwrite=args.overwrite, progress=not args.quiet)
    m = out["manifest"]
    for r in out["results"]:
        if r["status"] == "skipped":
            print(f"skipped {r['episode']}: {r['reason']}", file=sys.stderr)
    print(json.dumps({"out": os.path.abspath(args.out), "counts": m["counts"],
                      "manifest": os.path.join(os.path.abspath(args.out), "manifest.json")}))
    return 0


def cmd_verify(args) -> int:
    from pipeline.manifest import verify

    rep = verify(args.dir, progress=True)
    for e in rep["errors"]:
        print(f"MISMATCH {e}", file=sys.stderr)
    print(json.dumps({"ok": rep["ok"], "shards": rep["shards"], "samples": rep["samples"],
                      "errors": len(rep["errors"])}))
    return 0 if rep["ok"] else 1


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


# ------------------------------------------------------------------------------------- ray job submit entry
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m jobs.convert_bags", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="cmd")
    register(sub)
    p = sub.choices["convert-bags"]
    p.prog = parser.prog
    add_common_args(p)
    return p


def main(argv: list[str] | None = None) -> int:
    from mobilewam.runtime.cluster import connect_ray
    from pipeline.bags.parallel import convert_bags

    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    bags = expand_bags(args.bags)
    connect_ray(args.num_cpus or max(args.workers, 1), address=args.ray_address)
    s = settings_from_args(args)
    out = convert_bags(bags, s, workers=max(args.workers, 1), overwrite=args.overwrite, use_ray=True,
                       progress=not args.quiet)
    m = out["manifest"]
    print(json.dumps({"out": s.out_dir, "counts": m["counts"], "skipped": m["skipped"]}, indent=1))
    report_outputs({"shards": s.out_dir, "manifest": os.path.join(s.out_dir, "manifest.json")}, report=args.report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
