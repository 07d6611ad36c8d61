"""Every `jobs/` entry point through the real `ray job submit` against a real `ray start --head` (loopback).

The job table is data: add a row (job module, tiny args, expected outputs, optional input maker) when a job
lands. One cluster per module (Ray start ~10 s; each submission 10-50 s on 2 cores, ~3 min in all).
"""
from __future__ import annotations

import json
import re
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import pytest

from mobilewam.runtime.storage import read_json, resolve_storage
from ray_head import RayHead
from sweep_stand_in_eval import SUBTASKS, expected_rate

pytestmark = pytest.mark.slow
REPO = Path(__file__).resolve().parents[2]


@dataclass
class JobCase:
    """One entry point on a tiny config: ``python -m jobs.<module> <args(tmp)>`` must leave ``outputs(tmp)``."""

    module: str
    args: Callable[[Path], list[str]]
    outputs: Callable[[Path], list[Path]]
    make_inputs: Callable[[Path], None] | None = None  # writes the job's tiny inputs under tmp
    reported: list[str] = field(default_factory=list)  # keys the job must write to its --report file
    check: Callable[[Path], None] | None = None  # extra assertions on the outputs


def _check_hello(d: Path) -> None:
    """The job really ran Ray tasks on the cluster it was submitted to (2 CPUs, loopback node)."""
    data = json.loads((d / "hello" / "hello.json").read_text())
    assert [t["square"] for t in data["tasks"]] == [0, 1, 4, 9]
    assert data["cluster_resources"]["CPU"] == 2.0
    assert "node:127.0.0.1" in data["cluster_resources"], data["cluster_resources"]


def _sample_bag(d: Path) -> None:
    from pipeline.bags.sample import write_sample_bag

    write_sample_bag(str(d / "bags" / "s0.bag"), "ros1", duration_s=1.5, seed=0, image_hw=(48, 64))


def _check_dataset(d: Path) -> None:
    counts = json.loads((d / "ds" / "manifest.json").read_text())["counts"]
    assert counts["episodes"] == 1 and counts["samples"] > 0 and counts["skipped"] == 0, counts


def _synthetic_dataset(d: Path) -> None:
    from training.data import write_synthetic_dataset

    write_synthetic_dataset(str(d / "data"), episodes=2, steps=12)


def _check_results(d: Path) -> None:
    from jobs.sweep_report import load_results  # the sweep launcher must be able to read what evaluate wrote

    r = load_results(str(d / "eval" / "results.json"))
    assert r["suite"] == "procedural" and set(r["subtasks"]) == {"close_drawer"}


# The tiniest protocol: one subtask, one episode of 10 steps, one env actor, the random reference policy.
TINY_EVAL = ["--references", "", "--suite", "procedural", "--subtask", "close_drawer", "--episodes", "1",
             "--runs", "1", "--max-steps", "10", "--workers", "1", "--no-progress"]

JOBS = [
    JobCase("hello", lambda d: ["--output", f"file://{d}/hello", "--tasks", "4"],  # a URL; the sweep uses paths
            lambda d: [d / "hello" / "hello.json"], reported=["hello"], check=_check_hello),
    JobCase("convert_bags", lambda d: [str(d / "bags" / "s0.bag"), "--robot", "arx_lift2", "--out", str(d / "ds"),
                                       "--vae", "debug", "--image-hw", "32x64", "--workers", "1", "--quiet"],
            lambda d: [d / "ds" / "manifest.json", d / "ds" / "dataset.json"], make_inputs=_sample_bag,
            check=_check_dataset),
    JobCase("evaluate", lambda d: ["--checkpoint", "random", "--output", str(d / "eval"), *TINY_EVAL],
            lambda d: [d / "eval" / "results.json", d / "eval" / "table.md"], reported=["results", "table"],
            check=_check_results),
    JobCase("eval_sweep", lambda d: ["--entry", "r1=random", "--entry", "r2=random", "--output", str(d / "sweep"),
                                     *TINY_EVAL],
            lambda d: [d / "sweep" / "table.md"], reported=["table"]),
    JobCase("gen_sim", lambda d: ["--subtask", "pick_bowl", "--episodes", "1", "--obs-hw", "16x16",
                                  "--image-hw", "64x128", "--workers", "1", "--quiet", "--output", str(d / "sim")],
            lambda d: [d / "sim" / "manifest.json", d / "sim" / "labels.json"], reported=["shards", "manifest"]),
    JobCase("train", lambda d: ["--config", "debug", "--data", str(d / "data"), "--out", str(d / "run"),
                                "--workers", "1", "--max-steps", "2"],
            lambda d: [d / "run" / "deploy" / "config.json", d / "run" / "deploy" / "model.safetensors"],
            make_inputs=_synthetic_dataset, reported=["checkpoint"]),
]


