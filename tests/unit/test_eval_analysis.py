"""Analyses: MoE routing traced from a debug checkpoint's own router weights (Fig. S8), phase labels, and
predicted vs real future frames through the VAE (Fig. S3)."""
import json

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from mobilewam.deploy_checkpoint import save_deploy
from mobilewam.config import get_preset
from mobilewam.model.mobilewam import build_model
from mobilewam.normalize import Normalizer, Stats
from mobilewam.policy import MobileWAMPolicy
from mobilewam.types import Observation
from pipeline.evaluate.analysis import phase_labels, predicted_frames_figure, routing_by_phase, traced_infer

BIAS = torch.tensor([0.0, 3.0, -1.0])  # shared, loco, manip: the checkpoint's routers favour locomotion


def routed_checkpoint(path, seed: int = 0):
    """A debug deployment checkpoint off its initialisation (as after training: the zero action head and zero
    routers would make every denoising step route the same noise), with routers that favour locomotion."""
    cfg = get_preset("debug")
    model = build_model(cfg, seed=seed)
    g = torch.Generator().manual_seed(seed + 1)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn(p.shape, generator=g) * 0.05)
        for blk in model.action_experts[0].blocks:
            blk.ffn.router.weight.copy_(torch.randn(blk.ffn.router.weight.shape, generator=g) * 0.2)
            blk.ffn.router.bias.copy_(BIAS)
    norm = Normalizer(Stats.identity(cfg.action.action_dim), Stats.identity(cfg.action.state_dim))
    return save_deploy(path, model.deploy_state_dict(), cfg, norm, vae="debug", text_encoder="debug")


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    return routed_checkpoint(tmp_path_factory.mktemp("route") / "ck")


def _obs(seed=0):
    rng = np.random.default_rng(seed)
    return Observation(rng.integers(0, 255, (128, 128, 3), dtype=np.uint8),
                       rng.integers(0, 255, (128, 128, 3), dtype=np.uint8),
                       rng.normal(size=18).astype(np.float32), "open the counter drawer")


def test_traced_cycle_is_the_policy_cycle_and_reads_the_checkpoint_routers(ckpt):
    policy = MobileWAMPolicy.from_checkpoint(ckpt)
    acts, routes = traced_infer(policy, _obs(), seed=123)
    cfg = policy.cfg
    # bit-identical to what the policy executes for the same noise seed
    assert np.array_equal(acts, policy.infer(_obs(), seed=123).actions)
    assert routes.shape == (cfg.denoise_steps, 1, cfg.world.num_layers, 3)
    assert np.allclose(routes.sum(-1), 1.0, atol=1e-5)
    # step 0 routes the pure noise: recompute it by hand from the checkpoint's tensors
    state = load_file(str(ckpt / "model.safetensors"))
    noise = torch.randn(cfg.action_tokens, cfg.action.action_dim, generator=torch.Generator().manual_seed(123))
    with torch.no_grad():
        pooled = policy.model.action_experts[0].embed(noise[None]).mean(1)  # (1, D)
        for l in range(cfg.world.num_layers):
            w = state[f"action_experts.0.blocks.{l}.ffn.router.weight"]
            b = state[f"action_experts.0.blocks.{l}.ffn.router.bias"]
            expect = torch.softmax(pooled @ w.T + b, -1)[0].numpy()
            assert np.allclose(routes[0, 0, l], expect, atol=1e-5)
    # the later steps see the denoised actions: the weights move with the observation-conditioned trajectory
    assert not np.allclose(routes[0], routes[-1])
    assert routes[..., 1].mean() > 0.5 > max(routes[..., 0].mean(), routes[..., 2].mean())  # the loco bias


def test_routing_by_phase_pools_the_cycles_of_each_phase():
    eps = [{"key": "pick_bowl/r0/e00000", "phase": ["loco", "loco", "manip"],
            "weights": [[0.2, 0.6, 0.2], [0.4, 0.4, 0.2], [0.3, 0.1, 0.6]]},
           {"key": "pick_bowl/r0/e00001", "phase": ["manip", "mixed"], "weights": [[0.3, 0.3, 0.4], [1.0, 0.0, 0.0]]}]
    out = routing_by_phase(eps)
    assert out["loco"]["cycles"] == 2 and out["manip"]["cycles"] == 2 and out["mixed"]["cycles"] == 1
    assert np.isclose(out["loco"]["weights"]["loco"], 0.5) and np.isclose(out["manip"]["weights"]["manip"], 0.5)
    assert np.isclose(out["contrast"]["loco"], 0.5 - 0.2) and np.isclose(out["contrast"]["manip"], 0.2 - 0.5)
    assert "contrast" not in routing_by_phase(eps[1:])  # no loco cycle: no contrast
    with pytest.raises(ValueError, match="phase labels"):
        routing_by_phase([{"key": "x", "phase": ["loco"], "weights": [[1, 0, 0], [0, 1, 0]]}])


