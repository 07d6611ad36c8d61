"""Training on one process: losses fall on a learnable synthetic dataset, every ablation trains a step, the
data order / position rules, the configs and the schedule, and bad input errors."""
import json
import math
import os
import shutil

import numpy as np
import pytest
import torch

from mobilewam.config import ABLATIONS
from training.config import TrainConfig, get_train_preset
from training.data import MicroBatchStream, epoch_order, make_loader, open_dataset
from training.loop import Job, LRSchedule, check_run_dir, model_config, train_loop

# shared by every training test module (same arguments -> built once per pytest session)


@pytest.fixture(scope="module")
def dataset(train_dataset):  # tests/conftest.py
    return train_dataset


def job(ds, run, cfg, **kw):
    return Job(cfg.to_dict(), ds, str(run), torch_threads=1, **kw).to_dict()


def test_losses_fall_clearly(dataset, tmp_path):
    """100 steps of the debug model (batch 8, lr 3e-3): measured drop of the action loss ~70%, total ~40%."""
    cfg = get_train_preset("debug", **{"max_steps": 100, "data.global_batch": 8, "data.micro_batch": 8,
                                       "optim.lr": 3e-3, "export_deploy": False})
    out = train_loop(job(dataset, tmp_path / "run", cfg, save_checkpoints=False))
    h = out["history"]
    assert len(h) == 100 and all(math.isfinite(x["loss"]) for x in h)
    first, last = h[:15], h[-15:]
    mean = lambda rows, k: sum(r[k] for r in rows) / len(rows)  # noqa: E731
    for key, most in (("loss_action", 0.5), ("loss", 0.75), ("loss_video", 0.9), ("loss_cof", 0.9)):
        assert mean(last, key) < most * mean(first, key), (key, mean(first, key), mean(last, key))
    # observability: one JSONL record per step with every loss term, TensorBoard events, the PNG
    recs = [json.loads(line) for line in open(tmp_path / "run" / "logs" / "metrics.jsonl")]
    assert [r["step"] for r in recs] == list(range(1, 101))
    for k in ("loss", "loss_video", "loss_action", "loss_cof_1", "loss_cof_2", "loss_cof_3", "grad_norm", "lr",
              "samples_per_s", "tokens_per_s", "router_shared", "router_loco", "router_manip", "router_entropy"):
        assert k in recs[-1] and math.isfinite(recs[-1][k]), k
    assert recs[0]["lr"] < recs[5]["lr"] and recs[-1]["lr"] < recs[50]["lr"]  # warmup, then cosine decay
    assert any(f.startswith("events.out.tfevents") for f in os.listdir(tmp_path / "run" / "logs" / "tb"))
    assert open(out["loss_png"], "rb").read(8) == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("ablation", sorted(ABLATIONS))
def test_every_ablation_trains_one_step(dataset, tmp_path, ablation):
    cfg = get_train_preset("debug", max_steps=1, ablation=ablation, export_deploy=False)
    out = train_loop(job(dataset, tmp_path / "run", cfg, save_checkpoints=False, write_logs=False))
    m = out["history"][0]
    mcfg = model_config(cfg, open_dataset(dataset))
    assert math.isfinite(m["loss"]) and m["grad_norm"] > 0
    depth = mcfg.cof.depth if mcfg.cof.enabled else 0
    assert sorted(k for k in m if k.startswith("loss_cof_")) == [f"loss_cof_{k}" for k in range(1, depth + 1)]
    assert ("router_shared" in m) == mcfg.action.moe
    assert "loss_video" in m and "loss_action" in m


def test_epoch_order_is_a_permutation_and_changes_per_epoch():
    counts = [5, 3, 7, 1]
    orders = [epoch_order(counts, e, seed=0, shuffle_shards=0) for e in (0, 1)]
    want = sorted((s, i) for s, c in enumerate(counts) for i in range(c))
    for o in orders:
        assert sorted(map(tuple, o.tolist())) == want
    assert orders[0].tolist() != orders[1].tolist()
    assert epoch_order(counts, 0, 0, 0).tolist() == orders[0].tolist()  # deterministic
    per_shard = epoch_order(counts, 0, seed=0, shuffle_shards=1)[:, 0]  # groups of 1 shard: contiguous runs
    runs = 1 + int(np.count_nonzero(per_shard[1:] != per_shard[:-1]))
    assert runs == len(counts)


