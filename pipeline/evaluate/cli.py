"""`mobilewam eval`: closed-loop evaluation of checkpoints (and the reference policies) on Ray env actors.

    mobilewam eval --checkpoint runs/full/deploy --suite procedural --subtask pick_bowl --subtask open_drawer \
        --runs 3 --episodes 20 --workers 2 --out out/eval

``--checkpoint`` repeats (``NAME=PATH`` names a column; ``random`` / ``expert`` are policies too): several
give one sweep and one comparison table. The argument set is shared with ``jobs/evaluate.py`` and
``jobs/eval_sweep.py`` (``add_eval_args`` / ``run_from_args``). Imports stay lazy: ``mobilewam --help`` does
not import torch, Ray or ManiSkill.
"""
from __future__ import annotations

import argparse
import os
import sys
from typing import Any


def _step_limit(text: str) -> tuple[str, int]:
    name, sep, value = text.partition("=")
    if not sep or not name or not value.isdigit() or int(value) < 1:
        raise argparse.ArgumentTypeError(f"--step-limit wants SUBTASK=STEPS (STEPS >= 1), got {text!r}")
    return name, int(value)


def add_eval_args(p: argparse.ArgumentParser, checkpoint_required: bool = True) -> argparse.ArgumentParser:
    g = p.add_argument_group("what to evaluate")
    g.add_argument("--checkpoint", action="append", required=checkpoint_required, default=None,
                   metavar="[NAME=]PATH|random|expert",
                   help="deployment checkpoint folder, or a reference policy; repeat for a sweep")
    g.add_argument("--references", default="random,expert",
                   help="reference policies added as columns (comma-separated; '' for none)")
    g = p.add_argument_group("protocol")
    g.add_argument("--suite", choices=("procedural", "mshab"), default="procedural")
    g.add_argument("--subtask", action="append", default=None, help="subtask to evaluate (repeat; default all)")
    g.add_argument("--runs", type=int, default=3, help="independent evaluation runs (disjoint seeds)")
    g.add_argument("--episodes", type=int, default=50, help="episodes per subtask and run")
    g.add_argument("--max-steps", type=int, default=200, help="control-step limit of an episode")
    g.add_argument("--step-limit", type=_step_limit, action="append", default=[], metavar="SUBTASK=STEPS",
                   help="per-subtask step limit override (repeat)")
    g = p.add_argument_group("execution")
    g.add_argument("--workers", type=int, default=None, help="env actors (default: the cluster's CPUs)")
    g.add_argument("--mode", choices=("local", "shared"), default="local",
                   help="policy inside every env actor (local) or one batching policy actor (shared)")
    g.add_argument("--policy-gpus", type=float, default=0.0, help="GPUs of the shared policy actor")
    g.add_argument("--max-wait-ms", type=float, default=20.0, help="batching window of the shared policy actor")
    g.add_argument("--video", type=int, default=0, metavar="N",
                   help="record third-person | head | wrist videos of the first N episodes per subtask (run 0)")
    g.add_argument("--routing-episodes", type=int, default=0, metavar="N",
                   help="after the evaluation: routing heatmaps (Fig. S8) of every MoE checkpoint, N episodes "
                        "per subtask, run in this process")
    g.add_argument("--no-resume", action="store_true", help="ignore finished episodes of an interrupted run")
    g.add_argument("--no-progress", action="store_true", help="no progress bars")
    return p


def protocol_from_args(args: argparse.Namespace):
    from pipeline.evaluate.envs import check_suite, subtasks
    from pipeline.evaluate.protocol import EvalProtocol

    chosen = tuple(args.subtask) if args.subtask else subtasks(args.suite)
    check_suite(args.suite, chosen)
    return EvalProtocol(suite=args.suite, subtasks=chosen, episodes=args.episodes, max_steps=args.max_steps,
                        step_limits=dict(args.step_limit), runs=args.runs)


