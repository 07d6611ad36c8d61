"""Ray Train across two Ray nodes, one training worker per node, the worker node lost mid-run.

A real two-node Ray cluster on this machine (``ray_nodes.LocalCluster``: two `ray start` processes, own temp
dirs, own scratch dirs as every process's TMPDIR, a custom resource ``mw_train_slot: 1`` per node so each node
takes exactly one training worker). The dataset and the run folder are given as fsspec URLs (``local://``: the
storage is this machine's disk, but every access goes through fsspec, never a shared path): each rank downloads
the dataset into its own node's scratch, stages its checkpoint shards there (Ray uploads them to RUN), and
rank 0 writes its logs / deploy export into its scratch and uploads them. A shared-filesystem RUN is the
single-node case of tests/integration/test_train_ray.py.

When step 3 is logged the worker node is killed (every process of it SIGKILLed, its scratch deleted); a
replacement node joins (what KubeRay does for a lost pod) and ``FailureConfig`` restarts the group there, which
resumes from the newest checkpoint in the storage path. The final per-step losses must equal an uninterrupted
run's (one process: losses do not depend on the data-parallel split, tests/distributed).
"""
import json
import threading
import time

import pytest

from training.config import get_train_preset
from training.data import write_synthetic_dataset
from training.loop import Job, train_loop
from training.train_checkpoint import is_complete, read_trainer_state, step_dir_name

SYNTH = {"episodes": 8, "steps": 24, "n_future": 4}
STEPS = 8
SLOT = "mw_train_slot"


def _losses(path) -> dict[int, dict]:
    """Last record per step of a metrics.jsonl (a replayed step is logged twice)."""
    out = {}
    for line in open(path):
        if line.strip():
            r = json.loads(line)
            out[r["step"]] = r
    return out


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_lost_worker_node_resumes_on_replacement_with_equal_losses(tmp_path, monkeypatch):
    from ray_nodes import LocalCluster

    storage = tmp_path / "storage"  # the one shared storage path (an NFS mount / PVC on a real cluster)
    data, run = storage / "data", storage / "runs" / "multinode"
    write_synthetic_dataset(str(data), **SYNTH)
    cfg = get_train_preset("debug", max_steps=STEPS, checkpoint_every=2, log_every=1)
    ref = train_loop(Job(cfg.to_dict(), str(data), str(tmp_path / "ref"), torch_threads=1,
                         save_checkpoints=False, write_logs=False).to_dict())
    ref_loss = {h["step"]: h for h in ref["history"]}

    cluster = LocalCluster.start(head_cpus=1, head_resources={SLOT: 1})
    try:
        cluster.add_node("worker", 1, {SLOT: 1})
        import ray

        from ray._private import ray_constants

        monkeypatch.setenv("RAY_AUTH_TOKEN_PATH", cluster.env["RAY_AUTH_TOKEN_PATH"])
        # loopback: Ray reads RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 once, at import; this driver imported it already
        monkeypatch.setattr(ray_constants, "ENABLE_RAY_CLUSTER", False)
        from ray._private.authentication_test_utils import reset_auth_token_state

        reset_auth_token_state()  # an earlier test's Ray in this process cached its (absent) token: read this one
        ray.init(address=cluster.gcs, logging_level="ERROR")
        from training.ray_trainer import run_ray

        metrics = run / "logs" / "metrics.jsonl"
        events: dict = {}

        def lose_worker_node():  # fault injection from the test side: the node dies, a new one replaces it
            try:
                deadline = time.monotonic() + 400
                while time.monotonic() < deadline and "killed_at" not in events:
                    if metrics.is_file() and 3 in _losses(metrics):
                        events["killed_at"] = max(_losses(metrics))
                        cluster.nodes["worker"].kill()
                    time.sleep(0.2)
                for attempt in range(2 if "killed_at" in events else 0):  # a pod that fails to join is replaced
                    try:
                        cluster.add_node(f"replacement{attempt}", 1, {SLOT: 1}, timeout=120)
                        events["replaced"] = True
                        break
                    except (RuntimeError, TimeoutError) as e:
                        events.setdefault("join_failures", []).append(repr(e))
            except BaseException as e:  # reported below: a fault that did not happen must fail the test
                events["error"] = e

        watcher = threading.Thread(target=lose_worker_node, daemon=True)
        watcher.start()
        job = Job(cfg.to_dict(), f"local://{data}", f"local://{run}", torch_threads=1)
        out = run_ray(job, workers=2, cpus_per_worker=0.5, max_failures=2, worker_resources={SLOT: 1})
        watcher.join(timeout=150)
        assert "error" not in events, events.get("error")
        assert events.get("replaced") and events["killed_at"] < STEPS, events  # the node died mid-run
        assert not cluster.nodes["worker"].scratch.exists()  # ... with its local disk
    finally:
        import ray
        from ray._private.authentication_test_utils import reset_auth_token_state

        ray.shutdown()
        cluster.shutdown()
        monkeypatch.undo()  # this cluster's token path and the loopback switch, before the cache reset
        reset_auth_token_state()  # Ray caches the token per process: a later test's own Ray must not get this one

    last = run / step_dir_name(STEPS)
    assert out["metrics"]["step"] == STEPS and is_complete(str(last))
    state = read_trainer_state(str(last))
    assert state["world_size"] == 2 and state["data"]["samples_seen"] == 4 * STEPS  # 2 workers again: replaced
    got = _losses(metrics)
    assert sorted(got) == list(range(1, STEPS + 1))
    # rank 0 started twice (one TensorBoard event file per start), the second time from a checkpoint: a restart
    # from scratch would have logged step 1 again
    assert len(list((run / "logs" / "tb").glob("events.out.tfevents.*"))) == 2
    steps_logged = [json.loads(line)["step"] for line in open(metrics) if line.strip()]
    assert steps_logged.count(1) == 1, steps_logged
    for step, r in got.items():  # equal to the uninterrupted run, replayed steps included
        for k in ("loss", "loss_action", "loss_video", "grad_norm"):
            assert r[k] == pytest.approx(ref_loss[step][k], rel=1e-4, abs=1e-6), (step, k)
    assert (run / "deploy" / "model.safetensors").is_file()
