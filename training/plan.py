"""Memory plan of a training run, per GPU: ``mobilewam train --plan --config paper --workers 8 --gpu-mem 80``.

Counted from the meta-device model (no weights, no data): every parameter's shape, grouped into the FSDP units
of ``mobilewam.parallelize`` (one per world block, action block and CoF step; the root holds the rest).
Per GPU, with W data-parallel ranks (FSDP2 shards every tensor on dim 0, padded to a multiple of W):

  parameters    fp32 master shards                                  4 B x shard
  gradients     fp32 gradient shards (reduce-scattered)             4 B x shard
  optimiser     AdamW exp_avg + exp_avg_sq, fp32                    8 B x shard
  all-gather    unsharded parameters in param_dtype: the root (never resharded after forward), the running unit
                and the prefetched next one(s) (``parallel.prefetch``); in backward also the running unit's unsharded gradients
                (param_dtype) and their reduce-scatter copy (reduce_dtype). Without resharding after forward
                (``parallel.reshard_after_forward=false``) every unit stays gathered from forward to backward;
                with ``parallel.shard_blocks=false`` the root is the one unit (the whole model).
  activations   per micro-batch: bytes per token from ``ACTIVATION_COEFFS`` (below) times the token counts of
                the window spec (video tokens ``(1 + n_future) x tokens_per_frame``, context ``text_len + 1``,
                action tokens), summed over the blocks; with activation checkpointing only every unit's inputs
                stay, plus one unit recomputed in backward.
  init          the initialisation's own peak before step 1, by ``parallel.init`` (``mobilewam.parallelize``):
                ``sharded`` (the default) holds the fp32 shards plus one init chunk; ``rank0`` the shards on the
                GPU (rank 0's full fp32 model stays on the host); ``replicated`` the full fp32 model on every GPU
                plus its shards while it is sharded. Training must fit after it, and it must fit on its own.
  cpu_offload   (``parallel.cpu_offload``, FSDP2's ``CPUOffloadPolicy``; W > 1) the fp32 parameter, gradient and
                AdamW shards live in pinned host memory (the ``host`` line, not in the GPU total) and the optimiser
                steps on the CPU; the GPU holds the all-gather buffers, plus the fp32 shards of the running and
                prefetched units copied in for their all-gather and the running unit's reduce-scattered gradient
                shard on its way out; every init route fills host shards (``replicated`` still builds the full
                model on the GPU first; ``rank0`` broadcasts one tensor at a time through it).
  reserve       CUDA context, NCCL buffers and caching-allocator fragmentation: ``RESERVE_GIB`` + ``FRAGMENTATION``
                of the rest (assumed, not measured: no GPU here; ``benchmarks/gpu_check.sh`` measures the real peak).

One process without a process group (W = 1 under ``training.loop``) trains a plain module: full fp32
parameters, gradients and optimiser state, no all-gather buffers (bf16 compute through autocast).

``ACTIVATION_COEFFS`` are bytes per token x width, measured on this project's CPU (``benchmarks/bench_plan.py``:
peak tensor bytes of one forward + backward, ``training.memory_probe.LiveBytes``) over small variants of the
``debug`` preset and fitted by least squares; the same script checks the plan against measured CPU peaks of
whole presets. The activations a GPU keeps are the same tensors (flash attention saves out + log-sum-exp on both),
so the coefficients carry over; the GPU check compares them with ``torch.cuda.max_memory_allocated``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

from mobilewam.config import ModelConfig
from training.config import INIT_ROUTES

GIB = 2**30
DTYPE_BYTES = {"fp32": 4, "bf16": 2}
RESERVE_GIB = 2.0  # CUDA context (~0.5 GiB) + NCCL communicators and buffers (~1 GiB) + slack
FRAGMENTATION = 0.05  # caching-allocator overhead on top of what tensors hold

# Bytes per (token x width) of each activation feature (see activation_features), per compute dtype. Fitted by
# benchmarks/bench_plan.py on the CPU; stated in README "Memory plan" with the fit's residuals.
ACTIVATION_COEFFS: dict[str, dict[str, float]] = {
    "fp32": {"tok_width": 85.94, "tok_ffn": 7.58, "ctx_width": 13.38, "kv_cat": 19.76, "outside": 18.57,
             "transient": 0.0, "transient_ac": 0.0},
    "bf16": {"tok_width": 66.68, "tok_ffn": 4.04, "ctx_width": 10.00, "kv_cat": 6.45, "outside": 14.58,
             "transient": 0.0, "transient_ac": 0.0},
}
FEATURES = ("tok_width", "tok_ffn", "ctx_width", "kv_cat", "outside")


# ------------------------------------------------------------------------------------- counts (meta device)
@dataclass
class Unit:
    """One FSDP unit: its name, its parameter shapes, and the activation features of one sample through it."""

    name: str
    shapes: list[tuple[int, ...]]
    features: dict[str, float] = field(default_factory=dict)  # per sample, no checkpointing
    ac_inputs: float = 0.0  # per sample: elements x width kept as checkpoint inputs (with checkpointing)

    @property
    def numel(self) -> int:
        return sum(math.prod(s) for s in self.shapes)

    def shard_numel(self, world: int) -> int:
        """Elements one rank holds: FSDP2 pads dim 0 to a multiple of the world size."""
        return sum(math.ceil(s[0] / world) * math.prod(s[1:]) if s else 1 for s in self.shapes)


def fsdp_units(cfg: ModelConfig) -> tuple[Unit, list[Unit]]:
    """(root, block units) of ``cfg``'s training model, from the meta device, with per-sample features."""
    import torch

    from mobilewam.model.mobilewam import MobileWAM
    from mobilewam.parallelize import block_lists

    with torch.device("meta"):
        model = MobileWAM(cfg)
    units, seen = [], set()
    for name, blocks in block_lists(model):
        for i, blk in enumerate(blocks):
            ps = list(blk.parameters())
            seen |= {id(p) for p in ps}
            units.append(Unit(f"{name}.{i}", [tuple(p.shape) for p in ps]))
    root = Unit("root", [tuple(p.shape) for p in model.parameters() if id(p) not in seen])
    feats = unit_features(cfg)
    for u in units:
        u.features, u.ac_inputs = feats[u.name.rsplit(".", 1)[0]]
    root.features, root.ac_inputs = feats["root"]
    return root, units


