"""``mobilewam train --init-world DIR`` on 2 gloo ranks (sharded streaming init) from a tiny random diffusers
pipeline folder (``save_pretrained`` with sharded safetensors under ``transformer/``):
  * step 0 (``--stop-at 0``): the gathered world-expert weights equal the folder's bit for bit, every CoF block
    equals the folder's final block it was cloned from, and the checkpoint records the init source;
  * the same command with --resume then continues from the run's own checkpoints (step 0 -> 2, then, with the
    folder deleted, 2 -> 4) and its losses equal a straight 4-step run's exactly: nothing is read from the folder
    again.
The debug VAE / text encoder are not what a pretrained world expert expects: ``allow_encoder_mismatch`` (logged)
lets this test train on the debug dataset (the refusal itself: tests/unit/test_data_compat.py).
"""
import shutil

import pytest
import torch
import torch.distributed.checkpoint as dcp
from torch.distributed.checkpoint.state_dict import get_model_state_dict

from jobs.cli import main as cli
from jobs.train import build_parser, request_from_args
from mobilewam.config import ModelConfig, get_preset
from mobilewam.model.mobilewam import build_model
from mobilewam.weights import load_world_state
from training.loop import spawn_local
from training.run import prepare_run
from training.train_checkpoint import read_trainer_state, step_dir_name

KEYS = ("loss", "loss_action", "loss_video", "loss_cof", "grad_norm", "lr")


@pytest.fixture(scope="module")
def dataset(train_dataset):  # tests/conftest.py
    return train_dataset


def pipeline_folder(root, seed: int = 0) -> str:
    """A diffusers pipeline root holding only transformer/ (no vae/: it expects the official Wan2.2 VAE)."""
    from diffusers import WanTransformer3DModel

    w = get_preset("debug").world
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        m = WanTransformer3DModel(**{k: (list(v) if isinstance(v, tuple) else v) for k, v in w.__dict__.items()})
        with torch.no_grad():  # distinctive values everywhere (diffusers leaves some tensors at 0 / 1)
            for p in m.parameters():
                p.add_(torch.randn_like(p) * 0.01)
    m.save_pretrained(str(root / "transformer"), max_shard_size="60KB")
    assert len(list((root / "transformer").glob("*.safetensors"))) > 2  # really sharded
    return str(root)


def args(dataset, out, *extra) -> list[str]:
    return ["--config", "debug", "--data", dataset, "--out", str(out), "--workers", "2", "--launcher", "local",
            "--max-steps", "4", "--threads", "1", "--set", "parallel.init=sharded",
            "--set", "allow_encoder_mismatch=true", "--set", "checkpoint_every=2", *extra]


@pytest.mark.slow
def test_init_world_on_two_ranks_then_resume_without_the_folder(dataset, tmp_path):
    folder = pipeline_folder(tmp_path / "wan")
    run = tmp_path / "run"
    assert cli(["train", *args(dataset, run, "--init-world", folder, "--stop-at", "0")]) == 0

    # step 0: the gathered (DCP, written by 2 ranks) weights of the world expert are the folder's, bit for bit
    ck0 = run / step_dir_name(0)
    state = read_trainer_state(str(ck0))
    assert state["step"] == 0 and state["optimizer_saved"] is False
    assert state["init"]["path"] == folder and state["init"]["route"] == "sharded"
    assert state["init"]["expects_vae"]["kind"] == "wan2.2" and state["init"]["accepted_mismatches"]
    assert state["train_config"]["init_world"] == folder
    cfg = ModelConfig.from_dict(state["model_config"])
    model = build_model(cfg, rule="none")
    sd = {"model": get_model_state_dict(model)}
    dcp.load(sd, checkpoint_id=str(ck0), no_dist=True)
    got, want = sd["model"], load_world_state(folder)
    assert want and all(torch.equal(got["world." + k], v) for k, v in want.items())
    L = cfg.world.num_layers
    cof = [k for k in got if k.startswith("cof.steps.") and ".blocks." in k]
    assert cof
    for k in cof:  # blocks_per_module = 1: every F_k is the final backbone block
        rest = k.split(".blocks.", 1)[1].split(".", 1)[1]
        assert torch.equal(got[k], want[f"blocks.{L - 1}.{rest}"]), k

    # a straight 4-step run (the folder read once) and the resume 0 -> 2, on the same 2 ranks
    copy = shutil.copytree(folder, tmp_path / "wan_copy")
    straight = prepare_run(request_from_args(build_parser().parse_args(
        args(dataset, tmp_path / "straight", "--init-world", str(copy)))))
    resume = prepare_run(request_from_args(build_parser().parse_args(
        args(dataset, run, "--resume", "--stop-at", "2", "--init-world", folder))))
    s_ranks, r_ranks = spawn_local([straight.to_dict(), resume.to_dict()], world_size=2)
    assert r_ranks[0]["resumed_from"] == str(ck0)

    # the same command again (as a RayJob retry runs it), the folder gone: nothing may read it, the run resumes
    # from its own checkpoint
    shutil.rmtree(folder)
    assert cli(["train", *args(dataset, run, "--resume", "--init-world", folder)]) == 0
    last = read_trainer_state(str(run / step_dir_name(4)))
    assert last["init"]["path"] == folder and last["step"] == 4  # the record is carried, the folder not read
    got_hist = r_ranks[0]["history"]
    want_hist = s_ranks[0]["history"]
    assert [h["step"] for h in got_hist] == [1, 2]
    for g, w in zip(got_hist, want_hist[:2]):
        assert all(abs(g[k] - w[k]) <= 1e-7 * max(abs(w[k]), 1e-6) for k in KEYS), (g["step"], g, w)
    m4 = last["metrics"]
    assert all(abs(m4[k] - want_hist[3][k]) <= 1e-7 * max(abs(want_hist[3][k]), 1e-6) for k in KEYS), (m4, want_hist[3])
