"""MobileWAM: world expert + action expert(s) fused layer by layer under the asymmetric joint-attention mask.

Token groups per layer (Figure 2c of the paper):
  cur  (B, Lc, Dw)  current latent frame, clean (t = 0)      attends: cur
  fut  (B, Lf, Dw)  future latent frames, noisy (t = tau_v)  attends: cur + fut
  act  (B, Na, Da)  action tokens, noisy (t = tau_a)         attends: cur + act (+ the other action expert's
                                                             tokens in the two-expert ablation, per its mask)
No video token ever sees an action token, and cur sees only itself, so the current-frame features are the
same with or without future video: deployment runs the backbone once over `cur`, keeps each layer's K/V
(`prefill`), and denoises actions against that cache (`action_velocity`).
"""
from __future__ import annotations

import contextlib
from dataclasses import dataclass, field

import torch
import torch.nn as nn
import torch.nn.functional as F

from mobilewam.config import ModelConfig, tap_layers_for
from mobilewam.model.action import ActionExpert, KVBuffer, MobileMoE
from mobilewam.model.cof import ChainOfForesight
from mobilewam.model.flow import euler_sample, interpolate, per_sample_normal, shift_tau
from mobilewam.model.layers import attend
from mobilewam.model.wan import WanWorldExpert
from mobilewam.types import Batch

# state-dict prefixes that exist only for training (video prediction, Chain-of-Foresight)
TRAIN_ONLY_PREFIXES = ("cof.", "world.proj_out.", "world.scale_shift_table")


@dataclass
class JointOutput:
    video: torch.Tensor | None  # (B, C, n_future, h, w) velocity of the future latents
    actions: torch.Tensor  # (B, Na, d_a) action-head output: velocity, or the clean chunk (action_pred "sample")
    router: list[list[torch.Tensor]] | None  # per action expert: per layer (B, E) routing weights
    taps: list[torch.Tensor] = field(default_factory=list)  # current-frame hidden states at CoF tap layers
    ctx: torch.Tensor | None = None  # (B, Lctx, Dw) context (text + proprio)
    hidden: list[torch.Tensor] = field(default_factory=list)  # every layer's current-frame output (if asked)


@dataclass
class KVCache:
    """Everything the action expert reads from the backbone for one observation."""

    video_kv: list[tuple[torch.Tensor, torch.Tensor]]  # per layer (B, H, Lc, d) K and V of current tokens
    ctx_kv: list[list[tuple[torch.Tensor, torch.Tensor]]]  # per action expert, per layer: context K and V
    state: torch.Tensor | None = None  # (B, d_s) the proprio state (read by the action expert's FiLM path)


@dataclass
class TextCache:
    """Per-instruction part of the context: embedded text and its K/V in every cross-attention."""

    text: torch.Tensor  # (B, Lt, Dw)
    world_kv: list[tuple[torch.Tensor, torch.Tensor]]
    action_kv: list[list[tuple[torch.Tensor, torch.Tensor]]]


