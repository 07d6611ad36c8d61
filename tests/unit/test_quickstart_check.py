"""The quickstart's learning checks (primary subtask; the settable benchmark's mean + every subtask), its presets
and the routing-by-phase lines of its report, on hand-written evaluation summaries."""
import argparse
import json

import pytest

from jobs.quickstart import PRESETS, QuickstartConfig, build_parser, config_from_args, learning_check, routing_lines
from pipeline.sim.envs import SUBTASKS


def _summary(path, rates: dict[str, float]):
    """summary.json of one evaluated entry: success_at_end per subtask (percent) and their mean."""
    subs = {st: {"mean": r, "std": 0.0} for st, r in rates.items()}
    mean = sum(rates.values()) / len(rates)
    path.mkdir(parents=True, exist_ok=True)
    (path / "summary.json").write_text(json.dumps(
        {"metrics": {"success_at_end": {"subtasks": subs, "mean": {"mean": mean, "std": 1.0}}}}))


def test_settable_preset_is_all_seven_subtasks_with_both_references():
    c = config_from_args(build_parser().parse_args(["--preset", "settable", "--out", "x"]))
    assert c.subtasks == list(SUBTASKS) and c.references == ["random", "expert"] and c.check == "all"
    assert c.train_preset == "settable" and PRESETS.get("default") == QuickstartConfig(out="out/quickstart")
    d = config_from_args(build_parser().parse_args(["--out", "y", "--set", "a.b=1", "--train-steps", "7"]))
    assert d == QuickstartConfig(out="y", train_set=["a.b=1"], train_steps=7)  # the default preset + flags
    t = config_from_args(build_parser().parse_args(["--preset", "settable", "--out", "x", "--state-layout",
                                                    "proprio30"]))
    assert (c.state_layout, t.state_layout) == ("proprio30_target", "proprio30") and t.subtasks == c.subtasks
    assert d.state_layout == "proprio30"  # the quickstart's two subtasks need no fixture target
    with pytest.raises(ValueError, match="unknown state layout 'qpos'"):
        QuickstartConfig(out="x", state_layout="qpos")
    with pytest.raises(ValueError, match="references"):
        QuickstartConfig(out="x", references=["expert"])
    with pytest.raises(ValueError, match="check"):
        QuickstartConfig(out="x", check="mean")


@pytest.mark.parametrize("rates, passed", [
    ({"pick_bowl": 60.0, "place_bowl": 50.0, "open_drawer": 40.0}, True),
    ({"pick_bowl": 100.0, "place_bowl": 100.0, "open_drawer": 10.0}, False),  # mean 70 %, one subtask < 20 %
    ({"pick_bowl": 45.0, "place_bowl": 45.0, "open_drawer": 45.0}, False),  # every subtask >= 20 %, mean < 50 %
])
def test_settable_check_needs_the_mean_and_every_subtask(tmp_path, rates, passed):
    c = QuickstartConfig(out=str(tmp_path), subtasks=list(rates), check="all", references=["random", "expert"])
    _summary(tmp_path / "eval" / "mobilewam", rates)
    _summary(tmp_path / "eval" / "random", {st: 0.0 for st in rates})
    chk = learning_check(c)
    assert chk["passed"] is passed and chk["subtask"] == "mean"
    assert chk["policy"][0] == pytest.approx(sum(rates.values()) / 300) and chk["each"]["open_drawer"] == rates["open_drawer"] / 100


def test_primary_check_reads_the_first_subtask(tmp_path):
    c = QuickstartConfig(out=str(tmp_path), subtasks=["place_bowl", "pick_bowl"])
    _summary(tmp_path / "eval" / "mobilewam", {"place_bowl": 61.0, "pick_bowl": 0.0})
    _summary(tmp_path / "eval" / "random", {"place_bowl": 0.0, "pick_bowl": 0.0})
    assert learning_check(c)["passed"] and learning_check(c)["subtask"] == "place_bowl"
    _summary(tmp_path / "eval" / "mobilewam", {"place_bowl": 59.0, "pick_bowl": 100.0})
    assert not learning_check(c)["passed"]


def test_routing_lines_report_the_phase_table(tmp_path):
    assert routing_lines(str(tmp_path)) == []  # not traced: no section
    (tmp_path / "mobilewam").mkdir()
    w = lambda s, l, m: {"shared": s, "loco": l, "manip": m}  # noqa: E731
    (tmp_path / "mobilewam" / "routing.json").write_text(json.dumps({"by_phase": {"all": {
        "loco": {"cycles": 5, "weights": w(0.3, 0.5, 0.2)}, "manip": {"cycles": 7, "weights": w(0.3, 0.2, 0.5)},
        "contrast": w(0.0, 0.3, -0.3)}}}))
    text = "\n".join(routing_lines(str(tmp_path)))
    assert "| loco | 5 | 0.300 | 0.500 | 0.200 |" in text and "| manip | 7 |" in text and "+0.300" in text
    assert "| mixed |" not in text


def test_bad_quickstart_settings_are_one_line_exit_2(tmp_path, capsys):
    from jobs.cli import main

    assert main(["quickstart", "--out", str(tmp_path / "q"), "--episodes", "0"]) == 2
    err = capsys.readouterr().err
    assert "mobilewam quickstart: error: episodes" in err and len(err.strip().splitlines()) == 1
