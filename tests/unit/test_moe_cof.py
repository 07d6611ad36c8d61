"""Mobile MoE initialisation and Chain-of-Foresight gradient paths."""
import pytest
import torch

from mobilewam.config import get_preset
from mobilewam.model.action import MobileMoE
from mobilewam.model.layers import FeedForward
from mobilewam.model.mobilewam import build_model
from mobilewam.types import Batch


def _batch(cfg, B=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    h, w = cfg.latent_hw
    return Batch(torch.randn(B, 48, 1 + cfg.n_future, h, w, generator=g),
                 torch.randn(B, cfg.action_tokens, cfg.action.action_dim, generator=g),
                 torch.ones(B, cfg.action_tokens), torch.randn(B, cfg.action.state_dim, generator=g),
                 torch.randn(B, cfg.text_len, cfg.world.text_dim, generator=g))


def _joint_outputs(cfg, *models):
    """Every model's joint forward on one random batch, after giving all the same non-zero action heads (a zero
    head would make every output equal): (outputs, the forward's args, the generator for further draws)."""
    with torch.no_grad():
        for m in models:
            for ae in m.action_experts:
                torch.nn.init.normal_(ae.proj_out.weight, generator=torch.Generator().manual_seed(1))
    g = torch.Generator().manual_seed(2)
    h, w = cfg.latent_hw
    args = (torch.randn(2, 48, 1, h, w, generator=g), None, None, torch.randn(2, cfg.action_tokens, 13, generator=g),
            torch.rand(2, generator=g), torch.randn(2, cfg.text_len, 32, generator=g), torch.randn(2, 18, generator=g))
    with torch.no_grad():
        return [m.forward_joint(*args) for m in models], args, g


def test_zero_router_is_uniform_and_cloned_experts_equal_dense():
    torch.manual_seed(0)
    dense = FeedForward(16, 32)
    moe = MobileMoE(16, 32)
    moe.init_from_dense(dense)
    pooled = torch.randn(5, 16)
    w = moe.weights(pooled)
    assert torch.allclose(w, torch.full((5, 3), 1 / 3))
    x = torch.randn(5, 7, 16)
    assert torch.allclose(moe(x, w), dense(x), atol=1e-6)
    # a trained router gives non-uniform but convex weights
    torch.nn.init.normal_(moe.router.weight)
    w = moe.weights(pooled)
    assert not torch.allclose(w, torch.full((5, 3), 1 / 3)) and torch.allclose(w.sum(-1), torch.ones(5))


def test_moe_model_equals_dense_model_at_init(jitter):
    cfg = get_preset("debug")
    moe = build_model(cfg, seed=0)
    dense = build_model(cfg.replace(**{"action.moe": False}), seed=0)
    # give the dense model the MoE model's weights (expert 0 = the dense FFN), then compare outputs
    sd = {}
    for k, v in moe.state_dict().items():
        if ".ffn.router." in k or (".ffn.experts." in k and ".ffn.experts.0." not in k):
            continue
        sd[k.replace(".ffn.experts.0.", ".ffn.")] = v
    dense.load_state_dict(sd, strict=True)
    (a, b), args, _ = _joint_outputs(cfg, moe, dense)
    assert torch.allclose(a.actions, b.actions, atol=1e-5) and a.actions.abs().mean() > 1e-3
    r = moe.router_weights(args[3])  # (G, L, B, E)
    assert r.shape == (1, cfg.world.num_layers, 2, 3) and torch.allclose(r, torch.full_like(r, 1 / 3))
    assert a.router is not None and len(a.router[0]) == cfg.world.num_layers


def test_cof_gradients_reach_tapped_layers_only_through_fusion(jitter):
    cfg = get_preset("debug", **{"cof.tap_layers": (1, 2)})  # 4 layers, taps after blocks 1 and 2
    m = jitter(build_model(cfg, seed=0))
    b = _batch(cfg)
    g = torch.Generator().manual_seed(0)

    def cof_loss(model):
        h, w = cfg.latent_hw
        cur, fut = b.latents[:, :, :1], b.latents[:, :, 1:]
        out = model.forward_joint(cur, fut, torch.rand(2), b.actions, torch.rand(2), b.text, b.state)
        tau = torch.rand(2, cfg.cof.depth, generator=g)
        preds = model.cof(model.world, out.taps, fut[:, :, :cfg.cof.depth], tau, out.ctx,
                          model.world.patchify(cur), (h // 2, w // 2))
        return sum(p.pow(2).mean() for p in preds)

    cof_loss(m).backward()
    grad = {n: p.grad for n, p in m.named_parameters()}
    def block_grad(i):
        return sum(float(grad[n].abs().sum()) for n in grad if n.startswith(f"world.blocks.{i}.") and grad[n] is not None)
    assert block_grad(0) > 0 and block_grad(1) > 0  # tapped layers (and below) receive CoF gradients
    assert block_grad(2) == 0 and block_grad(3) == 0  # above the deepest tap: none
    assert float(m.cof.fusion[0].weight.grad.abs().sum()) > 0
    # cut the fusion MLP off the backbone: then no CoF gradient reaches any block
    m.zero_grad(set_to_none=True)
    fusion = m.cof.fusion
    m.cof.fusion = torch.nn.Sequential(*[torch.nn.Identity()])
    real = fusion
    m.cof.fusion.forward = lambda x: real(x.detach())
    cof_loss(m).backward()
    assert all(p.grad is None or float(p.grad.abs().sum()) == 0 for n, p in m.named_parameters()
               if n.startswith("world.blocks."))


def test_no_cof_means_no_cof_parameters():
    m = build_model(get_preset("debug", **{"cof.enabled": False}))
    assert m.cof is None and not any(n.startswith("cof.") for n, _ in m.named_parameters())
    loss, metrics = m.loss(_batch(m.cfg), seeds=[0, 1])
    assert "loss_cof" not in metrics and torch.isfinite(loss)


@pytest.mark.parametrize("style", ["transformer", "mlp", "parallel"])
def test_cof_styles_train(style):
    m = build_model(get_preset("debug", **{"cof.style": style}))
    loss, metrics = m.loss(_batch(m.cfg), seeds=[0, 1])
    loss.backward()
    assert all(f"loss_cof_{k}" in metrics for k in (1, 2, 3))
    assert float(m.cof.fusion[0].weight.grad.abs().sum()) > 0


def test_cof_blocks_are_cloned_from_final_backbone_blocks():
    cfg = get_preset("debug", **{"cof.blocks_per_module": 2})
    m = build_model(cfg, seed=0)
    L = cfg.world.num_layers
    for step in m.cof.steps:
        for j, blk in enumerate(step.blocks):
            src = m.world.blocks[L - 2 + j].state_dict()
            assert all(torch.equal(v, src[k]) for k, v in blk.state_dict().items())


def test_per_sample_seeds_make_the_loss_split_invariant():
    m = build_model(get_preset("debug"))
    b = _batch(m.cfg, B=4)
    full, _ = m.loss(b, seeds=[10, 11, 12, 13])
    halves = []
    for sl in (slice(0, 2), slice(2, 4)):
        part = Batch(b.latents[sl], b.actions[sl], b.action_mask[sl], b.state[sl], b.text[sl])
        halves.append(m.loss(part, seeds=[10, 11, 12, 13][sl])[0])
    assert torch.allclose(full, sum(halves) / 2, atol=1e-5)


def _expert_spread_after_training(noise: float, steps: int = 6) -> tuple[float, float]:
    """Train the debug model a few AdamW steps; return (max |expert_i - expert_0| over FFN weights, max |router|)."""
    cfg = get_preset("debug", **{"action.router_noise": noise, "cof.enabled": False})
    m = build_model(cfg, seed=0).train()
    opt = torch.optim.AdamW(m.parameters(), lr=1e-3)
    for i in range(steps):
        loss, _ = m.loss(_batch(cfg, B=4, seed=i), seeds=[4 * i + j for j in range(4)])
        opt.zero_grad()
        loss.backward()
        opt.step()
    spread = router = 0.0
    m.requires_grad_(False)
    for blk in m.action_experts[0].blocks:
        e = blk.ffn.experts
        for p0, p1, p2 in zip(e[0].parameters(), e[1].parameters(), e[2].parameters()):
            spread = max(spread, float((p1 - p0).abs().max()), float((p2 - p0).abs().max()))
        router = max(router, float(blk.ffn.router.weight.abs().max()))
    return spread, router


def test_noisy_gating_breaks_the_cloned_expert_symmetry():
    # exactly the paper's init with deterministic routing is a fixed point: the experts stay bit-identical and
    # the router only moves by AdamW-amplified round-off (its true gradient is zero)
    spread0, router0 = _expert_spread_after_training(0.0)
    assert spread0 == 0.0 and router0 < 1e-5
    # training-time noise on the router logits lets the experts (and then the router) diverge
    spread1, router1 = _expert_spread_after_training(1.0)
    assert spread1 > 1e-3 and router1 > 100 * max(router0, 1e-7)


def test_noisy_gating_is_training_only_and_keeps_moe_equal_dense():
    cfg = get_preset("debug", **{"action.router_noise": 1.0})
    m = build_model(cfg, seed=0)
    b = _batch(cfg, B=2)
    with torch.no_grad():
        for ae in m.action_experts:
            torch.nn.init.normal_(ae.proj_out.weight, generator=torch.Generator().manual_seed(1))
        m.train()
        noisy, met = m.loss(b, seeds=[1, 2])
        quiet = build_model(cfg.replace(**{"action.router_noise": 0.0}), seed=0)
        quiet.load_state_dict(m.state_dict())
        clean, _ = quiet.train().loss(b, seeds=[1, 2])
    # cloned experts: any convex mix is the dense FFN, so the noisy loss equals the noise-free one at init
    assert torch.allclose(noisy, clean, atol=1e-5)
    # the logged (noisy) routing is not uniform in training; deployment routing is deterministic and uniform
    assert abs(float(met["router_shared"]) - 1 / 3) > 1e-4
    r = m.eval().router_weights(b.actions)
    assert torch.allclose(r, torch.full_like(r, 1 / 3))


def test_expert_perturbation_keeps_moe_equal_dense_at_init_and_makes_experts_distinct():
    """action.expert_perturb: only the experts' output projections change (zero-sum over the experts), so the
    model equals the unperturbed one -- which equals the dense model (test above) -- while the experts differ."""
    cfg = get_preset("debug", **{"action.expert_perturb": 0.1, "action.router_noise": 0.0})
    moe = build_model(cfg, seed=0)
    clones = build_model(cfg.replace(**{"action.expert_perturb": 0.0}), seed=0)
    sa, sb = moe.state_dict(), clones.state_dict()
    changed = sorted(k for k in sa if not torch.equal(sa[k], sb[k]))
    assert changed and all(".ffn.experts." in k and ".net.2." in k for k in changed)  # every other weight as before
    for k in (k for k in changed if ".experts.0." in k):
        d = torch.stack([sa[k.replace(".experts.0.", f".experts.{e}.")] - sb[k] for e in range(3)])
        assert float(d.abs().max()) > 1e-3 and float(d.sum(0).abs().max()) < 1e-6  # zero-sum, not zero
    (a, b), _, g = _joint_outputs(cfg, moe, clones)
    with torch.no_grad():
        assert torch.allclose(a.actions, b.actions, atol=1e-5) and a.actions.abs().mean() > 1e-3
        ffn, ref = moe.action_experts[0].blocks[0].ffn, clones.action_experts[0].blocks[0].ffn
        x = torch.randn(3, 4, ffn.experts[0].net[0].proj.in_features, generator=g)
        one = torch.tensor([[1.0, 0.0, 0.0]] * 3)
        assert float((ffn(x, one) - ref(x, one)).abs().max()) > 1e-4  # one expert alone differs


def test_expert_perturbation_breaks_the_symmetry_without_routing_noise():
    def spread_after(perturb: float):
        cfg = get_preset("debug", **{"action.router_noise": 0.0, "action.expert_perturb": perturb,
                                     "cof.enabled": False})
        m = build_model(cfg, seed=0).train()
        opt = torch.optim.AdamW(m.parameters(), lr=1e-3)
        for i in range(6):
            loss, _ = m.loss(_batch(cfg, B=4, seed=i), seeds=[4 * i + j for j in range(4)])
            opt.zero_grad()
            loss.backward()
            opt.step()
        e = m.action_experts[0].blocks[0].ffn.experts
        w1 = float((e[1].net[0].proj.weight - e[0].net[0].proj.weight).abs().max())
        router = max(float(b.ffn.router.weight.abs().max()) for b in m.action_experts[0].blocks)
        return w1, router, m, cfg

    w1_0, router_0, _, _ = spread_after(0.0)
    w1_p, router_p, m, cfg = spread_after(0.1)
    assert w1_0 == 0.0 and router_0 < 1e-5  # the paper's clones under deterministic routing: a fixed point
    assert w1_p > 1e-4 and router_p > 1e-4  # identical input projections drift apart, the router learns
    # deployment routing is deterministic (no noise in eval) and, after training, no longer uniform
    m.eval()
    x = torch.randn(3, cfg.action_tokens, 13, generator=torch.Generator().manual_seed(5))
    r1, r2 = m.router_weights(x), m.router_weights(x)
    assert torch.equal(r1, r2) and float((r1 - 1 / 3).abs().max()) > 1e-5
    b = _batch(cfg, B=2)
    with torch.no_grad():
        assert torch.equal(m.loss(b, seeds=[1, 2])[0], m.loss(b, seeds=[1, 2])[0])