def test_stream_order_does_not_depend_on_ranks_or_workers(dataset):
    info = open_dataset(dataset)
    cfg = model_config(get_train_preset("debug"), info)

    def ids(world, rank, workers, start=0, n=6):
        ld = make_loader(info, cfg, micro_batch=2, rank=rank, world_size=world, start_sample=start, seed=3,
                         num_workers=workers)
        it = iter(ld)
        return [next(it)["sample_ids"].tolist() for _ in range(n)]

    one = ids(1, 0, 0, n=8)
    assert one == [[2 * j, 2 * j + 1] for j in range(8)]
    r0, r1 = ids(2, 0, 0, n=4), ids(2, 1, 0, n=4)
    assert sorted(r0 + r1) == sorted(one)  # the same micro-batches, split over ranks
    assert ids(2, 1, 2, n=4) == r1  # 2 loader workers: same order
    assert ids(1, 0, 0, start=8, n=4) == one[4:]  # a data position resumes on the next unseen samples
    # the content is the epoch order's: sample g of the stream is row g of epoch 0's permutation
    stream = MicroBatchStream(info, cfg, micro_batch=2, rank=0, world_size=1, start_sample=0, seed=3,
                              shuffle_shards=0)
    mb = next(iter(stream))
    s, i = epoch_order(info.counts, 0, 3, 0)[0]
    from pipeline.manifest import iter_shard
    rec = list(iter_shard(info.shards[s]))[i]
    np.testing.assert_allclose(mb["latents"][0].numpy(), rec["latents.npy"][:, :4].astype(np.float32))
    with pytest.raises(ValueError, match="multiple of micro_batch"):
        MicroBatchStream(info, cfg, micro_batch=2, rank=0, world_size=2, start_sample=2, seed=0, shuffle_shards=0)


def test_decoded_sample_cache_changes_no_batch_and_keeps_to_its_budget(dataset):
    """data.cache_mb: three epochs read through the cache equal the uncached stream exactly; a budget of a few
    samples caches only those (and no more); cached arrays are read-only (no consumer can alter a later read)."""
    from training.data import ShardReader

    info = open_dataset(dataset)
    cfg = model_config(get_train_preset("debug"), info)
    steps = 3 * info.num_samples // 4 + 1  # micro-batches of 4: past the end of epoch 2

    def batches(cache_mb):
        it = iter(MicroBatchStream(info, cfg, micro_batch=4, rank=0, world_size=1, start_sample=0, seed=5,
                                   shuffle_shards=0, cache_mb=cache_mb))
        return [next(it) for _ in range(steps)]

    plain, cached = batches(0.0), batches(64.0)
    for a, b in zip(plain, cached):
        assert a.keys() == b.keys()
        for k in a:
            assert torch.equal(a[k], b[k]), k

    one = ShardReader(info.shards, info.counts).read(0, 0)
    size = sum(v.nbytes for v in one.values() if isinstance(v, np.ndarray)) + 512
    reader = ShardReader(info.shards, info.counts, cache_bytes=3 * size)
    first = [reader.read(0, i) for i in range(5)]
    assert reader.cached_bytes == 3 * size and len(reader._cache) == 3
    assert reader.read(0, 1) is first[1] and reader.read(0, 4) is not first[4]  # 4 was over the budget
    with pytest.raises(ValueError, match="read-only"):
        first[0]["latents.npy"][...] = 0
    assert first[4]["latents.npy"].flags.writeable  # uncached: the caller's own copy
    np.testing.assert_array_equal(reader.read(0, 0)["actions.npy"], one["actions.npy"])
    with pytest.raises(ValueError, match="cache_mb"):
        get_train_preset("debug", **{"data.cache_mb": -1})


