"""Simulation demonstrations: ``mobilewam data gen-sim | replay-sim | mshab-status`` and the ``ray job submit`` entry.

    mobilewam data gen-sim --suite procedural --subtask pick_bowl --episodes 20 --workers 2 --out /data/sim
    mobilewam data gen-sim --subtask all --episodes 1000 --workers 8 --out /data/settable   # the 7 subtasks
    mobilewam data replay-sim /data/sim/trajectories/pick_bowl.h5 --obs-hw 256x256 --out /data/sim256
    mobilewam data mshab-status --checkpoints --dataset      # what the MS-HAB path needs, what is missing
    ray job submit --working-dir . --runtime-env jobs/runtime_env.yaml -- \
        python -m jobs.gen_sim --suite procedural --subtask all --episodes 1000 --workers 8 --out /data/settable

``python -m jobs.gen_sim`` takes the gen-sim options; it joins the cluster when RAY_ADDRESS is set (as ``ray job
submit`` does), else a local Ray, always runs the Ray actor pool (one env per actor), resumes an interrupted run in
the same ``--out``, and reports where its outputs went.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

from jobs.common import add_common_args, add_encoding_args, fail, hw_arg, local_dir_arg, report_outputs
from pipeline.sim.layouts import STATE_LAYOUTS  # pure Python (no simulator import)


def _subtasks(values: list[str]) -> list[str]:
    from pipeline.sim.envs import SUBTASKS

    out: list[str] = []
    for v in values or ["all"]:
        for name in v.split(","):
            names = list(SUBTASKS) if name == "all" else [name]
            out += [n for n in names if n not in out]
    return out


def add_gen_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--suite", choices=("procedural", "mshab"), default="procedural")
    p.add_argument("--subtask", action="append", default=[],
                   help="subtask name (repeatable, comma list, or 'all'; default all): pick_apple, place_apple, "
                        "open_fridge, pick_bowl, place_bowl, open_drawer, close_drawer")
    p.add_argument("--episodes", type=int, default=1000, help="episodes per subtask (default 1000, as MS-HAB)")
    p.add_argument("--workers", type=int, default=1, help="Ray actors, one env each (1: in-process, no Ray)")
    p.add_argument("--out", "--output", dest="out", required=True, type=local_dir_arg,
                   help="output folder (dataset + trajectories/ + labels.json); a path every node mounts")
    p.add_argument("--seed", type=int, default=0, help="subtask episode k uses seed + k")
    p.add_argument("--obs-hw", type=hw_arg, default=(128, 128), help="camera resolution HxW")
    p.add_argument("--max-steps", type=int, default=200, help="control steps per episode")
    p.add_argument("--robot-visual", choices=("full", "lod"), default="full",
                   help="Fetch's visual meshes: full (ManiSkill's) or lod (decimated, ~2x faster CPU renders; "
                        "evaluate with the same --robot-visual)")
    p.add_argument("--action-noise", type=float, default=0.0,
                   help="DART: Gaussian noise (sigma, normalised units) on the executed expert commands; the "
                        "recorded labels stay the expert's (procedural suite)")
    p.add_argument("--settle-steps", type=int, default=0,
                   help="record this many steps of the expert holding still after the first success")
    p.add_argument("--state-layout", default="proprio30", choices=list(STATE_LAYOUTS),
                   help="proprioceptive state: proprio30 = goal / grasp / object / TCP (the paper appendix's 18-D "
                        "mshab18) + the 12 body joint positions; proprio42 adds their velocities; proprio30_target "
                        "(procedural) puts the open / close goal at the handle's target position")
    p.add_argument("--keep", default="", help="keep rules, e.g. 'pick=straightforward_success+winding_success' "
                                              "(default: MS-HAB's)")
    p.add_argument("--no-shards", action="store_true", help="trajectories and labels only")
    p.add_argument("--no-obs", action="store_true", help="do not store camera frames in the trajectory .h5")
    add_encoding_args(p, augment=True)
    p.add_argument("--max-retries", type=int, default=2, help="re-runs of an episode whose worker died")
    p.add_argument("--overwrite", action="store_true", help="rebuild the output from scratch")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def settings_from_args(args):
    from pipeline.evaluate.eval_protocol import TRAIN_SEED_RANGE
    from pipeline.sim.generate import GenSettings

    lo, hi = TRAIN_SEED_RANGE  # evaluation episodes use seeds above it: data must never sit on them
    if not (lo <= args.seed and args.seed + max(args.episodes, 1) <= hi):
        raise ValueError(f"--seed {args.seed} with {args.episodes} episodes leaves the data-generation seed range "
                         f"[{lo}, {hi}) (seeds above it are the evaluation episodes')")
    return GenSettings(out_dir=os.path.abspath(args.out), subtasks=_subtasks(args.subtask), episodes=args.episodes,
                       seed=args.seed, suite=args.suite, obs_hw=args.obs_hw, max_steps=args.max_steps,
                       robot_visual=args.robot_visual,
                       keep=args.keep, store_obs=not args.no_obs, shards=not args.no_shards, vae=args.vae,
                       text_encoder=args.text_encoder, preset=args.preset, image_hw=args.image_hw,
                       stride=args.stride, maxcount=args.maxcount, max_retries=args.max_retries,
                       action_noise=args.action_noise, settle_steps=args.settle_steps,
                       state_layout=args.state_layout, augment_copies=args.augment_copies)


def register(sub) -> None:
    p = sub.add_parser("gen-sim", help="simulation demonstrations (scripted experts / MS-HAB) -> trajectories, "
                                       "labels and WebDataset shards")
    add_gen_args(p)
    p.set_defaults(func=cmd_gen)

    p = sub.add_parser("replay-sim", help="replay trajectory .h5 files, re-rendering the cameras, into shards")
    p.add_argument("h5", nargs="+", help="ManiSkill trajectory .h5 files (the .json beside each)")
    p.add_argument("--out", required=True, help="dataset folder")
    p.add_argument("--obs-hw", type=hw_arg, default=(128, 128), help="camera resolution to re-render at")
    p.add_argument("--kept-only", action="store_true", help="only episodes whose record says kept")
    p.add_argument("--limit", type=int, default=None, help="at most this many episodes per file")
    add_encoding_args(p, shards=False)
    p.add_argument("--overwrite", action="store_true")
    p.set_defaults(func=cmd_replay)

    p = sub.add_parser("mshab-status", help="list what the MS-HAB path needs and what is missing")
    p.add_argument("--subtask", action="append", default=[])
    p.add_argument("--checkpoints", action="store_true", help="include the released RL checkpoints")
    p.add_argument("--dataset", action="store_true", help="include the released SetTable demos")
    p.set_defaults(func=cmd_status)


def cmd_gen(args) -> int:
    from pipeline.sim.generate import generate
    from pipeline.sim.mshab import MSHABUnavailable

    try:
        settings = settings_from_args(args)
    except ValueError as e:
        return fail("mobilewam data gen-sim", e)
    try:
        report = generate(settings, workers=max(args.workers, 1), overwrite=args.overwrite,
                          progress=not args.quiet)
    except MSHABUnavailable as e:
        print(str(e))
        return 2
    except (ValueError, FileExistsError) as e:  # bad settings, another dataset in --out: one line, exit 2
        return fail("mobilewam data gen-sim", e)
    print(json.dumps({"out": os.path.abspath(args.out), "summary": report["summary"], "timing": report["timing"],
                      "dataset": report.get("dataset"), "errors": report["errors"]}, indent=1))
    return exit_code(report, "mobilewam data gen-sim")


def exit_code(report: dict, prog: str) -> int:
    """1 when an episode failed or is missing, or when no episode was kept (an empty dataset), with a line why."""
    if report["errors"] or report["missing"]:
        return 1
    if not report["summary"]["kept"]:
        print(f"{prog}: error: none of the {report['summary']['episodes']} episodes was kept (MS-HAB keep rules; "
              f"labels in labels.json): the dataset holds no demonstrations", file=sys.stderr)
        return 1
    return 0


def cmd_replay(args) -> int:
    from pipeline.sim.generate import GenSettings, _writer
    from pipeline.sim.replay import replay
    from mobilewam.text import load_text_encoder
    from mobilewam.vae import load_vae
    from tqdm import tqdm

    s = GenSettings(out_dir=os.path.abspath(args.out), vae=args.vae, text_encoder=args.text_encoder,
                    preset=args.preset, image_hw=args.image_hw, obs_hw=args.obs_hw)
    writer = _writer(s, load_vae(s.vae), load_text_encoder(s.text_encoder), overwrite=args.overwrite)
    n = 0
    for path in args.h5:
        for ep in tqdm(replay(path, args.obs_hw, limit=args.limit), desc=os.path.basename(path), unit="ep"):
            if writer.has_episode(ep.episode_id):
                continue
            if args.kept_only and not ep.events.get("kept", True):
                writer.skip_episode(ep.episode_id, f"not kept: label {ep.events.get('label')}")
                continue
            n += writer.add_episode(ep)
    m = writer.close()
    print(json.dumps({"out": s.out_dir, "samples_written": n, "counts": m["counts"]}, indent=1))
    return 0


def cmd_status(args) -> int:
    from pipeline.sim.mshab import requirements

    reqs = requirements(_subtasks(args.subtask), checkpoints=args.checkpoints, dataset=args.dataset)
    for r in reqs:
        print(f"[{'ok' if r.present else 'MISSING'}] {r.what}: {r.path}" + ("" if r.present else f"\n    get it with: {r.how}"))
    return 0 if all(r.present for r in reqs) else 2


# ------------------------------------------------------------------------------------- ray job submit entry
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m jobs.gen_sim", description=__doc__.splitlines()[0])
    add_gen_args(p)
    add_common_args(p)
    return p


def main(argv: list[str] | None = None) -> int:
    from mobilewam.runtime.cluster import connect_ray
    from pipeline.sim.generate import check_suite, generate
    from pipeline.sim.mshab import MSHABUnavailable

    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    try:
        settings = settings_from_args(args)
        check_suite(settings)  # before Ray starts
    except (MSHABUnavailable, ValueError) as e:
        return fail("python -m jobs.gen_sim", e)
    connect_ray(args.num_cpus or max(args.workers, 1), address=args.ray_address)
    try:
        report = generate(settings, workers=max(args.workers, 1), use_ray=True, overwrite=args.overwrite,
                          progress=not args.quiet)
    except (MSHABUnavailable, ValueError) as e:
        return fail("python -m jobs.gen_sim", e)
    print(json.dumps({"out": settings.out_dir, "summary": report["summary"], "timing": report["timing"],
                      "errors": report["errors"]}, indent=1))
    outputs = {"trajectories": os.path.join(settings.out_dir, "trajectories"),
               "labels": os.path.join(settings.out_dir, "labels.json")}
    if settings.shards:
        outputs["shards"] = settings.out_dir
        outputs["manifest"] = os.path.join(settings.out_dir, "manifest.json")
    report_outputs(outputs, report=args.report)
    return exit_code(report, "python -m jobs.gen_sim")


if __name__ == "__main__":
    sys.exit(main())
