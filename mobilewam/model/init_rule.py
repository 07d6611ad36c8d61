"""The keyed initialisation rule: every parameter's value depends only on (seed, its name), never on the order
in which parameters are initialised or on how they are split, so each data-parallel rank can fill just its own
shard and the gathered model equals the one-process build bit for bit, on any number of ranks.

``plan(model)`` says, per parameter (canonical name: activation-checkpoint wrappers stripped), how it starts:
  * ``uniform(b)`` / ``normal(std)`` / ``const(v)``: random or constant, with the same distributions as the
    sequential ``MobileWAM.init_weights`` (Linear / Conv3d: kaiming-uniform bound 1/sqrt(fan_in); action expert and
    CoF fusion: xavier-uniform, zero biases; adaLN tables normal(0, D^-1/2); ...);
  * ``clone(src)``: a copy of another parameter's final value (MoE experts = the dense FFN ``experts.0``, CoF
    blocks = the final backbone blocks, CoF heads = the world head);
  * ``pretrained(key)``: the world expert's tensor ``key`` of a diffusers folder (when a source is given);
  * ``perturb(src, scale)``: ``action.expert_perturb`` > 0: expert e's output projection = the dense clone source
    + (P_e - mean_j P_j) x scale, P_j keyed normal draws ("NAME#perturb"), scale = expert_perturb x the dense
    weight's std (bound / sqrt(3)): the zero-sum perturbation of ``MobileMoE.init_from_dense``, row by row.
Random tensors are generated in fixed row chunks of dim 0 (about ``CHUNK_ELEMS`` elements each), chunk c of
parameter n drawn from its own CPU generator seeded by sha256(seed, n, c): a rank that owns rows [a, b) draws only
the chunks overlapping them (one chunk of memory at a time), whatever the number of ranks.

``apply_plan(model, seed, source=..., local=...)`` fills the parameters; ``local(name, param)`` returns the tensor
to write and the rows [start, end) of the full parameter it holds (the whole tensor for a plain module; the rank's
shard for FSDP2, see ``mobilewam.parallelize``). Model code stays free of torch.distributed.
"""
from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from typing import Callable, Protocol

import torch
import torch.nn as nn

CHUNK_ELEMS = 1 << 20  # part of the rule: changing it changes every random value
WRAPPER = "_checkpoint_wrapped_module."


@dataclass(frozen=True)
class Spec:
    kind: str  # uniform | normal | const | clone | pretrained | perturb
    value: float = 0.0  # uniform bound, normal std, the constant, or the perturbation's std
    src: str | None = None  # clone / perturb: source parameter name; pretrained: the folder's key
    expert: int = 0  # perturb: this expert's index among `experts`
    experts: int = 0  # perturb: the number of experts sharing the zero-sum perturbation
    base: "Spec | None" = None  # perturb: the dense clone source's own rule (drawn under the name `src`)


class RowSource(Protocol):
    """Where pretrained world-expert tensors come from (``mobilewam.weights.WanFolder``, ``StateSource``)."""

    def shapes(self) -> dict[str, tuple[int, ...]]: ...

    def rows(self, key: str, start: int, end: int) -> torch.Tensor: ...


class StateSource:
    """A full in-memory world state dict (diffusers keys) as a ``RowSource``."""

    def __init__(self, state: dict[str, torch.Tensor]):
        self.state = state

    def shapes(self) -> dict[str, tuple[int, ...]]:
        return {k: tuple(v.shape) for k, v in self.state.items()}

    def rows(self, key: str, start: int, end: int) -> torch.Tensor:
        return self.state[key][start:end]


def canonical(name: str) -> str:
    """The parameter / module name without activation-checkpoint wrappers."""
    return name.replace(WRAPPER, "").removesuffix("." + WRAPPER[:-1])


def _fans(shape: tuple[int, ...]) -> tuple[int, int]:
    receptive = math.prod(shape[2:]) if len(shape) > 2 else 1
    return shape[1] * receptive, shape[0] * receptive


