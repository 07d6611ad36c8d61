"""Teleop bags: ``mobilewam data inspect | sample-bags | convert-bags | verify`` and the ``ray job submit`` entry.

    mobilewam data inspect BAG [--robot PROFILE]           # topics, types, rates, stamp sources, holes
    mobilewam data convert-bags BAGS... --robot arx_lift2 --out /data/shards [--workers 4]
    ray job submit --working-dir . --runtime-env jobs/runtime_env.yaml -- \
        python -m jobs.convert_bags BAGS_DIR_OR_FILES... --robot arx_lift2 --out /data/shards --workers 4

A directory argument expands to the bags inside it (``.bag`` and ``.mcap`` files, ROS2 bag folders, i.e. folders
holding ``metadata.yaml``), sorted by name, so a RayJob needs no shell glob. ``python -m jobs.convert_bags`` joins
the cluster when RAY_ADDRESS is set (as ``ray job submit`` does), else a local Ray; it always runs the Ray actor
pool and reports where its outputs went. Converting your own robot's bags: ``docs/bags.md``.

Exit codes: 0 when at least one episode is in the dataset; 1 when nothing was converted (every bag quarantined:
the reasons are printed, one line each, and kept in the manifest); 2 for a bad profile, bag path or setting (one
line naming the file and what is wrong).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from jobs.common import add_encoding_args, hw_arg, local_dir_arg, report_outputs, subcommand_parser


ROBOT_HELP = ("robot profile: a shipped one (arx_lift2, fetch_mshab) or the path of your own YAML; the schema, "
              "every field and a worked example: docs/bags.md")


def register(sub) -> None:
    from pipeline.bags.sample import FAULTS, FORMATS, LAYOUTS

    p = sub.add_parser("inspect", help="what a bag holds: topics, types, rates, stamp sources, holes (a table)")
    p.add_argument("bags", nargs="+", help=".bag files, ROS2 bag folders or .mcap files")
    p.add_argument("--robot", default=None, help="a profile whose custom_msgs define types the bag lacks")
    p.add_argument("--json", action="store_true", help="print JSON instead of the table")
    p.set_defaults(func=cmd_inspect)

    p = sub.add_parser("sample-bags", help="write synthetic teleop bags with ground truth (optionally with faults)")
    p.add_argument("--out", required=True, help="folder for the bags")
    p.add_argument("--format", choices=FORMATS, default="ros1")
    p.add_argument("--layout", choices=LAYOUTS, default="arx",
                   help="arx (ARX Lift2, the arx_lift2 profile) or rover (the robot of docs/bags.md's example)")
    p.add_argument("--count", type=int, default=1, help="number of bags (seeds seed..seed+count-1)")
    p.add_argument("--duration", type=float, default=3.0, help="seconds per bag")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--image-hw", type=hw_arg, default=None,
                   help="camera image size HxW (default arx 240x320, rover front camera 240x424)")
    p.add_argument("--headerless-delay", type=float, default=0.0,
                   help="extra receive delay [s] of the headerless topics (/cmd_vel), as a network adds")
    p.add_argument("--fault", action="append", default=[], choices=FAULTS, help="inject a fault (repeatable)")
    p.add_argument("--instruction", default="pick up the red cup and put it on the table")
    p.set_defaults(func=cmd_sample)

    p = sub.add_parser("convert-bags", help="teleop bags -> WebDataset shards with pre-encoded VAE latents")
    p.add_argument("bags", nargs="+", help=".bag files, ROS2 bag folders or .mcap files")
    p.add_argument("--robot", required=True, help=ROBOT_HELP)
    p.add_argument("--out", required=True, type=local_dir_arg, help="dataset folder (a path every node mounts)")
    add_encoding_args(p, augment=True)
    p.add_argument("--workers", type=int, default=1, help="parallel Ray actors (1: in-process, no Ray)")
    p.add_argument("--instruction", default=None, help="instruction for bags without one")
    p.add_argument("--no-salvage", action="store_true", help="quarantine truncated bags instead of salvaging")
    p.add_argument("--overwrite", action="store_true", help="rebuild the dataset from scratch")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_convert)

    p = sub.add_parser("verify", help="re-check shards against the manifest; non-zero exit on any mismatch")
    p.add_argument("dir", help="dataset folder")
    p.set_defaults(func=cmd_verify)

    p = sub.add_parser("info", help="what a dataset folder holds: counts, window, VAE, per-dim stats, episodes "
                                    "(docs/dataset.md)")
    p.add_argument("dir", help="dataset folder (manifest.json)")
    p.add_argument("--json", action="store_true", help="print JSON instead of the tables")
    p.add_argument("--rows", type=int, default=20, help="episodes listed in the table (default 20)")
    p.set_defaults(func=cmd_info)


def fail(msg: str, code: int = 2) -> int:
    """One line on stderr, no traceback: what is wrong and where."""
    print(f"error: {msg}", file=sys.stderr)
    return code


def cmd_inspect(args) -> int:
    from pipeline.bags.inspection import format_table, inspect_bag
    from pipeline.bags.profiles import load_profile
    from pipeline.bags.reader import BagError

    try:
        prof = load_profile(args.robot) if args.robot else None
        infos = [inspect_bag(b, prof) for b in expand_bags(args.bags)]
    except (ValueError, FileNotFoundError, BagError) as e:  # ProfileError is a ValueError
        return fail(str(e))
    if args.json:
        print(json.dumps(infos if len(infos) > 1 else infos[0], indent=1))
    else:
        print("\n\n".join(format_table(i) for i in infos))
    return 0


def cmd_sample(args) -> int:
    from pipeline.bags.sample import write_sample_bag

    ext = {"ros1": ".bag", "mcap": ".mcap", "ros2-sqlite3": "", "ros2-mcap": ""}[args.format]
    suffix = ("_" + "_".join(args.fault)) if args.fault else ""
    name = "sample" if args.layout == "arx" else args.layout
    try:
        for i in range(args.count):
            path = os.path.join(args.out, f"{name}_{args.seed + i:03d}{suffix}{ext}")
            write_sample_bag(path, args.format, duration_s=args.duration, seed=args.seed + i,
                             image_hw=args.image_hw, faults=args.fault, instruction=args.instruction,
                             progress=args.count == 1, layout=args.layout, headerless_delay_s=args.headerless_delay)
            print(path)
    except ValueError as e:
        return fail(str(e))
    return 0


def settings_from_args(args):
    from pipeline.bags.parallel import ConvertSettings

    return ConvertSettings(out_dir=os.path.abspath(args.out), profile=args.robot, vae=args.vae,
                           text_encoder=args.text_encoder, preset=args.preset, image_hw=args.image_hw,
                           stride=args.stride, maxcount=args.maxcount, instruction=args.instruction,
                           salvage=not args.no_salvage, augment_copies=args.augment_copies)


def run_convert(args, *, use_ray: bool | None = None) -> tuple[int, dict | None]:
    """Convert, print the skipped bags and notes; (exit code, convert_bags' output or None)."""
    from pipeline.bags.parallel import convert_bags
    from pipeline.bags.reader import BagError

    try:
        bags = expand_bags(args.bags)
        out = convert_bags(bags, settings_from_args(args), workers=max(args.workers, 1), overwrite=args.overwrite,
                           progress=not args.quiet, use_ray=use_ray)
    except (ValueError, FileNotFoundError, BagError) as e:  # bad profile (ProfileError), path or settings
        return fail(str(e)), None
    for r in out["results"]:
        if r["status"] == "skipped":
            print(f"skipped {r['episode']}: {r['reason']}", file=sys.stderr)
    for note in conversion_notes(out["manifest"]):
        print(f"note: {note}", file=sys.stderr)
    done = [r for r in out["results"] if r["status"] in ("ok", "exists")]
    if not done:
        return fail(f"nothing converted: all {len(bags)} bag(s) were quarantined (reasons above and in "
                    f"{os.path.join(settings_from_args(args).out_dir, 'manifest.json')})", 1), out
    return 0, out


def conversion_notes(manifest: dict) -> list[str]:
    """What the user should know although nothing failed: stretched or nearly black (16-bit) images, a timeline
    much shorter than the recording, masked frames."""
    notes, seen = [], set()
    for ep in manifest.get("episodes", []):
        rep = ep.get("report") or {}
        for cam, c in (rep.get("alignment") or {}).get("cameras", {}).items():
            img = c.get("image") or {}
            d = img.get("aspect_distortion")
            key = (cam, tuple(img.get("source_hw") or ()))
            top = img.get("uint16_max_value")
            if top is not None and top < 8192 and ("16bit", cam) not in seen:  # under 1/8 of the range
                seen.add(("16bit", cam))
                notes.append(f"{cam} images are 16-bit ({img.get('encoding')}) with values up to {top} of 65535: "
                             f"their top 8 bits make them nearly black (grey <= {top >> 8}); a depth camera is "
                             f"not a colour view")
            if img.get("aspect") == "stretch" and d and abs(d - 1) > 0.05 and key not in seen:
                seen.add(key)
                h, w = img["source_hw"]
                H, W = img["slot_hw"]
                notes.append(f"{cam} images {w}x{h} are stretched into {W}x{H} (shapes {d:.2f}x taller than "
                             f"recorded); set cameras.{cam}.aspect: letterbox or crop to keep them (docs/bags.md)")
        g = (rep.get("alignment") or {}).get("grid") or {}
        rec, kept = g.get("recorded_s"), g.get("timeline_s")
        bag = rep.get("bag") or ep["episode"]
        if rec and kept is not None and kept < 0.9 * rec and rec - kept > 1.0 and ("grid", bag) not in seen:
            seen.add(("grid", bag))
            notes.append(f"{bag}: the timeline keeps {kept:g} s of the {rec:g} s recorded "
                         f"(it starts with {g.get('anchor')}'s first message and ends with {g.get('end_set_by')}'s "
                         f"last: a stream that starts late or stops early bounds every stream; docs/bags.md)")
        if rep.get("masked_frames"):
            notes.append(f"{ep['episode']}: {len(rep['masked_frames'])} corrupt frame(s) masked (listed with "
                         f"their reasons in the manifest: episodes[].report.masked_frames)")
    return notes


def cmd_convert(args) -> int:
    code, out = run_convert(args)
    if out is not None:
        print(json.dumps({"out": os.path.abspath(args.out), "counts": out["manifest"]["counts"],
                          "manifest": os.path.join(os.path.abspath(args.out), "manifest.json")}))
    return code


def cmd_info(args) -> int:
    from pipeline.manifest import dataset_summary, format_dataset_summary

    try:
        d = dataset_summary(args.dir)
    except (OSError, ValueError) as e:
        return fail(str(e))
    print(json.dumps(d, indent=1) if args.json else format_dataset_summary(d, max_rows=args.rows))
    return 0


def cmd_verify(args) -> int:
    from pipeline.manifest import verify

    rep = verify(args.dir, progress=True)
    for e in rep["errors"]:
        print(f"MISMATCH {e}", file=sys.stderr)
    for n in rep.get("notes", []):
        print(f"NOTE {n}", file=sys.stderr)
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
    return subcommand_parser("python -m jobs.convert_bags", __doc__, register, "convert-bags")


def main(argv: list[str] | None = None) -> int:
    from mobilewam.runtime.cluster import connect_ray

    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    try:
        expand_bags(args.bags)
    except FileNotFoundError as e:
        return fail(str(e))
    connect_ray(args.num_cpus or max(args.workers, 1), address=args.ray_address)
    s = settings_from_args(args)
    code, out = run_convert(args, use_ray=True)
    if out is not None:
        m = out["manifest"]
        print(json.dumps({"out": s.out_dir, "counts": m["counts"], "skipped": m["skipped"]}, indent=1))
        report_outputs({"shards": s.out_dir, "manifest": os.path.join(s.out_dir, "manifest.json")},
                       report=args.report)
    return code


if __name__ == "__main__":
    sys.exit(main())