class MobileWAM(nn.Module):
    def __init__(self, cfg: ModelConfig, deploy: bool = False):
        """`deploy=True` builds the deployment module: no CoF, no video head (future video never exists)."""
        super().__init__()
        self.cfg, self.deploy = cfg, deploy
        w, a = cfg.world, cfg.action
        self.world = WanWorldExpert(w)
        if deploy:
            del self.world.proj_out, self.world.scale_shift_table
        self.state_proj = nn.Linear(a.state_dim, w.dim)
        if a.experts_layout == "single":
            groups = [tuple(range(a.action_dim))]
        else:
            groups = [a.loco_dims, a.manip_dims]
        self.action_experts = nn.ModuleList([ActionExpert(a, w, cfg.action_tokens, g) for g in groups])
        # which other action expert each one attends to (two-expert ablation; index 0 = loco, 1 = manip)
        self.sees = {"bidir": [[1], [0]], "m2l": [[], [0]], "l2m": [[1], []]}[a.two_expert_mask] \
            if len(groups) == 2 else [[]]
        self.taps = tap_layers_for(cfg.cof, w.num_layers) if cfg.cof.enabled else ()
        self.cof = ChainOfForesight(cfg.cof, w, self.taps) if (cfg.cof.enabled and not deploy) else None

    # ---- initialisation -----------------------------------------------------------------------------
    @torch.no_grad()
    def init_weights(self, world_state: dict | None = None) -> None:
        """Materialised (e.g. after `to_empty`) -> initialised. With `world_state` (diffusers keys), the world
        expert is loaded from it; CoF blocks are then cloned from its final blocks."""
        for m in self.modules():
            if isinstance(m, (nn.Linear, nn.Conv3d, nn.LayerNorm, nn.RMSNorm)):
                m.reset_parameters()
        self.world.rope.reset_buffers()
        for blk in self.world.blocks:
            blk.scale_shift_table.normal_(0, blk.scale_shift_table.shape[-1] ** -0.5)
        if not self.deploy:
            self.world.scale_shift_table.normal_(0, self.world.scale_shift_table.shape[-1] ** -0.5)
        if world_state is not None:
            self.load_world(world_state)
        for ae in self.action_experts:
            ae.init_weights()
        if self.cof is not None:
            self.cof.init_from_backbone(self.world)

    def load_world(self, state: dict) -> None:
        if self.deploy:  # the deployed module has no video head
            state = {k: v for k, v in state.items() if not ("world." + k).startswith(TRAIN_ONLY_PREFIXES)}
        keys = set(self.world.state_dict())
        unexpected = sorted(set(state) - keys)
        missing = sorted(keys - set(state))
        if unexpected or missing:
            raise ValueError(f"world-expert state dict mismatch: missing {missing[:5]}, unexpected {unexpected[:5]}")
        own = self.world.state_dict()
        bad = [f"{k}: {tuple(state[k].shape)} vs model {tuple(own[k].shape)}" for k in sorted(own)
               if tuple(state[k].shape) != tuple(own[k].shape)]
        if bad:  # one line, as the sharded route says it (init_rule.check_source), not torch's size-mismatch list
            raise ValueError(f"world-expert weight shapes differ from the model: {bad[:3]}")
        self.world.load_state_dict(state, strict=True)

    def deploy_state_dict(self) -> dict[str, torch.Tensor]:
        return {k: v for k, v in self.state_dict().items() if not k.startswith(TRAIN_ONLY_PREFIXES)}

    # ---- shared pieces ------------------------------------------------------------------------------
    def context(self, text: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """text (B, Lt, text_dim), state (B, d_s) -> context (B, Lt + 1, Dw): text tokens then the proprio token."""
        t = self.world.condition_embedder.text_embedder(text)
        return torch.cat([t, self.state_proj(state.to(t.dtype))[:, None]], dim=1)

    def _grid(self, cur: torch.Tensor) -> tuple[int, int]:
        _, h, w = self.world.grid(cur.shape)
        return h, w

    def _action_inputs(self, x_a: torch.Tensor, tau_a: torch.Tensor, state: torch.Tensor, dtype):
        """Embed noisy actions per action expert -> tokens, time(+state) projections, head temb, router input."""
        toks, projs, temb, pooled = [], [], [], []
        for ae in self.action_experts:
            tok = ae.embed(x_a.to(dtype))  # (B, Na, Da)
            te, proj = ae.condition(tau_a, state, dtype)
            toks.append(tok)
            projs.append(proj)
            temb.append(te)
            pooled.append(tok.mean(dim=1))  # router input: mean-pooled noisy-action embedding (B, Da)
        return toks, projs, temb, pooled

    def _action_readout(self, toks, temb, B, Na, dtype) -> torch.Tensor:
        parts = [(ae.dims, ae.head(x, te).to(dtype)) for ae, x, te in zip(self.action_experts, toks, temb)]
        if len(parts) == 1:
            return parts[0][1]
        v = torch.zeros(B, Na, self.cfg.action.action_dim, dtype=dtype, device=toks[0].device)
        for dims, val in parts:
            v[..., list(dims)] = val
        return v

    def head_velocity(self, x_a: torch.Tensor, head: torch.Tensor, tau_a: torch.Tensor) -> torch.Tensor:
        """The action head's output -> flow velocity at (x_a, tau_a). "sample" heads predict the clean chunk
        a_hat: v = (x_tau - a_hat) / tau (the sampler never evaluates tau = 0)."""
        if self.cfg.action_pred == "velocity":
            return head
        tau = tau_a.reshape(-1, 1, 1).to(torch.float32).clamp_min(1e-3)
        return ((x_a.float() - head.float()) / tau).to(head.dtype)

    def _action_layer(self, l, toks, projs, pooled, vid_kv, ctxs, routes, noise=None):
        """Layer l of every action expert; reads the current frame's K/V (never future video).
        noise: None or (G, L, B, E) router-logit noise (training-time noisy gating)."""
        experts = self.action_experts
        nz = (lambda g: None) if noise is None else (lambda g: noise[g, l])
        if len(experts) == 1:
            x, w = experts[0].blocks[l](toks[0], projs[0], vid_kv, ctxs[0][l], pooled[0], route_noise=nz(0))
            routes[0].append(w)
            return [x]
        qkv = [ae.blocks[l](x, p, vid_kv, None, None, stage="qkv") for ae, x, p in zip(experts, toks, projs)]
        new = []
        for g, ae in enumerate(experts):
            extra = [qkv[j][1:] for j in self.sees[g]]
            x, w = ae.blocks[l](toks[g], projs[g], vid_kv, ctxs[g][l], pooled[g], stage="finish", qkv=qkv[g],
                                extra_kv=extra, route_noise=nz(g))
            routes[g].append(w)
            new.append(x)
        return new

    # ---- the joint (training / reference) forward ---------------------------------------------------
    def forward_joint(self, cur: torch.Tensor, fut: torch.Tensor | None, tau_v: torch.Tensor | None,
                      x_a: torch.Tensor, tau_a: torch.Tensor, text: torch.Tensor, state: torch.Tensor,
                      return_hidden: bool = False, route_noise: torch.Tensor | None = None) -> JointOutput:
        """cur (B, C, 1, h, w) clean; fut (B, C, n, h, w) noisy or None; x_a (B, Na, d_a) noisy; tau_* (B,);
        route_noise (G, L, B, E) router-logit noise or None (deterministic routing)."""
        B, Na = x_a.shape[:2]
        world = self.world
        dtype = world.patch_embedding.weight.dtype
        gh, gw = self._grid(cur)
        n = 0 if fut is None else fut.shape[2]
        ctx = self.context(text.to(dtype), state)
        _, proj_c = world.condition_embedder.time(torch.zeros(B, 1, device=cur.device), dtype)
        xs, projs, ropes = [world.patchify(cur.to(dtype))], [proj_c], [world.rope.grid([0], gh, gw)]
        if n:
            temb_f, proj_f = world.condition_embedder.time(tau_v.view(B, 1) * 1000.0, dtype)
            xs.append(world.patchify(fut.to(dtype)))  # (B, n*Lc, Dw)
            projs.append(proj_f)
            ropes.append(world.rope.grid(range(1, n + 1), gh, gw))
        visible = [[0], [0, 1]]  # current: itself; future: all video
        toks, a_projs, temb_a, pooled = self._action_inputs(x_a, tau_a, state, dtype)
        ctxs = [[ctx] * len(world.blocks) for _ in self.action_experts]
        routes = [[] for _ in self.action_experts]
        taps, hidden = [], []
        for l, blk in enumerate(world.blocks):
            xs, kvs = blk(xs, ctx, projs, ropes, visible[: len(xs)])
            toks = self._action_layer(l, toks, a_projs, pooled, kvs[0], ctxs, routes, route_noise)
            if l + 1 in self.taps:
                taps.append(xs[0])
            if return_hidden:
                hidden.append(xs[0])
        video = world.unpatchify(world.head(xs[1], temb_f), n, gh, gw) if n else None
        return JointOutput(video, self._action_readout(toks, temb_a, B, Na, dtype),
                           routes if self.cfg.action.moe else None, taps, ctx, hidden)

    def forward(self, batch: Batch, seeds: list[int] | None = None, generator: torch.Generator | None = None):
        """Training entry point (what FSDP's root hooks see): the loss and its metrics."""
        return self.loss(batch, generator=generator, seeds=seeds)

    # ---- training loss ------------------------------------------------------------------------------
    def loss(self, batch: Batch, generator: torch.Generator | None = None,
             seeds: list[int] | None = None) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """L = L_v + L_a + lambda * sum_k w_k L_cof,k (flow matching on all three).

        Noise: per-sample `seeds` (reproducible under any data-parallel split) or one `generator`. The draws
        (`draw_noise`, eager: per-sample generators) are separate from the tensor-only rest (`loss_terms`), so
        a training loop can compile the latter (``TrainConfig.compile``)."""
        return self.loss_terms(batch, self.draw_noise(batch, generator, seeds))

    def draw_noise(self, batch: Batch, generator: torch.Generator | None = None,
                   seeds: list[int] | None = None) -> dict[str, torch.Tensor]:
        """Every random draw of one training step: noise levels, condition drop, interpolation noise, router
        noise. Stream i of sample s is seeded by s * 8 + i (0 levels/drop, 1 action, 2 video, 3/4 CoF, 5 router);
        with one `generator` they are drawn in the order written here."""
        cfg = self.cfg
        lat, dev = batch.latents, batch.latents.device
        B = lat.shape[0]
        sd = (lambda i: [s * 8 + i for s in seeds]) if seeds is not None else (lambda i: None)
        out = {"u": per_sample_normal((B, 3), sd(0), generator, dev, uniform=True),  # tau_v, tau_a, drop
               "eps_a": per_sample_normal(tuple(batch.actions.shape), sd(1), generator, dev)}
        if cfg.video_loss and cfg.n_future > 0:
            out["eps_v"] = per_sample_normal((B, lat.shape[1], cfg.n_future) + tuple(lat.shape[3:]), sd(2),
                                             generator, dev)
        if cfg.action.moe and cfg.action.router_noise > 0 and self.training:
            G, L, E = len(self.action_experts), len(self.world.blocks), cfg.action.num_experts
            rn = per_sample_normal((B, G, L, E), sd(5), generator, dev) * cfg.action.router_noise
            out["route"] = rn.permute(1, 2, 0, 3)  # (G, L, B, E)
        if self.cof is not None:
            K = cfg.cof.depth
            out["u_cof"] = per_sample_normal((B, K), sd(3), generator, dev, uniform=True)
            out["eps_cof"] = per_sample_normal((B, lat.shape[1], K) + tuple(lat.shape[3:]), sd(4), generator, dev)
        return out

    def loss_terms(self, batch: Batch, noise: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The loss given the step's draws (`draw_noise`): tensors in, tensors out (no Python RNG, no syncs)."""
        cfg = self.cfg
        lat = batch.latents
        cur, fut = lat[:, :, :1], lat[:, :, 1:1 + cfg.n_future]
        u, eps_a = noise["u"], noise["eps_a"]
        tau_v, tau_a = shift_tau(u[:, 0], cfg.video_shift), shift_tau(u[:, 1], cfg.action_shift)
        keep = (u[:, 2] >= cfg.cond_dropout).to(lat.dtype)
        text, state = batch.text * keep[:, None, None], batch.state * keep[:, None]
        x_a = interpolate(batch.actions, eps_a, tau_a)
        eps_v = noise.get("eps_v")
        fut_noisy = None if eps_v is None else interpolate(fut, eps_v, tau_v)
        out = self.forward_joint(cur, fut_noisy, tau_v, x_a, tau_a, text, state, route_noise=noise.get("route"))
        mask = batch.action_mask.to(out.actions.dtype)[..., None]  # (B, Na, 1)
        target = batch.actions if cfg.action_pred == "sample" else eps_a - batch.actions
        err_a = (out.actions.float() - target.float()) ** 2
        loss_a = (err_a * mask).sum() / (mask.sum() * err_a.shape[-1]).clamp(min=1.0)
        metrics = {"loss_action": loss_a.detach()}
        total = loss_a
        if eps_v is not None:
            loss_v = F.mse_loss(out.video.float(), (eps_v - fut).float())
            total = total + loss_v
            metrics["loss_video"] = loss_v.detach()
        if self.cof is not None:
            K = cfg.cof.depth
            z, eps_k = fut[:, :, :K], noise["eps_cof"]
            tau_k = shift_tau(noise["u_cof"], cfg.cof.shift)
            z_noisy = interpolate(z, eps_k, tau_k[:, None, :, None, None])
            obs_tok = self.world.patchify(cur.to(out.ctx.dtype))
            preds = self.cof(self.world, out.taps, z_noisy.to(out.ctx.dtype), tau_k, out.ctx, obs_tok,
                             self._grid(cur))
            loss_cof = 0
            for k, (pred, w) in enumerate(zip(preds, cfg.cof.weights)):
                lk = F.mse_loss(pred.float(), (eps_k[:, :, k:k + 1] - z[:, :, k:k + 1]).float())
                metrics[f"loss_cof_{k + 1}"] = lk.detach()
                loss_cof = loss_cof + w * lk
            total = total + cfg.cof.lam * loss_cof
            metrics["loss_cof"] = loss_cof.detach()
        if out.router is not None:
            r = torch.stack([torch.stack(layers) for layers in out.router])  # (G, L, B, E)
            for e, name in enumerate(("shared", "loco", "manip")):
                metrics[f"router_{name}"] = r[..., e].mean().detach()
        metrics["loss"] = total.detach()
        return total, metrics

    # ---- deployment: cached decoupled inference -----------------------------------------------------
    @torch.no_grad()
    def text_cache(self, text: torch.Tensor) -> TextCache:
        """Embed an instruction once and keep its K/V in every cross-attention (reused every cycle)."""
        t = self.world.condition_embedder.text_embedder(text.to(self.world.patch_embedding.weight.dtype))
        return TextCache(t, [blk.context_kv(t) for blk in self.world.blocks],
                         [[blk.context_kv(t) for blk in ae.blocks] for ae in self.action_experts])

    @torch.no_grad()
    def prefill(self, cur: torch.Tensor, tcache: TextCache, state: torch.Tensor) -> KVCache:
        """One backbone pass over the current frame: per-layer K/V for the action expert."""
        world = self.world
        dtype = world.patch_embedding.weight.dtype
        B = cur.shape[0]
        gh, gw = self._grid(cur)
        s = self.state_proj(state.to(dtype))[:, None]  # (B, 1, Dw) proprio token (changes every cycle)

        def with_state(kv_text, blk):
            ks, vs = blk.context_kv(s)
            kt, vt = kv_text
            return torch.cat([kt.expand(B, -1, -1, -1), ks], 2), torch.cat([vt.expand(B, -1, -1, -1), vs], 2)

        xs, rope = [world.patchify(cur.to(dtype))], [world.rope.grid([0], gh, gw)]
        _, proj = world.condition_embedder.time(torch.zeros(B, 1, device=cur.device), dtype)
        video_kv = []
        last = len(world.blocks) - 1
        single = len(self.action_experts) == 1
        for l, blk in enumerate(world.blocks):
            # the last block's output is never read by the action expert: only its K/V
            xs, kvs = blk(xs, with_state(tcache.world_kv[l], blk), [proj], rope, finish=l < last)
            video_kv.append(KVBuffer(*kvs[0], self.cfg.action_tokens) if single else kvs[0])
        ctx_kv = [[with_state(tcache.action_kv[g][l], blk) for l, blk in enumerate(ae.blocks)]
                  for g, ae in enumerate(self.action_experts)]
        return KVCache(video_kv, ctx_kv, state)

    @torch.no_grad()
    def action_velocity(self, cache: KVCache, x_a: torch.Tensor, tau_a: torch.Tensor) -> torch.Tensor:
        """One action-expert pass against the cache: x_a (B, Na, d_a), tau_a (B,) -> velocity (B, Na, d_a)
        (converted from the predicted clean chunk for action_pred "sample")."""
        B, Na = x_a.shape[:2]
        dtype = self.world.patch_embedding.weight.dtype
        toks, projs, temb, pooled = self._action_inputs(x_a, tau_a, cache.state, dtype)
        routes = [[] for _ in self.action_experts]
        for l, kv in enumerate(cache.video_kv):
            toks = self._action_layer(l, toks, projs, pooled, kv, cache.ctx_kv, routes)
        return self.head_velocity(x_a, self._action_readout(toks, temb, B, Na, dtype), tau_a)

    @torch.no_grad()
    def router_weights(self, x_a: torch.Tensor) -> torch.Tensor | None:
        """Routing weights (G, L, B, E) the MoE uses for noisy actions x_a (observable for Fig. S8)."""
        if not self.cfg.action.moe:
            return None
        dtype = self.world.patch_embedding.weight.dtype
        out = []
        for ae in self.action_experts:
            pooled = ae.embed(x_a.to(dtype)).mean(dim=1)
            out.append(torch.stack([blk.ffn.weights(pooled) for blk in ae.blocks]))
        return torch.stack(out)

    @torch.no_grad()
    def sample_actions(self, cur, tcache: TextCache, state, noise, steps: int | None = None,
                       step_threads: int | None = None) -> torch.Tensor:
        """Decoupled inference: prefill once, then `steps` Euler steps of the action expert alone.

        step_threads: intra-op threads for the denoising steps (None: as set). A step's ops are tiny (a few
        action tokens), so on a CPU their thread fork/join costs more than the work: see README "Benchmarks"."""
        cache = self.prefill(cur, tcache, state)
        with intra_op_threads(step_threads):
            return euler_sample(lambda x, t: self.action_velocity(cache, x, t), noise,
                                steps or self.cfg.denoise_steps, self.cfg.sample_shift)

    @torch.no_grad()
    def sample_actions_uncached(self, cur, text, state, noise, steps: int | None = None) -> torch.Tensor:
        """Baseline: the backbone is recomputed at every denoising step (joint forward without future video)."""
        return euler_sample(lambda x, t: self.head_velocity(x, self.forward_joint(cur, None, None, x, t, text,
                                                                                  state).actions, t), noise,
                            steps or self.cfg.denoise_steps, self.cfg.sample_shift)

    @torch.no_grad()
    def imagine_then_act(self, cur, text, state, noise_a, noise_v, steps: int | None = None):
        """Generate-then-act baseline: future video and actions denoised jointly at every step."""
        if self.deploy:
            raise RuntimeError("imagine-then-act needs the video head: build MobileWAM(cfg, deploy=False)")
        steps = steps or self.cfg.denoise_steps
        from mobilewam.model.flow import schedule
        tv, ta = schedule(steps, self.cfg.video_shift, noise_a.device), schedule(steps, self.cfg.sample_shift,
                                                                                  noise_a.device)
        x_a, x_v = noise_a, noise_v
        B = noise_a.shape[0]
        for i in range(steps):
            out = self.forward_joint(cur, x_v, tv[i].expand(B), x_a, ta[i].expand(B), text, state)
            x_v = x_v + (tv[i + 1] - tv[i]) * out.video
            x_a = x_a + (ta[i + 1] - ta[i]) * self.head_velocity(x_a, out.actions, ta[i].expand(B))
        return x_a, x_v


@contextlib.contextmanager
def intra_op_threads(n: int | None):
    """Run the block with `n` torch intra-op threads (None: unchanged); the previous count is restored."""
    if n is None:
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


INIT_RULES = ("sequential", "keyed", "none")


def build_model(cfg: ModelConfig, device="cpu", dtype=torch.float32, deploy: bool = False,
                world_state: dict | None = None, seed: int | None = 0, rule: str = "sequential",
                world_source=None, chunk_elems: int | None = None) -> MobileWAM:
    """Build on the meta device, materialise on `device`, initialise (torchtitan style).

    rule "sequential": ``init_weights`` after ``torch.manual_seed(seed)`` (one global RNG stream in module order;
    the debug / quickstart presets' values). "keyed": ``mobilewam.model.init_rule`` (each parameter from
    (seed, its name): what the sharded build reproduces on any number of ranks). "none": materialised but not
    initialised (everything is loaded afterwards, e.g. from a checkpoint). The pretrained world expert comes
    from `world_state` (a diffusers state dict) or `world_source` (rows on demand, ``mobilewam.weights.WanFolder``).
    """
    from mobilewam.model import init_rule

    if rule not in INIT_RULES:
        raise ValueError(f"init rule must be one of {INIT_RULES}, got {rule!r}")
    if world_state is not None and world_source is not None:
        raise ValueError("give world_state or world_source, not both")
    with torch.device("meta"):
        model = MobileWAM(cfg, deploy=deploy)
    model.to_empty(device=device)
    model.world.rope.reset_buffers()
    if rule == "keyed":
        if seed is None:
            raise ValueError("the keyed init rule needs a seed")
        source = init_rule.StateSource(world_state) if world_state is not None else world_source
        init_rule.apply_plan(model, seed, source=source, chunk_elems=chunk_elems or init_rule.CHUNK_ELEMS)
    elif rule == "sequential":
        if world_source is not None:
            world_state = {k: world_source.rows(k, 0, s[0]) for k, s in world_source.shapes().items()}
        if seed is not None:
            torch.manual_seed(seed)
        model.init_weights(world_state=world_state)
    return model.to(dtype)


def count_params(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


__all__ = ["MobileWAM", "JointOutput", "KVCache", "TextCache", "build_model", "count_params", "MobileMoE",
           "TRAIN_ONLY_PREFIXES", "INIT_RULES"]
