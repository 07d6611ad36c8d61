"""The memory plan's arithmetic (training.plan) against hand-computed small cases, and the LiveBytes probe."""
import pytest
import torch

from mobilewam.config import get_preset
from training import plan as P
from training.memory_probe import LiveBytes


def test_shard_numel_pads_dim0_to_the_world_size():
    u = P.Unit("u", [(10, 3), (7,)])
    assert u.numel == 37
    assert u.shard_numel(4) == 3 * 3 + 2  # ceil(10/4) rows of 3, ceil(7/4)
    assert u.shard_numel(1) == 37


def _toy():
    root = P.Unit("root", [(8, 2)])  # 16
    return root, [P.Unit("a", [(4, 4)]), P.Unit("b", [(6, 2)])]  # 16, 12; 44 in all


def test_static_bytes_by_hand():
    root, units = _toy()
    inp = P.PlanInput(get_preset("debug"), workers=2, param_dtype="bf16", reduce_dtype="fp32")
    s = P.static_bytes(inp, root, units)
    shard = 8 + 8 + 6  # root (4, 2)->8, a (2, 4)->8, b (3, 2)->6 elements per rank
    assert s["parameters"] == 4 * shard and s["gradients"] == 4 * shard and s["optimiser"] == 8 * shard
    # root + running + prefetched unit in bf16, the running unit's bf16 grads + fp32 reduce-scatter copy
    assert s["all-gather"] == 2 * (16 + 2 * 16) + (2 + 4) * 16
    inp.reshard_after_forward = False  # everything gathered from forward to backward
    assert P.static_bytes(inp, root, units)["all-gather"] == 2 * 44 + 6 * 16
    inp.reshard_after_forward, inp.shard_blocks = True, False  # one unit: the whole model
    assert P.static_bytes(inp, root, units)["all-gather"] == 2 * 44 + 6 * 44
    inp.optimizer = False
    assert P.static_bytes(inp, root, units)["optimiser"] == 0
    one = P.static_bytes(P.PlanInput(get_preset("debug"), workers=1, param_dtype="bf16"), root, units)
    assert one == {"parameters": 176, "gradients": 176, "optimiser": 352, "all-gather": 88}  # plain module


def test_init_peak_by_route_by_hand():
    from mobilewam.model.init_rule import CHUNK_ELEMS

    root, units = _toy()  # 44 elements, 22 per rank on 2 ranks (see above)
    inp = P.PlanInput(get_preset("debug"), workers=2, init="sharded")
    assert P.init_bytes(inp, root, units) == 4 * (22 + CHUNK_ELEMS)  # shards + one random chunk
    inp.init = "rank0"  # the full model lives on rank 0's host, the GPU holds the shards
    assert P.init_bytes(inp, root, units) == 4 * 22
    inp.init = "replicated"  # the full fp32 model on every GPU, plus its shards while sharding
    assert P.init_bytes(inp, root, units) == 4 * (44 + 22)
    assert P.init_bytes(P.PlanInput(get_preset("debug"), workers=1), root, units) == 4 * 44
    with pytest.raises(ValueError, match="init must be one of"):
        P.PlanInput(get_preset("debug"), init="lazy")


def test_init_peak_alone_can_refuse_a_plan():
    cfg = get_preset("small")
    fits = P.make_plan(P.PlanInput(cfg, workers=8, micro_batch=1, gpu_mem_gib=2.9, init="sharded"))
    rep = P.make_plan(P.PlanInput(cfg, workers=8, micro_batch=1, gpu_mem_gib=2.9, init="replicated"))
    assert rep.total == fits.total and rep.init_peak > rep.total  # same training peak, larger init
    assert fits.fits and not rep.fits


def test_activation_bytes_by_hand(monkeypatch):
    coeffs = {"tok_width": 2.0, "tok_ffn": 1.0, "ctx_width": 0.5, "kv_cat": 3.0, "outside": 10.0, "transient": 0.5,
              "transient_ac": 0.25}
    monkeypatch.setitem(P.ACTIVATION_COEFFS, "fp32", coeffs)
    root = P.Unit("root", [], {"outside": 4.0}, 4.0)
    units = [P.Unit("w", [], {"tok_width": 10.0, "tok_ffn": 20.0, "ctx_width": 4.0}, 7.0),
             P.Unit("a", [], {"tok_width": 1.0, "kv_cat": 2.0}, 1.0)]
    a = P.activation_bytes(root, units, "fp32", checkpointing=False)
    assert a.per_unit == [20 + 20 + 2, 2 + 6, 40]  # 42, 8, root 40
    assert a.saved == 90 and a.transient == 0.5 * 42
    assert a.peak(3) == 3 * (90 + 21)
    c = P.activation_bytes(root, units, "fp32", checkpointing=True)
    assert c.saved == 4 * (7 + 1) + 40  # fp32 unit inputs + the root's activations
    assert c.transient == (1 + 0.25) * 42  # the largest unit recomputed, plus its backward


def test_unit_features_of_the_debug_preset_by_hand():
    cfg = get_preset("debug")  # D 32, F 64, 8 tokens / frame, 4 frames, context 8 + 1, 4 action tokens
    f = P.unit_features(cfg)
    world, w_in = f["world.blocks"]
    assert world == {"tok_width": 32 * 32, "tok_ffn": 32 * 64, "ctx_width": 9 * 32, "kv_cat": 0, "outside": 0}
    assert w_in == (32 + 2 * 8) * 32
    act, a_in = f["action_experts.0.blocks"]
    assert act == {"tok_width": 4 * 32, "tok_ffn": 4 * 64 * 3, "ctx_width": 9 * 32, "kv_cat": (8 + 4) * 32,
                   "outside": 0}
    assert a_in == 4 * 32
    cof, c_in = f["cof.steps"]
    assert cof["tok_width"] == 2 * 8 * 32 and cof["tok_ffn"] == 2 * 8 * 64 and cof["ctx_width"] == (9 + 8) * 32
    assert c_in == 2 * 8 * 32
    assert f["root"][0]["outside"] == (32 + 9 + (4 + 2) * 8) * 32 + 8 * 32