def tokens(cfg: ModelConfig) -> dict[str, int]:
    """Token counts of one training sample (the window spec): current frame, video, context, actions."""
    use_video = cfg.video_loss and cfg.n_future > 0
    Lc = cfg.tokens_per_frame
    return {"current": Lc, "video": (1 + (cfg.n_future if use_video else 0)) * Lc, "context": cfg.text_len + 1,
            "actions": cfg.action_tokens}


def unit_features(cfg: ModelConfig) -> dict[str, tuple[dict[str, float], float]]:
    """Per kind of unit (``world.blocks``, ``action_experts.G.blocks``, ``cof.steps``, ``root``): the activation
    features of ONE unit for one sample, and its checkpoint inputs (elements x 1, width included).

      tok_width  tokens x width of the unit's own tokens      tok_ffn  tokens x FFN width (x experts)
      ctx_width  context tokens x world width (cross-attention K/V of every block)
      kv_cat     current-frame tokens x world width (an action block's joint-attention K/V)
      outside    tokens x width outside every block (embeddings, context, heads, CoF fusion)
    """
    t = tokens(cfg)
    w, a = cfg.world, cfg.action
    D, F, Lc, Tv, C, Na = w.dim, w.ffn_dim, t["current"], t["video"], t["context"], t["actions"]
    E = a.num_experts if a.moe else 1
    zero = dict.fromkeys(FEATURES, 0.0)
    out = {"world.blocks": ({**zero, "tok_width": Tv * D, "tok_ffn": Tv * F, "ctx_width": C * D},
                            (Tv + 2 * Lc) * D)}  # checkpoint inputs: its tokens; the K/V it hands the action block
    groups = 1 if a.experts_layout == "single" else 2
    for g in range(groups):
        out[f"action_experts.{g}.blocks"] = ({**zero, "tok_width": Na * a.dim, "tok_ffn": Na * a.ffn_dim * E,
                                              "ctx_width": C * D, "kv_cat": (Lc + Na) * D}, Na * a.dim)
    n_taps = 0
    if cfg.cof.enabled:
        n_taps = cfg.cof.num_taps if cfg.cof.tap_layers is None else len(cfg.cof.tap_layers)
        if cfg.cof.style == "mlp":
            f = {**zero, "tok_width": Lc * 4 * D, "tok_ffn": 0.0}
        else:  # blocks_per_module Wan blocks over [belief | noisy latent], context + observation tokens
            bpm = cfg.cof.blocks_per_module
            f = {**zero, "tok_width": bpm * 2 * Lc * D, "tok_ffn": bpm * 2 * Lc * F, "ctx_width": bpm * (C + Lc) * D}
        out["cof.steps"] = (f, 2 * Lc * D)
    outside = (Tv + C + (n_taps + 2) * Lc) * D + cfg.text_len * w.text_dim
    out["root"] = ({**zero, "outside": float(outside)}, float(outside))
    return out


