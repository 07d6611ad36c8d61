"""A ``--gpu`` training run on a machine (or private local Ray) without the GPUs it needs stops with one line and
exit 2 before anything is written: before, the local launcher failed inside torch ("no NCCL" on a CPU build) and
the Ray launcher's Ray Train waited forever for GPUs that a private local Ray never gets."""
import os
import subprocess
import sys

import torch

from jobs.cli import main as cli

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _more_than_here() -> int:
    return (torch.cuda.device_count() if torch.cuda.is_available() else 0) + 1


def test_local_launcher_needs_a_cuda_device_per_worker(train_dataset, tmp_path, capsys):
    n = _more_than_here()
    run = tmp_path / "run"
    rc = cli(["train", "--data", train_dataset, "--out", str(run), "--config", "debug", "--max-steps", "1",
              "--workers", str(n), "--gpu", "--launcher", "local", "--set", f"data.global_batch={2 * n}"])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert f"needs {n} CUDA device(s); this machine has {n - 1}" in err and len(err.strip().splitlines()) == 1
    assert not run.exists()


def test_private_local_ray_without_gpus_refuses_instead_of_waiting(train_dataset, tmp_path):
    n = _more_than_here()
    run = tmp_path / "run"
    env = dict(os.environ, PYTHONPATH=ROOT, RAY_USAGE_STATS_ENABLED="0", HF_HUB_OFFLINE="1")
    env.pop("RAY_ADDRESS", None)
    p = subprocess.run([sys.executable, "-m", "jobs.cli", "train", "--data", train_dataset, "--out", str(run),
                        "--config", "debug", "--max-steps", "1", "--workers", str(n), "--gpu", "--launcher", "ray",
                        "--num-cpus", "2", "--set", f"data.global_batch={2 * n}"],
                       capture_output=True, text=True, env=env, timeout=240, cwd=ROOT)
    assert p.returncode == 2, p.stderr[-2000:]
    assert f"needs {n} GPU(s); the local Ray started here has {n - 1}" in p.stderr
    assert not run.exists()
