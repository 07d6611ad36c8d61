"""Sharded streaming init (meta -> fully_shard -> to_empty -> each rank fills its own rows) == the unsharded build
with the same (keyed) rule, bit for bit, on 1, 2 and 3 gloo ranks: random and from a sharded diffusers folder
(fp32 and bf16), with tiny row chunks so that shard boundaries fall inside chunks, activation-checkpoint wrappers
(parameter names change) and the two-expert ablation. Also: the world expert equals the folder, CoF blocks equal
its final blocks, MoE experts equal the dense FFN, and the keyed rule depends on the seed.
"""
import pytest
import torch

from mobilewam.config import apply_ablation, get_preset
from mobilewam.model.mobilewam import build_model
from mobilewam.weights import WanFolder

CASES = {  # name -> (ablation, folder dtype or None for random, parallelize kwargs, chunk_elems)
    "random": ("full", None, {}, 64),
    "random_default_chunks": ("two_experts_bidir", None, {"activation_checkpointing": True}, None),
    "pretrained": ("full", "fp32", {"activation_checkpointing": True}, 64),
    "pretrained_bf16": ("two_experts_bidir", "bf16", {}, None),
}
SEED = 3


def save_tiny_wan(path: str, world, dtype: torch.dtype, seed: int = 0) -> str:
    """A random diffusers WanTransformer3DModel folder, sharded into several safetensors files."""
    from diffusers import WanTransformer3DModel

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        m = WanTransformer3DModel(**{k: (list(v) if isinstance(v, tuple) else v) for k, v in world.__dict__.items()})
    with torch.no_grad():  # diffusers zero-initialises nothing we rely on; make every tensor distinctive anyway
        g = torch.Generator().manual_seed(seed + 1)
        for p in m.parameters():
            p.add_(torch.randn(p.shape, generator=g) * 0.01)
    m.to(dtype).save_pretrained(path, max_shard_size="60KB")
    return path


def _rank(rank: int, world: int, store: str, folders: dict, out: str) -> None:
    import torch.distributed as dist
    from torch.distributed.checkpoint.state_dict import StateDictOptions, get_model_state_dict
    from torch.distributed.device_mesh import init_device_mesh

    from mobilewam.parallelize import build_sharded_model

    torch.set_num_threads(1)
    dist.init_process_group("gloo", store=dist.FileStore(store, world), rank=rank, world_size=world)
    try:
        mesh = init_device_mesh("cpu", (world,), mesh_dim_names=("dp",))
        got = {}
        for name, (ablation, dtype, kw, chunk) in CASES.items():
            cfg = apply_ablation(get_preset("debug"), ablation)
            model = build_sharded_model(cfg, mesh, seed=SEED, init="sharded", world=folders.get(dtype),
                                        chunk_elems=chunk, **kw)
            got[name] = get_model_state_dict(model, options=StateDictOptions(full_state_dict=True, cpu_offload=True))
        if rank == 0:
            torch.save(got, out)
    finally:
        dist.destroy_process_group()


def sharded_states(world: int, folders: dict, tmp_path) -> dict:
    import torch.multiprocessing as mp

    ctx = mp.get_context("spawn")
    out, store = str(tmp_path / f"states_{world}.pt"), str(tmp_path / f"store_{world}")
    procs = [ctx.Process(target=_rank, args=(r, world, store, folders, out)) for r in range(world)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(timeout=600)
    assert [p.exitcode for p in procs] == [0] * world, f"ranks failed: {[p.exitcode for p in procs]}"
    return torch.load(out, weights_only=True)


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    base = tmp_path_factory.mktemp("wan_folders")
    world = get_preset("debug").world
    return {"fp32": save_tiny_wan(str(base / "fp32"), world, torch.float32),
            "bf16": save_tiny_wan(str(base / "bf16"), world, torch.bfloat16, seed=5)}


def reference(name: str, folders: dict) -> dict:
    ablation, dtype, _, chunk = CASES[name]
    cfg = apply_ablation(get_preset("debug"), ablation)
    src = WanFolder(folders[dtype]) if dtype else None
    return build_model(cfg, seed=SEED, rule="keyed", world_source=src, chunk_elems=chunk).state_dict()


def test_keyed_rule_clones_and_pretrained_world(folders):
    """One process: the world expert equals the folder, CoF blocks its final blocks, MoE experts the dense FFN."""
    from mobilewam.weights import load_world_state

    sd = reference("pretrained", folders)
    folder = load_world_state(folders["fp32"])
    assert folder and all(torch.equal(sd["world." + k], v) for k, v in folder.items())
    L, n = get_preset("debug").world.num_layers, get_preset("debug").cof.blocks_per_module
    cof = {k: v for k, v in sd.items() if k.startswith("cof.steps.") and ".blocks." in k}
    assert cof
    for k, v in cof.items():
        step_j, rest = k.split(".blocks.", 1)[1].split(".", 1)
        assert torch.equal(v, folder[f"blocks.{L - n + int(step_j)}.{rest}"]), k
    experts = [k for k in sd if ".ffn.experts.1." in k]
    assert experts and all(torch.equal(sd[k], sd[k.replace(".experts.1.", ".experts.0.")]) for k in experts)
    bf = load_world_state(folders["bf16"])
    sd16 = reference("pretrained_bf16", folders)
    assert all(v.dtype == torch.bfloat16 and torch.equal(sd16["world." + k], v.float()) for k, v in bf.items())
    # the keyed rule depends on the seed (random parts), not on the folder (pretrained parts)
    other = build_model(get_preset("debug"), seed=SEED + 1, rule="keyed").state_dict()
    rand = reference("random", folders)
    assert not torch.equal(other["action_experts.0.action_embed.weight"], rand["action_experts.0.action_embed.weight"])


@pytest.mark.slow
@pytest.mark.parametrize("world", [1, 2, 3])
def test_sharded_init_equals_unsharded(world, folders, tmp_path):
    got = sharded_states(world, folders, tmp_path)
    for name in CASES:
        want = reference(name, folders)
        g = {k.replace("_checkpoint_wrapped_module.", ""): v for k, v in got[name].items()}
        assert g.keys() == want.keys(), name
        diff = [k for k in want if not torch.equal(g[k], want[k])]
        assert not diff, (world, name, diff[:5])
