"""Closed-loop evaluation: ``mobilewam eval`` and the ``ray job submit`` entry point.

    mobilewam eval --checkpoint runs/full/deploy --suite procedural --subtask pick_bowl --subtask open_drawer \\
        --runs 3 --episodes 20 --workers 2 --out out/eval
    ray job submit --working-dir . --runtime-env jobs/runtime_env.yaml -- \\
        python -m jobs.evaluate --checkpoint /mnt/shared/runs/full/deploy --output s3://bucket/eval/full \\
        --episodes 50 --runs 3

``--checkpoint`` repeats (``NAME=PATH`` names a column; ``random`` / ``expert`` are policies too): several give one
sweep and one comparison table. Writes (locally, then uploaded by ``local_staging`` when ``--output`` is a URL)
``results.json`` (schema 1, ``jobs/sweep_report.py``), ``table.md`` (Table 1 layout), ``taxonomy.md``,
``comparison.json``, and per entry ``episodes.json`` / ``summary.json``; it reports ``results`` (what
``jobs.ablation_sweep`` reads), ``table`` and ``taxonomy``. Imports stay lazy: ``mobilewam --help`` does not import torch,
Ray or ManiSkill.
"""
from __future__ import annotations

import argparse
import os
import sys
from dataclasses import dataclass

from jobs.common import add_common_args, fail, hw_arg, report_outputs, storage_arg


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
    g.add_argument("--first-episode", type=int, default=0, metavar="N",
                   help="seeds from episode N of each subtask's seed block on (default 0: the reported tables' "
                        "episodes; e.g. 50 evaluates on 50 fresh episodes per subtask and run)")
    g.add_argument("--max-steps", type=int, default=200, help="control-step limit of an episode")
    g.add_argument("--robot-visual", choices=("full", "lod"), default="full",
                   help="Fetch's visual meshes (procedural suite): the same as the training data's")
    g.add_argument("--obs-hw", type=hw_arg, default=(128, 128),
                   help="camera resolution HxW: the training data's (gen-sim --obs-hw)")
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


@dataclass
class EvalRequest:
    """What an evaluation command asks for, typed (built from the arguments, handed to the library)."""

    protocol: object  # pipeline.evaluate.eval_protocol.EvalProtocol
    entries: list  # [pipeline.evaluate.run.EvalEntry]
    workers: int | None
    mode: str
    policy_gpus: float
    max_wait_ms: float
    video: int
    routing_episodes: int
    progress: bool
    resume: bool


def request_from_args(args: argparse.Namespace) -> EvalRequest:
    """Arguments -> typed request; everything checkable without Ray is checked (clear ValueError otherwise)."""
    from pipeline.evaluate.sim_adapter import check_suite, subtasks
    from pipeline.evaluate.eval_protocol import EvalProtocol
    from pipeline.evaluate.run import parse_entries

    chosen = tuple(args.subtask) if args.subtask else subtasks(args.suite)
    check_suite(args.suite, chosen)
    protocol = EvalProtocol(suite=args.suite, subtasks=chosen, episodes=args.episodes, max_steps=args.max_steps,
                            step_limits=dict(args.step_limit), runs=args.runs, robot_visual=args.robot_visual,
                            obs_hw=args.obs_hw, first_episode=args.first_episode)
    if args.workers is not None and args.workers < 1:
        raise ValueError(f"--workers must be >= 1, got {args.workers}")
    if args.video < 0 or args.routing_episodes < 0:
        raise ValueError("--video and --routing-episodes must be >= 0")
    refs = [r.strip() for r in (args.references or "").split(",") if r.strip()]
    return EvalRequest(protocol, parse_entries(args.checkpoint or [], refs), args.workers, args.mode,
                       args.policy_gpus, args.max_wait_ms, args.video, args.routing_episodes,
                       progress=not args.no_progress, resume=not args.no_resume)


