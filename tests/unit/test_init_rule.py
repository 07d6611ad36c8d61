"""The keyed init rule (mobilewam.model.init_rule): any rows of a parameter are the same slice of the same full
tensor whatever the split; and it mirrors the sequential ``init_weights`` rule for rule (same constants, same
clones, same distributions), so a sharded run starts like a replicated one, only with other random draws."""
import math

import pytest
import torch

from mobilewam.config import apply_ablation, get_preset
from mobilewam.model.init_rule import Spec, plan, random_rows
from mobilewam.model.mobilewam import build_model


@pytest.mark.parametrize("chunk", [7, 64, 1 << 20])
def test_rows_are_slices_of_one_full_tensor(chunk):
    shape = (37, 5, 3)
    spec = Spec("uniform", 0.5)
    full = random_rows(spec, "a.weight", shape, 0, shape[0], seed=1, chunk_elems=chunk)
    for world in (2, 3, 5):
        per = math.ceil(shape[0] / world)
        parts = [random_rows(spec, "a.weight", shape, min(r * per, 37), min((r + 1) * per, 37), 1, chunk)
                 for r in range(world)]
        assert torch.equal(torch.cat(parts), full)
    assert torch.equal(random_rows(spec, "a.weight", shape, 11, 29, 1, chunk), full[11:29])
    assert not torch.equal(random_rows(spec, "b.weight", shape, 0, 37, 1, chunk), full)  # keyed by name
    assert not torch.equal(random_rows(spec, "a.weight", shape, 0, 37, 2, chunk), full)  # and by seed
    assert full.abs().max() <= 0.5 and full.std() > 0.2


def _kind(x: torch.Tensor) -> str:
    if x.numel() > 1 and bool((x == x.flatten()[0]).all()):
        return f"const {x.flatten()[0].item()}"
    return "random"


@pytest.mark.parametrize("ablation", ["full", "mlp_cof", "two_experts_bidir", "wam_only"])
def test_keyed_rule_mirrors_the_sequential_rule(ablation):
    cfg = apply_ablation(get_preset("debug", **{"world.ffn_dim": 256, "action.ffn_dim": 256}), ablation)
    seq = build_model(cfg, seed=0).state_dict()
    key = build_model(cfg, seed=0, rule="keyed").state_dict()
    specs = plan(build_model(cfg, rule="none"))
    assert seq.keys() == key.keys() == specs.keys()
    for name, spec in specs.items():
        a, b = seq[name], key[name]
        assert _kind(a) == _kind(b), (name, _kind(a), _kind(b))
        if spec.kind == "clone":  # the same parameter is cloned from the same source in both rules
            assert torch.equal(a, seq[spec.src]) and torch.equal(b, key[spec.src]), name
        elif spec.kind == "uniform":
            assert a.abs().max() <= spec.value + 1e-7 and b.abs().max() <= spec.value + 1e-7, name
            if a.numel() >= 256:  # the sequential draw fills the same range: its std is bound / sqrt(3)
                assert abs(a.std().item() / (spec.value / math.sqrt(3)) - 1) < 0.2, name
        elif spec.kind == "normal" and a.numel() >= 256:
            assert abs(a.std().item() / spec.value - 1) < 0.2 and abs(b.std().item() / spec.value - 1) < 0.2, name
    # MoE: clones of the dense FFN behind a zero router, in both rules
    moe = [k for k in specs if ".experts.2." in k]
    assert bool(moe) == cfg.action.moe


def test_build_model_rules():
    cfg = get_preset("debug")
    a, b = build_model(cfg, seed=4, rule="keyed").state_dict(), build_model(cfg, seed=4, rule="keyed").state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    with pytest.raises(ValueError, match="init rule"):
        build_model(cfg, rule="lucky")
    with pytest.raises(ValueError, match="needs a seed"):
        build_model(cfg, rule="keyed", seed=None)


def test_keyed_rule_perturbs_the_experts_zero_sum_and_split_invariant():
    """action.expert_perturb under the keyed rule (the sharded route): only the experts' output projections
    differ from the unperturbed keyed build, by a zero-sum perturbation of the stated std, and any row split of
    a perturbed parameter is the same slice of the full tensor (what each FSDP rank fills on its own)."""
    from mobilewam.model.init_rule import apply_plan, canonical

    cfg = get_preset("debug", **{"action.expert_perturb": 0.3})
    pert = build_model(cfg, seed=3, rule="keyed").state_dict()
    ref = build_model(cfg.replace(**{"action.expert_perturb": 0.0}), seed=3, rule="keyed").state_dict()
    changed = sorted(k for k in pert if not torch.equal(pert[k], ref[k]))
    assert changed and all(".ffn.experts." in k and ".net.2." in k for k in changed)
    specs = plan(build_model(cfg, rule="none"))
    for k in (k for k in changed if ".experts.0." in k):
        d = torch.stack([pert[k.replace(".experts.0.", f".experts.{e}.")] - ref[k] for e in range(3)])
        assert float(d.sum(0).abs().max()) < 1e-5  # zero-sum: the uniform mix is the dense FFN
        if k.endswith("weight"):
            std = 0.3 * specs[k].base.value / math.sqrt(3) * math.sqrt(2 / 3)  # zero-sum over 3: sqrt(1 - 1/3)
            assert abs(float(d.std()) / std - 1) < 0.1 and float(d.abs().max()) > 1e-3
    # row-split invariance: fill each perturbed parameter in two halves through `local`
    model = build_model(cfg, rule="none")
    halves = {}
    for half in (0, 1):
        def local(name, p, half=half):
            n = p.shape[0] // 2
            a, b = (0, n) if half == 0 else (n, p.shape[0])
            t = torch.empty((b - a, *p.shape[1:]))
            halves[(canonical(name), half)] = t
            return t, a, b
        apply_plan(model, 3, local=local)
    for k in changed:
        assert torch.equal(torch.cat([halves[(k, 0)], halves[(k, 1)]]), pert[k]), k