# ----------------------------------------------------------------------------------------------- activations
def unit_bytes(features: dict[str, float], coeffs: dict[str, float]) -> float:
    return sum(coeffs[k] * features.get(k, 0.0) for k in FEATURES)


@dataclass
class Activations:
    saved: float  # bytes per sample kept from forward to backward
    transient: float  # bytes per sample that exist only while one unit runs backward (recompute included)
    per_unit: list[float]  # bytes per sample of each unit in forward order, no checkpointing (root last)

    def peak(self, micro_batch: int) -> float:
        return micro_batch * (self.saved + self.transient)


def activation_bytes(root: Unit, units: list[Unit], dtype: str, checkpointing: bool) -> Activations:
    """Per-sample activation bytes of the training forward + backward (see the module docstring)."""
    c = ACTIVATION_COEFFS[dtype]
    per_unit = [unit_bytes(u.features, c) for u in units] + [unit_bytes(root.features, c)]
    largest = max(per_unit[:-1], default=0.0)
    if not checkpointing:
        return Activations(sum(per_unit), c["transient"] * largest, per_unit)
    elem = DTYPE_BYTES[dtype]
    saved = elem * sum(u.ac_inputs for u in units) + per_unit[-1]  # unit inputs + everything outside the units
    return Activations(saved, (1 + c["transient_ac"]) * largest, per_unit)  # one unit recomputed + its backward


# -------------------------------------------------------------------------------------------------- the plan
@dataclass
class PlanInput:
    model: ModelConfig
    workers: int = 1
    micro_batch: int = 1
    param_dtype: str = "bf16"
    reduce_dtype: str = "fp32"
    activation_checkpointing: bool = True
    reshard_after_forward: bool = True
    shard_blocks: bool = True
    prefetch: int = 0  # explicit prefetch depth (0: FSDP2's default, one unit ahead)
    optimizer: bool = True  # AdamW state resident (False: forward + backward only)
    gpu_mem_gib: float = 80.0
    global_batch: int | None = None  # for the largest micro-batch that also splits the global batch
    init: str = "sharded"  # parallel.init: sharded | replicated | rank0 (its peak before step 1)
    cpu_offload: bool = False  # parallel.cpu_offload: fp32 shards + AdamW state in host memory (W > 1)

    def __post_init__(self):
        if self.workers < 1 or self.micro_batch < 1 or self.gpu_mem_gib <= 0:
            raise ValueError("workers >= 1, micro_batch >= 1 and gpu_mem_gib > 0 are required")
        for name in ("param_dtype", "reduce_dtype"):
            if getattr(self, name) not in DTYPE_BYTES:
                raise ValueError(f"{name} must be one of {sorted(DTYPE_BYTES)}, got {getattr(self, name)!r}")
        if self.init not in INIT_ROUTES:
            raise ValueError(f"init must be one of {INIT_ROUTES}, got {self.init!r}")

    @classmethod
    def from_train_config(cls, cfg, gpu_mem_gib: float = 80.0, workers: int | None = None) -> "PlanInput":
        p = cfg.parallel
        return cls(cfg.model, workers or p.workers, cfg.data.micro_batch, p.param_dtype, p.reduce_dtype,
                   p.activation_checkpointing, p.reshard_after_forward, p.shard_blocks, p.prefetch, True,
                   gpu_mem_gib, cfg.data.global_batch, p.init, p.cpu_offload)


