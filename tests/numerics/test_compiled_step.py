"""``TrainConfig.compile``: the Inductor-compiled training step computes what the eager one does.

The debug model cut to one layer and one CoF step (Inductor's cold compile of the 4-layer model takes minutes
on 2 CPU cores) with every branch on (video, CoF, mobile MoE with router-logit noise), 3 AdamW steps of 2
micro-batches, eager vs compiled in the same process from the same initialisation and data. Tolerance: per-step
losses and grad norms to 1e-5 relative and the exported weights to 1e-5 absolute (measured on the quickstart
model: losses agree to ~3e-7 relative after 13 steps; Inductor only reorders fp32 sums and fuses elementwise
ops, it does not change dtypes).
"""
import pytest

from mobilewam.deploy_checkpoint import load_deploy_model
from training.config import get_train_preset
from training.loop import Job, train_loop

SMALL = {"model.world.num_layers": 1, "model.cof.depth": 1, "model.n_future": 1}
KEYS = ("loss", "loss_action", "loss_video", "loss_cof", "grad_norm", "router_loco")


@pytest.fixture(scope="module")
def dataset(train_dataset):  # tests/conftest.py
    return train_dataset


@pytest.mark.slow
def test_compiled_training_step_equals_eager(dataset, tmp_path):
    runs = {}
    for name, compiled in (("eager", False), ("compiled", True)):
        cfg = get_train_preset("debug", max_steps=3, compile=compiled, **SMALL)
        runs[name] = train_loop(Job(cfg.to_dict(), dataset, str(tmp_path / name), torch_threads=1,
                                    save_checkpoints=False, write_logs=False).to_dict())
    eager, comp = runs["eager"]["history"], runs["compiled"]["history"]
    assert len(eager) == len(comp) == 3
    for e, c in zip(eager, comp):
        for k in KEYS:
            assert abs(e[k] - c[k]) <= 1e-5 * max(abs(e[k]), 1e-6), (e["step"], k, e[k], c[k])
    assert eager[0]["loss"] != eager[-1]["loss"]  # the steps did change the model
    a, _ = load_deploy_model(tmp_path / "eager" / "deploy")
    b, _ = load_deploy_model(tmp_path / "compiled" / "deploy")
    sa, sb = a.state_dict(), b.state_dict()
    assert max(float((sa[k] - sb[k]).abs().max()) for k in sa) < 1e-5
    # the compiled run really ran compiled code: one Inductor graph for the loss, no eager fallback
    from torch._dynamo.utils import counters

    assert counters["stats"]["unique_graphs"] >= 1 and not counters["graph_break"]
