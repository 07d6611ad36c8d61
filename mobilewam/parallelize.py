"""FSDP2 (ZeRO-3) sharding of MobileWAM, kept beside the model: model code never imports torch.distributed.

``parallelize(model, mesh, ...)`` applies, in this order,
  1. activation checkpointing (``checkpoint_wrapper``, non-reentrant) around every block, if asked;
  2. ``fully_shard`` on every block: ``world.blocks[i]``, ``action_experts[g].blocks[i]``, ``cof.steps[k]``
     (skipped with ``shard_blocks=False``: then the root below is the one unit);
  3. ``fully_shard`` on the root (embeddings, heads, projections, everything outside a block).
Each block is one FSDP unit: its parameters are all-gathered just before its forward, freed after it
(``reshard_after_forward``), all-gathered again for its backward and reduce-scattered once per backward.
Parameters live sharded on dim 0 across the mesh; every rank holds 1/W of every tensor.

Initialisation (``build_sharded_model``), three routes; `world` (a diffusers folder) makes the world expert
pretrained (CoF blocks then clone its final blocks):
  * ``"replicated"``: every rank builds the full model (``build_model``, the sequential rule: the debug and
    quickstart presets' values), loading the whole folder when given, then shards it (each rank keeps its
    slice). Needs the full fp32 model (plus the folder's tensors) once per rank (5B + CoF: ~34 GB).
  * ``"rank0"``: rank 0 builds the full model on the CPU (same values); the other ranks build on the meta
    device; after sharding, rank 0's weights are broadcast into the shards (DCP ``set_model_state_dict`` with
    ``broadcast_from_rank0``). Only one process ever holds the full model.
  * ``"sharded"`` (torchtitan's recipe; the default of every preset larger than ``debug``): meta device ->
    ``fully_shard`` -> ``to_empty`` -> each rank fills only its own rows of every parameter by the keyed rule
    (``mobilewam.model.init_rule``: random rows drawn chunk by chunk from (seed, name, chunk) generators;
    pretrained rows read from the safetensors files by ``get_slice``; clones copied from the source's local
    shard, which FSDP2 splits the same way). No process ever holds more than its shards plus one chunk or one
    tensor's rows. Bit-identical to ``build_model(cfg, seed=seed, rule="keyed")`` on any number of ranks.
With ``fill=False`` the sharded route leaves the weights uninitialised (a resume loads all of them).

Mixed precision: ``param_dtype`` bf16 with fp32 reductions on GPU (the paper's setting); fp32 on the CPU.
The sharded master weights and optimiser state stay fp32. ``cpu_offload`` keeps the shards (and the optimiser
step) on the host; it needs an accelerator for the compute.
"""
from __future__ import annotations

import warnings
from typing import Iterator

import torch
import torch.nn as nn
from torch.distributed.algorithms._checkpoint.checkpoint_wrapper import CheckpointImpl, checkpoint_wrapper
from torch.distributed.device_mesh import DeviceMesh
from torch.distributed.fsdp import CPUOffloadPolicy, MixedPrecisionPolicy, OffloadPolicy, fully_shard
from torch.distributed.tensor import DTensor, Shard

from mobilewam.config import ModelConfig
from mobilewam.model.mobilewam import MobileWAM, build_model

DTYPES = {"fp32": torch.float32, "float32": torch.float32, "bf16": torch.bfloat16, "bfloat16": torch.bfloat16}


def dtype_of(name: str | torch.dtype) -> torch.dtype:
    if isinstance(name, torch.dtype):
        return name
    if name not in DTYPES:
        raise ValueError(f"unknown dtype {name!r}; choose from {sorted(DTYPES)}")
    return DTYPES[name]


def block_lists(model: MobileWAM) -> Iterator[tuple[str, nn.ModuleList]]:
    """The ModuleLists whose entries are FSDP units (one transformer block / CoF step each)."""
    yield "world.blocks", model.world.blocks
    for g, ae in enumerate(model.action_experts):
        yield f"action_experts.{g}.blocks", ae.blocks
    if model.cof is not None:
        yield "cof.steps", model.cof.steps


# FSDP2 warns, at every forward, when a wrapped block returns a view (Linear outputs on 3-D inputs, the K/V head
# split), because an in-place op on such a view would skip the pre-backward hook. MobileWAM never modifies a
# block output in place (the FSDP equality tests would catch it), so this one message is filtered.
warnings.filterwarnings("ignore", message=r"FSDP2-wrapped module .* returned a view tensor")


