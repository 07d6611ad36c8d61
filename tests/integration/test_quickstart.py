"""The quickstart chain, reduced (`--preset reduced`): sim demos -> sample bags -> 2-worker FSDP training on Ray
Train -> 3-run closed-loop evaluation -> report, as one `python -m jobs.quickstart` process on a private local Ray.

Reduced sizes check that the chain runs and reports; that the default chain learns is measured by running the
quickstart itself (README, closing notes), not here."""
import json
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


@pytest.mark.slow
def test_reduced_quickstart_chain(tmp_path):
    out = tmp_path / "qs"
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0", "HF_HUB_OFFLINE": "1", "PYTHONPATH": ROOT}
    env.pop("RAY_ADDRESS", None)
    p = subprocess.run([sys.executable, "-m", "jobs.quickstart", "--preset", "reduced", "--out", str(out),
                        "--num-cpus", "2"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=1200)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    assert f"report: {out / 'report.md'}" in p.stdout

    stages = json.load(open(out / "stages.json"))
    assert set(stages["times_s"]) == {"sim", "bags", "train", "eval", "report"}
    assert all(t > 0 for t in stages["times_s"].values())
    info = stages["info"]
    assert info["sim"]["counts"]["episodes"] == 2 and info["sim"]["counts"]["samples"] > 0  # both kept
    assert info["bags"]["counts"]["episodes"] == 3 and not info["bags"]["skipped"]  # ROS1, ROS2 sqlite3, MCAP
    assert info["train"]["steps"] == 4
    # training ran with 2 FSDP ranks under Ray Train and exported a deployment checkpoint
    from training.train_checkpoint import read_trainer_state, step_dir_name

    assert read_trainer_state(str(out / "run" / step_dir_name(4)))["world_size"] == 2
    assert (out / "run" / "deploy" / "model.safetensors").is_file()
    # evaluation: the trained policy and the random reference, 3 runs each
    for name in ("mobilewam", "random"):
        s = json.load(open(out / "eval" / name / "summary.json"))
        assert len(s["metrics"]["success_at_end"]["subtasks"]["pick_bowl"]["runs"]) == 3
    chk = info["check"]
    assert chk["subtask"] == "pick_bowl" and isinstance(chk["passed"], bool)

    report = (out / "report.md").read_text()
    for row in ("| sim |", "| bags |", "| train |", "| eval |", "| **total** |", "Pick Bowl", "## Learning check"):
        assert row in report, row
    for png in ("run/loss_curves.png", "eval/mobilewam/routing.png"):
        assert (out / png).stat().st_size > 1000 and f"]({png})" in report

    # a re-run into the same folder resumes every stage and keeps the first run's stage times in the report
    p2 = subprocess.run([sys.executable, "-m", "jobs.quickstart", "--preset", "reduced", "--out", str(out),
                         "--num-cpus", "2"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=1200)
    assert p2.returncode == 0, p2.stdout[-3000:] + p2.stderr[-3000:]
    again = json.load(open(out / "stages.json"))
    assert again["earlier_times_s"][-1]["sim"] == pytest.approx(stages["times_s"]["sim"])
    assert again["times_s"]["sim"] < stages["times_s"]["sim"]  # nothing was regenerated
    assert "(resumed; earlier runs" in (out / "report.md").read_text()
