"""`mobilewam eval` and the eval jobs: arguments, and bad input refused before Ray starts (naming the problem)."""
import json

import pytest

from jobs.cli import main


def _eval(tmp_path, *extra):
    return main(["eval", "--out", str(tmp_path / "out"), *extra])


@pytest.mark.parametrize("args, msg", [
    (["--checkpoint", "/nonexistent/ckpt"], "no config.json"),
    (["--checkpoint", "random", "--subtask", "fold_laundry"], "unknown subtasks ['fold_laundry']"),
    (["--checkpoint", "random", "--suite", "mshab"], "ReplicaCAD"),
    (["--checkpoint", "random", "--subtask", "pick_bowl", "--episodes", "0"], "episodes"),
    (["--checkpoint", "random", "--subtask", "pick_bowl", "--workers", "0"], "--workers"),
    (["--checkpoint", "random", "--references", "oracle"], "unknown reference policy 'oracle'"),
    (["--checkpoint", "a=random", "--checkpoint", "a=expert"], "duplicate entry names"),
    (["--checkpoint", "random", "--subtask", "pick_bowl", "--first-episode", "-3"], "first_episode must be in"),
])
def test_bad_arguments_fail_before_ray(tmp_path, capsys, args, msg):
    assert _eval(tmp_path, *args) == 2
    assert msg in capsys.readouterr().err
    assert not (tmp_path / "out").exists()  # nothing written, no Ray started


def test_existing_output_with_another_protocol_is_refused(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "protocol.json").write_text(json.dumps({"suite": "procedural", "subtasks": ["pick_bowl"], "episodes": 1,
                                                   "max_steps": 5, "step_limits": {}, "runs": 1}))
    assert _eval(tmp_path, "--checkpoint", "random", "--subtask", "pick_bowl") == 2
    assert "another protocol" in capsys.readouterr().err


def test_step_limit_syntax():
    with pytest.raises(SystemExit):
        main(["eval", "--checkpoint", "random", "--out", "x", "--step-limit", "pick_bowl:10"])


def test_job_parsers_and_sweep_file(tmp_path):
    from jobs.eval_sweep import build_parser as sweep_parser, load_sweep_file
    from jobs.evaluate import build_parser

    a = build_parser().parse_args(["--checkpoint", "random", "--output", "s3://b/eval", "--episodes", "2",
                                   "--subtask", "pick_bowl", "--step-limit", "pick_bowl=30"])
    assert a.output == "s3://b/eval" and a.step_limit == [("pick_bowl", 30)] and a.runs == 3
    from jobs.evaluate import request_from_args

    fresh = request_from_args(build_parser().parse_args(["--checkpoint", "random", "--output", "o", "--subtask",
                                                         "pick_bowl", "--episodes", "2", "--first-episode", "50"]))
    assert fresh.protocol.first_episode == 50 and fresh.protocol.episode_specs()[0].seed % 100_000 == 50
    with pytest.raises(SystemExit):
        build_parser().parse_args(["--checkpoint", "random", "--output", "nosuch://x"])
    assert sweep_parser().parse_args(["--entry", "a=random", "--output", "o"]).entry == ["a=random"]
    f = tmp_path / "sweep.yaml"
    f.write_text("entries:\n  full: /ckpt/full\n  wam_only: /ckpt/wam\n")
    assert load_sweep_file(str(f)) == ["full=/ckpt/full", "wam_only=/ckpt/wam"]
    f.write_text("entries: [a, b]\n")
    with pytest.raises(ValueError, match="sweep.yaml: expected a mapping"):
        load_sweep_file(str(f))
    f.write_text("entries: {a: [1]}\n")
    with pytest.raises(ValueError, match=r"entries \['a'\] need a checkpoint path"):
        load_sweep_file(str(f))


def test_sweep_entries_and_resume_files(tmp_path):
    from pipeline.evaluate.run import EvalEntry, _check_entry, _load_partial, parse_entries

    es = parse_entries(["/runs/full/deploy", "abl=/runs/k2/deploy", "expert"], references=["random", "expert"])
    assert [(e.name, e.spec, e.reference) for e in es] == [
        ("deploy", "/runs/full/deploy", False), ("abl", "/runs/k2/deploy", False), ("expert", "expert", True),
        ("random", "random", True)]
    with pytest.raises(ValueError, match="must match"):
        EvalEntry("a/b", "random")
    # an entry folder is bound to its policy
    d = tmp_path / "abl"
    d.mkdir()
    _check_entry(str(d), EvalEntry("abl", "/runs/k2/deploy"), {"kind": "checkpoint", "path": "/runs/k2/deploy"})
    _check_entry(str(d), EvalEntry("abl", "/runs/k2/deploy"), {"kind": "checkpoint", "path": "/runs/k2/deploy"})
    with pytest.raises(ValueError, match="was evaluated with '/runs/k2/deploy'"):
        _check_entry(str(d), EvalEntry("abl", "/runs/k4/deploy"), {"kind": "checkpoint", "path": "/runs/k4/deploy"})
    # partial results: a torn last line (killed mid-write) is dropped, a torn middle line is an error
    p = d / "partial.jsonl"
    p.write_text('{"key": "a/r0/e00000", "x": 1}\n{"key": "a/r0/e00001", "x": 2}\n{"key": "a/r0/e0')
    assert sorted(_load_partial(str(p), {"a/r0/e00000", "a/r0/e00001"})) == ["a/r0/e00000", "a/r0/e00001"]
    assert list(_load_partial(str(p), {"a/r0/e00001"})) == ["a/r0/e00001"]  # keys outside the protocol ignored
    p.write_text('{"key": "a/r0/e0\n{"key": "a/r0/e00001"}\n')
    with pytest.raises(ValueError, match="line 1 is not valid JSON"):
        _load_partial(str(p), {"a/r0/e00001"})


def test_a_resume_with_a_record_torn_in_the_middle_is_refused_before_ray(tmp_path, capsys):
    """Only a torn LAST line is an interrupted write (dropped); a bad line before it was a traceback after Ray
    had started."""
    d = tmp_path / "out" / "random"
    d.mkdir(parents=True)
    (d / "partial.jsonl").write_text('{"key": "a"}\n{garbage\n{"key": "b"}\n')
    assert _eval(tmp_path, "--checkpoint", "random", "--references", "", "--subtask", "pick_bowl") == 2
    err = capsys.readouterr().err
    assert "partial.jsonl: line 2 is not valid JSON" in err and len(err.strip().splitlines()) == 1


def test_more_workers_than_a_private_local_ray_has_cpus_is_one_line(tmp_path):
    import os
    import subprocess
    import sys

    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    env = dict(os.environ, PYTHONPATH=root, RAY_USAGE_STATS_ENABLED="0", HF_HUB_OFFLINE="1")
    env.pop("RAY_ADDRESS", None)
    p = subprocess.run([sys.executable, "-m", "jobs.cli", "eval", "--checkpoint", "random", "--references", "",
                        "--subtask", "pick_bowl", "--episodes", "1", "--runs", "1", "--workers", "3",
                        "--num-cpus", "1", "--no-progress", "--out", str(tmp_path / "ev")],
                       capture_output=True, text=True, env=env, timeout=240, cwd=root)
    assert p.returncode == 2, p.stderr[-2000:]
    assert "--workers 3 need 3 CPUs, the local Ray started here has 1" in p.stderr