def _params():
    for case in JOBS:  # every job must exist: a missing entry point is a failure, not a skip
        assert (REPO / "jobs" / f"{case.module}.py").is_file(), f"jobs/{case.module}.py is missing"
        yield pytest.param(case, id=case.module)


@pytest.fixture(scope="module")
def head():
    cluster = RayHead.start(num_cpus=2)
    try:
        yield cluster
    finally:
        cluster.stop()


def _assert_succeeded(proc: subprocess.CompletedProcess, what: str) -> None:
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, f"{what}: ray job submit exited {proc.returncode}\n{out[-4000:]}"
    assert re.search(r"Job '\S+' succeeded", out), f"{what}: no success line\n{out[-4000:]}"


@pytest.mark.parametrize("case", _params())
def test_job_entry_point(head: RayHead, case: JobCase, tmp_path: Path):
    if case.make_inputs:
        case.make_inputs(tmp_path)
    report = tmp_path / "outputs.json"  # the job's typed result (a launcher reads this file, never the log)
    proc = head.submit(["python", "-m", f"jobs.{case.module}", *case.args(tmp_path), "--report", str(report)],
                       cwd=REPO)
    _assert_succeeded(proc, f"jobs.{case.module}")
    for path in case.outputs(tmp_path):
        assert path.exists(), f"jobs.{case.module} did not write {path}"
    reported = read_json(str(report))
    for key in case.reported:
        assert key in reported, f"jobs.{case.module} reported {sorted(reported)}, missing {key!r}"
        fs, path = resolve_storage(reported[key])
        assert fs.exists(path), f"reported output {reported[key]} does not exist"
    if case.check:
        case.check(tmp_path)


def test_failing_job_fails_the_submit(head: RayHead, tmp_path: Path):
    """The harness can fail: a job that exits non-zero makes `ray job submit` fail with its message."""
    proc = head.submit(["python", "-m", "jobs.hello", "--output", str(tmp_path), "--tasks", "0"], cwd=REPO)
    assert proc.returncode != 0
    assert "--tasks must be >= 1" in proc.stdout + proc.stderr
    assert not (tmp_path / "hello.json").exists()


def test_sweep_submits_chains_and_tabulates(head: RayHead, tmp_path: Path):
    """jobs.ablation_sweep: train job per ablation -> eval job fed by the train job's reported outputs -> one table.
    The train stage is jobs.hello and the eval stage a stand-in (fast); the real chain is the quickstart's."""
    ablations = ["full", "no_cof"]
    cmd = [sys.executable, "-m", "jobs.ablation_sweep", "--address", head.address, "--output", str(tmp_path),
           "--ablations", ",".join(ablations), "--poll", "1", "--timeout", "300",
           "--train-cmd", "python -m jobs.hello --output {out}/train --tasks 2",
           "--eval-cmd", "python tests/integration/sweep_stand_in_eval.py --train-output {train[hello]} "
                         "--ablation {ablation} --output {out}/eval"]
    proc = subprocess.run(cmd, cwd=REPO, env=head.env, capture_output=True, text=True, timeout=400)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    sweep = json.loads((tmp_path / "sweep.json").read_text())
    assert [r["stage"] for r in sweep["runs"]] == ["done", "done"], sweep
    assert all(set(r["job_ids"]) == {"train", "eval"} for r in sweep["runs"])
    table = (tmp_path / "comparison.md").read_text()
    assert "| Subtask | full | no_cof |" in table
    for s in SUBTASKS:
        a, b = (100 * expected_rate(x, s) for x in ablations)
        cells = [f"{v:.1f} ± 1.0" for v in (a, b)]
        cells = [f"**{c}**" if v == max(a, b) else c for c, v in zip(cells, (a, b))]
        assert f"| {s} | {cells[0]} | {cells[1]} |" in table, table
    comparison = json.loads((tmp_path / "comparison.json").read_text())
    assert comparison["skipped"] == {} and set(comparison["results"]) == set(ablations)
