"""jobs/ablation_sweep.py + jobs/sweep_report.py without a cluster: grid selection, templates, results schema, table."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from jobs import ablation_sweep as sweep
from jobs.sweep_report import ResultsError, comparison_table, load_results, validate_results
from mobilewam.config import ABLATIONS


def _results(rates: dict[str, float], std: float = 0.01) -> dict:
    sub = {s: {"success_once": {"mean": min(1.0, r + 0.1), "std": std}, "success_at_end": {"mean": r, "std": std}}
           for s, r in rates.items()}
    mean = sum(rates.values()) / len(rates)
    return {"schema": 1, "checkpoint": "/ck", "suite": "settable", "runs": 3, "subtasks": sub,
            "mean": {"success_once": {"mean": min(1.0, mean + 0.1), "std": 0.0},
                     "success_at_end": {"mean": mean, "std": 0.0}}}


def test_tables_use_known_ablations():
    for table, names in sweep.TABLES.items():
        assert names and set(names) <= set(ABLATIONS), table
    assert sweep.TABLES["all"] == list(ABLATIONS)
    assert sweep.TABLES["2"] == ["wam_only", "cof_no_moe", "full"]  # WAM only, + CoF, + mobile MoE


def test_render_command_and_missing_output():
    run = sweep.Run("k2", "/s/k2")
    assert sweep.render_command("train --ablation {ablation} --out {out} --over {overrides}", run, {}) == \
        "train --ablation k2 --out /s/k2 --over '{\"cof.depth\": 2}'"
    assert sweep.render_command(sweep.DEFAULT_EVAL_CMD, run, {"checkpoint": "/c"}) == \
        "python -m jobs.evaluate --checkpoint /c --output /s/k2/eval"
    with pytest.raises(KeyError, match=r"reported \['model'\]"):
        sweep.render_command(sweep.DEFAULT_EVAL_CMD, run, {"model": "/c"})


def test_dry_run_prints_commands(capsys, tmp_path: Path):
    assert sweep.main(["--output", str(tmp_path), "--table", "6", "--dry-run", "--address", "http://h:1"]) == 0
    out = capsys.readouterr().out.splitlines()
    submits = [ln for ln in out if ln.startswith("ray job submit --address http://h:1 ")]
    assert len(submits) == 2 * len(sweep.TABLES["6"])
    assert f"-- python -m jobs.train --ablation two_experts_m2l --data /mnt/shared/datasets/sim-settable --out {tmp_path}/two_experts_m2l/train" in \
        "\n".join(submits)
    assert "--checkpoint <train:checkpoint>" in submits[1]
    with pytest.raises(SystemExit, match="unknown ablation"):
        sweep.main(["--output", str(tmp_path), "--ablations", "full,bogus", "--dry-run"])


def test_validate_results_accepts_schema_and_names_file_on_errors():
    ok = validate_results(_results({"pick": 0.5}), "r.json")
    assert ok["subtasks"]["pick"]["success_at_end"] == {"mean": 0.5, "std": 0.01}
    bad_rate = _results({"pick": 0.5})
    bad_rate["subtasks"]["pick"]["success_at_end"]["mean"] = 73.0  # a percentage, not a fraction
    with pytest.raises(ResultsError, match=r"r.json: subtasks.pick.success_at_end.mean: rates are fractions"):
        validate_results(bad_rate, "r.json")
    no_mean = _results({"pick": 0.5})
    del no_mean["mean"]
    with pytest.raises(ResultsError, match="r.json: 'mean' must be an object"):
        validate_results(no_mean, "r.json")
    with pytest.raises(ResultsError, match="schema 2"):
        validate_results({**_results({"pick": 0.5}), "schema": 2}, "r.json")


def test_comparison_table_marks_best_and_gaps():
    results = {"full": validate_results(_results({"pick": 0.46, "place": 0.64}), "a"),
               "no_cof": validate_results(_results({"pick": 0.40}), "b")}
    table = comparison_table(results, "success_at_end", {"k4": "train job FAILED"}, title="T")
    assert "| Subtask | full | no_cof |" in table
    assert "| pick | **46.0 ± 1.0** | 40.0 ± 1.0 |" in table
    assert "| place | 64.0 ± 1.0 | – |" in table  # only one value in the row: nothing to mark best
    assert "| **Mean** | 55.0 ± 0.0 | 40.0 ± 0.0 |" not in table
    assert "| **Mean** | **55.0 ± 0.0** | 40.0 ± 0.0 |" in table
    assert "- k4: train job FAILED" in table
    with pytest.raises(ValueError):
        comparison_table(results, "success_rate")


def test_collect_only_rebuilds_table_from_files(tmp_path: Path, capsys):
    runs = []
    for name, rate in (("full", 0.7), ("no_cof", 0.6)):
        res = tmp_path / name / "eval" / "results.json"
        res.parent.mkdir(parents=True)
        res.write_text(json.dumps(_results({"pick": rate})))
        runs.append({"ablation": name, "out": str(tmp_path / name), "stage": "done", "results": str(res),
                     "train_outputs": {"checkpoint": f"/ck/{name}"}})
    broken = tmp_path / "k1" / "results.json"
    broken.parent.mkdir()
    broken.write_text("{not json")
    runs.append({"ablation": "k1", "out": str(tmp_path / "k1"), "stage": "done", "results": str(broken)})
    runs.append({"ablation": "k2", "out": str(tmp_path / "k2"), "stage": "skipped", "reason": "eval job FAILED"})
    (tmp_path / "sweep.json").write_text(json.dumps({"name": "t", "runs": runs}))
    rc = sweep.main(["--output", str(tmp_path), "--collect-only"])
    assert rc == 1  # not every ablation produced results
    table = (tmp_path / "comparison.md").read_text()
    assert "| pick | **70.0 ± 1.0** | 60.0 ± 1.0 |" in table
    assert f"- k1: results unusable: {broken}: not valid JSON" in table
    assert "- k2: eval job FAILED" in table
    comparison = json.loads((tmp_path / "comparison.json").read_text())
    assert set(comparison["results"]) == {"full", "no_cof"} and set(comparison["skipped"]) == {"k1", "k2"}
    assert "comparison.md" in capsys.readouterr().out  # the outputs are reported
    from jobs.eval_sweep import load_sweep_file  # the entries file feeds jobs.eval_sweep --sweep-file

    assert load_sweep_file(str(tmp_path / "entries.yaml")) == ["full=/ck/full", "no_cof=/ck/no_cof"]


def test_load_results_missing_file(tmp_path: Path):
    with pytest.raises(ResultsError, match="does not exist"):
        load_results(str(tmp_path / "none.json"))
