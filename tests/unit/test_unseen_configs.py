"""Model configs, folders and job arguments nobody here wrote: each is refused with one line naming the field or
the file before anything is written (they ended in NaN actions, deep tracebacks, a deleted folder or a dataset
written under the working directory)."""
import json

import numpy as np
import pytest
import torch

from mobilewam.config import ModelConfig, WorldConfig, get_preset
from mobilewam.normalize import Normalizer, Stats


@pytest.mark.parametrize("over, words", [
    ({"sample_shift": 0.0}, "sample_shift must be > 0"),
    ({"action_shift": -1.0}, "action_shift must be > 0"),
    ({"video_shift": -1.0}, "video_shift must be > 0"),
    ({"cof.shift": 0.0}, "cof.shift must be > 0"),
    ({"text_len": -1}, "text_len must be >= 0"),
    ({"world.patch_size": (2, 2, 2)}, "temporal patch must be 1"),
    ({"world.out_channels": 16}, "out_channels 16 must equal in_channels 48"),
    ({"world.rope_max_seq_len": 2}, "rope_max_seq_len 2 is below the largest position"),
    ({"cof.tap_layers": (99,)}, r"\[99\] outside the backbone's block outputs 1..4"),
])
def test_model_config_refuses_values_that_broke_later(over, words):
    with pytest.raises(ValueError, match=words):
        get_preset("debug", **over)


def test_wan_folder_config_with_a_temporal_patch_is_refused():
    with pytest.raises(ValueError, match="temporal patch"):
        WorldConfig.from_diffusers({**get_preset("debug").world.__dict__, "patch_size": [2, 2, 2]})


def _deploy(out):
    from mobilewam.deploy_checkpoint import save_deploy

    cfg = get_preset("debug")
    norm = Normalizer(Stats.identity(cfg.action.action_dim), Stats.identity(cfg.action.state_dim))
    return save_deploy(out, {"w": torch.zeros(2)}, cfg, norm, "debug", "debug")


def test_export_never_replaces_a_folder_that_is_not_a_deployment_checkpoint(tmp_path):
    run = tmp_path / "run"
    (run / "step_00000002").mkdir(parents=True)
    (run / "notes.txt").write_text("precious")
    with pytest.raises(FileExistsError, match="is not a deployment checkpoint .*notes.txt, step_00000002"):
        _deploy(run)
    assert (run / "notes.txt").read_text() == "precious" and (run / "step_00000002").is_dir()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".run.")]  # no temp folder left either
    dep = _deploy(tmp_path / "deploy")  # a new folder, then the same deployment folder again: replaced
    (dep / "config.json").write_text(json.dumps({**json.loads((dep / "config.json").read_text()), "extra": {"a": 1}}))
    _deploy(dep)
    assert json.loads((dep / "config.json").read_text())["extra"] == {}
    (tmp_path / "empty").mkdir()
    _deploy(tmp_path / "empty")


def test_init_world_folder_whose_config_lies_about_its_tensors_is_refused_on_the_driver(tmp_path):
    """config.json says the debug preset's FFN (64) but the tensors are FFN 48: refused from the safetensors
    headers on every init route (the replicated route ended in torch's 40-line size-mismatch traceback)."""
    from diffusers import WanTransformer3DModel

    from training.compat import init_record
    from training.config import get_train_preset

    w = get_preset("debug").world
    kw = {k: (list(v) if isinstance(v, tuple) else v) for k, v in w.__dict__.items()}
    WanTransformer3DModel(**{**kw, "ffn_dim": 48}).save_pretrained(str(tmp_path / "transformer"))
    conf = tmp_path / "transformer" / "config.json"
    conf.write_text(json.dumps({**json.loads(conf.read_text()), "ffn_dim": w.ffn_dim}))
    for route in ("replicated", "sharded"):
        cfg = get_train_preset("debug", init_world=str(tmp_path), **{"parallel.init": route})
        with pytest.raises(ValueError, match=r"init_world .*: world-expert weight shapes differ .*\(48,\) vs model "
                                             r"\(64,\)"):
            init_record(cfg)


def test_policy_refuses_a_vae_whose_latents_do_not_fit_the_model(tmp_path):
    from diffusers import AutoencoderKLWan

    from mobilewam.policy import MobileWAMPolicy
    from mobilewam.vae import DebugVAEConfig, _debug_kwargs

    vae = tmp_path / "vae16"
    AutoencoderKLWan(**{**_debug_kwargs(DebugVAEConfig()), "z_dim": 16, "latents_mean": [0.0] * 16,
                        "latents_std": [1.0] * 16}).save_pretrained(str(vae / "vae"))
    from mobilewam.deploy_checkpoint import save_deploy
    from mobilewam.model.mobilewam import build_model

    cfg = get_preset("debug")
    model = build_model(cfg, deploy=True)
    norm = Normalizer(Stats.identity(cfg.action.action_dim), Stats.identity(cfg.action.state_dim))
    save_deploy(tmp_path / "dep", model.deploy_state_dict(), cfg, norm, str(vae), "debug")
    with pytest.raises(ValueError, match="gives 16 latent channels at 16x compression, the model expects 48"):
        MobileWAMPolicy.from_checkpoint(tmp_path / "dep")


def test_dataset_builders_write_in_place_so_out_is_a_folder_not_a_url(tmp_path, capsys):
    from jobs.gen_sim import build_parser

    args = build_parser().parse_args(["--out", f"file://{tmp_path}/ds"])
    assert args.out == f"{tmp_path}/ds"
    with pytest.raises(SystemExit):
        build_parser().parse_args(["--out", "s3://bucket/ds"])
    assert "--out must be a folder every node mounts" in capsys.readouterr().err


def test_gen_sim_seeds_stay_out_of_the_evaluation_range(tmp_path, capsys):
    from jobs.gen_sim import main

    assert main(["--out", str(tmp_path / "ds"), "--seed", "1500300000", "--episodes", "1"]) == 2
    assert "leaves the data-generation seed range [0, 1000000000)" in capsys.readouterr().err
    assert not (tmp_path / "ds").exists()


def test_gen_sim_exits_1_when_no_episode_was_kept(capsys):
    from jobs.gen_sim import exit_code

    rep = {"errors": [], "missing": [], "summary": {"episodes": 2, "kept": 0}}
    assert exit_code(rep, "gen-sim") == 1 and "none of the 2 episodes was kept" in capsys.readouterr().err
    assert exit_code({**rep, "summary": {"episodes": 2, "kept": 1}}, "gen-sim") == 0


def test_evaluate_job_with_a_missing_checkpoint_is_one_line_before_ray(tmp_path, capsys):
    from jobs.evaluate import main

    rc = main(["--checkpoint", str(tmp_path / "nope"), "--output", str(tmp_path / "ev"), "--episodes", "1",
               "--runs", "1"])
    err = capsys.readouterr().err
    assert rc == 2 and "not a MobileWAM deployment checkpoint" in err and len(err.strip().splitlines()) == 1


def test_model_info_takes_set_overrides_as_train_spells_them(capsys):
    from jobs.cli import main

    assert main(["model", "info", "--preset", "debug", "--set", "model.world.num_layers=2", "--json"]) == 0
    two = json.loads(capsys.readouterr().out)
    assert main(["model", "info", "--preset", "debug", "--set", "world.num_layers=3", "--json"]) == 0
    three = json.loads(capsys.readouterr().out)
    assert sum(three["params"].values()) > sum(two["params"].values())
    assert main(["model", "info", "--preset", "debug", "--set", "world.nope=2"]) == 2
    assert "unknown field 'world.nope'" in capsys.readouterr().err
