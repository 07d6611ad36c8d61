"""Analyses of closed-loop rollouts: MoE routing heatmaps (Fig. S8), predicted vs real futures (Fig. S3), videos.

Routing (Fig. S8). ``RoutingTracer`` wraps a ``MobileWAMPolicy``: each policy cycle it calls the policy's
own ``infer`` (same VAE encoding, cached backbone pass, seeded noise, Euler steps: the actions are the
policy's) with ``model.action_velocity`` wrapped, and records ``policy.model.router_weights(x)`` for the noisy
actions ``x`` entering *every* denoising step. The router reads only the mean-pooled noisy-action embedding, so at the
first step (pure noise) it carries no information about the observation; the reported weight of a cycle is
therefore the mean over all denoising steps and all action-expert layers (per-step, per-layer weights are kept
in the JSON). Timesteps are policy cycles (one H = 4 chunk each); speeds are the mean over the chunk's control
steps: base speed = base displacement in the world per control step, arm TCP speed = TCP displacement in the
base frame per control step (both measured, m / step). Phase of a timestep, on speeds normalised by their
maxima over the episode-averaged curve: loco-dominant if base > 1.3 x arm, manip-dominant if arm > 1.3 x base,
mixed otherwise. ``routing_by_phase`` turns it into numbers: each expert's mean weight over the cycles of
each phase, and its loco-minus-manip contrast (``routing.json: by_phase``).

Predicted futures (Fig. S3): ``predicted_frames_figure`` takes a *training* ``MobileWAM`` (with its video head),
runs ``imagine_then_act`` from the current composite frame and decodes the future latents with the VAE beside
the real frames at the same times (decoded frame j of the 1 + 4n clip <-> control step t + j, as the dataset
windows are built).

Videos: ``write_rollout_video`` writes third-person | head | wrist side by side (mp4, OpenCV).
"""
from __future__ import annotations

import os
from typing import Any, Sequence

import numpy as np
import torch

from pipeline.evaluate.policies import EpisodePolicy
from pipeline.evaluate.eval_protocol import EpisodeSpec, policy_seed
from mobilewam.runtime.files import atomic_path, atomic_write_json

EXPERTS = ("shared", "loco", "manip")
PHASES = ("loco", "manip", "mixed")
PHASE_COLORS = {"loco": "#d62728", "manip": "#1f77b4", "mixed": "#2ca02c"}
LOCO_RATIO = 1.3