@dataclass
class MemoryPlan:
    inp: PlanInput
    params: int  # elements of the whole training model
    rows: dict[str, float]  # bytes per GPU: parameters, gradients, optimiser, all-gather, activations
    activations_no_ac: float  # bytes per GPU at this micro-batch without checkpointing
    activations_ac: float  # ... with checkpointing
    per_sample: float  # activation bytes per extra sample (the chosen checkpointing)
    total: float  # predicted peak tensor bytes (rows summed)
    usable: float  # GPU memory minus the reserve
    max_micro_batch: int  # largest micro-batch that fits (0: not even one sample)
    max_micro_batch_valid: int | None  # ... that also splits global_batch over the workers
    units: int
    largest_unit: tuple[str, int]
    init_peak: float = 0.0  # bytes per GPU while parallel.init runs (before step 1; init_bytes)
    host: float = 0.0  # pinned host bytes per rank under cpu_offload (the shards and AdamW state)

    @property
    def fits(self) -> bool:
        return max(self.total, self.init_peak) <= self.usable

    def to_dict(self) -> dict:
        from mobilewam.settings import to_dict

        d = {k: v for k, v in self.__dict__.items() if k != "inp"}
        d["inp"] = {**{k: v for k, v in self.inp.__dict__.items() if k != "model"}, "model": self.inp.model.name}
        d["model_config"] = to_dict(self.inp.model)
        d["fits"] = self.fits
        return d


def static_bytes(inp: PlanInput, root: Unit, units: list[Unit]) -> dict[str, float]:
    """Parameters, gradients, optimiser state and all-gather buffers per GPU (no activations)."""
    W, pb, rb = inp.workers, DTYPE_BYTES[inp.param_dtype], DTYPE_BYTES[inp.reduce_dtype]
    everything = [root] + units
    total = sum(u.numel for u in everything)
    if W == 1:  # a plain module (training.loop builds no FSDP without a process group)
        autocast = total * pb if inp.param_dtype != "fp32" else 0  # autocast's casted weight cache
        return {"parameters": 4 * total, "gradients": 4 * total, "optimiser": 8 * total if inp.optimizer else 0,
                "all-gather": autocast}
    shard = sum(u.shard_numel(W) for u in everything)
    ahead = max(1, inp.prefetch)
    if not inp.shard_blocks:  # one unit: the whole model gathered, its gradients reduce-scattered at once
        gather = pb * total + (pb + rb) * total
        moving = shard  # under cpu_offload: the whole (single unit's) shard copied in, its gradient shard out
    else:
        biggest = max((u.numel for u in units), default=0)
        if inp.reshard_after_forward:  # root + running unit + prefetched unit(s); in backward its grads + RS copy
            gather = pb * (root.numel + (1 + ahead) * biggest) + (pb + rb) * max(biggest, root.numel)
        else:  # every unit stays gathered from its forward to its backward
            gather = pb * total + (pb + rb) * max(biggest, root.numel)
        big_shard = max((u.shard_numel(W) for u in units), default=0)
        moving = root.shard_numel(W) + (1 + ahead) * big_shard
    if inp.cpu_offload:  # the shards stay on the host; the units being gathered copy theirs in (fp32), the
        # running unit's reduce-scattered gradient shard (reduce_dtype) waits on the GPU for its copy out
        return {"parameters": 4 * moving, "gradients": rb * moving, "optimiser": 0, "all-gather": gather}
    return {"parameters": 4 * shard, "gradients": 4 * shard, "optimiser": 8 * shard if inp.optimizer else 0,
            "all-gather": gather}


def host_bytes(inp: PlanInput, root: Unit, units: list[Unit]) -> float:
    """Pinned host bytes per rank under ``cpu_offload`` (fp32 parameter + gradient shards, AdamW state)."""
    if not inp.cpu_offload or inp.workers == 1:
        return 0.0
    shard = sum(u.shard_numel(inp.workers) for u in [root] + units)
    return (16.0 if inp.optimizer else 8.0) * shard


def init_bytes(inp: PlanInput, root: Unit, units: list[Unit]) -> float:
    """Peak bytes per GPU of the initialisation route (module docstring, "init"), fp32 weights."""
    everything = [root] + units
    total = sum(u.numel for u in everything)
    if inp.workers == 1:  # a plain module, built whole on the GPU
        return 4.0 * total
    shard = sum(u.shard_numel(inp.workers) for u in everything)
    if inp.cpu_offload:  # shards filled on the host (parallelize.build_sharded_model: to_empty("cpu"))
        if inp.init == "replicated":  # the full model is built on the GPU before it is sharded out to the host
            return 4.0 * total
        if inp.init == "rank0":  # the full state broadcast tensor by tensor through the GPU
            return 4.0 * max((max((math.prod(s) for s in u.shapes), default=0) for u in everything), default=0)
        return 0.0
    if inp.init == "replicated":
        return 4.0 * (total + shard)
    if inp.init == "rank0":
        return 4.0 * shard
    from mobilewam.model.init_rule import CHUNK_ELEMS  # the sharded route draws one chunk at a time

    return 4.0 * (shard + CHUNK_ELEMS)