def check_request(req: EvalRequest, out: str | None) -> None:
    from pipeline.evaluate.run import check_evaluation

    check_evaluation(req.protocol, req.entries, out, resume=req.resume)


def run_request(req: EvalRequest, out_dir: str) -> dict[str, str]:
    """Connected Ray -> pool config -> ``pipeline.evaluate.run.evaluate``; returns the outputs (local paths)."""
    import ray

    from pipeline.evaluate.actors import PoolConfig
    from pipeline.evaluate.run import evaluate

    workers = req.workers or max(1, int(ray.cluster_resources().get("CPU", 1)))
    cfg = PoolConfig(workers=workers, mode=req.mode, policy_gpus=req.policy_gpus, max_wait_ms=req.max_wait_ms,
                     video_episodes=req.video)
    return evaluate(req.protocol, req.entries, out_dir, cfg, routing_episodes=req.routing_episodes,
                    progress=req.progress, resume=req.resume)


def run(req: EvalRequest, output: str, *, num_cpus: int | None = None, ray_address: str | None = None,
        report: str | None = None) -> dict[str, str]:
    """Connect, evaluate into a local staging folder that lands at ``output`` (path or URL), report the outputs
    at their final locations. What ``jobs.eval_sweep`` and ``jobs.quickstart`` call."""
    from mobilewam.runtime.cluster import connect_ray
    from mobilewam.runtime.storage import join_url, local_staging

    check_request(req, output)  # a bad protocol or checkpoint fails before Ray starts
    private = connect_ray(num_cpus, address=ray_address)
    if private and req.workers:  # a private local Ray never grows: workers it cannot place would wait 300 s
        import ray

        from pipeline.evaluate.actors import PoolConfig

        need = req.workers * PoolConfig().cpus_per_worker
        have = ray.cluster_resources().get("CPU", 0)
        if need > have:
            raise ValueError(f"--workers {req.workers} need {need:g} CPUs, the local Ray started here has {have:g} "
                             f"(--num-cpus, or fewer --workers)")
    with local_staging(output, download_existing=req.resume) as out:
        local = run_request(req, out)
    prefix = len(out.rstrip("/")) + 1
    return report_outputs({k: join_url(output, v[prefix:]) for k, v in local.items()}, report=report)


def _cli(args: argparse.Namespace) -> int:
    try:
        req = request_from_args(args)
        check_request(req, os.path.abspath(args.out))
    except (ValueError, KeyError, FileNotFoundError) as e:
        return fail("mobilewam eval", e)
    try:
        run(req, os.path.abspath(args.out), num_cpus=args.num_cpus, ray_address=args.ray_address,
            report=args.report)
    except (ValueError, FileNotFoundError) as e:  # bad input found once Ray is up (too few CPUs for --workers)
        return fail("mobilewam eval", e)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval", help="closed-loop evaluation on Ray env actors (Table 1 report, taxonomy, analyses)",
                       description=__doc__.splitlines()[0])
    add_eval_args(p)
    p.add_argument("--out", required=True, help="output folder (resumable: rerun with the same protocol)")
    add_common_args(p)
    p.set_defaults(func=_cli)


# ------------------------------------------------------------------------------------- ray job submit entry
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m jobs.evaluate", description=__doc__.splitlines()[0])
    add_eval_args(p)
    p.add_argument("--output", type=storage_arg, required=True, help="output directory or URL")
    add_common_args(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        req = request_from_args(args)
        check_request(req, args.output)  # what run() checks first: here, to exit 2 with one line
    except (ValueError, KeyError, FileNotFoundError) as e:
        return fail("python -m jobs.evaluate", e)
    try:
        run(req, args.output, num_cpus=args.num_cpus, ray_address=args.ray_address, report=args.report)
    except (ValueError, FileNotFoundError) as e:
        return fail("python -m jobs.evaluate", e)
    return 0


if __name__ == "__main__":
    sys.exit(main())