def plan(model: nn.Module, pretrained: bool = False) -> dict[str, Spec]:
    """Per-parameter init of a ``MobileWAM`` (canonical names); see the module docstring. Mirrors
    ``MobileWAM.init_weights`` rule for rule (``tests/unit/test_init_rule.py`` compares the two)."""
    from mobilewam.model.action import ActionExpert, MobileMoE
    from mobilewam.model.cof import TransformerStep

    specs: dict[str, Spec] = {}
    mods = {canonical(n): m for n, m in model.named_modules()}
    shape = {canonical(n): tuple(p.shape) for n, p in model.named_parameters()}

    def linear(prefix: str, xavier: bool) -> None:
        w = shape[f"{prefix}.weight"]
        fan_in, fan_out = _fans(w)
        if xavier:
            specs[f"{prefix}.weight"] = Spec("uniform", math.sqrt(6.0 / (fan_in + fan_out)))
        else:
            specs[f"{prefix}.weight"] = Spec("uniform", 1.0 / math.sqrt(fan_in))
        if f"{prefix}.bias" in shape:
            specs[f"{prefix}.bias"] = Spec("const", 0.0) if xavier else Spec("uniform", 1.0 / math.sqrt(fan_in))

    def table(name: str) -> None:  # adaLN modulation tables (1, n, D)
        specs[name] = Spec("normal", shape[name][-1] ** -0.5)

    # defaults (what reset_parameters gives), then the module-specific rules override them
    for name, m in mods.items():
        p = f"{name}." if name else ""
        if isinstance(m, (nn.Linear, nn.Conv3d)):
            linear(p[:-1], xavier=False)
        elif isinstance(m, (nn.LayerNorm, nn.RMSNorm)) and m.weight is not None:
            specs[f"{p}weight"] = Spec("const", 1.0)
            if getattr(m, "bias", None) is not None:
                specs[f"{p}bias"] = Spec("const", 0.0)
    for name in shape:
        if name.startswith("world.") and name.endswith("scale_shift_table"):
            table(name)
    for name, m in mods.items():
        if isinstance(m, ActionExpert):
            for sub, sm in m.named_modules():
                if isinstance(sm, nn.Linear):
                    linear(f"{name}.{canonical(sub)}", xavier=True)
            specs[f"{name}.pos_embed"] = Spec("normal", 0.02)
            table(f"{name}.scale_shift_table")
            specs[f"{name}.proj_out.weight"] = Spec("const", 0.0)
            for i in range(len(m.blocks)):
                table(f"{name}.blocks.{i}.scale_shift_table")
        elif isinstance(m, MobileMoE):
            for k in shape:
                if k.startswith(f"{name}.experts.") and not k.startswith(f"{name}.experts.0."):
                    rest = k[len(f"{name}.experts."):].split(".", 1)[1]
                    specs[k] = Spec("clone", src=f"{name}.experts.0.{rest}")
            specs[f"{name}.router.weight"] = specs[f"{name}.router.bias"] = Spec("const", 0.0)
    for name, m in mods.items():
        if isinstance(m, ActionExpert) and m.expert_perturb > 0:
            for sub, sm in m.named_modules():
                if isinstance(sm, MobileMoE):
                    _perturb_specs(specs, f"{name}.{canonical(sub)}", len(sm.experts), m.expert_perturb)
    cof = mods.get("cof")
    if cof is not None:
        L = len(mods["world.blocks"])
        for sub, sm in cof.fusion.named_modules():
            if isinstance(sm, nn.Linear):
                linear(f"cof.fusion.{sub}", xavier=True)
        for k in range(len(cof.steps)):
            step = mods[f"cof.steps.{k}"]  # the wrapped module, under activation checkpointing
            if isinstance(step, TransformerStep):
                n = len(step.blocks)
                for key in shape:
                    pre = f"cof.steps.{k}.blocks."
                    if key.startswith(pre):
                        j, rest = key[len(pre):].split(".", 1)
                        specs[key] = Spec("clone", src=f"world.blocks.{L - n + int(j)}.{rest}")
            else:
                for sub, sm in step.net.named_modules():
                    if isinstance(sm, nn.Linear):
                        linear(f"cof.steps.{k}.net.{sub}", xavier=True)
            for leaf in ("proj_out.weight", "proj_out.bias", "scale_shift_table"):
                specs[f"cof.steps.{k}.head.{leaf}"] = Spec("clone", src=f"world.{leaf}")
    if pretrained:
        for name in shape:
            if name.startswith("world."):
                specs[name] = Spec("pretrained", src=name[len("world."):])
    missing = sorted(set(shape) - set(specs))
    if missing:
        raise RuntimeError(f"init rule has no entry for parameters {missing[:5]} (add them to init_rule.plan)")
    return {k: specs[k] for k in shape}


def _perturb_specs(specs: dict[str, Spec], moe: str, experts: int, perturb: float) -> None:
    """The MoE `moe`'s experts' output projections (``net.2``): zero-sum perturbations of the dense clone."""
    bound = specs[f"{moe}.experts.0.net.2.weight"].value  # xavier-uniform: std = bound / sqrt(3)
    for leaf in ("weight", "bias"):
        src = f"{moe}.experts.0.net.2.{leaf}"
        base = specs[src]
        for e in range(experts):
            specs[f"{moe}.experts.{e}.net.2.{leaf}"] = Spec("perturb", perturb * bound / math.sqrt(3), src=src,
                                                            expert=e, experts=experts, base=base)


