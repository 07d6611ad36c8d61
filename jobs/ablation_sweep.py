"""Ablation sweep launcher: one train job + one eval job per ablation, then one comparison table.

    python -m jobs.ablation_sweep --address http://127.0.0.1:8265 --output /mnt/shared/sweeps/table2 --table 2
    python -m jobs.ablation_sweep --output s3://bucket/sweeps/k --ablations k1,k2,full,k4 --dry-run

The switches are ``mobilewam.config.ABLATIONS`` (``--table N`` picks the paper's Table N set). For each
ablation the launcher submits ``--train-cmd`` through ``JobSubmissionClient``, with ``--report OUT/train.outputs.json``
appended (every project job takes ``--report``: ``jobs.common.add_common_args``); when the job succeeds it reads
that file (the job's typed result, never its log), e.g. ``checkpoint``, and submits ``--eval-cmd`` the same way,
whose reported ``results`` is a ``results.json`` (schema in ``jobs/sweep_report.py``).
Templates see ``{ablation}``, ``{out}`` (= OUTPUT/ABLATION), ``{overrides}`` (the ablation's dotted
overrides as quoted JSON) and ``{train[KEY]}`` (the train job's outputs). At the end it writes
``comparison.md``, ``comparison.json``, ``sweep.json`` (job ids, commands, skipped ablations and why) and
``entries.yaml`` (ablation -> trained checkpoint: a ``jobs.eval_sweep --sweep-file`` for one paired evaluation)
to OUTPUT. ``--collect-only`` rebuilds the table from an earlier sweep.json.
"""
from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import time
import uuid
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import yaml

from jobs.common import report_outputs, storage_arg
from mobilewam.runtime.files import atomic_write_json, atomic_write_text
from mobilewam.runtime.storage import is_local, join_url, local_staging, read_json, resolve_storage
from jobs.sweep_report import METRICS, ResultsError, comparison_table, load_results
from mobilewam.config import ABLATIONS

# The paper's ablation tables (Tables 2-6) as ablation-name columns, baseline first.
TABLES: dict[str, list[str]] = {
    "2": ["wam_only", "cof_no_moe", "full"],
    "3": ["wam_only", "parallel_foresight", "mlp_cof", "transformer_cof"],
    "4": ["full", "taps_all", "taps_first_last", "taps_last4", "taps_middle4", "taps_first4"],
    "5": ["k1", "k2", "full", "k4"],
    "6": ["full", "two_experts_bidir", "two_experts_m2l", "two_experts_l2m"],
    "all": list(ABLATIONS),
}
DEFAULT_TRAIN_CMD = ("python -m jobs.train --ablation {ablation} --data /mnt/shared/datasets/sim-settable "
                     "--out {out}/train")  # --train-cmd for another dataset
DEFAULT_EVAL_CMD = "python -m jobs.evaluate --checkpoint {train[checkpoint]} --output {out}/eval"


@dataclass
class Run:
    """One ablation's progress through the sweep."""

    ablation: str
    out: str
    stage: str = "train"  # train -> eval -> done | skipped
    job_ids: dict[str, str] = field(default_factory=dict)
    commands: dict[str, str] = field(default_factory=dict)
    train_outputs: dict[str, str] = field(default_factory=dict)
    results: str | None = None  # results.json URL reported by the eval job
    reason: str | None = None  # why it was skipped


class _Pending(dict):
    """Stands for the train job's outputs in a dry run: ``{train[checkpoint]}`` -> ``<train:checkpoint>``."""

    def __missing__(self, key: str) -> str:
        return f"<train:{key}>"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m jobs.ablation_sweep", description=__doc__.splitlines()[0])
    p.add_argument("--output", type=storage_arg, required=True, help="sweep directory or URL")
    sel = p.add_mutually_exclusive_group()
    sel.add_argument("--table", choices=sorted(TABLES), help="the paper's Table N ablation set (default 2), or all")
    sel.add_argument("--ablations", help="comma-separated names from mobilewam.config.ABLATIONS")
    p.add_argument("--address", default=os.environ.get("RAY_API_SERVER_ADDRESS") or "http://127.0.0.1:8265",
                   help="Ray dashboard / job API address (env RAY_API_SERVER_ADDRESS)")
    p.add_argument("--train-cmd", default=DEFAULT_TRAIN_CMD, help="entrypoint template of the train job")
    p.add_argument("--eval-cmd", default=DEFAULT_EVAL_CMD, help="entrypoint template of the eval job")
    p.add_argument("--runtime-env", default="jobs/runtime_env.yaml", help="runtime env YAML for every job")
    p.add_argument("--working-dir", default=".", help="shipped as the jobs' working_dir; '' ships none")
    p.add_argument("--metric", choices=METRICS, default="success_at_end", help="metric of the table")
    p.add_argument("--max-concurrent", type=int, default=4, help="jobs running at once")
    p.add_argument("--poll", type=float, default=2.0, help="seconds between status polls")
    p.add_argument("--timeout", type=float, default=0, help="give up after this many seconds (0 = never)")
    p.add_argument("--name", default=None, help="sweep name used in job ids (default: output's base name)")
    p.add_argument("--dry-run", action="store_true", help="print the commands, submit nothing")
    p.add_argument("--collect-only", action="store_true", help="rebuild the table from OUTPUT/sweep.json")
    return p


