"""Camera resolution as part of the evaluation protocol: recorded, validated, resumable from older folders, the
env workers render at it, and a checkpoint whose data recorded another resolution is refused before Ray starts."""
import json

import pytest

from pipeline.evaluate.eval_protocol import EvalProtocol


def _deploy(path, profile: dict, **overrides) -> str:
    """A random debug deployment checkpoint whose config.json records ``profile`` (its dataset's)."""
    from mobilewam.deploy_checkpoint import write_random_checkpoint

    write_random_checkpoint(path, preset="debug", **overrides)
    meta = json.loads((path / "config.json").read_text())
    (path / "config.json").write_text(json.dumps({**meta, "profile": profile}))
    return str(path)


def test_protocol_records_obs_hw_and_validates_it():
    p = EvalProtocol(subtasks=("pick_bowl",), episodes=2, obs_hw=[64, 96])
    assert p.obs_hw == (64, 96) and p.to_dict()["obs_hw"] == [64, 96]
    assert EvalProtocol.from_dict(json.loads(json.dumps(p.to_dict()))) == p
    assert EvalProtocol(subtasks=("pick_bowl",)).obs_hw == (128, 128)  # the library default (MS-HAB's cameras)
    for bad in ((8, 8), (64,), (64, 64, 3)):
        with pytest.raises(ValueError, match="obs_hw"):
            EvalProtocol(subtasks=("pick_bowl",), obs_hw=bad)


@pytest.mark.parametrize("field, old_value, other", [("obs_hw", [128, 128], (64, 64)), ("robot_visual", "full", "lod"),
                                                        ("first_episode", 0, 2)])
def test_protocol_folders_from_before_a_field_resume_at_its_old_value(tmp_path, field, old_value, other):
    from pipeline.evaluate.run import check_protocol

    base = dict(subtasks=("pick_bowl",), episodes=2, runs=1)
    old = EvalProtocol(**base).to_dict()
    assert old.pop(field) == old_value
    (tmp_path / "protocol.json").write_text(json.dumps(old))
    check_protocol(str(tmp_path), EvalProtocol(**base), write=False)
    with pytest.raises(ValueError, match="another protocol"):
        check_protocol(str(tmp_path), EvalProtocol(**base, **{field: other}))


def test_checkpoint_trained_at_another_resolution_is_refused(tmp_path):
    from pipeline.evaluate.run import EvalEntry, check_evaluation

    ck = _deploy(tmp_path / "ck", {"name": "fetch", "obs_hw": [64, 64]})
    at64 = EvalProtocol(subtasks=("pick_bowl",), episodes=1, obs_hw=(64, 64))
    check_evaluation(at64, [EvalEntry("ck", ck), EvalEntry("random", "random", reference=True)])
    with pytest.raises(ValueError, match=r"ck: trained on cameras at 64x64 .* renders at 128x128: pass --obs-hw 64x64"):
        check_evaluation(EvalProtocol(subtasks=("pick_bowl",), episodes=1), [EvalEntry("ck", ck)])
    old = _deploy(tmp_path / "old", {"name": "fetch"})  # a profile without the field: nothing to compare
    check_evaluation(at64, [EvalEntry("old", old)])


def test_eval_cli_refuses_the_mismatch_before_ray(tmp_path, capsys):
    from jobs.cli import main

    ck = _deploy(tmp_path / "ck", {"name": "fetch", "obs_hw": [64, 64]})
    args = ["eval", "--checkpoint", ck, "--subtask", "pick_bowl", "--references", "", "--out", str(tmp_path / "o")]
    assert main(args) == 2
    assert "pass --obs-hw 64x64" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_env_worker_renders_at_the_protocols_resolution():
    from pipeline.evaluate.actors import EnvWorkerImpl

    w = EnvWorkerImpl("procedural", "w0", (32, 48), robot_visual="full")
    try:
        env = w.env("pick_bowl", 8)
        env.reset(0)
        obs = env.observe()
        assert obs.head_rgb.shape == obs.wrist_rgb.shape == (32, 48, 3)
    finally:
        w.close()


def test_quickstart_cameras_preset_and_flag():
    from jobs.quickstart import PRESETS, build_parser, config_from_args

    assert PRESETS.get("default").obs_hw == (64, 64)  # half the debug model's 64x128 frame per camera
    assert PRESETS.get("settable").obs_hw == (128, 128)  # what its README figures were measured at
    c = config_from_args(build_parser().parse_args(["--out", "x", "--obs-hw", "32x48"]))
    assert c.obs_hw == (32, 48)
    with pytest.raises(ValueError, match="obs_hw"):
        config_from_args(build_parser().parse_args(["--out", "x", "--obs-hw", "8x8"]))


def test_checkpoints_that_cannot_run_are_refused_before_ray_in_one_line(tmp_path, capsys):
    """Truncated weights, weights of another model than config.json's, a robot the simulated Fetch is not, the
    other robot meshes, and an entry name already used by another checkpoint: each one line, exit 2, before
    anything is written (they were tracebacks inside the env actors, leaving protocol.json / entry.json)."""
    from jobs.cli import main

    fetch = {"name": "fetch", "obs_hw": [64, 64], "robot_visual": "lod"}
    good = _deploy(tmp_path / "good", fetch)
    trunc = _deploy(tmp_path / "trunc", fetch)
    with open(tmp_path / "trunc" / "model.safetensors", "r+b") as f:
        f.truncate(5000)
    other = _deploy(tmp_path / "other", fetch)
    meta = json.loads((tmp_path / "other" / "config.json").read_text())
    meta["model"]["action"]["dim"] = 64
    (tmp_path / "other" / "config.json").write_text(json.dumps(meta))
    arx = _deploy(tmp_path / "arx", {"name": "arx_lift2"}, **{"action.action_dim": 10, "action.loco_dims": (8, 9),
                                                              "action.manip_dims": tuple(range(8)),
                                                              "action.state_dim": 10})
    base = ["eval", "--subtask", "pick_bowl", "--episodes", "1", "--runs", "1", "--references", "",
            "--obs-hw", "64x64", "--robot-visual", "lod"]
    out = tmp_path / "out"
    for ck, args, msg in ((trunc, [], "model.safetensors: unreadable"),
                          (other, [], "tensors of other shapes than config.json's model gives"),
                          (arx, [], "trained on arx_lift2 data, it cannot drive the procedural suite's Fetch "
                                    "(10-D actions, the simulated Fetch takes 13)"),
                          (good, ["--robot-visual", "full"], "pictures of the 'lod' robot meshes"),):
        capsys.readouterr()
        assert main(base + ["--checkpoint", ck, "--out", str(out)] + args) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and msg in err[0], err
        assert not out.exists()
    from pipeline.evaluate.run import EvalEntry, _check_entry, check_evaluation

    proto = EvalProtocol(subtasks=("pick_bowl",), episodes=1, obs_hw=(64, 64), robot_visual="lod")
    with pytest.raises(ValueError, match="other shapes than config.json's model"):
        check_evaluation(proto, [EvalEntry("other", other)])
    (out / "deploy").mkdir(parents=True)
    from pipeline.evaluate.policies import policy_metadata

    _check_entry(str(out / "deploy"), EvalEntry("deploy", good), policy_metadata(good))
    with pytest.raises(ValueError, match="entry 'deploy' was evaluated with .*good.*name this one NAME=PATH"):
        check_evaluation(proto, [EvalEntry("deploy", _deploy(tmp_path / "good2", fetch))], str(out))
