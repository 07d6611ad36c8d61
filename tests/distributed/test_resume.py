"""Train 2 steps, stop, resume to 4 == 4 steps straight: on the same worker count (2 ranks, FSDP2) and on another
(2 ranks -> 1 process, 1 process -> 2 ranks); plus the offline deployment export of a sharded checkpoint.

Tolerances: same worker count: exact (1e-7 relative: the resumed run replays the same arithmetic);
another worker count: 2e-5 relative (the data-parallel gradient average sums in another order).
"""
import json

import pytest
import torch

from mobilewam.deploy_checkpoint import load_deploy_model
from training.train_checkpoint import export_from_checkpoint, read_trainer_state, step_dir_name
from training.config import get_train_preset
from training.loop import Job, spawn_local, train_loop

KEYS = ("loss", "loss_action", "loss_video", "loss_cof", "grad_norm", "lr")


@pytest.fixture(scope="module")
def dataset(train_dataset):  # tests/conftest.py
    return train_dataset


def series(*summaries) -> list[dict]:
    return [h for s in summaries for h in s["history"]]


def assert_same(got: list[dict], want: list[dict], rel: float, what: str) -> None:
    assert [h["step"] for h in got] == [h["step"] for h in want], what
    for g, w in zip(got, want):
        assert g["samples_seen"] == w["samples_seen"], what  # the resumed run read the next unseen samples
        for k in KEYS:
            assert abs(g[k] - w[k]) <= rel * max(abs(w[k]), 1e-6), (what, g["step"], k, g[k], w[k])


@pytest.mark.slow
def test_stop_and_resume_equals_straight_run(dataset, tmp_path):
    cfg = get_train_preset("debug", max_steps=4, checkpoint_every=1000, keep_checkpoints=2)

    def mk(run, **kw):
        return Job(cfg.to_dict(), dataset, str(tmp_path / run), torch_threads=1, write_logs=False,
                   **kw).to_dict()

    one_a = train_loop(mk("one", stop_at=2, **{}))  # 1 process, stopped after step 2
    ckpt = lambda run, step: str(tmp_path / run / step_dir_name(step))  # noqa: E731
    straight, split_a, split_b, from_one = spawn_local(
        [mk("straight"), mk("split", stop_at=2), mk("split", resume=True),
         mk("one_on_two", resume_from=ckpt("one", 2))], world_size=2)
    two_on_one = train_loop(mk("two_on_one", resume_from=ckpt("split", 2)))  # 2-rank checkpoint, 1 process

    want = straight[0]["history"]
    assert split_b[0]["resumed_from"] == ckpt("split", 2) and split_a[0]["steps"] == 2
    assert_same(series(split_a[0], split_b[0]), want, 1e-7, "2 ranks -> 2 ranks")
    assert_same(series(split_a[0], two_on_one), want, 2e-5, "2 ranks -> 1 process")
    assert_same(series(one_a, from_one[0]), want, 2e-5, "1 process -> 2 ranks")

    state = read_trainer_state(ckpt("split", 4))
    assert state["step"] == 4 and state["world_size"] == 2 and state["grad_accum"] == 1
    assert state["data"]["samples_seen"] == 16 and state["data"]["num_samples"] == 48
    assert state["scheduler"]["last_epoch"] == 4
    assert read_trainer_state(ckpt("two_on_one", 4))["grad_accum"] == 2
    assert sorted(p.name for p in (tmp_path / "split").iterdir() if p.name.startswith("step_")) == \
        [step_dir_name(2), step_dir_name(4)]

    # offline export of the sharded step-4 checkpoint == the straight run's export (written by 2 ranks at the end)
    out = export_from_checkpoint(ckpt("split", 4), str(tmp_path / "exported"))
    got, meta = load_deploy_model(out)
    ref, _ = load_deploy_model(tmp_path / "straight" / "deploy")
    g, r = got.state_dict(), ref.state_dict()
    assert g.keys() == r.keys() and not any(k.startswith("cof.") for k in g)
    assert max((g[k] - r[k]).abs().max().item() for k in g) < 1e-6
    assert meta["extra"]["step"] == 4
    cfg_json = json.loads((tmp_path / "exported" / "config.json").read_text())
    assert cfg_json["model"]["action"]["action_dim"] == 13 and cfg_json["text_encoder"] == "debug"
    assert torch.isfinite(torch.cat([v.flatten() for v in g.values()])).all()
