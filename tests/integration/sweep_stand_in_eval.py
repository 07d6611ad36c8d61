"""Stand-in evaluation job for the sweep harness (seconds instead of minutes for a real evaluation).

It is submitted with the real ``ray job submit`` machinery by ``jobs.ablation_sweep``: it reads the train job's output
(``hello.json`` from ``jobs.hello``, proving the train -> eval chaining), writes a schema-1 ``results.json``
with rates derived from the ablation name by ``expected_rate`` (so the test can check the table), and reports
it to ``--report`` as every project job does (``jobs.common.report_outputs``).
"""
from __future__ import annotations

import argparse
import json
import os
import sys

SUBTASKS = ("pick_apple", "place_apple", "open_fridge")


def expected_rate(ablation: str, subtask: str) -> float:
    """A deterministic rate in [0.05, 0.94] for (ablation, subtask)."""
    return (sum(map(ord, ablation + "/" + subtask)) % 90 + 5) / 100


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="sweep_stand_in_eval.py")
    p.add_argument("--train-output", required=True, help="hello.json written by the train stage")
    p.add_argument("--ablation", required=True)
    p.add_argument("--output", required=True)
    p.add_argument("--report", default=None)
    args = p.parse_args(argv)
    sys.path.insert(0, os.getcwd())  # the job's working dir (the shipped checkout)
    from jobs.common import report_outputs
    from mobilewam.runtime.files import atomic_write_json
    from mobilewam.runtime.storage import join_url, local_staging, resolve_storage

    fs, path = resolve_storage(args.train_output)
    with fs.open(path, "r") as f:
        train = json.load(f)
    if not train.get("tasks"):
        raise SystemExit(f"{args.train_output}: the train stage wrote no tasks")
    subtasks = {s: {m: {"mean": expected_rate(args.ablation, s), "std": 0.01} for m in ("success_once",
                                                                                         "success_at_end")}
                for s in SUBTASKS}
    mean = sum(expected_rate(args.ablation, s) for s in SUBTASKS) / len(SUBTASKS)
    results = {"schema": 1, "checkpoint": args.train_output, "suite": "stand-in", "runs": 1,
               "subtasks": subtasks,
               "mean": {m: {"mean": mean, "std": 0.0} for m in ("success_once", "success_at_end")}}
    with local_staging(args.output) as out:
        atomic_write_json(os.path.join(out, "results.json"), results)
    report_outputs({"results": join_url(args.output, "results.json")}, report=args.report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
