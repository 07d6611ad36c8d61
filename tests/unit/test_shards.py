"""pipeline.shards / pipeline.manifest: windowing rule, record layout, manifest, resume, overwrite, verify."""
import json
import os

import numpy as np
import pytest

from mobilewam.config import get_preset
from mobilewam.text import load_text_encoder
from mobilewam.types import SAMPLE_KEYS, Episode
from mobilewam.vae import load_vae
from mobilewam.frames import composite
from pipeline.manifest import iter_samples, load_instructions, load_manifest, shard_paths, sha256_file, verify
from pipeline.shards import DatasetWriter, WindowSpec

HW = (32, 64)


@pytest.fixture(scope="module")
def models():
    return load_vae("debug"), load_text_encoder("debug")


def spec(**kw) -> WindowSpec:
    return WindowSpec(**{"n_future": 2, "action_chunks": 2, "horizon": 4, "image_hw": HW, **kw})


def episode(i: int, T: int = 14, instruction: str = "pick up the cup", d_a: int = 13) -> Episode:
    rng = np.random.default_rng(i)
    # frame t is a flat image of grey level 10 * t: each frame is identifiable
    head = np.stack([np.full((16, 16, 3), 10 * t + i, np.uint8) for t in range(T)])
    wrist = np.stack([np.full((24, 24, 3), 255 - 10 * t, np.uint8) for t in range(T)])
    return Episode(f"ep{i:02d}", head, wrist, rng.normal(size=(T, d_a)), rng.normal(size=(T, 18)), instruction)


def write(out, eps, models, **kw):
    vae, text = models
    with DatasetWriter(str(out), kw.pop("spec", spec()), vae, text, robot="fetch", source="sim", **kw) as w:
        for ep in eps:
            w.add_episode(ep)
        return w


def test_window_spec_from_model_and_validation():
    s = WindowSpec.from_model(get_preset("debug"))
    assert (s.n_future, s.action_chunks, s.horizon, s.stride, s.image_hw) == (3, 1, 4, 4, (64, 128))
    assert s.clip_len == 13 and s.latent_shape == (4, 4, 8) and s.starts(9) == [0, 4, 8]
    assert WindowSpec.from_model(get_preset("debug"), stride=2).stride == 2
    with pytest.raises(ValueError, match="multiples of 16"):
        WindowSpec(n_future=1, action_chunks=1, horizon=4, image_hw=(40, 64))
    with pytest.raises(ValueError, match="n_future"):
        WindowSpec(n_future=-1, action_chunks=1, horizon=4, image_hw=HW)


def test_windowing_rule_matches_definition(tmp_path, models):
    vae, _ = models
    ep = episode(0, T=14)
    write(tmp_path, [ep], models)
    samples = list(iter_samples(str(tmp_path)))
    s = spec()
    assert [x["meta"]["step"] for x in samples] == [0, 4, 8, 12]
    frames = np.stack([composite(ep.head_rgb[t], ep.wrist_rgb[t], HW) for t in range(14)])
    for x in samples:
        t = x["meta"]["step"]
        idx = [min(t + i, 13) for i in range(s.clip_len)]  # current frame first; past the end: last frame
        want = vae.encode(frames[idx][None])[0]  # batch of 1 vs the writer's batch of 4: fp32 rounding only
        np.testing.assert_allclose(x["latents"].astype(np.float32), want, atol=2e-3, rtol=2e-3)
        n = min(8, 14 - t)
        np.testing.assert_array_equal(x["actions"][:n], ep.actions[t:t + n])
        assert (x["actions"][n:] == 0).all() and x["action_mask"].tolist() == [1] * n + [0] * (8 - n)
        np.testing.assert_array_equal(x["state"], ep.state[t])
        assert x["meta"] == {"instruction_key": x["meta"]["instruction_key"], "episode": "ep00", "step": t,
                             "source": "sim", "robot": "fetch", "frame_index": t}
        assert x["latents"].dtype == np.float16 and x["actions"].dtype == np.float32
    # the current-frame latent equals the one-frame encode deployment does
    np.testing.assert_allclose(samples[1]["latents"][:, 0].astype(np.float32),
                               vae.encode(frames[4][None, None])[0, :, 0], atol=2e-3)


def test_invalid_frames_drop_their_windows(tmp_path, models):
    ep = episode(1, T=14)
    ep.frame_valid[5] = False  # touches the clips starting at 0 (0..8) and 4 (4..12)
    write(tmp_path, [ep], models)
    assert [x["meta"]["step"] for x in iter_samples(str(tmp_path))] == [8, 12]
    assert load_manifest(str(tmp_path))["episodes"][0]["windows_dropped"] == 2


