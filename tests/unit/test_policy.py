"""Deployment policy and checkpoints: determinism, shapes, normalisation, clear errors."""
import json

import numpy as np
import pytest

from mobilewam.deploy_checkpoint import load_deploy_meta, write_random_checkpoint
from mobilewam.normalize import Normalizer, Stats
from mobilewam.policy import MobileWAMPolicy
from mobilewam.types import Observation


@pytest.fixture(scope="module")
def policy(tmp_path_factory):
    return MobileWAMPolicy.from_checkpoint(write_random_checkpoint(tmp_path_factory.mktemp("c") / "ck", seed=0))


def _obs(seed=0, instruction="pick the apple from the fridge"):
    rng = np.random.default_rng(seed)
    return Observation(rng.integers(0, 255, (96, 96, 3), dtype=np.uint8),
                       rng.integers(0, 255, (80, 112, 3), dtype=np.uint8),
                       rng.normal(size=18).astype(np.float32), instruction)


def test_infer_is_deterministic_and_shaped(policy):
    a, b = policy.infer(_obs(), seed=7), policy.infer(_obs(), seed=7)
    assert a.actions.shape == (4, 13) and a.actions.dtype == np.float32
    assert np.array_equal(a.actions, b.actions)
    c = policy.infer(_obs(), seed=8)
    assert not np.array_equal(a.actions, c.actions)
    assert set(a.timing_ms) == {"encode", "backbone", "denoise", "total"}
    batch = policy.infer_batch([_obs(), _obs(1, "open the drawer")], seeds=[7, 9])
    assert np.allclose(batch[0].actions, a.actions, atol=1e-5)
    assert "pick the apple from the fridge" in policy._text and "open the drawer" in policy._text


def test_bad_state_is_refused(policy):
    o = _obs()
    o.state = np.zeros(5, np.float32)
    with pytest.raises(ValueError, match="state"):
        policy.infer(o)
    with pytest.raises(ValueError, match="uint8"):
        Observation(np.zeros((8, 8, 3), np.float32), np.zeros((8, 8, 3), np.uint8), np.zeros(18), "x")


def test_normalizer_round_trip_and_constant_dims():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(100, 4)).astype(np.float32) * [1, 2, 3, 0]
    st = Stats(x.mean(0), x.std(0), np.quantile(x, 0.01, 0), np.quantile(x, 0.99, 0))
    n = Normalizer(st, st)
    y = n.norm_actions(x)
    assert np.allclose(n.unnorm_actions(y), x, atol=1e-5) and np.all(y[:, 3] == 0)
    assert np.isclose(np.quantile(y[:, 0], 0.99), 1.0, atol=1e-4)
    with pytest.raises(ValueError, match="q99"):
        Stats.from_dict({"mean": [0], "std": [1], "q01": [0]})


def test_checkpoint_errors_name_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="config.json"):
        load_deploy_meta(tmp_path)
    ck = write_random_checkpoint(tmp_path / "ck")
    meta = json.loads((ck / "config.json").read_text())
    (ck / "config.json").write_text(json.dumps({**meta, "format": "other"}))
    with pytest.raises(ValueError, match="format"):
        load_deploy_meta(ck)


@pytest.mark.gpu
def test_cuda_graph_denoiser_matches_eager(tmp_path):
    import torch

    ck = write_random_checkpoint(tmp_path / "ck", seed=0)
    graphed = MobileWAMPolicy.from_checkpoint(ck, device="cuda", cuda_graphs=True)
    eager = MobileWAMPolicy.from_checkpoint(ck, device="cuda", cuda_graphs=False)
    for s in (1, 2):  # the second call replays the captured graph with new inputs
        a, b = graphed.infer(_obs(s), seed=s), eager.infer(_obs(s), seed=s)
        assert np.allclose(a.actions, b.actions, atol=1e-4)
    assert torch.cuda.is_available() and graphed._graphs


def test_deployed_conditioning_equals_the_training_samples(policy, tmp_path):
    """The policy's instruction embedding and current-frame latent of an observation are what the training loader
    feeds the model for the same frame (an instruction longer than text_len included: encoding a cut prompt gave
    different embeddings, a train / deploy mismatch)."""
    from training.data import Collate, ShardReader, open_dataset, synthetic_episodes, write_synthetic_dataset

    write_synthetic_dataset(str(tmp_path / "ds"), episodes=1, steps=8)
    info = open_dataset(str(tmp_path / "ds"))
    ep = synthetic_episodes(1, 8, 0)[0]
    assert len(policy.text_encoder.encode([ep.instruction])[0]) > policy.cfg.text_len  # a long prompt
    rec = ShardReader(info.shards, info.counts).read(0, 0)
    row = Collate(policy.cfg, info).one(rec)
    t = rec["meta.json"]["step"]
    obs = Observation(ep.head_rgb[t], ep.wrist_rgb[t], ep.state[t], ep.instruction)
    np.testing.assert_allclose(policy.text_embedding(ep.instruction)[0].numpy(), row["text"], atol=1e-6)
    np.testing.assert_allclose(policy.encode_frames([obs])[0, :, 0].numpy(), row["latents"][:, 0], atol=5e-3)


def test_sample_temperature_zero_is_deterministic(tmp_path):
    from mobilewam.config import get_preset

    pol = MobileWAMPolicy.from_checkpoint(write_random_checkpoint(tmp_path / "ck", seed=0))
    a, b = pol.infer(_obs(), seed=1).actions, pol.infer(_obs(), seed=2).actions
    assert not np.allclose(a, b)
    pol.cfg.sample_temperature = 0.0  # the flow from the origin: the seed no longer matters
    c, d = pol.infer(_obs(), seed=1).actions, pol.infer(_obs(), seed=2).actions
    assert np.array_equal(c, d) and not np.allclose(c, a)
    with pytest.raises(ValueError, match="sample_temperature"):
        get_preset("debug", sample_temperature=-1.0)
