"""2-rank FSDP2 over gloo (torch.multiprocessing + FileStore) == 1-process unsharded training, each rank holding
only its shard; activation checkpointing, the two-expert ablation (blocks called twice per layer) and the
consolidated deployment export included; also with the root as the only FSDP unit (``parallel.shard_blocks=False``).

Tolerance: losses and grad norms agree to 2e-5 relative (measured ~1e-6: only the fp32 summation order of the
data-parallel gradient average differs); exported weights to 1e-5 absolute.
"""
import pytest
import torch

from mobilewam.deploy_checkpoint import load_deploy_model
from training.config import get_train_preset
from training.loop import Job, spawn_local, train_loop

KEYS = ("loss", "loss_action", "loss_video", "loss_cof_1", "loss_cof_2", "loss_cof_3", "grad_norm")


@pytest.fixture(scope="module")
def dataset(train_dataset):  # tests/conftest.py
    return train_dataset


def close(a: float, b: float, rel: float = 2e-5) -> bool:
    return abs(a - b) <= rel * max(abs(a), abs(b), 1e-6)


@pytest.mark.slow
def test_two_rank_fsdp_equals_one_process(dataset, tmp_path):
    full = get_train_preset("debug", max_steps=3, **{"parallel.activation_checkpointing": True})
    two = get_train_preset("debug", max_steps=2, ablation="two_experts_bidir", export_deploy=False)
    # the root as the only FSDP unit (the CPU quickstart's layout), multi-tensor optimiser kernels on DTensors
    root = get_train_preset("debug", max_steps=2, export_deploy=False,
                            **{"parallel.shard_blocks": False, "optim.foreach": True})
    jobs = [(full, "full"), (two, "two"), (root, "root")]

    def mk(cfg, run):
        return Job(cfg.to_dict(), dataset, str(tmp_path / run), torch_threads=1, save_checkpoints=False,
                   write_logs=False).to_dict()

    sharded = spawn_local([mk(c, f"fsdp_{n}") for c, n in jobs], world_size=2)
    for (cfg, name), ranks in zip(jobs, sharded):
        ref = train_loop(mk(cfg, f"ref_{name}"))  # one process, plain (unsharded) module
        assert len(ranks) == 2  # losses are averaged over ranks: both report the same
        assert [[h[k] for k in KEYS if k in h] for h in ranks[0]["history"]] == \
            [[h[k] for k in KEYS if k in h] for h in ranks[1]["history"]]
        assert [r["grad_accum"] for r in ranks] == [1, 1] and ref["grad_accum"] == 2
        for got, want in zip(ranks[0]["history"], ref["history"]):
            for k in KEYS:
                if k in want:
                    assert close(got[k], want[k]), (name, got["step"], k, got[k], want[k])
        # ZeRO-3: every rank stores about half of every tensor, and together exactly the model once
        total = ref["total_params"]
        assert ref["local_params"] == total and all(r["total_params"] == total for r in ranks)
        assert sum(r["local_params"] for r in ranks) == total
        assert all(0.4 * total < r["local_params"] < 0.6 * total for r in ranks)
    # the consolidated export of the sharded run equals the unsharded run's, without any CoF parameter
    got, meta = load_deploy_model(tmp_path / "fsdp_full" / "deploy")
    want, _ = load_deploy_model(tmp_path / "ref_full" / "deploy")
    sd_got, sd_want = got.state_dict(), want.state_dict()
    assert sd_got.keys() == sd_want.keys() and not any(k.startswith("cof.") for k in sd_got)
    assert max((sd_got[k] - sd_want[k]).abs().max().item() for k in sd_got) < 1e-5
    assert meta["extra"]["step"] == 3 and meta["norm"]["actions"]["q99"]
    assert torch.isfinite(torch.cat([v.flatten() for v in sd_got.values()])).all()


@pytest.mark.parametrize("shard_blocks", [True, False])
def test_shard_blocks_sets_the_fsdp_units(shard_blocks, tmp_path):
    """shard_blocks=True: every block is its own FSDP unit; False: only the root is (blocks stay plain modules)."""
    import torch.distributed as dist
    from torch.distributed.device_mesh import init_device_mesh
    from torch.distributed.fsdp import FSDPModule

    from mobilewam.config import get_preset
    from mobilewam.parallelize import block_lists, build_sharded_model

    dist.init_process_group("gloo", store=dist.FileStore(str(tmp_path / "store"), 1), rank=0, world_size=1)
    try:
        mesh = init_device_mesh("cpu", (1,), mesh_dim_names=("dp",))
        model = build_sharded_model(get_preset("debug"), mesh, shard_blocks=shard_blocks)
        blocks = [b for _, bl in block_lists(model) for b in bl]
        assert blocks and isinstance(model, FSDPModule)
        assert [isinstance(b, FSDPModule) for b in blocks] == [shard_blocks] * len(blocks)
    finally:
        dist.destroy_process_group()