def parallelize(model: MobileWAM, mesh: DeviceMesh, *, param_dtype: str | torch.dtype = "fp32",
                reduce_dtype: str | torch.dtype = "fp32", activation_checkpointing: bool = False,
                cpu_offload: bool = False, reshard_after_forward: bool = True, shard_blocks: bool = True) -> MobileWAM:
    """Shard `model` in place over the 1-D data-parallel `mesh` (see the module docstring); returns it.

    shard_blocks=False makes the root the only FSDP unit: parameters stay sharded at rest (ZeRO-3), but the
    whole model is all-gathered once per forward and once per backward and its gradients reduce-scattered once,
    instead of once per block. For tiny models on CPU (gloo), where every collective costs milliseconds
    whatever its size, this is the fast layout; large models need per-block units to bound peak memory."""
    if cpu_offload and mesh.device_type == "cpu":
        raise ValueError("cpu_offload moves shards to the host between uses; it needs a GPU mesh, not 'cpu'")
    mp = MixedPrecisionPolicy(param_dtype=dtype_of(param_dtype), reduce_dtype=dtype_of(reduce_dtype))
    offload = CPUOffloadPolicy(pin_memory=True) if cpu_offload else OffloadPolicy()
    kw = dict(mesh=mesh, mp_policy=mp, offload_policy=offload)
    for _, blocks in block_lists(model):
        for i in range(len(blocks)):
            if activation_checkpointing:
                blocks[i] = checkpoint_wrapper(blocks[i], checkpoint_impl=CheckpointImpl.NO_REENTRANT)
            if shard_blocks:
                fully_shard(blocks[i], reshard_after_forward=reshard_after_forward, **kw)
    fully_shard(model, reshard_after_forward=reshard_after_forward, **kw)
    return model


INIT_ROUTES = ("replicated", "rank0", "sharded")


def init_rule_of(route: str) -> str:
    """The init rule an unsharded build must use to equal the sharded `route` (see the module docstring)."""
    if route not in INIT_ROUTES:
        raise ValueError(f"init must be one of {INIT_ROUTES}, got {route!r}")
    return "keyed" if route == "sharded" else "sequential"


def shard_rows(name: str, p: torch.Tensor) -> tuple[torch.Tensor, int, int]:
    """The local shard of FSDP2 parameter `p` and the rows [start, end) of the full tensor it holds (FSDP2
    splits dim 0 like ``torch.chunk``: ceil(N / W) rows per rank, the last ranks possibly fewer or none)."""
    if not isinstance(p, DTensor):
        return p, 0, p.shape[0]
    if len(p.placements) != 1 or not isinstance(p.placements[0], Shard) or p.placements[0].dim != 0:
        raise RuntimeError(f"{name}: expected FSDP2's Shard(0) on a 1-D mesh, got {p.placements}")
    mesh = p.device_mesh
    n, world, rank = p.shape[0], mesh.size(), mesh.get_local_rank()
    per = -(-n // world)
    start = min(rank * per, n)
    end = min(start + per, n)
    local = p.to_local()
    if local.shape[0] != end - start:
        raise RuntimeError(f"{name}: local shard has {local.shape[0]} rows, expected {end - start} ({start}:{end})")
    return local, start, end


def build_sharded_model(cfg: ModelConfig, mesh: DeviceMesh, *, seed: int = 0, init: str = "replicated",
                        world: str | None = None, fill: bool = True, chunk_elems: int | None = None,
                        **parallel_kw) -> MobileWAM:
    """Build, initialise (as ``build_model(cfg, seed=seed, rule=init_rule_of(init))``) and shard MobileWAM."""
    from mobilewam.model import init_rule
    from mobilewam.weights import WanFolder, load_world_state

    init_rule_of(init)  # validates
    device = torch.device(mesh.device_type, torch.cuda.current_device()) if mesh.device_type == "cuda" \
        else torch.device(mesh.device_type)
    if init == "replicated":
        state = load_world_state(world) if world else None
        model = build_model(cfg, device=device, seed=seed, world_state=state)
        del state
        return parallelize(model, mesh, **parallel_kw)
    from torch.distributed.checkpoint.state_dict import StateDictOptions, set_model_state_dict

    rank = mesh.get_rank()
    full = {}
    if init == "rank0" and rank == 0:
        full = build_model(cfg, device="cpu", seed=seed, world_state=load_world_state(world) if world else None
                           ).state_dict()
    with torch.device("meta"):
        model = MobileWAM(cfg)
    parallelize(model, mesh, **parallel_kw)
    model.to_empty(device="cpu" if parallel_kw.get("cpu_offload") else device)
    model.world.rope.reset_buffers()  # non-persistent buffers are not in the state dict
    if init == "rank0":
        set_model_state_dict(model, full, options=StateDictOptions(full_state_dict=True, broadcast_from_rank0=True))
    elif fill:
        init_rule.apply_plan(model, seed, source=WanFolder(world) if world else None, local=shard_rows,
                             chunk_elems=chunk_elems or init_rule.CHUNK_ELEMS)
    return model


def local_numel(model: nn.Module) -> tuple[int, int]:
    """(elements this rank stores, elements of the full model) over all parameters."""
    local = total = 0
    for p in model.parameters():
        total += p.numel()
        local += p.to_local().numel() if hasattr(p, "to_local") else p.numel()
    return local, total
