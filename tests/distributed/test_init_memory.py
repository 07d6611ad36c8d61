"""Peak host memory of the sharded streaming init (a memory test, not a timing): on 2 gloo ranks, loading a random
diffusers folder of 312M parameters (bf16; full MobileWAM 464M = 1.73 GiB fp32), each rank's peak RSS grows by
less than 0.65x the full model's fp32 bytes (the rank's shard is 0.5x; measured 0.533x). Runs
benchmarks/bench_init.py (which also measures the replicated and rank-0 routes for comparison).
"""
import json
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


@pytest.mark.slow
def test_sharded_init_peak_rss_per_rank(tmp_path):
    out = tmp_path / "bench.json"
    subprocess.run([sys.executable, os.path.join(ROOT, "benchmarks", "bench_init.py"), "--size", "300m",
                    "--workers", "2", "--routes", "sharded", "--json", str(out), "--tmp", str(tmp_path)],
                   check=True, cwd=ROOT, timeout=900)
    res = json.loads(out.read_text())
    ranks, full = res["results"]["sharded"], res["full_fp32_bytes"]
    assert res["counts"]["world"] >= 300e6 and len(ranks) == 2
    for r in ranks:
        assert r["local_params"] < 0.51 * r["total_params"]  # it holds its shard ...
        assert r["growth_bytes"] < 0.65 * full, (r["rank"], r["growth_bytes"] / full)  # ... and little more
        assert r["growth_bytes"] > 0.45 * full  # the measurement sees the shard being filled
    assert not list(tmp_path.glob("mobilewam-bench-init-*"))  # the folder was deleted