def test_train_configs_and_schedule():
    p = get_train_preset("paper")
    assert (p.optim.betas, p.optim.weight_decay, p.optim.lr, p.optim.warmup_frac, p.optim.clip_grad) == \
        ((0.9, 0.95), 0.01, 1e-5, 0.05, 1.0)
    assert p.data.global_batch == 256 and p.parallel.param_dtype == "bf16" and p.parallel.reduce_dtype == "fp32"
    assert p.grad_accum(8) == 8 and p.grad_accum(64) == 1
    with pytest.raises(ValueError, match="not a multiple"):
        p.grad_accum(3)
    with pytest.raises(ValueError, match="multiple of data.micro_batch"):
        get_train_preset("debug", **{"data.global_batch": 5})
    with pytest.raises(KeyError):
        get_train_preset("debug", **{"optim.nope": 1})
    assert TrainConfig.from_dict(p.to_dict()) == p
    s = LRSchedule(warmup=5, total=100, kind="cosine", min_ratio=0.1)
    lrs = [s(i) for i in range(100)]
    assert lrs[:6] == pytest.approx([1 / 6, 2 / 6, 3 / 6, 4 / 6, 5 / 6, 1.0])
    assert all(a >= b for a, b in zip(lrs[5:], lrs[6:])) and lrs[-1] == pytest.approx(0.1, abs=1e-3)


