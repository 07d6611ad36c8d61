"""The GPU check's CPU dry run (benchmarks/gpu_check.py --tiny): every section's code path runs and the JSON holds
what the README's performance table reads, so the script works the day it meets a GPU."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_gpu_check_tiny_writes_every_section(tmp_path):
    out = tmp_path / "gpu_check.json"
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "gpu_check.py"), "--tiny", "--reps", "1",
                        "--train-steps", "1", "--out", str(out)], capture_output=True, text=True, timeout=900,
                       env={**__import__("os").environ, "OMP_NUM_THREADS": "1"})
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    res = json.loads(out.read_text())
    assert res["failed"] == [] and res["tiny"] is True
    c = res["cycle"]["eager"]
    assert c["cycle_ms"] > 0 and c["repeatable_max_abs_diff"] == 0.0 and c["cuda_graph"] is False
    t = res["train"]
    assert t["fake_world_size"] == 2 and t["local_params"] * 2 >= t["params"] > t["local_params"]
    assert t["tokens_per_s"] > 0 and t["plan_predicted_gib"] > 0 and t["train_flops_per_step"] > 0
    assert res["vae"]["latent_shape"] == [1, 48, 1, 4, 8] and res["vae"]["finite"]
    e = res["equality"]
    assert e["equal"] and e["moved"] > 0.05 and e["max_abs_diff"] <= 1e-4 * e["actions_max_abs"]


def test_gpu_check_refuses_to_run_without_a_gpu_unless_tiny(tmp_path):
    import torch

    if torch.cuda.is_available():
        pytest.skip("a GPU is present: the full check would run")
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "gpu_check.py"), "--out", str(tmp_path / "x.json")],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "no CUDA device" in r.stderr