def test_manifest_counts_checksums_stats_instructions(tmp_path, models):
    eps = [episode(0), episode(1, instruction="pick up   the cup"), episode(2, T=9, instruction="open it")]
    write(tmp_path, eps, models, maxcount=3, profile={"name": "test"})
    with DatasetWriter(str(tmp_path), spec(), *models, robot="fetch", source="sim", maxcount=3,
                       profile={"name": "test"}) as w:
        w.skip_episode("ep09", "NaN in joint stream /joint_states at t=1.2")
    m = load_manifest(str(tmp_path))
    assert m["counts"] == {"episodes": 3, "samples": 4 + 4 + 3, "shards": 2 + 2 + 1, "skipped": 1}
    assert m["skipped"] == [{"episode": "ep09", "reason": "NaN in joint stream /joint_states at t=1.2"}]
    for sh in m["shards"]:
        assert sha256_file(os.path.join(tmp_path, "shards", sh["name"])) == sh["sha256"]
    acts = np.concatenate([e.actions for e in eps])
    np.testing.assert_allclose(m["stats"]["actions"]["mean"], acts.mean(0), rtol=1e-5)
    np.testing.assert_allclose(m["stats"]["actions"]["q99"], np.quantile(acts, 0.99, axis=0), rtol=1e-5)
    np.testing.assert_allclose(m["stats"]["state"]["std"], np.concatenate([e.state for e in eps]).std(0),
                               rtol=1e-5)
    inst = load_instructions(str(tmp_path))
    assert len(inst) == 2 and m["instructions"]["count"] == 2  # whitespace-equal prompts share one key
    te = m["text_encoder"]
    assert {k: te[k] for k in ("spec", "dim", "kind")} == {"spec": "debug", "dim": 32, "kind": "debug"}
    assert len(te["config_sha256"]) == 64 and m["profile"] == {"name": "test"}
    assert m["vae_identity"]["kind"] == "debug" and m["latent"] == {"channels": 48, "spatial": 16, "temporal": 4}
    assert m["augment"] is None  # "auto": no augmented copies for the debug VAE
    keys = {x["meta"]["instruction_key"] for x in iter_samples(str(tmp_path))}
    assert keys == set(inst) and all(v.shape[1] == 32 for v in inst.values())


def test_webdataset_reads_the_shards(tmp_path, models):
    import webdataset as wds

    write(tmp_path, [episode(0)], models)
    got = list(wds.WebDataset(shard_paths(str(tmp_path)), shardshuffle=False))
    assert len(got) == 4 and set(got[0]) - {"__key__", "__url__", "__local_path__"} == set(SAMPLE_KEYS)


def test_crash_mid_episode_then_resume_is_byte_identical(tmp_path, models):
    eps = [episode(i) for i in range(3)]
    write(tmp_path / "clean", eps, models, maxcount=3)

    def exploding(ep, at):
        def frames():
            for t in range(ep.length):
                if t == at:
                    raise RuntimeError("killed")
                yield composite(ep.head_rgb[t], ep.wrist_rgb[t], HW), True
        return frames()

    out = tmp_path / "resumed"
    w = DatasetWriter(str(out), spec(), *models, robot="fetch", source="sim", maxcount=3)
    w.add_episode(eps[0])
    with pytest.raises(RuntimeError, match="killed"):
        w.add_stream("ep01", eps[1].actions, eps[1].state, exploding(eps[1], 11), eps[1].instruction)
    assert not w.has_episode("ep01")
    assert sorted(os.listdir(out / "shards")) == ["ep00-0000.tar", "ep00-0001.tar"]  # no partial shard
    w2 = DatasetWriter(str(out), spec(), *models, robot="fetch", source="sim", maxcount=3)
    for ep in eps:
        if not w2.has_episode(ep.episode_id):
            w2.add_episode(ep)
    w2.close()
    a, b = load_manifest(str(tmp_path / "clean")), load_manifest(str(out))
    assert a == b
    for sh in a["shards"]:
        assert (tmp_path / "clean" / "shards" / sh["name"]).read_bytes() == (out / "shards" / sh["name"]).read_bytes()


def test_overwrite_and_settings_mismatch(tmp_path, models):
    write(tmp_path, [episode(0)], models)
    with pytest.raises(ValueError, match="other settings .*window.*--overwrite"):
        DatasetWriter(str(tmp_path), spec(n_future=1), *models, robot="fetch", source="sim")
    write(tmp_path, [episode(1)], models, spec=spec(n_future=1), overwrite=True)
    m = load_manifest(str(tmp_path))
    assert [e["episode"] for e in m["episodes"]] == ["ep01"] and m["window"]["n_future"] == 1
    with pytest.raises(ValueError, match="already in"):
        write(tmp_path, [episode(1)], models, spec=spec(n_future=1))


def test_shape_mismatch_is_a_clear_error(tmp_path, models):
    vae, text = models
    w = DatasetWriter(str(tmp_path), spec(), vae, text, robot="fetch", source="sim", action_dim=13)
    with pytest.raises(ValueError, match="ep03: action dim 7 != dataset's 13"):
        w.add_episode(episode(3, d_a=7))
    ep = episode(4)
    with pytest.raises(ValueError, match="ep04 step 0: frame"):
        w.add_stream("ep04", ep.actions, ep.state, iter([(np.zeros((8, 8, 3), np.uint8), True)]), "x")
    assert os.listdir(tmp_path / "shards") == []


def test_verify_catches_tampering(tmp_path, models):
    write(tmp_path, [episode(0), episode(1)], models, maxcount=3)
    assert verify(str(tmp_path))["ok"]
    m = load_manifest(str(tmp_path))
    victim = tmp_path / "shards" / m["shards"][1]["name"]
    data = bytearray(victim.read_bytes())
    data[2000] ^= 0xFF
    victim.write_bytes(bytes(data))
    rep = verify(str(tmp_path))
    assert not rep["ok"] and any(m["shards"][1]["name"] in e and "checksum" in e for e in rep["errors"])
    victim.write_bytes(bytes(data[:1536]))  # truncated shard: fewer samples
    assert any("samples, manifest says" in e for e in verify(str(tmp_path))["errors"])
    os.remove(victim)
    (tmp_path / "shards" / "extra-0000.tar").write_bytes(b"")
    errs = verify(str(tmp_path))["errors"]
    assert any("missing" in e for e in errs) and any("extra-0000.tar is on disk but not" in e for e in errs)
    (tmp_path / "manifest.json").write_text(json.dumps({"schema_version": 99}))
    assert "schema_version 99" in verify(str(tmp_path))["errors"][0]
