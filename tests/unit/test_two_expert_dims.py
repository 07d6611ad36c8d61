"""The two-expert ablations on a robot whose action is not Fetch's 13 dims: the locomotion / manipulation split is
given with ``--set`` against the dataset's action (its dims are the first overrides), and a split that does not
partition the action is refused naming the dims at fault."""
import json

import pytest

from jobs.train import build_parser, request_from_args
from mobilewam.config import ActionConfig


def _dataset(tmp_path, action_dim=10, state_dim=10):
    (tmp_path / "manifest.json").write_text(json.dumps({"action_dim": action_dim, "state_dim": state_dim}))
    return str(tmp_path)


def _cfg(data, *extra):
    args = build_parser().parse_args(["--data", data, "--out", "unused", "--config", "debug",
                                      "--ablation", "two_experts_bidir", *extra])
    return request_from_args(args).config


def test_split_given_for_a_10d_robot_validates_against_the_dataset_action(tmp_path):
    cfg = _cfg(_dataset(tmp_path), "--set", "model.action.loco_dims=[8,9]",
               "--set", "model.action.manip_dims=[0,1,2,3,4,5,6,7]")
    a = cfg.model.action
    assert (a.action_dim, a.state_dim, a.experts_layout) == (10, 10, "two")
    assert a.loco_dims == (8, 9) and a.manip_dims == tuple(range(8))


def test_fetch_split_on_a_10d_robot_names_the_dims_and_the_settings(tmp_path):
    with pytest.raises(ValueError) as e:
        _cfg(_dataset(tmp_path))
    msg = str(e.value)
    assert "[10, 11, 12] out of range" in msg and "10 dims" in msg
    assert "model.action.loco_dims" in msg and "model.action.manip_dims" in msg


def test_set_overrides_win_over_the_dataset_dims(tmp_path):
    cfg = _cfg(_dataset(tmp_path, 13, 18), "--set", "model.action.action_dim=13")
    assert cfg.model.action.action_dim == 13


@pytest.mark.parametrize("loco, manip, words", [
    ((3,), (0, 1), "[2] in neither"),
    ((1, 2), (0, 1, 3), "[1] given more than once"),
    ((), (0, 1, 2, 3), "at least one dim"),
    ((3, 4), (0, 1, 2), "[4] out of range"),
])
def test_partition_problems_each_named(loco, manip, words):
    with pytest.raises(ValueError, match=words.replace("[", r"\[").replace("]", r"\]")):
        ActionConfig(action_dim=4, experts_layout="two", loco_dims=loco, manip_dims=manip)
    ActionConfig(action_dim=4, experts_layout="two", loco_dims=(3,), manip_dims=(0, 1, 2))  # a partition passes


def test_workers_given_twice_must_agree(tmp_path):
    with pytest.raises(ValueError, match="--workers 2 and --set parallel.workers=4 disagree"):
        request_from_args(build_parser().parse_args(["--data", _dataset(tmp_path), "--out", "x", "--config", "debug",
                                                     "--workers", "2", "--set", "parallel.workers=4"]))
    args = build_parser().parse_args(["--data", _dataset(tmp_path), "--out", "x", "--config", "debug",
                                      "--set", "parallel.workers=2", "--set", "data.global_batch=4"])
    assert request_from_args(args).config.parallel.workers == 2  # --set alone is taken (it was overridden by 1)
