"""Ray Train edge: run ``training.loop.train_loop`` on a ``TorchTrainer`` worker group.

  * ``ScalingConfig``: ``workers`` ranks, GPU (one per worker, NCCL) or CPU (gloo); on a small CPU box each
    worker asks for a fraction of a CPU (default 0.5) so a 2-core machine fits 2 workers plus Ray's own tasks
    (the field notes' Ray-Data hang with 1 CPU per worker cannot occur, and this loader needs no Ray Data).
  * ``FailureConfig(max_failures)``: a dead worker makes Ray restart the whole group; the loop then resumes
    from the last reported checkpoint (``ray.train.get_checkpoint``).
  * ``RunConfig(name, storage_path)``: RUN = storage_path/name, a path every node mounts or an fsspec URL
    (``training.run_folder``: Ray gets a pyarrow wrapper of the fsspec filesystem). Checkpoints are
    ``RUN/step_XXXXXXXX`` (the same layout as local runs): each rank stages its shards in its own node's scratch
    and ``ray.train.report`` copies them there; rank 0 also writes RUN/logs, the loss PNG and RUN/deploy (for a
    URL through a scratch copy it uploads). Running again with the same RUN resumes the run.
  * ``CheckpointConfig(num_to_keep)``: Ray deletes older checkpoints.
The Ray cluster must already be connected (``mobilewam.runtime.cluster.connect_ray``).
"""
from __future__ import annotations

import os
from typing import Any

from mobilewam.runtime.storage import is_local, join_url, read_json
from training.config import TrainConfig
from training.loop import STOPPED_FILE, Job, TrainingStopped, check_run_dir, train_loop
from training.run_folder import exists, ray_storage, remove


def input_error(err: BaseException) -> ValueError | None:
    """The ``ValueError`` a training worker raised (bad input, e.g. a refused sample) inside Ray Train's failure
    report (``WorkerGroupError.worker_failures``, Ray's task-error wrappers and ``__cause__`` chains), or None."""
    todo, seen = [err], set()
    while todo:
        e = todo.pop()
        if e is None or id(e) in seen:
            continue
        seen.add(id(e))
        inner = getattr(e, "cause", None)  # a RayTaskError subclasses its cause's class: look inside it first
        if isinstance(inner, BaseException):
            todo.append(inner)
            continue
        if isinstance(e, ValueError):
            return e
        todo += list((getattr(e, "worker_failures", None) or {}).values()) + [e.__cause__, e.__context__]
    return None


def run_ray(job: Job, workers: int, *, use_gpu: bool = False, cpus_per_worker: float = 0.5,
            max_failures: int = 1, worker_resources: dict[str, float] | None = None) -> dict[str, Any]:
    """Fit on `workers` Ray workers; returns {checkpoint, metrics, run_dir}. Raises when training fails for good.

    ``worker_resources``: extra Ray resources every worker asks for (e.g. a custom resource each node offers
    once, to place one worker per node)."""
    import ray
    from ray.train import CheckpointConfig, FailureConfig, RunConfig, ScalingConfig
    from ray.train.torch import TorchConfig, TorchTrainer

    if workers < 1 or cpus_per_worker <= 0 or max_failures < 0:
        raise ValueError("workers >= 1, cpus_per_worker > 0 and max_failures >= 0 are required")
    if not ray.is_initialized():
        raise RuntimeError("run_ray needs a connected Ray (mobilewam.runtime.cluster.connect_ray)")
    cfg = TrainConfig.from_dict(job.train)
    cfg.grad_accum(workers)  # fail before Ray starts workers when the batch does not split
    run_dir = os.path.abspath(job.run_dir) if is_local(job.run_dir) else job.run_dir
    config = {**job.to_dict(), "launcher": "ray", "run_dir": run_dir}
    check_run_dir(Job(**config))
    resources = {"CPU": cpus_per_worker, **({"GPU": 1} if use_gpu else {}), **(worker_resources or {})}
    trainer = TorchTrainer(
        train_loop,
        train_loop_config=config,
        torch_config=TorchConfig(backend="nccl" if use_gpu else "gloo"),
        scaling_config=ScalingConfig(num_workers=workers, use_gpu=use_gpu, resources_per_worker=resources),
        run_config=RunConfig(**ray_storage(run_dir), failure_config=FailureConfig(max_failures=max_failures),
                             checkpoint_config=CheckpointConfig(num_to_keep=cfg.keep_checkpoints)),
    )
    remove(run_dir, STOPPED_FILE)  # an earlier run's reason
    result = trainer.fit()
    if exists(run_dir, STOPPED_FILE):  # the ranks stopped themselves (train_loop: TrainingStopped)
        reason = read_json(join_url(run_dir, STOPPED_FILE))["reason"]
        remove(run_dir, STOPPED_FILE)
        raise TrainingStopped(reason)
    if result.error is not None:
        cause = input_error(result.error)
        if cause is not None:  # a sample the reader refused: the worker's own one-line error, not Ray's report
            raise ValueError(str(cause)) from result.error
        raise RuntimeError(f"training run {run_dir} failed: {result.error}") from result.error
    return {"checkpoint": result.checkpoint.path if result.checkpoint else None, "metrics": result.metrics,
            "run_dir": run_dir}
