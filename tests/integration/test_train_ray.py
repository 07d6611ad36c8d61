"""Ray Train TorchTrainer, 2 CPU workers (FSDP2 over gloo): one worker process is SIGKILLed from the test (the
Ray state API gives its pid) once step 3 is logged; ``FailureConfig`` restarts the group, it resumes from the newest
checkpoint and completes. Every replayed step must reproduce the lost one exactly (same weights, same samples,
same noise)."""
import json

import pytest

from training.train_checkpoint import is_complete, read_trainer_state, step_dir_name
from training.config import get_train_preset
from faults import ActorKiller
from training.loop import Job


@pytest.fixture(scope="module")
def dataset(train_dataset):  # tests/conftest.py
    return train_dataset


@pytest.mark.slow
def test_killed_worker_recovers_from_last_checkpoint(dataset, tmp_path, ray_session):
    from training.ray_trainer import run_ray

    run, steps_total = tmp_path / "ray_run", 8
    cfg = get_train_preset("debug", max_steps=steps_total, checkpoint_every=2, log_every=1)
    job = Job(cfg.to_dict(), dataset, str(run), torch_threads=1)
    metrics = run / "logs" / "metrics.jsonl"

    def logged_step_3() -> bool:
        return metrics.is_file() and any(json.loads(line).get("step") == 3 for line in open(metrics) if line.strip())

    killer = ActorKiller("RayTrainWorker", logged_step_3)
    killer.start()
    out = run_ray(job, workers=2, cpus_per_worker=0.5, max_failures=1)
    killer.stop()
    killer.join()
    assert killer.killed is not None and killer.killed["alive_before"] == 2  # the failure did happen

    assert out["metrics"]["step"] == steps_total and out["checkpoint"].endswith(step_dir_name(steps_total))
    assert is_complete(str(run / step_dir_name(steps_total)))
    state = read_trainer_state(str(run / step_dir_name(steps_total)))
    assert state["step"] == steps_total and state["world_size"] == 2
    assert state["data"]["samples_seen"] == 4 * steps_total
    recs = [json.loads(line) for line in open(metrics)]
    steps = [r["step"] for r in recs]
    assert sorted(set(steps)) == list(range(1, steps_total + 1)), steps
    first = {}
    replayed = 0
    for r in recs:  # a step logged twice ran, was lost with the worker, and was replayed from a checkpoint
        if r["step"] in first:
            replayed += 1
            for k in ("loss", "loss_action", "loss_video", "grad_norm", "lr"):
                assert r[k] == pytest.approx(first[r["step"]][k], rel=1e-6), (r["step"], k)
        else:
            first[r["step"]] = r
    assert steps[:3] == [1, 2, 3], steps  # the kill came after step 3; the steps lost with it (if any) were replayed
    assert (run / "deploy" / "model.safetensors").is_file() and (run / "loss_curves.png").is_file()
    # Ray registered step 8, then a file of it went missing: a resume under Ray starts from the newest complete
    # checkpoint of the run folder (step 6) instead of failing on Ray's incomplete one in every worker
    import os

    newest = run / step_dir_name(steps_total)
    os.remove(next(p for p in newest.iterdir() if p.suffix == ".distcp"))
    again = Job(cfg.replace(max_steps=steps_total + 2).to_dict(), dataset, str(run), resume=True, torch_threads=1)
    out = run_ray(again, workers=2, cpus_per_worker=0.5, max_failures=0)
    assert out["metrics"]["step"] == steps_total + 2
    resumed = [json.loads(line) for line in open(metrics)][len(recs):]
    assert sorted({r["step"] for r in resumed}) == list(range(steps_total - 1, steps_total + 3)), resumed
    assert is_complete(str(run / step_dir_name(steps_total + 2)))


def _huge_actions_copy(src, dst):
    """The dataset with every action at 3e38: finite (the reader takes it), but its loss overflows to inf."""
    import io
    import shutil
    import tarfile

    import numpy as np

    from pipeline.manifest import sha256_file

    shutil.copytree(src, dst)
    m = json.loads((dst / "manifest.json").read_text())
    for s in m["shards"]:
        path = dst / "shards" / s["name"]
        with tarfile.open(path) as tar:
            members = [(mem.name, tar.extractfile(mem).read()) for mem in tar]
        with tarfile.open(path, "w") as tar:
            for name, data in members:
                if name.endswith(".actions.npy"):
                    a = np.load(io.BytesIO(data))
                    buf = io.BytesIO()
                    np.save(buf, np.full_like(a, 3e38))
                    data = buf.getvalue()
                info = tarfile.TarInfo(name)
                info.size = len(data)
                tar.addfile(info, io.BytesIO(data))
        s.update(bytes=path.stat().st_size, sha256=sha256_file(str(path)))
    (dst / "manifest.json").write_text(json.dumps(m))
    return str(dst)


@pytest.mark.slow
def test_ranks_that_stop_on_a_non_finite_gradient_are_not_retried_by_ray(dataset, tmp_path, ray_session):
    """Every rank stops at the same step (the norm is global) and reports it: Ray Train does not restart the group
    to replay the same batch, and the driver raises the ranks' own TrainingStopped (one line at the CLI)."""
    from training.loop import TrainingStopped
    from training.ray_trainer import run_ray

    data = _huge_actions_copy(dataset, tmp_path / "huge")
    run = tmp_path / "run"
    cfg = get_train_preset("debug", max_steps=4, checkpoint_every=2, log_every=1)
    with pytest.raises(TrainingStopped, match="step 1: the gradient norm is"):
        run_ray(Job(cfg.to_dict(), data, str(run), torch_threads=1), workers=2, cpus_per_worker=0.5, max_failures=1)
    assert not (run / "deploy").exists()


def test_a_workers_value_error_is_found_inside_ray_trains_failure_report():
    from ray.exceptions import RayTaskError
    from ray.train.v2.api.exceptions import WorkerGroupError

    from training.ray_trainer import input_error

    cause = ValueError("shard-0.tar:k: latents.npy holds a non-finite value")
    wrapped = RayTaskError("train_fn", "Traceback ...", cause)
    err = WorkerGroupError("rank 1 failed", {1: RuntimeError("outer"), 0: wrapped})
    assert input_error(err) is cause
    assert input_error(WorkerGroupError("oom", {0: MemoryError()})) is None
