"""LeRobotDataset in and out: ``mobilewam data convert-lerobot | export-lerobot`` and the ``ray job submit`` entry.

    mobilewam data convert-lerobot /data/so100_pick --robot my_robot.yaml --out /data/shards --workers 4
    mobilewam data export-lerobot /data/sim --out /data/sim_lerobot            # then browse it with LeRobot's tools
    mobilewam data export-lerobot /data/teleop --bags /data/bags --out /data/teleop_lerobot
    ray job submit --working-dir . --runtime-env jobs/runtime_env.yaml -- \
        python -m jobs.convert_lerobot /data/so100_pick --robot my_robot.yaml --out /data/shards --workers 4

``python -m jobs.convert_lerobot`` takes convert-lerobot's options, joins the cluster when RAY_ADDRESS is set (as
``ray job submit`` does), else a local Ray; it always runs the Ray actor pool (one episode per task) and reports
where its outputs went. Exit codes: 0 done, 1 no episode converted (all quarantined), 2 the folder or the
mapping is unusable (one line naming the file and what is wrong; nothing written).
"""
from __future__ import annotations

import argparse
import json
import os
import sys

from jobs.common import add_encoding_args, fail, local_dir_arg, report_outputs, subcommand_parser


def add_convert_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("dir", help="a local LeRobotDataset folder (meta/info.json, data/, videos/): v3.0, v2.1, v2.0")
    p.add_argument("--robot", default="", help="LeRobot profile (pipeline/lerobot/profiles name or YAML path) "
                                               "mapping features to head / wrist / state / action; default: the "
                                               "export-lerobot sidecar, else an unambiguous info.json")
    p.add_argument("--out", required=True, type=local_dir_arg, help="dataset folder (a path every node mounts)")
    add_encoding_args(p)
    p.add_argument("--source", choices=("sim", "real"), default=None, help="default: the sidecar's, else real")
    p.add_argument("--tolerance-s", type=float, default=None,
                   help="max distance of a video frame from its row timestamp (default 1e-4 s, as LeRobot)")
    p.add_argument("--min-steps", type=int, default=0, help="quarantine shorter episodes (default: one window)")
    p.add_argument("--workers", type=int, default=1, help="parallel Ray actors (1: in-process, no Ray)")
    p.add_argument("--overwrite", action="store_true", help="rebuild the dataset from scratch")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def register(sub) -> None:
    p = sub.add_parser("convert-lerobot", help="a LeRobotDataset folder -> WebDataset shards with pre-encoded latents")
    add_convert_args(p)
    p.set_defaults(func=cmd_convert)

    p = sub.add_parser("export-lerobot", help="a gen-sim / convert-bags dataset folder -> a LeRobotDataset v3.0")
    p.add_argument("dataset_dir", help="dataset folder written by gen-sim or convert-bags")
    p.add_argument("--out", required=True, help="LeRobotDataset folder to write")
    p.add_argument("--bags", default=None, help="convert-bags datasets: the folder of the bags (frames live there)")
    p.add_argument("--fps", type=int, default=None, help="default: the control rate (sim 20, bags: the profile's)")
    p.add_argument("--vcodec", default="libx264", help="libx264 (H.264, default: plays in browsers) or libsvtav1")
    p.add_argument("--crf", type=int, default=18, help="encoder quality (lower = better, larger)")
    p.add_argument("--gop", type=int, default=2, help="frames between key frames (LeRobot's default 2)")
    p.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_export)


def settings_from_args(args):
    from pipeline.lerobot.convert import LeRobotSettings
    from pipeline.lerobot.format import DEFAULT_TOLERANCE_S

    return LeRobotSettings(out_dir=os.path.abspath(args.out), robot=args.robot, vae=args.vae,
                           text_encoder=args.text_encoder, preset=args.preset, image_hw=args.image_hw,
                           stride=args.stride, maxcount=args.maxcount, source=args.source or "",
                           tolerance_s=DEFAULT_TOLERANCE_S if args.tolerance_s is None else args.tolerance_s,
                           min_steps=args.min_steps)


def _convert(args, prog: str, *, use_ray: bool | None) -> tuple[int, dict | None]:
    """Print the mapping, convert, print the skipped episodes; (exit code, result)."""
    from pipeline.lerobot.convert import convert_lerobot, open_dataset
    from pipeline.lerobot.format import LeRobotFormatError
    from pipeline.lerobot.profile import MappingError

    try:
        s = settings_from_args(args)
        _, res = open_dataset(args.dir, s.robot)
        print(f"{res.mapping.describe()}\n  state dims: {res.state_names}\n  action dims: {res.action_names}",
              file=sys.stderr)
        out = convert_lerobot(args.dir, s, workers=max(args.workers, 1), overwrite=args.overwrite, use_ray=use_ray,
                              progress=not args.quiet)
    except (LeRobotFormatError, MappingError, ValueError, FileNotFoundError) as e:  # bad folder / setting / --out
        return fail(prog, e), None
    m = out["manifest"]
    for r in out["results"]:
        if r["status"] == "skipped":
            print(f"skipped {r['episode']}: {r['reason']}", file=sys.stderr)
    print(json.dumps({"out": s.out_dir, "counts": m["counts"], "manifest": os.path.join(s.out_dir, "manifest.json")}))
    return (0 if m["counts"]["episodes"] else 1), out  # nothing converted: non-zero


def cmd_convert(args) -> int:
    return _convert(args, "mobilewam data convert-lerobot", use_ray=None)[0]


def cmd_export(args) -> int:
    from pipeline.lerobot.export import ExportError, export_lerobot

    try:
        out = export_lerobot(args.dataset_dir, args.out, bags=args.bags, fps=args.fps, codec=args.vcodec,
                             crf=args.crf, gop=args.gop, overwrite=args.overwrite, progress=not args.quiet)
    except (ExportError, FileNotFoundError, ValueError) as e:
        return fail("mobilewam data export-lerobot", e)
    print(json.dumps({"out": out["out"], "episodes": out["episodes"], "frames": out["info"]["total_frames"],
                      "skipped": out["skipped"]}))
    return 0


# ------------------------------------------------------------------------------------- ray job submit entry
def build_parser() -> argparse.ArgumentParser:
    return subcommand_parser("python -m jobs.convert_lerobot", __doc__, register, "convert-lerobot")


def main(argv: list[str] | None = None) -> int:
    from mobilewam.runtime.cluster import connect_ray

    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    connect_ray(args.num_cpus or max(args.workers, 1), address=args.ray_address)
    rc, out = _convert(args, "python -m jobs.convert_lerobot", use_ray=True)
    if out is not None:
        s = out["manifest"]
        print(json.dumps({"counts": s["counts"], "skipped": s["skipped"]}, indent=1))
        dest = os.path.abspath(args.out)
        report_outputs({"shards": dest, "manifest": os.path.join(dest, "manifest.json")}, report=args.report)
    return rc


if __name__ == "__main__":
    sys.exit(main())