def test_units_cover_every_parameter_of_the_meta_model():
    from mobilewam.flops import param_table

    for name in ("debug", "wan2.2-ti2v-5b"):
        cfg = get_preset(name)
        root, units = P.fsdp_units(cfg)
        assert root.numel + sum(u.numel for u in units) == param_table(cfg)["total (training)"]
    head = 3072 * 192 + 192 + 2 * 3072  # a CoF step's velocity head (proj_out to 48 x 2 x 2, modulation table)
    assert len(units) == 30 + 30 + 3 and max(u.numel for u in units) == 3 * units[0].numel + head


def test_plan_largest_micro_batch_is_the_edge_of_fitting():
    cfg = get_preset("small")
    inp = P.PlanInput(cfg, workers=8, micro_batch=1, gpu_mem_gib=6.0, global_batch=64)
    plan = P.make_plan(inp)
    m = plan.max_micro_batch
    assert m >= 1
    inp.micro_batch = m
    assert P.make_plan(inp).fits
    inp.micro_batch = m + 1
    assert not P.make_plan(inp).fits
    assert plan.max_micro_batch_valid <= m and 64 % (plan.max_micro_batch_valid * 8) == 0
    assert plan.activations_ac < plan.activations_no_ac


def test_live_bytes_counts_storages_once_until_freed():
    with LiveBytes() as mem:
        a = torch.empty(1000, 250)  # 1,000,000 bytes
        v = a.view(-1)[:10]  # a view: no new storage
        assert mem.live == 1_000_000
        b = a * 2
        assert mem.live == 2_000_000 and mem.peak == 2_000_000
        del a, v
        assert mem.live == 1_000_000
        del b
    assert mem.live == 0 and mem.peak == 2_000_000
    w = torch.empty(500, 500)
    with LiveBytes() as mem:  # a view of a tensor made before (a weight's .t()) is no allocation
        wt = w.t()
        wt.mul_(2)
        assert mem.live == 0
    pre = torch.empty(1000)  # FSDP2 frees / re-allocates unsharded parameters with storage.resize_
    with LiveBytes() as mem:
        pre.untyped_storage().resize_(0)
        assert mem.live == -4000
        pre.untyped_storage().resize_(8000)
        assert mem.live == 4000 and mem.peak == 4000


@pytest.mark.parametrize("argv,code,text", [
    (["--config", "paper", "--workers", "8", "--gpu-mem", "80"], 0, "fits: YES"),
    (["--config", "paper", "--workers", "8", "--gpu-mem", "20"], 1, "fits: NO"),
])
def test_cli_plan(argv, code, text, capsys):
    from jobs.cli import main

    assert main(["train", "--plan", *argv]) == code
    assert text in capsys.readouterr().out


def test_cli_train_without_data_is_refused(capsys):
    from jobs.cli import main

    assert main(["train", "--config", "debug"]) == 2
    assert "--data and --out are required" in capsys.readouterr().err


def test_cpu_offload_moves_shards_and_adamw_to_the_host_by_hand():
    root, units = _toy()  # 44 elements; per rank on 2: root 8, a 8, b 6 (see test_static_bytes_by_hand)
    inp = P.PlanInput(get_preset("debug"), workers=2, param_dtype="bf16", reduce_dtype="fp32", cpu_offload=True)
    s = P.static_bytes(inp, root, units)
    moving = 8 + 2 * 8  # the root's shard + the running and prefetched units' (the larger unit's shard, 8)
    assert s == {"parameters": 4 * moving, "gradients": 4 * moving, "optimiser": 0,
                 "all-gather": 2 * (16 + 2 * 16) + (2 + 4) * 16}  # the all-gather buffers stay on the GPU
    assert P.host_bytes(inp, root, units) == 16 * 22  # fp32 params + grads + AdamW's two moments, per rank
    assert P.init_bytes(inp, root, units) == 0  # the sharded route fills host shards
    inp.init = "replicated"  # the full model is built on the GPU first
    assert P.init_bytes(inp, root, units) == 4 * 44
    inp.init = "rank0"  # broadcast one tensor at a time through the GPU: the largest tensor (root's 8x2)
    assert P.init_bytes(inp, root, units) == 4 * 16
    assert P.host_bytes(P.PlanInput(get_preset("debug"), workers=1, cpu_offload=True), root, units) == 0


def test_plan_of_a_train_config_reads_cpu_offload():
    from training.config import get_train_preset

    cfg = get_train_preset("debug", **{"parallel.workers": 2, "parallel.cpu_offload": True})
    inp = P.PlanInput.from_train_config(cfg)
    assert inp.cpu_offload
    on, off = P.make_plan(inp), P.make_plan(P.PlanInput.from_train_config(
        get_train_preset("debug", **{"parallel.workers": 2})))
    assert on.rows["optimiser"] == 0 and off.rows["optimiser"] > 0
    assert on.host == off.rows["parameters"] + off.rows["gradients"] + off.rows["optimiser"]
    assert on.total < off.total and "host (pinned" in P.format_plan(on)