def check_args(args: argparse.Namespace) -> None:
    """Everything that can be checked before Ray starts: protocol, entry names, checkpoint folders."""
    from pipeline.evaluate.policies import policy_metadata
    from pipeline.evaluate.sweep import parse_entries

    from pipeline.evaluate.sweep import check_protocol

    protocol = protocol_from_args(args)
    out = getattr(args, "out", None) or getattr(args, "output", None)
    if out and "://" not in out:
        check_protocol(out, protocol, write=False)
    if args.workers is not None and args.workers < 1:
        raise ValueError(f"--workers must be >= 1, got {args.workers}")
    if args.video < 0 or args.routing_episodes < 0:
        raise ValueError("--video and --routing-episodes must be >= 0")
    refs = [r.strip() for r in (args.references or "").split(",") if r.strip()]
    for e in parse_entries(args.checkpoint or [], refs):
        policy_metadata(e.spec)  # a missing / malformed checkpoint fails here, naming its file


def run_from_args(args: argparse.Namespace, out_dir: str) -> dict[str, Any]:
    """Parse -> protocol + entries -> Ray pool -> sweep -> analyses. Returns output paths (name -> path)."""
    import ray

    from pipeline.evaluate.actors import PoolConfig
    from pipeline.evaluate.sweep import parse_entries, run_sweep

    protocol = protocol_from_args(args)
    refs = [r.strip() for r in (args.references or "").split(",") if r.strip()]
    entries = parse_entries(args.checkpoint or [], refs)
    workers = args.workers or max(1, int(ray.cluster_resources().get("CPU", 1)))
    cfg = PoolConfig(workers=workers, mode=args.mode, policy_gpus=args.policy_gpus, max_wait_ms=args.max_wait_ms,
                     video_episodes=args.video)
    summaries = run_sweep(protocol, entries, out_dir, cfg, progress=not args.no_progress, resume=not args.no_resume)
    outputs = {"results": os.path.join(out_dir, "results.json"), "table": os.path.join(out_dir, "table.md"),
               "taxonomy": os.path.join(out_dir, "taxonomy.md"), "comparison": os.path.join(out_dir, "comparison.json")}
    if args.routing_episodes > 0:
        outputs.update(_routing(entries, protocol, out_dir, args.routing_episodes))
    for name, s in summaries.items():
        m = s["metrics"]["success_at_end"]["mean"]
        print(f"[mobilewam] {name}: mean success_at_end {m['mean']:.1f} ± {m['std']:.1f} %", flush=True)
    return outputs


def _routing(entries, protocol, out_dir: str, episodes: int) -> dict[str, str]:
    from mobilewam.config import ModelConfig
    from mobilewam.checkpoint import load_deploy_meta
    from pipeline.evaluate.analysis import routing_analysis
    from pipeline.evaluate.policies import load_checkpoint_policy

    out = {}
    for e in entries:
        if e.reference:
            continue
        if not ModelConfig.from_dict(load_deploy_meta(e.spec)["model"]).action.moe:
            print(f"[mobilewam] {e.name}: no mobile MoE, no routing heatmap", flush=True)
            continue
        res = routing_analysis(load_checkpoint_policy(e.spec), protocol, os.path.join(out_dir, e.name), episodes)
        out[f"routing_{e.name}"] = res["png"]
    return out


def run_eval(args: argparse.Namespace) -> int:
    from jobs.common import connect_ray, report_outputs

    try:
        check_args(args)  # fail on a bad protocol or checkpoint before Ray starts
    except (ValueError, KeyError, FileNotFoundError) as e:
        print(f"mobilewam eval: error: {e}", file=sys.stderr)
        return 2
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    connect_ray(args.num_cpus, address=args.ray_address)
    report_outputs(run_from_args(args, os.path.abspath(args.out)))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    from jobs.common import add_common_args

    p = sub.add_parser("eval", help="closed-loop evaluation on Ray env actors (Table 1 report, taxonomy, analyses)",
                       description=__doc__.splitlines()[0])
    add_eval_args(p)
    p.add_argument("--out", required=True, help="output folder (resumable: rerun with the same protocol)")
    add_common_args(p)
    p.set_defaults(func=run_eval)
