"""``TrainConfig.compile`` under 2 FSDP2 ranks (the ``settable`` preset's layout: the root as the only FSDP unit,
fp32, multi-tensor AdamW) computes what the eager 2-rank step does.

The debug model cut to one layer and one CoF step, as in tests/numerics/test_compiled_step.py (Inductor's cold
compile of a bigger model takes minutes on 2 cores). Tolerance: per-step losses and grad norms 1e-5 relative
(only fused elementwise ops and fp32 summation order differ).
"""
import pytest

from training.config import get_train_preset
from training.loop import Job, spawn_local

SMALL = {"model.world.num_layers": 1, "model.cof.depth": 1, "model.n_future": 1,
         "parallel.shard_blocks": False, "optim.foreach": True}
KEYS = ("loss", "loss_action", "loss_video", "grad_norm")


@pytest.mark.slow
def test_compiled_step_on_two_fsdp_ranks_equals_eager(train_dataset, tmp_path):  # tests/conftest.py
    cfgs = {name: get_train_preset("debug", max_steps=2, compile=comp, export_deploy=False, **SMALL)
            for name, comp in (("eager", False), ("compiled", True))}
    jobs = [Job(c.to_dict(), train_dataset, str(tmp_path / n), torch_threads=1, save_checkpoints=False,
                write_logs=False).to_dict() for n, c in cfgs.items()]
    eager, comp = spawn_local(jobs, world_size=2)
    assert len(eager) == len(comp) == 2
    for got, want in zip(comp[0]["history"], eager[0]["history"]):
        for k in KEYS:
            if k in want:
                assert got[k] == pytest.approx(want[k], rel=1e-5, abs=1e-11), (got["step"], k, got[k], want[k])
    assert [h["step"] for h in comp[0]["history"]] == [1, 2]
    # each rank really ran compiled code: an Inductor graph for the loss, no eager fallback
    assert all(r["compile"]["graphs"] >= 1 and r["compile"]["graph_breaks"] == 0 for r in comp)
    assert all("compile" not in r for r in eager)
