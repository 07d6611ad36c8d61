"""Start a training run from a typed request: the library call behind ``mobilewam train`` and ``jobs.train``.

    req = RunRequest(get_train_preset("debug", **{"parallel.workers": 2}), data_dir, run_dir)
    job = prepare_run(req)        # dataset opened, model config resolved ONCE (dims from the data), folder checked
    result = launch(job, req)     # local process(es) or Ray Train (Ray must be connected: mobilewam.runtime.cluster)

``prepare_run`` is where a run's model config is settled: the train config's ``model`` (an ablation already
applied by ``TrainConfig.with_ablation``) gets the dataset's action / state dims and is checked against the data;
the resolved ``TrainConfig`` goes into ``RUN/config.json``, the ``Job`` and every checkpoint.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

from training.config import TrainConfig

LAUNCHERS = ("auto", "local", "ray")


@dataclass
class RunRequest:
    config: TrainConfig
    data_dir: str
    run_dir: str
    launcher: str = "auto"  # auto: local for one worker, Ray Train for more
    resume: bool = False  # continue the run in run_dir from its newest checkpoint
    resume_from: str | None = None  # or start from this checkpoint folder (e.g. another run's)
    stop_at: int | None = None  # stop with a checkpoint after this step
    torch_threads: int | None = None
    cpus_per_worker: float = 0.5  # Ray CPUs per worker (CPU training on a small box)
    max_failures: int = 1  # Ray Train restarts after a worker failure

    def __post_init__(self):
        if self.launcher not in LAUNCHERS:
            raise ValueError(f"launcher must be one of {LAUNCHERS}, got {self.launcher!r}")
        if self.cpus_per_worker <= 0 or self.max_failures < 0:
            raise ValueError("cpus_per_worker > 0 and max_failures >= 0 are required")

    @property
    def workers(self) -> int:
        return self.config.parallel.workers

    @property
    def use_gpu(self) -> bool:
        return self.config.parallel.device == "cuda"

    @property
    def resolved_launcher(self) -> str:
        return self.launcher if self.launcher != "auto" else ("ray" if self.workers > 1 else "local")


@dataclass
class TrainResult:
    run_dir: str
    steps: int | None
    metrics: dict[str, Any]
    deploy: str | None  # the deployment checkpoint folder, when the run finished
    checkpoint: str | None  # the newest training (DCP) checkpoint


def prepare_run(req: RunRequest):
    """Resolve and check everything before any launch; returns the ``training.loop.Job``. Raises
    ``FileNotFoundError`` / ``FileExistsError`` / ``ValueError`` with one clear line on bad input."""
    from mobilewam.runtime.storage import is_local, join_url, read_json
    from training.data import open_dataset, resolve_from_manifest, resolve_model_config
    from training.loop import Job, check_run_dir

    cfg = req.config
    cfg.grad_accum()  # the global batch splits over parallel.workers
    if is_local(req.data_dir):
        data = os.path.abspath(req.data_dir)
        mcfg = resolve_model_config(cfg.model, open_dataset(data))
    else:  # a URL: checked from its manifest here; every training worker downloads it to its own node
        data = req.data_dir
        where = join_url(data, "manifest.json")
        try:
            manifest = read_json(where)
        except FileNotFoundError:
            raise FileNotFoundError(f"dataset {data}: no manifest.json") from None
        mcfg = resolve_from_manifest(cfg.model, manifest, where)
    cfg = cfg.replace(model=mcfg.to_dict())
    run = os.path.abspath(req.run_dir) if is_local(req.run_dir) else req.run_dir  # a URL needs the Ray launcher
    job = Job(cfg.to_dict(), data, run, resume=req.resume,
              launcher="ray" if req.resolved_launcher == "ray" else "local", torch_threads=req.torch_threads,
              stop_at=req.stop_at, resume_from=os.path.abspath(req.resume_from) if req.resume_from else None)
    check_run_dir(job)
    return job


def write_run_config(job) -> str:
    from training.run_folder import write_config

    return write_config(job.run_dir, job.to_dict())


def launch(job, req: RunRequest) -> TrainResult:
    """Run ``job`` (from ``prepare_run(req)``) to its end; the Ray launcher needs a connected Ray."""
    from mobilewam.runtime.storage import join_url
    from training.run_folder import exists, latest_checkpoint

    write_run_config(job)
    if req.resolved_launcher == "ray":
        from training.ray_trainer import run_ray

        out = run_ray(job, req.workers, use_gpu=req.use_gpu, cpus_per_worker=req.cpus_per_worker,
                      max_failures=req.max_failures)
        metrics = out.get("metrics") or {}
        deploy = join_url(job.run_dir, "deploy")
        return TrainResult(job.run_dir, metrics.get("step"), metrics,
                           deploy if exists(job.run_dir, "deploy", "model.safetensors") else None,
                           out.get("checkpoint"))
    if req.workers == 1:
        from training.loop import train_loop

        s = train_loop(job.to_dict())
    else:
        from training.loop import spawn_local

        s = spawn_local([job.to_dict()], req.workers)[0][0]
    last = s["history"][-1] if s["history"] else {}
    return TrainResult(job.run_dir, s["steps"], last, s.get("deploy"), latest_checkpoint(job.run_dir))