def make_plan(inp: PlanInput) -> MemoryPlan:
    root, units = fsdp_units(inp.model)
    rows = static_bytes(inp, root, units)
    act = {ac: activation_bytes(root, units, inp.param_dtype, ac) for ac in (False, True)}
    chosen = act[inp.activation_checkpointing]
    rows["activations"] = chosen.peak(inp.micro_batch)
    allocated = sum(rows.values())
    usable = inp.gpu_mem_gib * GIB - RESERVE_GIB * GIB
    total = allocated * (1 + FRAGMENTATION)
    per = chosen.saved + chosen.transient
    static = sum(v for k, v in rows.items() if k != "activations")
    room = usable / (1 + FRAGMENTATION) - static
    max_mb = max(0, int(room // per)) if per > 0 else 0
    valid = None
    if inp.global_batch:
        ok = [m for m in range(1, max_mb + 1) if inp.global_batch % (m * inp.workers) == 0]
        valid = max(ok) if ok else 0
    big = max(units, key=lambda u: u.numel) if units else root
    return MemoryPlan(inp, sum(u.numel for u in [root] + units), rows, act[False].peak(inp.micro_batch),
                      act[True].peak(inp.micro_batch), per, total, usable, max_mb, valid, len(units) + 1,
                      (big.name, big.numel), init_bytes(inp, root, units), host_bytes(inp, root, units))


def format_plan(plan: MemoryPlan) -> str:
    i = plan.inp
    g = lambda b: f"{b / GIB:8.2f}"  # noqa: E731
    lines = [f"memory plan: model {i.model.name} ({plan.params / 1e9:.2f} B parameters, {plan.units} FSDP units, "
             f"largest {plan.largest_unit[0]} {plan.largest_unit[1] / 1e6:.0f} M), {i.workers} GPU(s) x "
             f"{i.gpu_mem_gib:g} GiB, micro-batch {i.micro_batch}, params {i.param_dtype} / reduce {i.reduce_dtype}, "
             f"activation checkpointing {'on' if i.activation_checkpointing else 'off'}, reshard after forward "
             f"{i.reshard_after_forward}, per-block units {i.shard_blocks}"
             + (f", cpu_offload {i.cpu_offload}" if i.cpu_offload else ""),
             f"tokens per sample: {tokens(i.model)}", "", "| per GPU | GiB |", "|---|---:|"]
    for k, v in plan.rows.items():
        lines.append(f"| {k} | {g(v)} |")
    lines += [f"| (activations without checkpointing) | {g(plan.activations_no_ac)} |",
              f"| (activations with checkpointing) | {g(plan.activations_ac)} |",
              f"| total (+{FRAGMENTATION:.0%} fragmentation) | {g(plan.total)} |",
              f"| init peak before step 1 (parallel.init={i.init}) | {g(plan.init_peak)} |",
              f"| usable ({i.gpu_mem_gib:g} GiB - {RESERVE_GIB:g} GiB reserve) | {g(plan.usable)} |"]
    if i.cpu_offload:
        lines.append(f"| host (pinned, per rank: fp32 shards + AdamW; cpu_offload) | {g(plan.host)} |")
        if i.workers == 1:
            lines.append("cpu_offload: the plan counts 1 worker as one process without a process group (a plain "
                         "module, which cpu_offload does not touch)")
    lines += ["",
              f"fits: {'YES' if plan.fits else 'NO'}; largest micro-batch that fits: {plan.max_micro_batch}"
              + (f" ({plan.max_micro_batch_valid} also splits global batch {i.global_batch} over {i.workers} workers)"
                 if plan.max_micro_batch_valid is not None else ""),
              f"activations: {plan.per_sample / GIB:.3f} GiB per sample (bytes per token calibrated on the CPU, "
              f"training.plan.ACTIVATION_COEFFS)"]
    return "\n".join(lines)