def select_ablations(args: argparse.Namespace) -> list[str]:
    names = [n.strip() for n in args.ablations.split(",") if n.strip()] if args.ablations \
        else TABLES[args.table or "2"]
    unknown = [n for n in names if n not in ABLATIONS]
    if unknown or not names:
        raise SystemExit(f"unknown ablation(s) {unknown}; choose from {sorted(ABLATIONS)}")
    return list(dict.fromkeys(names))


def render_command(template: str, run: Run, train_outputs: dict[str, str]) -> str:
    fields = {"ablation": run.ablation, "out": run.out, "train": train_outputs,
              "overrides": shlex.quote(json.dumps(ABLATIONS[run.ablation], sort_keys=True))}
    try:
        return template.format_map(fields)
    except KeyError as e:
        raise KeyError(f"template {template!r} needs {e} (train job reported {sorted(train_outputs)})") from e


def report_url(run: Run, stage: str) -> str:
    """Where the ``stage`` job of ``run`` writes its outputs (the ``--report`` the sweep appends)."""
    return join_url(run.out, f"{stage}.outputs.json")


def with_report(command: str, run: Run, stage: str) -> str:
    return f"{command} --report {shlex.quote(report_url(run, stage))}"


def read_reported(run: Run, stage: str) -> dict[str, str]:
    """The outputs the ``stage`` job wrote to its report file; {} when it wrote none."""
    try:
        out = read_json(report_url(run, stage))
    except (FileNotFoundError, ValueError, OSError):
        return {}
    return {str(k): str(v) for k, v in out.items()} if isinstance(out, dict) else {}


def _log_tail(client: Any, job_id: str, n: int = 5) -> str:
    try:
        lines = [ln for ln in client.get_job_logs(job_id).splitlines() if ln.strip()]
    except Exception as e:  # the reason line should never hide the original failure
        return f"(logs unavailable: {e})"
    return " | ".join(lines[-n:])


def run_sweep(client: Any, runs: list[Run], submit: Callable[[Run, str, str], str], *, max_concurrent: int,
              poll: float, timeout: float, eval_cmd: str, log: Callable[[str], None] = print) -> None:
    """Drive every run through train -> eval; ``submit(run, stage, command) -> job id``."""
    from tqdm import tqdm

    start = time.monotonic()
    running: dict[str, tuple[Run, str]] = {}  # job id -> (run, stage)
    bar = tqdm(total=2 * len(runs), desc="sweep jobs", unit="job")

    def launch(run: Run, stage: str, command: str) -> None:
        run.commands[stage] = command
        job_id = submit(run, stage, with_report(command, run, stage))
        run.job_ids[stage] = job_id
        running[job_id] = (run, stage)
        log(f"[sweep] {run.ablation}: submitted {stage} job {job_id}: {command}")

    queue = [r for r in runs if r.stage == "train"]
    while queue or running:
        while queue and len(running) < max_concurrent:
            run = queue.pop(0)
            if run.stage == "train":
                launch(run, "train", run.commands["train"])
            else:
                launch(run, "eval", render_command(eval_cmd, run, run.train_outputs))
        time.sleep(poll)
        for job_id, (run, stage) in list(running.items()):
            status = client.get_job_status(job_id)
            if not status.is_terminal():
                continue
            del running[job_id]
            bar.update(2 if stage == "train" and status.value != "SUCCEEDED" else 1)  # a failed train ends its run
            if status.value != "SUCCEEDED":
                run.stage, run.reason = "skipped", f"{stage} job {job_id} {status.value}: {_log_tail(client, job_id)}"
                log(f"[sweep] {run.ablation}: {run.reason}")
                continue
            outputs = read_reported(run, stage)
            if stage == "train":
                run.train_outputs = outputs
                try:
                    render_command(eval_cmd, run, outputs)
                except KeyError as e:
                    run.stage, run.reason = "skipped", str(e)
                    continue
                run.stage = "eval"
                queue.insert(0, run)
            elif "results" not in outputs:
                run.stage = "skipped"
                run.reason = f"eval job {job_id} reported no 'results' output (reported {sorted(outputs)})"
            else:
                run.stage, run.results = "done", outputs["results"]
            log(f"[sweep] {run.ablation}: {stage} succeeded -> {outputs}")
        if timeout and time.monotonic() - start > timeout:
            for job_id, (run, stage) in running.items():
                client.stop_job(job_id)
                run.stage, run.reason = "skipped", f"sweep timeout after {timeout:g}s during {stage} ({job_id})"
            for run in queue:
                run.stage, run.reason = "skipped", f"sweep timeout after {timeout:g}s before {run.stage}"
            running.clear()
            queue.clear()
    bar.close()


