"""Camera resolution as part of the evaluation protocol: recorded, validated, resumable from older folders, the
env workers render at it, and a checkpoint whose data recorded another resolution is refused before Ray starts."""
import json

import pytest

from pipeline.evaluate.eval_protocol import EvalProtocol


def _deploy(path, profile: dict) -> str:
    from mobilewam.deploy_checkpoint import FORMAT, VERSION

    path.mkdir()
    (path / "config.json").write_text(json.dumps({"format": FORMAT, "version": VERSION, "model": {"name": "debug"},
                                                  "profile": profile}))
    (path / "model.safetensors").write_bytes(b"")  # existence is all load_deploy_meta checks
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
