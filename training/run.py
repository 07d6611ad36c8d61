"""Start a training run from a typed request: the library call behind ``mobilewam train`` and ``jobs.train``.

    req = RunRequest(get_train_preset("debug", **{"parallel.workers": 2}), data_dir, run_dir)
    job = prepare_run(req)        # dataset opened, model config resolved ONCE (dims from the data), folder checked
    result = launch(job, req)     # local process(es) or Ray Train (Ray must be connected: mobilewam.runtime.cluster)

``prepare_run`` is where a run's model config is settled: the train config's ``model`` (an ablation already
applied by ``TrainConfig.with_ablation``) gets the dataset's action / state dims and is checked against the data;
the resolved ``TrainConfig`` goes into ``RUN/config.json``, the ``Job`` and every checkpoint. With ``init_world``
the folder's config is checked against ``model.world`` and its record (config hash, files, the VAE it expects) is
the Job's ``init``; ``training.compat.check_data`` then refuses data that does not fit (before any launch). A
resumed run takes the record from its checkpoint and never reads the folder.
"""
from __future__ import annotations

import dataclasses
import json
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
        if self.stop_at is not None and self.stop_at < 0:
            raise ValueError(f"stop_at must be >= 0 (0: write the initialised weights as step 0), got {self.stop_at}")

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
    from training.compat import check_data, init_record
    from training.data import ManifestOnly, open_dataset, resolve_model_config
    from training.loop import Job, check_run_dir
    from training.run_folder import read_trainer_state

    cfg = req.config
    cfg.grad_accum()  # the global batch splits over parallel.workers
    if cfg.init_world:
        cfg = cfg.replace(init_world=os.path.abspath(cfg.init_world))
    if is_local(req.data_dir):
        data = os.path.abspath(req.data_dir)
        info = open_dataset(data)
    else:  # a URL: checked from its manifest here; every training worker downloads it to its own node
        data = req.data_dir
        where = join_url(data, "manifest.json")
        try:
            info = ManifestOnly(data, read_json(where))
        except FileNotFoundError:
            raise FileNotFoundError(f"dataset {data}: no manifest.json") from None
    run = os.path.abspath(req.run_dir) if is_local(req.run_dir) else req.run_dir  # a URL needs the Ray launcher
    job = Job(cfg.to_dict(), data, run, resume=req.resume,
              launcher="ray" if req.resolved_launcher == "ray" else "local", torch_threads=req.torch_threads,
              stop_at=req.stop_at, resume_from=os.path.abspath(req.resume_from) if req.resume_from else None)
    if job.resume_from and is_local(job.resume_from):
        from training.train_checkpoint import is_complete

        if not os.path.isdir(job.resume_from) or not is_complete(job.resume_from):
            raise FileNotFoundError(f"--resume-from {job.resume_from}: not a complete training checkpoint (needs "
                                    f".metadata, trainer_state.json and every shard file the metadata lists)")
    start = check_run_dir(job) or job.resume_from  # the checkpoint a resume starts from (None: fresh)
    state = read_trainer_state(start) if start else {}
    init = state.get("init") if start else init_record(cfg)
    check_data(cfg, info, init)
    cfg = cfg.replace(model=resolve_model_config(cfg.model, info).to_dict())
    if start:
        check_resume(start, state, cfg)
    return dataclasses.replace(job, train=cfg.to_dict(), init=init)


# deployment-only model fields: a resume may change them (they never touch training)
RESUME_FREE_MODEL_FIELDS = {"name", "denoise_steps", "sample_temperature", "sample_shift"}


def _flat(d, prefix: str = "") -> dict:
    out = {}
    for k, v in (d or {}).items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flat(v, key + "."))
        else:
            out[key] = json.loads(json.dumps(v))  # tuples and lists alike
    return out


def check_resume(ckpt: str, state: dict, cfg) -> None:
    """A resume continues the run its checkpoint belongs to: the same model (every field but the sampler's),
    the same seed (it fixes the data order), and a ``max_steps`` it has not passed. Refused in one line before anything is
    written (a changed model used to fail in DCP with a size mismatch, or to train on silently as another one)."""
    step = int(state.get("step", 0))
    if cfg.max_steps < step:  # (== : a finished run, resumed to re-export its deployment checkpoint)
        raise ValueError(f"{ckpt}: the run is at step {step}, past --max-steps {cfg.max_steps} (its deployment "
                         f"checkpoint is RUN/deploy); give --max-steps {step} or more to continue it")
    was, now = _flat(state.get("model_config")), _flat(cfg.model.to_dict())
    diff = [k for k in sorted(set(was) | set(now)) if was.get(k) != now.get(k)
            and k.rsplit(".", 1)[-1] not in RESUME_FREE_MODEL_FIELDS]
    if was and diff:
        show = ", ".join(f"{k} {was.get(k)!r} -> {now.get(k)!r}" for k in diff[:3])
        raise ValueError(f"{ckpt}: resuming as another model ({show}{', ...' if len(diff) > 3 else ''}); a resume "
                         f"continues the run's own model: train the new one into another --out")
    old_seed = (state.get("train_config") or {}).get("seed")
    if old_seed is not None and old_seed != cfg.seed:
        raise ValueError(f"{ckpt}: the run was trained with seed {old_seed} (it fixes the data order), --set seed="
                         f"{cfg.seed} cannot resume it")


def write_run_config(job) -> str:
    from training.run_folder import write_config

    return write_config(job.run_dir, job.to_dict())


def launch(job, req: RunRequest) -> TrainResult:
    """Run ``job`` (from ``prepare_run(req)``) to its end; the Ray launcher needs a connected Ray. The driver
    holds the run folder's lease meanwhile (``run_folder.RunLease``: a second run into it is refused)."""
    from mobilewam.runtime.storage import is_local
    from training.run_folder import RunLease

    if is_local(job.run_dir):
        os.makedirs(job.run_dir, exist_ok=True)
    with RunLease(job.run_dir):
        return _launch(job, req)


def _launch(job, req: RunRequest) -> TrainResult:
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
