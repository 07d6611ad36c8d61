"""Training configuration: dataclasses with validation and named presets (pure Python: no torch import).

A ``TrainConfig`` holds everything a run is: the resolved ``ModelConfig`` (``model``; ablation and dataset dims are
applied once, where the run is built: ``with_ablation`` and ``training.run.prepare_run``), optimiser, data,
parallelism (``parallel.workers`` data-parallel ranks: it sets the gradient accumulation). Overrides use the one
mechanism of the project, dotted keys (``mobilewam.settings``): ``--set optim.lr=1e-4 --set model.action.dim=128``.

Presets (``TRAIN_PRESETS``, ``get_train_preset(name, **dotted_overrides)``):
  * ``debug`` - the ``debug`` model, a few steps, global batch 4 (micro-batch 2), lr 1e-3, fp32, checkpoints
    every 2 steps. What the tests and the CPU quickstart run.
  * ``quickstart`` - the ``debug`` model with a wider action expert (width 128, FFN 512: at width 32 it
    underfits the scripted demonstrations) and the small-data switches of ``QUICKSTART_MODEL``, global batch 128,
    lr 1e-3, 2500 steps, the model one FSDP unit: what ``mobilewam quickstart`` trains on 2 CPU FSDP workers
    within its 30-minute budget.
  * ``settable`` - the quickstart's model and switches, compiled, 10000 steps: the learning benchmark's one
    multi-task policy for all 7 SetTable subtasks (``mobilewam quickstart --preset settable``).
  * ``small`` - the ``small`` model (384x640 latent grid), for CPU/GPU benchmarks.
  * ``paper`` - the paper's appendix: Wan2.2-TI2V-5B + 1024-wide action expert, AdamW (0.9, 0.95), weight decay
    0.01, lr 1e-5 with cosine decay and 5% linear warmup, gradient clipping 1.0, global batch 256 (reached by
    gradient accumulation on small clusters), bf16 params with fp32 reductions, activation checkpointing,
    5000 optimiser steps (the paper's ablation budget; the main runs' length is not stated), image augmentation
    with p = 0.5 (``data.augment_p``). Give the pretrained folder with ``init_world`` (``--init-world DIR``).

Initialisation: ``init_world`` (a local diffusers folder: ``transformer/`` subfolder or the pipeline root) makes the
world expert pretrained (its config must equal ``model.world``), CoF blocks cloned from its final blocks; the rest
is fresh. ``parallel.init`` picks the route (``mobilewam.parallelize``): ``sharded`` (streaming, the default of
every preset larger than ``debug``), ``replicated`` (the ``debug`` / ``quickstart`` presets: their init values are
the sequential rule's, unchanged), ``rank0``. A resumed run restores its own checkpoint and never reads the
folder again.

Batching: every optimiser step consumes ``data.global_batch`` samples as micro-batches of ``data.micro_batch``;
with W data-parallel ranks the gradient-accumulation count is ``global_batch / (micro_batch * W)`` (must be an
integer). The micro-batches of a step are the same whatever W is, so a run may resume on another worker count
and compute the same losses.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from mobilewam import settings
from mobilewam.config import ABLATIONS, ModelConfig, apply_ablation, get_preset

SCHEDULES = ("cosine", "constant")
INIT_ROUTES = ("sharded", "replicated", "rank0")  # = mobilewam.parallelize.INIT_ROUTES (no torch import here)
DTYPE_NAMES = ("fp32", "bf16")


@dataclass
class OptimConfig:
    lr: float = 1e-5
    betas: tuple[float, float] = (0.9, 0.95)
    weight_decay: float = 0.01  # on matrices only (not biases, norms, modulation tables, position embeddings)
    eps: float = 1e-8
    schedule: str = "cosine"  # cosine decay after a linear warmup | constant after the warmup
    warmup_frac: float = 0.05  # fraction of max_steps
    min_lr_ratio: float = 0.0  # cosine floor as a fraction of lr
    clip_grad: float = 1.0  # max global grad norm; 0 disables clipping
    # multi-tensor kernels: fastest per step, but with FSDP2's DTensors the first step pays a long one-off
    # sharding-propagation cost (~25 s for the debug model on 2 CPU cores), so short CPU runs turn it off
    foreach: bool = True

    def __post_init__(self):
        self.betas = tuple(float(b) for b in self.betas)
        if self.lr <= 0 or self.eps <= 0:
            raise ValueError(f"optim.lr and optim.eps must be > 0, got {self.lr}, {self.eps}")
        if len(self.betas) != 2 or not all(0.0 <= b < 1.0 for b in self.betas):
            raise ValueError(f"optim.betas must be two values in [0, 1), got {self.betas}")
        if self.weight_decay < 0 or self.clip_grad < 0:
            raise ValueError("optim.weight_decay and optim.clip_grad must be >= 0")
        if self.schedule not in SCHEDULES:
            raise ValueError(f"optim.schedule must be one of {SCHEDULES}, got {self.schedule!r}")
        if not 0.0 <= self.warmup_frac < 1.0 or not 0.0 <= self.min_lr_ratio <= 1.0:
            raise ValueError("optim.warmup_frac must be in [0, 1) and optim.min_lr_ratio in [0, 1]")


@dataclass
class DataConfig:
    global_batch: int = 256  # samples per optimiser step, over all ranks and accumulation steps
    micro_batch: int = 1  # samples per forward/backward on one rank
    num_workers: int = 4  # loader worker processes per rank (0: read in the training process)
    shuffle_shards: int = 0  # 0: shuffle all samples of an epoch; N: shuffle within groups of N shards
    prefetch_factor: int = 2  # micro-batches each loader worker keeps ready
    # probability that a sample's latents are drawn from one of its augmented copies (colour jitter + a mild
    # corruption applied to the pixels and encoded when the dataset was built: pipeline.augment); seeded by
    # (seed, global sample index). 0 = the unaugmented latents exactly. The paper: 0.5.
    augment_p: float = 0.0
    # MiB of decoded samples each rank keeps in memory (split over its loader workers; filled in reading order
    # until full, never evicted): a dataset that fits is read from disk and decoded once, not once per epoch.
    # 0 = off (read every sample every time). Not a paper setting: the CPU presets that run many epochs of a small
    # dataset turn it on (README "Training the paper's way", "Decoded-sample cache": the measurement).
    cache_mb: float = 0.0

    def __post_init__(self):
        if self.global_batch < 1 or self.micro_batch < 1:
            raise ValueError("data.global_batch and data.micro_batch must be >= 1")
        if self.global_batch % self.micro_batch:
            raise ValueError(f"data.global_batch {self.global_batch} must be a multiple of data.micro_batch "
                             f"{self.micro_batch}")
        if self.num_workers < 0 or self.shuffle_shards < 0 or self.prefetch_factor < 1:
            raise ValueError("data.num_workers, data.shuffle_shards must be >= 0, data.prefetch_factor >= 1")
        if not 0.0 <= self.augment_p <= 1.0:
            raise ValueError(f"data.augment_p must be in [0, 1], got {self.augment_p}")
        if not self.cache_mb >= 0:
            raise ValueError(f"data.cache_mb must be >= 0 (MiB; 0 = off), got {self.cache_mb}")


@dataclass
class ParallelConfig:
    workers: int = 1  # data-parallel ranks (FSDP2 shards over them); sets the gradient accumulation
    fsdp: bool = True  # shard with FSDP2 when a process group exists (always with > 1 rank)
    param_dtype: str = "fp32"  # compute dtype of the all-gathered params: fp32 | bf16
    reduce_dtype: str = "fp32"  # gradient reduce-scatter dtype
    activation_checkpointing: bool = False
    cpu_offload: bool = False  # GPU only
    reshard_after_forward: bool = True  # ZeRO-3 (True) or ZeRO-2-like (False)
    shard_blocks: bool = True  # one FSDP unit per block (False: the root is the only unit; mobilewam.parallelize)
    prefetch: int = 0  # explicit FSDP2 prefetch depth in units (0: FSDP2's default, one unit ahead in backward)
    # sharded | replicated | rank0 (mobilewam.parallelize). sharded: meta -> fully_shard -> each rank fills its own
    # rows (keyed rule); replicated / rank0: the full model built first (sequential rule: debug / quickstart values)
    init: str = "sharded"
    device: str = "auto"  # auto (cuda if present) | cpu | cuda

    def __post_init__(self):
        if self.workers < 1:
            raise ValueError(f"parallel.workers must be >= 1, got {self.workers}")
        for name in ("param_dtype", "reduce_dtype"):
            if getattr(self, name) not in DTYPE_NAMES:
                raise ValueError(f"parallel.{name} must be one of {DTYPE_NAMES}, got {getattr(self, name)!r}")
        if self.init not in INIT_ROUTES:
            raise ValueError(f"parallel.init must be one of {INIT_ROUTES}, got {self.init!r}")
        if self.prefetch < 0:
            raise ValueError(f"parallel.prefetch must be >= 0, got {self.prefetch}")
        if self.device not in ("auto", "cpu", "cuda"):
            raise ValueError(f"parallel.device must be auto|cpu|cuda, got {self.device!r}")


@dataclass
class TrainConfig:
    name: str = "custom"
    model: ModelConfig = field(default_factory=lambda: get_preset("debug"))  # resolved (see with_ablation)
    ablation: str = "full"  # which mobilewam.config.ABLATIONS entry `model` has applied (a record, set by with_ablation)
    max_steps: int = 1000
    seed: int = 0  # model init, data order, noise
    log_every: int = 1
    checkpoint_every: int = 500  # also at the last step
    keep_checkpoints: int = 2  # newest checkpoints kept (older ones deleted)
    export_deploy: bool = True  # write RUN/deploy (safetensors, no CoF) at the end
    # torch.compile (Inductor) of the training step's tensor part (MobileWAM.loss_terms: joint forward, losses
    # and, through AOTAutograd, their backward); the noise draws stay eager. Off = eager (the reference).
    # training.loop._compile_step has the measured speed-up and the numerics (tests/numerics/test_compiled_step.py).
    compile: bool = False
    # a local diffusers folder (transformer/ or the pipeline root) initialising the world expert; None = random
    init_world: str | None = None
    # experiments only: train although the dataset's VAE / text encoder is not the one the pretrained world
    # expert expects (logged, recorded in the checkpoint); channel and width mismatches are never accepted
    allow_encoder_mismatch: bool = False
    optim: OptimConfig = field(default_factory=OptimConfig)
    data: DataConfig = field(default_factory=DataConfig)
    parallel: ParallelConfig = field(default_factory=ParallelConfig)

    def __post_init__(self):
        if self.max_steps < 1 or self.log_every < 1 or self.checkpoint_every < 1 or self.keep_checkpoints < 1:
            raise ValueError("max_steps, log_every, checkpoint_every and keep_checkpoints must be >= 1")
        if self.ablation not in ABLATIONS:
            raise ValueError(f"unknown ablation {self.ablation!r}; choose from {sorted(ABLATIONS)}")
        if self.init_world is not None and not (isinstance(self.init_world, str) and self.init_world):
            raise ValueError(f"init_world must be a folder path or None, got {self.init_world!r}")
        self.grad_accum()  # the global batch must split over the workers

    def grad_accum(self, world_size: int | None = None) -> int:
        """Micro-batches per rank per optimiser step (``world_size`` defaults to ``parallel.workers``)."""
        world_size = self.parallel.workers if world_size is None else world_size
        per_step = self.data.micro_batch * world_size
        if world_size < 1 or self.data.global_batch % per_step:
            raise ValueError(f"data.global_batch {self.data.global_batch} is not a multiple of micro_batch "
                             f"{self.data.micro_batch} x {world_size} workers; change --workers or the batch")
        return self.data.global_batch // per_step

    @property
    def warmup_steps(self) -> int:
        return int(round(self.optim.warmup_frac * self.max_steps))

    def to_dict(self) -> dict:
        return settings.to_dict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        return settings.from_dict(cls, d)

    def replace(self, **overrides) -> "TrainConfig":
        """Copy with dotted overrides, e.g. ``replace(**{"optim.lr": 1e-4, "model.action.dim": 64})``."""
        return settings.replace(self, **overrides)

    def with_ablation(self, name: str) -> "TrainConfig":
        """The model with ablation ``name`` applied (once: a config that has one already is refused)."""
        if name == self.ablation:
            return self
        if self.ablation != "full":
            raise ValueError(f"train config {self.name!r} has ablation {self.ablation!r} already; not also {name!r}")
        return settings.replace(self, model=apply_ablation(self.model, name).to_dict(), ablation=name)


TRAIN_PRESETS: settings.Registry[TrainConfig] = settings.Registry("train preset")


@TRAIN_PRESETS.register("debug")
def _debug() -> TrainConfig:
    return TrainConfig(
        name="debug", model=get_preset("debug"), max_steps=20, log_every=1, checkpoint_every=2, keep_checkpoints=2,
        optim=OptimConfig(lr=1e-3, warmup_frac=0.05, foreach=False),
        data=DataConfig(global_batch=4, micro_batch=2, num_workers=0, shuffle_shards=0),
        parallel=ParallelConfig(param_dtype="fp32", reduce_dtype="fp32", device="cpu", init="replicated"),
    )


# The debug model as the CPU quickstart trains it (issue 9, README "Quickstart"): measured on its own 50 + 50
# demonstrations (action-only variant, 2500 steps, pick_bowl, 18 closed-loop episodes), the paper's head and
# regularisers reach 0-17 %; these switches together 50 %. A wider action expert (at width 32 it underfits); the
# head predicts the clean chunk (x-prediction) and the state also enters through FiLM; no condition dropout and
# no router-logit noise (both are regularisers a 50-demonstration clone cannot afford: they keep its training
# loss above what a precise clone needs); the sampler starts from the noise mean (temperature 0) and takes few
# Euler steps (a deterministic, mode-seeking chunk; 20 steps at temperature 1 sample the clone's spread).
# Without router noise the cloned experts behind the zero router would stay a symmetric fixed point (uniform
# routing); the zero-sum expert perturbation (action.expert_perturb, MoE == dense at init, deterministic routing)
# breaks it at no measured cost: paired, 300 steps on the quickstart data, action loss 0.0525 (exact clones, router
# exactly 1/3 each) vs 0.0524 (perturb 0.1, mean router weights 0.338 / 0.340 / 0.322).
# At equal budget (2500 steps, closed loop, README "The paper's recipe at small data, at equal budget") the
# velocity head without dropout at temperature 0 is within a seed of the clean-chunk head at 20 Euler steps, but
# falls far behind at the clean-chunk head's 2; condition dropout and temperature 1 are what cost success.
QUICKSTART_MODEL = {"action.dim": 128, "action.ffn_dim": 512, "action_pred": "sample", "action.state_film": True,
                    "cond_dropout": 0.0, "action.router_noise": 0.0, "action.expert_perturb": 0.1,
                    "sample_temperature": 0.0, "denoise_steps": 2}


@TRAIN_PRESETS.register("quickstart")
def _quickstart() -> TrainConfig:
    return TrainConfig(
        name="quickstart", model=get_preset("debug", **QUICKSTART_MODEL),
        max_steps=2500, log_every=10, checkpoint_every=500, keep_checkpoints=2,
        optim=OptimConfig(lr=1e-3, warmup_frac=0.05, foreach=True),
        # On 2 CPU ranks over gloo every collective costs milliseconds whatever its size, so the tiny model is one
        # FSDP unit (shard_blocks=False: one all-gather per forward / backward, one reduce-scatter per step) and the
        # optimiser uses multi-tensor kernels. Measured, global batch 128, 2 local ranks: per-block units and
        # per-tensor AdamW 0.42 s/step (~300 samples/s), foreach 0.34 s, + root-only unit 0.30 s (~420 samples/s).
        # 2500 steps are 26 epochs of its ~12k samples: they are decoded once and kept (data.cache_mb, README).
        data=DataConfig(global_batch=128, micro_batch=64, num_workers=0, shuffle_shards=0, cache_mb=1024),
        parallel=ParallelConfig(param_dtype="fp32", reduce_dtype="fp32", device="cpu", shard_blocks=False,
                                init="replicated"),
    )


# The learning benchmark (`mobilewam quickstart --preset settable`, README "Learning benchmark"): the quickstart's
# model and switches on all 7 SetTable subtasks at once (one multi-task policy), compiled (the step is ~1.5x
# cheaper and the compile is paid once in a long run), 10000 steps at global batch 128 (15000 until 2026-12-17:
# 10000 keeps the benchmark under ~150 min on a slower host; measured in the README: mean 80.2 %).
@TRAIN_PRESETS.register("settable")
def _settable() -> TrainConfig:
    cfg = _quickstart()
    return cfg.replace(name="settable", max_steps=10000, checkpoint_every=1000, compile=True)


@TRAIN_PRESETS.register("small")
def _small() -> TrainConfig:
    return TrainConfig(
        name="small", model=get_preset("small"), max_steps=200, checkpoint_every=50,
        optim=OptimConfig(lr=1e-4),
        data=DataConfig(global_batch=16, micro_batch=2, num_workers=2),
        parallel=ParallelConfig(activation_checkpointing=True),
    )


@TRAIN_PRESETS.register("paper")
def _paper() -> TrainConfig:
    return TrainConfig(
        name="paper", model=get_preset("wan2.2-ti2v-5b"), max_steps=5000, log_every=10, checkpoint_every=500,
        keep_checkpoints=3,
        optim=OptimConfig(lr=1e-5, betas=(0.9, 0.95), weight_decay=0.01, schedule="cosine", warmup_frac=0.05,
                          clip_grad=1.0),
        data=DataConfig(global_batch=256, micro_batch=4, num_workers=4, shuffle_shards=0, augment_p=0.5),
        parallel=ParallelConfig(param_dtype="bf16", reduce_dtype="fp32", activation_checkpointing=True,
                                device="cuda"),
    )


def get_train_preset(name: str, **overrides) -> TrainConfig:
    """A fresh train preset (``TRAIN_PRESETS``) with dotted overrides."""
    return TRAIN_PRESETS.get(name, **overrides)

