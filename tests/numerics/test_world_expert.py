"""The world expert is Wan: official diffusers checkpoints load unchanged and the video forward matches."""
import json

import pytest
import torch
from diffusers import WanTransformer3DModel

from mobilewam.config import get_preset
from mobilewam.model.mobilewam import build_model
from mobilewam.model.wan import WanWorldExpert
from mobilewam.weights import build_from_wan, load_world_state, read_world_config

TINY = dict(patch_size=(1, 2, 2), num_attention_heads=2, attention_head_dim=16, in_channels=48, out_channels=48,
            text_dim=32, freq_dim=32, ffn_dim=64, num_layers=3, cross_attn_norm=True, eps=1e-6,
            rope_max_seq_len=1024, qk_norm="rms_norm_across_heads")


@pytest.fixture(scope="module")
def wan_dir(tmp_path_factory):
    torch.manual_seed(0)
    ref = WanTransformer3DModel(**TINY).eval()
    with torch.no_grad():  # move away from the init so every parameter matters
        for p in ref.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    d = tmp_path_factory.mktemp("wan") / "transformer"
    ref.save_pretrained(d, max_shard_size="20KB")  # sharded: exercises the index file
    return d, ref


@pytest.fixture(scope="module")
def wan_path(wan_dir):
    return wan_dir[0]


def test_sharded_checkpoint_loads_without_unexpected_keys(wan_path):
    wan_dir = wan_path
    assert (wan_dir / "diffusion_pytorch_model.safetensors.index.json").is_file()
    cfg = read_world_config(wan_dir)
    state = load_world_state(wan_dir)
    ours = WanWorldExpert(cfg)
    assert set(state) == set(ours.state_dict())
    ours.load_state_dict(state, strict=True)
    # the full MobileWAM keeps the same keys under `world.`
    model = build_from_wan(wan_dir, get_preset("debug"))
    assert all(torch.equal(model.state_dict()["world." + k], v) for k, v in state.items())


@pytest.mark.parametrize("per_token", [False, True])
def test_video_forward_matches_diffusers(wan_dir, per_token):
    wan_dir, ref = wan_dir
    ours = WanWorldExpert(read_world_config(wan_dir)).eval()
    ours.load_state_dict(load_world_state(wan_dir), strict=True)
    g = torch.Generator().manual_seed(1)
    x = torch.randn(2, 48, 3, 4, 8, generator=g)
    ctx = torch.randn(2, 7, 32, generator=g)
    if per_token:  # TI2V convention: first latent frame clean (t = 0), the rest noisy
        L = 3 * 2 * 4
        t = torch.cat([torch.zeros(2, 8), torch.tensor([[700.0], [150.0]]).expand(2, L - 8)], dim=1)
    else:
        t = torch.tensor([500.0, 20.0])
    with torch.no_grad():
        a = ref(x, t, ctx).sample
        b = ours(x, t, ctx)
    assert a.shape == b.shape == x.shape
    assert (a - b).abs().max().item() <= 1e-5
    assert a.abs().mean() > 0.1  # a meaningful output, not zeros


def test_config_json_is_refused_when_not_wan(tmp_path):
    (tmp_path / "config.json").write_text(json.dumps({"_class_name": "UNet2DModel"}))
    with pytest.raises(ValueError, match="WanTransformer3DModel"):
        read_world_config(tmp_path)


def test_state_dict_mismatch_is_refused(wan_path):
    state = load_world_state(wan_path)
    state.pop("blocks.0.ffn.net.2.weight")
    model = build_model(get_preset("debug", **{"world.num_layers": 3}))
    with pytest.raises(ValueError, match="missing"):
        model.load_world(state)


def test_full_preset_world_expert_has_wan_5b_parameter_count():
    cfg = get_preset("wan2.2-ti2v-5b")
    with torch.device("meta"):
        world = WanWorldExpert(cfg.world)
    assert sum(p.numel() for p in world.parameters()) == 4_999_787_712
    ref_keys = set(WanTransformer3DModel(**{**TINY, "num_layers": 1}).state_dict())
    ours_keys = {k for k in world.state_dict() if not k.startswith("blocks.") or k.startswith("blocks.0.")}
    assert ours_keys == ref_keys