def _perturbation(spec: Spec, name: str, shape: tuple[int, ...], start: int, end: int, seed: int,
                  chunk_elems: int) -> torch.Tensor:
    """Rows [start, end) of expert `spec.expert`'s zero-sum perturbation (its siblings' draws are keyed by
    their own names, so every rank computes the same mean over the experts for its rows)."""
    own = f".experts.{spec.expert}."
    draws = [random_rows(Spec("normal", 1.0), name.replace(own, f".experts.{j}.") + "#perturb", shape, start, end,
                         seed, chunk_elems) for j in range(spec.experts)]
    d = torch.stack(draws)  # (E, rows, ...)
    return (d[spec.expert] - d.mean(dim=0)) * spec.value


def chunk_seed(seed: int, name: str, chunk: int) -> int:
    digest = hashlib.sha256(f"mobilewam-init:{int(seed)}:{name}:{chunk}".encode()).digest()
    return int.from_bytes(digest[:8], "little") & ((1 << 63) - 1)


def random_rows(spec: Spec, name: str, shape: tuple[int, ...], start: int, end: int, seed: int,
                chunk_elems: int = CHUNK_ELEMS) -> torch.Tensor:
    """Rows [start, end) of parameter `name`'s random initial value (float32, CPU): (end - start, *shape[1:])."""
    row = math.prod(shape[1:])
    per = max(1, chunk_elems // max(row, 1))  # rows per chunk: a function of the shape only
    out = torch.empty((end - start) * row)
    for c in range(start // per, -(-end // per)):
        r0, r1 = c * per, min((c + 1) * per, shape[0])
        g = torch.Generator().manual_seed(chunk_seed(seed, name, c))
        t = torch.empty((r1 - r0) * row)
        if spec.kind == "uniform":
            t.uniform_(-spec.value, spec.value, generator=g)
        elif spec.kind == "normal":
            t.normal_(0.0, spec.value, generator=g)
        else:
            raise ValueError(f"{name}: {spec.kind} is not a random init")
        a, b = max(r0, start), min(r1, end)
        out[(a - start) * row:(b - start) * row] = t[(a - r0) * row:(b - r0) * row]
    return out.view(end - start, *shape[1:])


Local = Callable[[str, torch.Tensor], tuple[torch.Tensor, int, int]]


def whole(name: str, p: torch.Tensor) -> tuple[torch.Tensor, int, int]:
    return p, 0, p.shape[0]


def check_source(model: nn.Module, source: RowSource) -> None:
    """The source's keys and shapes equal the world expert's (diffusers' ignored keys already dropped)."""
    want = {canonical(n)[len("world."):]: tuple(p.shape) for n, p in model.named_parameters()
            if canonical(n).startswith("world.")}
    got = source.shapes()
    missing, unexpected = sorted(set(want) - set(got)), sorted(set(got) - set(want))
    if missing or unexpected:
        raise ValueError(f"world-expert weights do not fit the model: missing {missing[:5]}, unexpected "
                         f"{unexpected[:5]}")
    bad = [f"{k}: {got[k]} vs model {want[k]}" for k in sorted(want) if got[k] != want[k]]
    if bad:
        raise ValueError(f"world-expert weight shapes differ from the model: {bad[:3]}")


@torch.no_grad()
def apply_plan(model: nn.Module, seed: int, *, source: RowSource | None = None, local: Local = whole,
               chunk_elems: int = CHUNK_ELEMS) -> None:
    """Fill every parameter of `model` by ``plan`` (see the module docstring). Clone sources first."""
    specs = plan(model, pretrained=source is not None)
    if source is not None:
        check_source(model, source)
    params = {canonical(n): p for n, p in model.named_parameters()}
    order = [n for n in params if specs[n].kind != "clone"] + [n for n in params if specs[n].kind == "clone"]
    for name in order:
        spec, p = specs[name], params[name]
        dst, start, end = local(name, p)
        if end <= start:
            continue
        if spec.kind == "clone":
            src, s0, s1 = local(spec.src, params[spec.src])
            if (s0, s1) != (start, end) or src.shape != dst.shape:
                raise RuntimeError(f"{name}: clone source {spec.src} is split differently ({s0}:{s1} vs {start}:{end})")
            dst.copy_(src)
        elif spec.kind == "perturb":  # the dense clone's rows (drawn again: no order between the experts)
            shape, b = tuple(p.shape), spec.base
            if b.kind == "const":
                base = torch.full((end - start, *shape[1:]), b.value)
            else:
                base = random_rows(b, spec.src, shape, start, end, seed, chunk_elems)
            dst.copy_(base + _perturbation(spec, name, shape, start, end, seed, chunk_elems))
        elif spec.kind == "pretrained":
            dst.copy_(source.rows(spec.src, start, end))
        elif spec.kind == "const":
            dst.fill_(spec.value)
        else:
            dst.copy_(random_rows(spec, name, tuple(p.shape), start, end, seed, chunk_elems))