def collect(runs: list[Run]) -> tuple[dict[str, dict], dict[str, str]]:
    results, skipped = {}, {}
    for run in runs:
        if run.stage != "done" or not run.results:
            skipped[run.ablation] = run.reason or f"not finished (stage {run.stage})"
            continue
        try:
            results[run.ablation] = load_results(run.results)
        except (ResultsError, ValueError, OSError) as e:
            skipped[run.ablation] = f"results unusable: {e}"
    return results, skipped


def write_report(output: str, runs: list[Run], metric: str, meta: dict[str, Any]) -> dict[str, str]:
    results, skipped = collect(runs)
    table = comparison_table(results, metric, skipped, title=f"Sweep {meta.get('name', '')}".strip())
    with local_staging(output) as d:
        atomic_write_text(Path(d, "comparison.md"), table)
        atomic_write_json(Path(d, "comparison.json"), {"metric": metric, "results": results, "skipped": skipped},
                          indent=2)
        atomic_write_json(Path(d, "sweep.json"), {**meta, "metric": metric, "runs": [asdict(r) for r in runs]},
                          indent=2)
        # the trained checkpoints as a jobs.eval_sweep --sweep-file (one paired evaluation of all of them)
        entries = {r.ablation: r.train_outputs["checkpoint"] for r in runs if "checkpoint" in r.train_outputs}
        atomic_write_text(Path(d, "entries.yaml"), yaml.safe_dump({"entries": entries}, sort_keys=False))
    print(table)
    return {"comparison": join_url(output, "comparison.md"), "comparison_json": join_url(output, "comparison.json"),
            "sweep": join_url(output, "sweep.json"), "entries": join_url(output, "entries.yaml")}


def _load_runs(output: str) -> tuple[list[Run], dict[str, Any]]:
    fs, path = resolve_storage(join_url(output, "sweep.json"))
    if not fs.exists(path):
        raise SystemExit(f"--collect-only: {join_url(output, 'sweep.json')} does not exist")
    with fs.open(path, "r") as f:
        meta = json.load(f)
    return [Run(**r) for r in meta.pop("runs")], meta


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    output = os.path.abspath(args.output) if is_local(args.output) and "://" not in args.output else args.output
    if args.collect_only:
        runs, meta = _load_runs(output)
        report_outputs(write_report(output, runs, args.metric, meta))
        return 0 if all(r.stage == "done" for r in runs) else 1
    names = select_ablations(args)
    runs = [Run(a, join_url(output, a)) for a in names]
    for run in runs:
        run.commands["train"] = render_command(args.train_cmd, run, {})
    if args.dry_run:
        wd = f" --working-dir {shlex.quote(args.working_dir)}" if args.working_dir else ""
        submit_cmd = f"ray job submit --address {shlex.quote(args.address)}{wd} --runtime-env {args.runtime_env} --"
        for run in runs:
            print(f"# {run.ablation}: {json.dumps(ABLATIONS[run.ablation], sort_keys=True)}")
            print(f"{submit_cmd} {with_report(run.commands['train'], run, 'train')}")
            print(f"{submit_cmd} {with_report(render_command(args.eval_cmd, run, _Pending()), run, 'eval')}")
        return 0
    if args.max_concurrent < 1:
        raise SystemExit("--max-concurrent must be >= 1")
    runtime_env = yaml.safe_load(Path(args.runtime_env).read_text()) or {}
    if args.working_dir:
        runtime_env["working_dir"] = args.working_dir
    name = args.name or os.path.basename(output.rstrip("/")) or "sweep"
    from ray.job_submission import JobSubmissionClient

    client = JobSubmissionClient(args.address)

    def submit(run: Run, stage: str, command: str) -> str:
        sid = f"sweep-{name}-{run.ablation}-{stage}-{uuid.uuid4().hex[:8]}"
        return client.submit_job(entrypoint=command, runtime_env=runtime_env, submission_id=sid,
                                 metadata={"sweep": name, "ablation": run.ablation, "stage": stage})

    meta = {"name": name, "address": args.address, "train_cmd": args.train_cmd, "eval_cmd": args.eval_cmd}
    try:
        run_sweep(client, runs, submit, max_concurrent=args.max_concurrent, poll=args.poll,
                  timeout=args.timeout, eval_cmd=args.eval_cmd)
    finally:
        report_outputs(write_report(output, runs, args.metric, meta))
    return 0 if all(r.stage == "done" for r in runs) else 1


if __name__ == "__main__":
    sys.exit(main())