# ------------------------------------------------------------------------------------------- routing
@torch.no_grad()
def traced_infer(policy, obs, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """The policy's own cycle for one observation -> (actions (H, d_a), router weights (S, G, L, E)).

    ``policy.infer`` runs unchanged; only ``model.action_velocity`` is wrapped for the call, to read
    ``model.router_weights(x)`` for the noisy actions ``x`` of every denoising step (S = denoise_steps).
    CUDA-graph replay would bypass Python, so the traced call runs the eager path.
    """
    model = policy.model
    if not policy.cfg.action.moe:
        raise ValueError("routing analysis needs a mobile-MoE checkpoint (cfg.action.moe is False)")
    routes: list[torch.Tensor] = []
    velocity = model.action_velocity

    def traced(cache, x, t):
        routes.append(model.router_weights(x)[:, :, 0].float().cpu())  # (G, L, E) for the one sample
        return velocity(cache, x, t)

    graphs = getattr(policy, "cuda_graphs", False)
    model.action_velocity = traced  # instance attribute shadows the method for this call only
    try:
        policy.cuda_graphs = False
        out = policy.infer(obs, seed=int(seed))
    finally:
        del model.action_velocity
        policy.cuda_graphs = graphs
    if not routes:
        raise RuntimeError("the policy never called model.action_velocity: cannot trace its routing")
    return np.asarray(out.actions, np.float32), torch.stack(routes).numpy()


class RoutingTracer(EpisodePolicy):
    """Episode policy over a ``MobileWAMPolicy`` that exposes each cycle's routing weights in ``extras``."""

    needs_images = True

    def __init__(self, policy, name: str = "checkpoint"):
        self.policy, self.name = policy, name
        self._seed = 0
        self.extras: dict = {}

    def begin(self, env, spec: EpisodeSpec) -> None:
        self._seed = spec.seed

    def chunk(self, env, obs, step: int) -> np.ndarray:
        acts, routes = traced_infer(self.policy, obs, policy_seed(self._seed, step))
        self.extras = {"router": routes}
        return acts


def phase_labels(base_speed: np.ndarray, arm_speed: np.ndarray, ratio: float = LOCO_RATIO,
                 normalize: bool = True) -> list[str]:
    """Per-timestep dominant modality: 'loco' if base > ratio * arm, 'manip' if arm > ratio * base, else 'mixed'."""
    b, a = np.asarray(base_speed, np.float64), np.asarray(arm_speed, np.float64)
    if b.shape != a.shape:
        raise ValueError(f"base and arm speed curves differ in length: {b.shape} vs {a.shape}")
    if normalize:
        b = b / b.max() if b.size and b.max() > 0 else b
        a = a / a.max() if a.size and a.max() > 0 else a
    return ["loco" if bi > ratio * ai else "manip" if ai > ratio * bi else "mixed" for bi, ai in zip(b, a)]


def cycle_profile(trace, horizon_steps: int | None = None) -> dict[str, np.ndarray]:
    """One traced episode -> per policy cycle: routing (E,) [mean over steps, groups, layers], speeds."""
    steps = list(trace.call_steps) + [len(trace.base_speed)]
    w, bs, ts = [], [], []
    for c, extra in enumerate(trace.call_extras):
        r = np.asarray(extra["router"])  # (S, G, L, E)
        w.append(r.mean(axis=(0, 1, 2)))
        lo, hi = steps[c], max(steps[c + 1], steps[c] + 1)
        bs.append(float(np.mean(trace.base_speed[lo:hi])))
        ts.append(float(np.mean(trace.tcp_speed[lo:hi])))
    return {"weights": np.asarray(w), "base_speed": np.asarray(bs), "tcp_speed": np.asarray(ts)}


def aggregate_profiles(profiles: Sequence[dict[str, np.ndarray]]) -> dict[str, Any]:
    """Episodes of one subtask -> mean / std per cycle index (episodes that ended early drop out)."""
    T = max(len(p["weights"]) for p in profiles)
    out: dict[str, Any] = {"episodes": len(profiles), "count": []}
    for key in ("weights", "base_speed", "tcp_speed"):
        means, stds = [], []
        for t in range(T):
            vals = np.stack([p[key][t] for p in profiles if len(p[key]) > t])
            means.append(vals.mean(0))
            stds.append(vals.std(0))
        out[key], out[key + "_std"] = np.asarray(means), np.asarray(stds)
    out["count"] = [sum(len(p["weights"]) > t for p in profiles) for t in range(T)]
    out["phase"] = phase_labels(out["base_speed"], out["tcp_speed"])
    return out


def routing_by_phase(episodes: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Fig. S8 as numbers: the mean routing weight of every expert over the policy cycles of each phase.

    episodes: per-episode records with ``phase`` (one label per cycle, from that episode's own speed curves)
    and ``weights`` (T, E). Returns {phase: {"cycles": n, "weights": {expert: mean}}} pooled over the episodes,
    plus ``contrast``: per expert, its mean weight in loco-dominant minus manip-dominant cycles (positive = the
    expert rises when the base moves; the paper's claim is loco > 0 > manip). Phases without cycles are absent."""
    pooled: dict[str, list[np.ndarray]] = {p: [] for p in PHASES}
    for ep in episodes:
        w = np.asarray(ep["weights"], np.float64)
        if len(ep["phase"]) != len(w):
            raise ValueError(f"episode {ep.get('key')}: {len(ep['phase'])} phase labels for {len(w)} cycles")
        for ph, wt in zip(ep["phase"], w):
            pooled[ph].append(wt)
    out: dict[str, Any] = {}
    for ph, rows in pooled.items():
        if rows:
            m = np.mean(rows, axis=0)
            out[ph] = {"cycles": len(rows), "weights": {e: float(v) for e, v in zip(EXPERTS, m)}}
    if "loco" in out and "manip" in out:
        out["contrast"] = {e: out["loco"]["weights"][e] - out["manip"]["weights"][e] for e in EXPERTS}
    return out


def plot_routing(panels: dict[str, dict[str, Any]], out_png: str) -> str:
    """One column per subtask: phase strip, routing heatmap (experts x cycles), normalised speed curves."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap

    n = len(panels)
    fig, axes = plt.subplots(3, n, figsize=(4.2 * n, 4.6), squeeze=False,
                             gridspec_kw={"height_ratios": [0.18, 1.0, 1.1]})
    cmap = ListedColormap([PHASE_COLORS[p] for p in PHASES])
    for j, (name, agg) in enumerate(panels.items()):
        w, phase = agg["weights"].T, agg["phase"]  # (E, T)
        T = w.shape[1]
        axes[0, j].imshow([[PHASES.index(p) for p in phase]], aspect="auto", cmap=cmap, vmin=0, vmax=2)
        axes[0, j].set_axis_off()
        axes[0, j].set_title(name.replace("_", " "), fontsize=10)
        im = axes[1, j].imshow(w, aspect="auto", cmap="magma", vmin=0.0, vmax=max(0.5, float(w.max())))
        axes[1, j].set_yticks(range(len(EXPERTS)), EXPERTS, fontsize=8)
        axes[1, j].set_xticks([])
        fig.colorbar(im, ax=axes[1, j], fraction=0.04, pad=0.02)
        ax = axes[2, j]
        t = np.arange(T)
        for key, color, label in (("base_speed", PHASE_COLORS["loco"], "base"),
                                  ("tcp_speed", PHASE_COLORS["manip"], "arm TCP")):
            m, s = agg[key], agg[key + "_std"]
            scale = m.max() if m.max() > 0 else 1.0
            ax.plot(t, m / scale, color=color, label=label)
            ax.fill_between(t, (m - s) / scale, (m + s) / scale, color=color, alpha=0.2, lw=0)
        for i, p in enumerate(phase):
            ax.axvspan(i - 0.5, i + 0.5, color=PHASE_COLORS[p], alpha=0.08, lw=0)
        ax.set_xlim(-0.5, T - 0.5)
        ax.set_xlabel("policy cycle (4 control steps)", fontsize=8)
        if j == 0:
            ax.set_ylabel("normalised speed", fontsize=8)
            ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    return _save_fig(fig, out_png)


def _save_fig(fig, out_png: str) -> str:
    import matplotlib.pyplot as plt

    with atomic_path(out_png) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)
    return out_png


def routing_analysis(policy, protocol, out_dir: str, episodes: int = 1, envs: dict | None = None) -> dict[str, Any]:
    """Closed-loop rollouts of ``policy`` (a ``MobileWAMPolicy``) on every protocol subtask, in this process.

    Uses the protocol's run-0 seeds (the first ``episodes`` of each subtask), writes ``routing.png`` and
    ``routing.json`` (per-cycle mean/std weights, speeds, phases; per-episode per-layer weights) to ``out_dir``.
    """
    from pipeline.evaluate.sim_adapter import EvalEnv
    from pipeline.evaluate.closed_loop import run_episode

    specs = [s for s in protocol.episode_specs() if s.run == 0 and s.index < episodes]
    tracer = RoutingTracer(policy)
    panels, per_episode = {}, []
    meta = getattr(policy, "metadata", {})
    layout = None
    if meta.get("state_dim") is not None:  # observations in the layout the policy was trained on
        from pipeline.sim.layouts import layout_for

        layout = layout_for(int(meta["state_dim"]), meta.get("state_layout"))
    for st in protocol.subtasks:
        env = (envs or {}).get(st) or EvalEnv(protocol.suite, st, protocol.limit(st), protocol.obs_hw,
                                              robot_visual=protocol.robot_visual)
        env.state_layout = layout or env.state_layout
        profiles = []
        for spec in (s for s in specs if s.subtask == st):
            res, tr = run_episode(env, tracer, spec, trace=True)
            prof = cycle_profile(tr)
            profiles.append(prof)
            layers = np.stack([np.asarray(e["router"]).mean(axis=(0, 1)) for e in tr.call_extras])  # (T, L, E)
            per_episode.append({"key": res.key, "success_at_end": res.success_at_end, "phase":
                                phase_labels(prof["base_speed"], prof["tcp_speed"]),
                                "weights": prof["weights"].tolist(), "per_layer": layers.tolist(),
                                "base_speed": prof["base_speed"].tolist(), "tcp_speed": prof["tcp_speed"].tolist()})
        panels[st] = aggregate_profiles(profiles)
        if envs is None:
            env.close()
    png = plot_routing(panels, os.path.join(out_dir, "routing.png"))
    by_phase = {"all": routing_by_phase(per_episode)}
    for st in protocol.subtasks:
        by_phase[st] = routing_by_phase([e for e in per_episode if e["key"].split("/")[0] == st])
    summary = {"png": png, "experts": list(EXPERTS), "ratio": LOCO_RATIO,
               "weights": "mean over denoising steps, action-expert layers and expert groups",
               "by_phase": by_phase,
               "subtasks": {st: {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in agg.items()}
                            for st, agg in panels.items()},
               "episodes": per_episode}
    atomic_write_json(os.path.join(out_dir, "routing.json"), summary)
    return summary


# ------------------------------------------------------------------------------------------- Fig. S3
@torch.no_grad()
def predicted_frames_figure(model, vae, text: torch.Tensor, head: np.ndarray, wrist: np.ndarray, state: np.ndarray,
                            t0: int, out_png: str, image_hw: tuple[int, int], seed: int = 0,
                            steps: int | None = None) -> dict[str, Any]:
    """Predicted future frames (VAE-decoded ``imagine_then_act`` latents) beside the real ones.

    model: training ``MobileWAM`` (video head present); vae: ``mobilewam.vae.WanVAE``; text: (text_len, text_dim)
    or (1, text_len, text_dim) zero-padded embedding; head / wrist: (T, h, w, 3) uint8 frames of one episode;
    state: (d_s,) *normalised* proprio at ``t0``; image_hw: composite size (latent_hw * 16).
    Writes a grid (rows: current frame then each future latent's last frame; columns: real head, predicted
    head, real wrist, predicted wrist) and returns the per-frame PSNR of the predictions.
    """
    from mobilewam.frames import composite

    cfg = model.cfg
    n = cfg.n_future
    if model.deploy:
        raise ValueError("predicted frames need the training model (deploy=False): it has the video head")
    if n < 1:
        raise ValueError("the model predicts no future frames (n_future = 0)")
    T = len(head)
    if len(wrist) != T or t0 < 0 or t0 + 4 * n >= T:
        raise ValueError(f"need frames t0..t0+{4 * n} (t0={t0}) of an episode with {T} head / {len(wrist)} wrist frames")
    dtype = model.world.patch_embedding.weight.dtype
    real = np.stack([composite(head[t0 + j], wrist[t0 + j], image_hw) for j in range(4 * n + 1)])  # (1+4n, H, W, 3)
    cur = torch.as_tensor(vae.encode(real[None, :1]), dtype=dtype)  # (1, 48, 1, h, w)
    text = torch.as_tensor(text, dtype=dtype).reshape(1, cfg.text_len, cfg.world.text_dim)
    state_t = torch.as_tensor(np.asarray(state, np.float32)[None], dtype=dtype)
    g = torch.Generator().manual_seed(int(seed))
    noise_a = torch.randn(1, cfg.action_tokens, cfg.action.action_dim, generator=g).to(dtype)
    noise_v = torch.randn(1, cur.shape[1], n, *cur.shape[3:], generator=g).to(dtype)
    _, x_v = model.imagine_then_act(cur, text, state_t, noise_a, noise_v, steps)
    pred = vae.decode(torch.cat([cur, x_v], dim=2).float().numpy())[0]  # (1 + 4n, H, W, 3)
    rows = [0] + [4 * k for k in range(1, n + 1)]
    W2 = image_hw[1] // 2
    psnr = [_psnr(pred[j], real[j]) for j in rows]
    _plot_frames(real, pred, rows, W2, t0, psnr, out_png)
    return {"png": out_png, "rows": [t0 + j for j in rows], "psnr_db": psnr}


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return float("inf") if mse == 0 else float(10 * np.log10(255.0 ** 2 / mse))


def _plot_frames(real, pred, rows, W2, t0, psnr, out_png) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = [("real head", real, slice(0, W2)), ("predicted head", pred, slice(0, W2)),
            ("real wrist", real, slice(W2, None)), ("predicted wrist", pred, slice(W2, None))]
    fig, axes = plt.subplots(len(rows), 4, figsize=(8, 2.0 * len(rows)), squeeze=False)
    for i, j in enumerate(rows):
        for c, (title, clip, xs) in enumerate(cols):
            ax = axes[i, c]
            ax.imshow(clip[j][:, xs])
            ax.set_xticks([])
            ax.set_yticks([])
            if i == 0:
                ax.set_title(title, fontsize=9)
            if c == 0:
                ax.set_ylabel(f"t={t0 + j}" + (" (current)" if j == 0 else f"\n{psnr[i]:.1f} dB"), fontsize=8)
    fig.tight_layout()
    _save_fig(fig, out_png)


# ------------------------------------------------------------------------------------------- videos
def write_rollout_video(trace, path: str, fps: int = 20) -> str:
    """third | head | wrist per control step -> mp4 (written to a temp name, then renamed)."""
    import cv2

    views = [trace.frames[k] for k in ("third", "head", "wrist") if trace.frames.get(k)]
    if not views:
        raise ValueError(f"{path}: the trace holds no frames (run the episode with video=True)")
    H = max(v[0].shape[0] for v in views)
    with atomic_path(path) as tmp:
        writer = None
        try:
            for t in range(min(len(v) for v in views)):
                row = np.concatenate([cv2.resize(v[t], (round(v[t].shape[1] * H / v[t].shape[0]), H)) for v in views],
                                     1)
                if writer is None:
                    writer = cv2.VideoWriter(tmp, cv2.VideoWriter_fourcc(*"mp4v"), fps, (row.shape[1], row.shape[0]))
                    if not writer.isOpened():
                        raise RuntimeError(f"{path}: OpenCV could not open an mp4 writer")
                writer.write(cv2.cvtColor(row, cv2.COLOR_RGB2BGR))
        finally:
            if writer is not None:
                writer.release()
    return path
