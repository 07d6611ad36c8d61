"""Ray Train TorchTrainer, 2 CPU workers (FSDP2 over gloo): rank 1 is killed (``os._exit(1)``) once after step 3;
``FailureConfig`` restarts the group, it resumes from the step-2 checkpoint and completes. The replayed step 3
must reproduce the lost one exactly (same weights, same samples, same noise)."""
import json
import os

import pytest

from training.checkpoint import is_complete, read_trainer_state, step_dir_name
from training.config import get_train_preset
from training.data import write_synthetic_dataset
from training.loop import Job

SYNTH = {"episodes": 8, "steps": 24, "n_future": 4}  # the same dataset as the other training tests


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = str(tmp_path_factory.getbasetemp() / "mobilewam_train_ds")
    write_synthetic_dataset(path, **SYNTH)
    return path


@pytest.fixture(scope="module")
def ray_session():
    os.environ["RAY_USAGE_STATS_ENABLED"] = "0"
    import ray

    ray.init(num_cpus=2, include_dashboard=False)
    yield ray
    ray.shutdown()


@pytest.mark.slow
def test_killed_worker_recovers_from_last_checkpoint(dataset, tmp_path, ray_session):
    from training.ray_trainer import run_ray

    run, marker = tmp_path / "ray_run", tmp_path / "crashed"
    cfg = get_train_preset("debug", max_steps=4, checkpoint_every=2)
    job = Job(cfg.to_dict(), dataset, str(run), torch_threads=1,
              test_crash={"rank": 1, "step": 3, "marker": str(marker)})
    out = run_ray(job, workers=2, cpus_per_worker=0.5, max_failures=1)

    assert marker.read_text().startswith("rank 1 exited at step 3")  # the failure did happen
    assert out["metrics"]["step"] == 4 and out["checkpoint"].endswith(step_dir_name(4))
    assert is_complete(str(run / step_dir_name(4)))
    state = read_trainer_state(str(run / step_dir_name(4)))
    assert state["step"] == 4 and state["world_size"] == 2 and state["data"]["samples_seen"] == 16
    recs = [json.loads(line) for line in open(run / "logs" / "metrics.jsonl")]
    steps = [r["step"] for r in recs]
    assert steps == [1, 2, 3, 3, 4], steps  # step 3 ran, was lost with the worker, and was replayed
    lost, replayed = recs[2], recs[3]
    for k in ("loss", "loss_action", "loss_video", "grad_norm", "lr"):
        assert replayed[k] == pytest.approx(lost[k], rel=1e-6), k
    assert (run / "deploy" / "model.safetensors").is_file() and (run / "loss_curves.png").is_file()
