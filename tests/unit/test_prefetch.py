"""parallel.prefetch: explicit FSDP2 prefetching follows the order the training forward runs the units."""
import torch
import torch.distributed as dist

from mobilewam.config import get_preset
from mobilewam.model.mobilewam import MobileWAM
from mobilewam.parallelize import forward_order, parallelize


def test_forward_order_interleaves_world_and_action_blocks_then_cof():
    with torch.device("meta"):
        m = MobileWAM(get_preset("debug"))
    order = forward_order(m)
    L = len(m.world.blocks)
    assert len(order) == 2 * L + len(m.cof.steps)
    assert order[0] is m.world.blocks[0] and order[1] is m.action_experts[0].blocks[0]
    assert order[2 * L - 1] is m.action_experts[0].blocks[L - 1] and order[-1] is m.cof.steps[-1]


def test_prefetch_sets_the_next_units():
    from torch.distributed.device_mesh import init_device_mesh
    from torch.testing._internal.distributed.fake_pg import FakeStore

    if not dist.is_initialized():
        dist.init_process_group("fake", store=FakeStore(), rank=0, world_size=2)
    try:
        mesh = init_device_mesh("cpu", (2,))
        for depth in (0, 2):
            with torch.device("meta"):
                m = MobileWAM(get_preset("debug"))
            parallelize(m, mesh, prefetch=depth)
            order = forward_order(m)
            fwd = [len(u._get_fsdp_state()._states_to_forward_prefetch) for u in order]
            bwd = [len(u._get_fsdp_state()._states_to_backward_prefetch) for u in order]
            if depth == 0:  # FSDP2's default: nothing explicit
                assert set(fwd) == {0} and set(bwd) == {0}
            else:
                assert fwd[0] == 2 and fwd[-2] == 1 and fwd[-1] == 0
                assert bwd[-1] == 2 and bwd[1] == 1 and bwd[0] == 0
                assert order[0]._get_fsdp_state()._states_to_forward_prefetch[0] is order[1]._get_fsdp_state()
    finally:
        dist.destroy_process_group()
