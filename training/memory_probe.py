"""Measure the tensor memory of one training forward + backward on the CPU (what calibrates ``training.plan``).

``LiveBytes`` is a ``TorchDispatchMode`` that sees every tensor an op returns and counts the bytes of each new
storage until that storage is freed (a weak reference per storage), so ``peak`` is the high-water mark of live
tensor bytes allocated inside the block: what ``torch.cuda.max_memory_allocated`` reports on a GPU, without
the caching allocator's rounding and fragmentation. Tensors that existed before (the parameters) are not
counted, nor are views, in-place and ``out=`` results (their storage is an input's).

``measure_step(cfg, micro_batch, ...)`` builds the model (fp32 or bf16 parameters; activation checkpointing
wrapped around every block exactly as ``mobilewam.parallelize`` does), runs ``loss.backward()`` on a random
batch inside ``LiveBytes`` and returns the bytes live at the end of the forward (the activations saved for
backward), the peak over forward + backward, and the gradient bytes. ``measure_fsdp_step(train_cfg, world)``
measures one whole training step of rank 0 of a ``world``-way FSDP2 job in this one process (a fake process
group: real shards, all-gather buffers and activations, no-op collectives): what ``training.plan`` predicts.
"""
from __future__ import annotations

import weakref
from dataclasses import dataclass

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_flatten

from mobilewam.config import ModelConfig


class LiveBytes(TorchDispatchMode):
    """Live / peak bytes of the tensor storages created while the mode is active (one thread)."""

    def __init__(self):
        super().__init__()
        self.live = self.peak = 0
        self._tracked: dict[int, int] = {}  # id(storage) -> bytes counted for it
        self._resize = None

    def __enter__(self):
        # FSDP2 frees and re-allocates its unsharded parameters with UntypedStorage.resize_, which bypasses the
        # dispatcher: count those changes too (a pre-existing storage counts by the bytes it gains or loses)
        original, tracker = torch.UntypedStorage.resize_, self

        def resize_(st, size):
            before = st.nbytes()
            out = original(st, size)
            tracker._resized(st, st.nbytes() - before)
            return out

        self._resize, torch.UntypedStorage.resize_ = original, resize_
        return super().__enter__()

    def __exit__(self, *exc):
        torch.UntypedStorage.resize_ = self._resize
        return super().__exit__(*exc)

    def _resized(self, st: torch.UntypedStorage, delta: int) -> None:
        key = id(st)
        if key not in self._tracked:
            self._tracked[key] = 0
            weakref.finalize(st, self._free, key)
        self._tracked[key] += delta
        self.live += delta
        self.peak = max(self.peak, self.live)

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        # a storage an input already has (a view, an in-place or out= op) is not an allocation
        inputs = {id(t.untyped_storage()) for t in tree_flatten((args, kwargs))[0]
                  if isinstance(t, torch.Tensor) and t.device.type != "meta"}
        for t in tree_flatten(out)[0]:
            if isinstance(t, torch.Tensor) and t.device.type != "meta":
                st = t.untyped_storage()
                if id(st) not in inputs:
                    self._track(st)
        return out

    def _track(self, st: torch.UntypedStorage) -> None:
        key = id(st)
        if key in self._tracked:
            return
        n = st.nbytes()
        self._tracked[key] = n
        self.live += n
        self.peak = max(self.peak, self.live)
        weakref.finalize(st, self._free, key)  # storages keep their Python object while alive

    def _free(self, key: int) -> None:
        self.live -= self._tracked.pop(key, 0)

    def reset_peak(self) -> None:
        self.peak = self.live


@dataclass
class StepMemory:
    saved_bytes: int  # live at the end of the forward: activations kept for backward (+ the loss)
    peak_bytes: int  # high-water mark over forward + backward (above the parameters)
    grad_bytes: int  # gradients alive after backward
    param_bytes: int  # parameters (allocated before the measurement)
    micro_batch: int
    dtype: str
    activation_checkpointing: bool


def random_batch(cfg: ModelConfig, micro_batch: int, dtype: torch.dtype, seed: int = 0):
    from mobilewam.types import Batch

    g = torch.Generator().manual_seed(seed)
    h, w = cfg.latent_hw
    n, A = cfg.n_future, cfg.action_tokens
    return Batch(torch.randn(micro_batch, cfg.world.in_channels, 1 + n, h, w, generator=g).to(dtype),
                 torch.randn(micro_batch, A, cfg.action.action_dim, generator=g),
                 torch.ones(micro_batch, A), torch.randn(micro_batch, cfg.action.state_dim, generator=g),
                 torch.randn(micro_batch, cfg.text_len, cfg.world.text_dim, generator=g).to(dtype))