def test_bad_dataset_and_run_folder_errors(dataset, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(dataset, bad)
    shard = sorted((bad / "shards").iterdir())[0]
    shard.write_bytes(shard.read_bytes()[: 512 * 6])  # truncated tar: fewer samples than the manifest says
    info = open_dataset(str(bad))
    cfg = model_config(get_train_preset("debug"), info)
    stream = MicroBatchStream(info, cfg, micro_batch=info.num_samples, rank=0, world_size=1, start_sample=0,
                              seed=0, shuffle_shards=0)
    with pytest.raises(ValueError, match=shard.name):
        next(iter(stream))
    m = json.loads((bad / "manifest.json").read_text())
    (bad / "manifest.json").write_text("{bad")
    with pytest.raises(ValueError, match=r"bad/manifest.json: not valid JSON"):
        open_dataset(str(bad))
    (bad / "manifest.json").write_text(json.dumps({k: v for k, v in m.items() if k != "window"}))
    with pytest.raises(ValueError, match=r"bad/manifest.json: lacks \['window'\]"):
        open_dataset(str(bad))
    os.remove(bad / "manifest.json")
    with pytest.raises(FileNotFoundError, match="manifest.json"):
        open_dataset(str(bad))
    wrong = get_train_preset("debug", **{"model.world.text_dim": 16})
    with pytest.raises(ValueError, match="text encoder dim 32"):
        model_config(wrong, open_dataset(dataset))
    run = tmp_path / "run"
    cfg = get_train_preset("debug", max_steps=1, export_deploy=False)
    with pytest.raises(FileNotFoundError, match="no complete checkpoint"):
        check_run_dir(Job(cfg.to_dict(), dataset, str(run), resume=True))
    train_loop(job(dataset, run, cfg, write_logs=False))
    with pytest.raises(FileExistsError, match="--resume"):
        check_run_dir(Job(cfg.to_dict(), dataset, str(run)))
    from jobs.cli import main

    step = sorted(p for p in run.iterdir() if p.name.startswith("step_"))[-1]
    os.remove(step / ".metadata")
    assert main(["export-deploy", "--checkpoint", str(step), "--out", str(tmp_path / "dep")]) == 2
    assert not (tmp_path / "dep").exists()


def test_cli_train_resume_by_run_name(dataset, tmp_path, capsys):
    from jobs.train import build_parser
    from jobs.cli import main
    from training.train_checkpoint import list_checkpoints

    run = str(tmp_path / "exp")
    base = ["train", "--config", "debug", "--data", dataset, "--out", run, "--threads", "1",
            "--set", "export_deploy=false", "--set", "checkpoint_every=1"]
    assert main(base + ["--max-steps", "2"]) == 0
    assert [s for s, _ in list_checkpoints(run)] == [1, 2]
    assert main(base + ["--max-steps", "3"]) == 2 and "--resume" in capsys.readouterr().err  # refuses a rerun
    assert main(base + ["--max-steps", "3", "--resume"]) == 0
    assert [s for s, _ in list_checkpoints(run)] == [2, 3]  # keep_checkpoints=2
    assert json.loads(open(os.path.join(run, "config.json")).read())["resume"] is True
    assert main(base + ["--max-steps", "4", "--auto-resume"]) == 0  # a retried job: resumes what is there
    assert [s for s, _ in list_checkpoints(run)] == [3, 4]
    fresh = str(tmp_path / "fresh")
    assert main([*base[:6], fresh, *base[7:], "--max-steps", "1", "--auto-resume"]) == 0  # ... or starts
    assert [s for s, _ in list_checkpoints(fresh)] == [1]
    args = build_parser().parse_args(["--data", dataset, "--out", run, "--workers", "2"])
    assert args.launcher == "ray" and args.workers == 2 and args.cpus_per_worker == 0.5
    # a resume continues its own run: another model, another seed, or no steps left are refused in one line,
    # before config.json is rewritten (they used to fail in DCP with a traceback, or train on as another model)
    config = open(os.path.join(run, "config.json")).read()
    capsys.readouterr()
    for extra, msg in ((["--set", "model.action.moe=false"], "resuming as another model (action.moe True -> False)"),
                       (["--set", "model.cof.enabled=false"], "resuming as another model (cof.enabled True -> False)"),
                       (["--set", "seed=5"], "trained with seed 0 (it fixes the data order)"),
                       ([], "the run is at step 4, past --max-steps 3")):
        assert main(base + ["--max-steps", "6" if extra else "3", "--resume", *extra]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and msg in err[0], err
    assert open(os.path.join(run, "config.json")).read() == config
    assert main(base + ["--max-steps", "5", "--resume", "--set", "model.denoise_steps=4"]) == 0  # sampler: free
    assert main(base + ["--max-steps", "5", "--resume"]) == 0  # a finished run: resumed to re-export, no error
    os.remove(os.path.join(run, "step_00000005", ".metadata"))
    assert main([*base[:6], str(tmp_path / "b"), *base[7:], "--max-steps", "6", "--resume-from",
                 os.path.join(run, "step_00000005")]) == 2
    assert "not a complete training checkpoint" in capsys.readouterr().err


def test_activation_checkpointing_on_one_process(dataset, tmp_path):
    """parallel.activation_checkpointing wraps every block on the unsharded route too (it used to be honoured by
    FSDP ranks only, so one process did less work than a rank); recomputation changes no loss, and the run's
    checkpoint and deployment export keep the plain parameter names."""
    from torch.distributed.algorithms._checkpoint.checkpoint_wrapper import CheckpointWrapper

    from training.loop import Context, _build_model

    import torch

    cfg = get_train_preset("debug", max_steps=2, export_deploy=True,
                           **{"data.global_batch": 4, "data.micro_batch": 4})
    on = cfg.replace(**{"parallel.activation_checkpointing": True})
    mcfg = model_config(cfg, open_dataset(dataset))
    model, sharded = _build_model(mcfg, on, Context(0, 1, torch.device("cpu"), False))
    assert not sharded and any(isinstance(m, CheckpointWrapper) for m in model.modules())
    plain, _ = _build_model(mcfg, cfg, Context(0, 1, torch.device("cpu"), False))
    assert not any(isinstance(m, CheckpointWrapper) for m in plain.modules())
    assert set(model.state_dict()) == set(plain.state_dict())

    a = train_loop(job(dataset, tmp_path / "off", cfg, write_logs=False))["history"]
    b = train_loop(job(dataset, tmp_path / "on", on, write_logs=False))["history"]
    for x, y in zip(a, b):
        assert math.isclose(x["loss"], y["loss"], rel_tol=1e-5), (x["loss"], y["loss"])
    assert os.path.isdir(tmp_path / "on" / "deploy")