def test_phase_labels_rule():
    base = np.array([1.0, 0.2, 0.5, 0.0, 0.0])
    arm = np.array([0.1, 1.0, 0.45, 0.0, 0.5])
    assert phase_labels(base, arm, normalize=False) == ["loco", "manip", "mixed", "mixed", "manip"]
    # normalised by each curve's maximum (different units): base / 2 vs arm / 1
    assert phase_labels(base * 2, arm, normalize=True) == ["loco", "manip", "mixed", "mixed", "manip"]
    with pytest.raises(ValueError, match="length"):
        phase_labels(base, arm[:3])


def test_predicted_frames_figure(tmp_path, jitter):
    from mobilewam.vae import load_vae

    cfg = get_preset("debug")
    model = jitter(build_model(cfg, seed=0), scale=0.02).eval()
    vae = load_vae("debug")
    T = 1 + 4 * cfg.n_future + 2
    rng = np.random.default_rng(0)
    ramp = np.linspace(0, 255, 64, dtype=np.float32)
    head = np.stack([np.broadcast_to(((ramp[None, :, None] + 8 * t) % 255).astype(np.uint8), (64, 64, 3))
                     for t in range(T)])
    wrist = rng.integers(0, 255, (T, 48, 48, 3), dtype=np.uint8)
    text = torch.zeros(cfg.text_len, cfg.world.text_dim)
    text[:3] = torch.randn(3, cfg.world.text_dim)
    hw = (cfg.latent_hw[0] * 16, cfg.latent_hw[1] * 16)
    out = predicted_frames_figure(model, vae, text, head, wrist, np.zeros(18, np.float32), t0=1,
                                  out_png=str(tmp_path / "fig_s3.png"), image_hw=hw, seed=0, steps=4)
    assert out["rows"] == [1, 5, 9, 13]
    assert len(out["psnr_db"]) == 4 and all(np.isfinite(out["psnr_db"]))
    import matplotlib.image as mpimg

    img = mpimg.imread(out["png"])
    assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 400
    with pytest.raises(ValueError, match="need frames"):
        predicted_frames_figure(model, vae, text, head[:10], wrist[:10], np.zeros(18, np.float32), t0=1,
                                out_png=str(tmp_path / "x.png"), image_hw=hw)
    deploy = build_model(cfg, seed=0, deploy=True)
    with pytest.raises(ValueError, match="training model"):
        predicted_frames_figure(deploy, vae, text, head, wrist, np.zeros(18), 1, str(tmp_path / "y.png"), hw)


@pytest.mark.slow
def test_routing_heatmap_from_closed_loop_rollout(ckpt, tmp_path):
    """Fig. S8 end to end on the real simulator: a short rollout of the checkpoint, weights per cycle."""
    from pipeline.evaluate.analysis import routing_analysis
    from pipeline.evaluate.eval_protocol import EvalProtocol

    policy = MobileWAMPolicy.from_checkpoint(ckpt)
    protocol = EvalProtocol(subtasks=("open_drawer",), episodes=1, runs=1, max_steps=12)
    res = routing_analysis(policy, protocol, str(tmp_path), episodes=1)
    import matplotlib.image as mpimg

    img = mpimg.imread(res["png"])
    assert img.ndim == 3 and img.shape[0] > 300
    saved = json.loads((tmp_path / "routing.json").read_text())
    panel = saved["subtasks"]["open_drawer"]
    w = np.asarray(panel["weights"])  # (cycles, 3)
    assert w.shape == (3, 3) and np.allclose(w.sum(1), 1.0, atol=1e-5)
    assert len(panel["phase"]) == 3 and set(panel["phase"]) <= {"loco", "manip", "mixed"}
    ep = saved["episodes"][0]
    # the per-cycle weights equal the per-layer weights of the same cycles, averaged: one source, the model
    assert np.allclose(np.asarray(ep["per_layer"]).mean(1), w, atol=1e-6)
    assert (w[:, 1] > 0.5).all()  # the checkpoint's loco bias dominates every cycle
    assert len(ep["base_speed"]) == 3 and min(ep["tcp_speed"]) >= 0


def test_rollout_video_side_by_side(tmp_path):
    import cv2

    from pipeline.evaluate.analysis import write_rollout_video
    from pipeline.evaluate.closed_loop import EpisodeTrace

    rng = np.random.default_rng(0)
    tr = EpisodeTrace(frames={"third": [rng.integers(0, 255, (96, 96, 3), dtype=np.uint8) for _ in range(5)],
                              "head": [np.full((48, 48, 3), 200, np.uint8)] * 5,
                              "wrist": [np.full((48, 48, 3), 30, np.uint8)] * 5})
    path = write_rollout_video(tr, str(tmp_path / "v" / "ep.mp4"), fps=10)
    cap = cv2.VideoCapture(path)
    n, shape = 0, None
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        n, shape = n + 1, frame.shape
    cap.release()
    assert n == 5 and shape == (96, 96 * 3, 3)  # third | head | wrist, all scaled to the tallest view
    assert not list((tmp_path / "v").glob(".*"))  # no temp file left
    with pytest.raises(ValueError, match="no frames"):
        write_rollout_video(EpisodeTrace(), str(tmp_path / "none.mp4"))