def measure_step(cfg: ModelConfig, micro_batch: int, *, dtype: str = "fp32",
                 activation_checkpointing: bool = False, seed: int = 0) -> StepMemory:
    """One forward + backward of the training loss on the CPU, tensor memory measured with ``LiveBytes``."""
    from mobilewam.model.mobilewam import build_model
    from mobilewam.parallelize import checkpoint_blocks, dtype_of

    dt = dtype_of(dtype)
    model = build_model(cfg, device="cpu", dtype=dt, seed=seed).train()
    if activation_checkpointing:
        checkpoint_blocks(model)
    batch = random_batch(cfg, micro_batch, dt, seed)
    seeds = list(range(micro_batch))
    params = sum(p.numel() * p.element_size() for p in model.parameters())
    with LiveBytes() as mem:
        loss, _ = model(batch, seeds=seeds)
        saved = mem.live
        loss.backward()
        del loss
    grads = sum(p.grad.numel() * p.grad.element_size() for p in model.parameters() if p.grad is not None)
    return StepMemory(saved, mem.peak, grads, params, micro_batch, dtype, activation_checkpointing)


# ------------------------------------------------------------------------------- one rank of an FSDP2 job
def fake_rank_model(cfg, world: int, device: str | torch.device = "cpu"):
    """Rank 0 of a ``world``-way FSDP2 job inside this one process: a fake process group (every collective is a
    no-op, so all-gathered values are garbage but every buffer has its real size), the model sharded exactly as
    ``training.loop`` shards it (``mobilewam.parallelize.parallelize`` with the run's ``parallel`` settings) and
    every local shard drawn at random. Returns (model, AdamW optimiser of ``training.loop``)."""
    import torch.distributed as dist
    from torch.distributed.device_mesh import init_device_mesh
    from torch.testing._internal.distributed.fake_pg import FakeStore

    from mobilewam.model.mobilewam import MobileWAM
    from mobilewam.parallelize import parallelize
    from training.loop import make_optimizer

    dev = torch.device(device)
    if dist.is_initialized() and dist.get_world_size() != world:
        dist.destroy_process_group()
    if not dist.is_initialized():
        dist.init_process_group("fake", store=FakeStore(), rank=0, world_size=world)
    mesh = init_device_mesh(dev.type, (world,), mesh_dim_names=("dp",))
    p = cfg.parallel
    with torch.device("meta"):
        model = MobileWAM(cfg.model)
    parallelize(model, mesh, param_dtype=p.param_dtype, reduce_dtype=p.reduce_dtype,
                activation_checkpointing=p.activation_checkpointing, reshard_after_forward=p.reshard_after_forward,
                shard_blocks=p.shard_blocks, prefetch=p.prefetch)
    model.to_empty(device=dev)
    with torch.no_grad():  # the values do not matter for memory or speed
        for name, prm in model.named_parameters():
            local = prm.to_local()
            local.zero_() if name.endswith("bias") else local.normal_(0, 0.02)
        model.world.rope.reset_buffers()
    return model.train(), make_optimizer(model, cfg)


def _local_bytes(tensors) -> int:
    return sum((t.to_local() if hasattr(t, "to_local") else t).untyped_storage().nbytes() for t in tensors)


@dataclass
class RankMemory:
    param_bytes: int  # this rank's parameter shards
    optimizer_bytes: int  # its AdamW state
    step_peak_bytes: int  # high-water mark of everything else over one step (grads, buffers, activations)
    world: int
    micro_batch: int

    @property
    def total(self) -> int:
        return self.param_bytes + self.optimizer_bytes + self.step_peak_bytes


def measure_fsdp_step(cfg, world: int, device: str | torch.device = "cpu") -> RankMemory:
    """Peak tensor bytes of rank 0 over one training step (forward, backward, clipping, AdamW) of ``cfg`` (a
    ``TrainConfig``) sharded over ``world`` ranks (``fake_rank_model``)."""
    dev = torch.device(device)
    if dev.type == "cpu":
        torch.set_flush_denormal(True)  # garbage all-gathered values must not hit the slow denormal path
    model, opt = fake_rank_model(cfg, world, dev)
    params = list(model.parameters())
    for prm in params:  # AdamW allocates its state at the first step: do it here, outside the measurement
        prm.grad = torch.zeros_like(prm)
    opt.step()
    opt.zero_grad(set_to_none=True)
    optim = _local_bytes(t for st in opt.state.values() for t in st.values() if isinstance(t, torch.Tensor))
    mb = cfg.data.micro_batch
    batch = random_batch(cfg.model, mb, torch.float32).to(dev)
    with LiveBytes() as mem:
        loss, _ = model(batch, seeds=list(range(mb)))
        loss.backward()
        del loss
        torch.nn.utils.clip_grad_norm_(params, cfg.optim.clip_grad or float("inf"), foreach=cfg.optim.foreach)
        opt.step()
        opt.zero_grad(set_to_none=True)
    return RankMemory(_local_bytes(params), optim, mem.peak, world, mb)
