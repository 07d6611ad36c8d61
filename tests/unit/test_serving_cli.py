"""`mobilewam serve` as a process, and the example robot loop as a torch-free process talking to it."""
import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mobilewam.deploy_checkpoint import write_random_checkpoint

ROOT = Path(__file__).resolve().parents[2]
NO_TORCH = "import sys; sys.modules['torch'] = None; "  # any `import torch` below raises ImportError


def _env():
    return {**os.environ, "PYTHONPATH": str(ROOT), "HF_HUB_OFFLINE": "1"}


def test_client_side_imports_without_torch():
    code = NO_TORCH + ("import numpy as np; import mobilewam.serving.client as c; from mobilewam.serving import "
                       "protocol as P; from mobilewam.types import Observation; "
                       "img = np.zeros((8, 8, 3), np.uint8); "
                       "P.encode_infer_request(Observation(img, img, np.zeros(3), 'x'), image_format='jpeg'); "
                       "assert c.ActionChunkBuffer and 'torch' not in [m.split('.')[0] for m in sys.modules "
                       "if sys.modules[m] is not None]; print('ok')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=_env(), timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr


def test_serve_refuses_non_loopback_without_token(tmp_path):
    out = subprocess.run([sys.executable, "-m", "jobs.cli", "serve", "--checkpoint", str(tmp_path / "none"),
                          "--host", "0.0.0.0"], capture_output=True, text=True, env=_env(), timeout=60)
    assert out.returncode == 2 and "not a loopback address" in out.stderr and "--token" in out.stderr


def test_serve_refuses_missing_checkpoint(tmp_path):
    out = subprocess.run([sys.executable, "-m", "jobs.cli", "serve", "--checkpoint", str(tmp_path / "none"),
                          "--port", "0"], capture_output=True, text=True, env=_env(), timeout=120)
    assert out.returncode == 2 and str(tmp_path / "none") in out.stderr


def test_serve_refuses_bad_port_absent_cuda_and_truncated_weights_in_one_line(tmp_path):
    import torch

    from jobs.cli import main

    with pytest.raises(SystemExit) as ei:  # argparse: exit 2, "a TCP port is 0-65535"
        main(["serve", "--checkpoint", str(tmp_path), "--port", "99999"])
    assert ei.value.code == 2
    ck = write_random_checkpoint(tmp_path / "ck", preset="debug")
    if not torch.cuda.is_available():
        out = subprocess.run([sys.executable, "-m", "jobs.cli", "serve", "--checkpoint", str(ck), "--port", "0",
                              "--device", "cuda"], capture_output=True, text=True, env=_env(), timeout=120)
        assert out.returncode == 2 and "--device cuda: this machine has 0 CUDA device(s)" in out.stderr
    with open(ck / "model.safetensors", "r+b") as f:
        f.truncate(100)
    out = subprocess.run([sys.executable, "-m", "jobs.cli", "serve", "--checkpoint", str(ck), "--port", "0"],
                         capture_output=True, text=True, env=_env(), timeout=120)
    lines = out.stderr.strip().splitlines()
    assert out.returncode == 2 and len(lines) == 1 and "model.safetensors: unreadable" in lines[0], out.stderr


@pytest.mark.slow
def test_serve_process_and_torch_free_robot_loop(tmp_path):
    """The documented robot loop against a checkpoint whose training states lie in [5, 6] (a trained robot's
    never include the all-zero state the example used to start from: every observation was refused and it
    ended "no server for 60 s"); it starts inside the hello's state_bounds."""
    import json

    ckpt = write_random_checkpoint(tmp_path / "ckpt", preset="debug", seed=0)
    meta = json.loads((ckpt / "config.json").read_text())
    n = len(meta["norm"]["state"]["mean"])
    meta["norm"]["state"].update(mean=[5.5] * n, std=[0.3] * n, q01=[5.0] * n, q99=[6.0] * n)
    (ckpt / "config.json").write_text(json.dumps(meta))
    server = subprocess.Popen([sys.executable, "-m", "jobs.cli", "serve", "--checkpoint", str(ckpt),
                               "--port", "0", "--warmup", "1", "--action-margin", "4"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True, env=_env())
    try:
        url, deadline = None, time.time() + 180
        while url is None and time.time() < deadline and server.poll() is None:
            if select.select([server.stdout], [], [], 1.0)[0]:
                line = server.stdout.readline()
                if line.startswith("ready: "):
                    url = line.split()[1]
        assert url and url.startswith("ws://127.0.0.1:"), server.stderr.read() if server.poll() is not None else ""
        loop = NO_TORCH + ("import runpy; sys.argv = ['robot_loop.py', '--url', %r, '--steps', '9', '--hz', '1000', "
                           "'--jpeg']; runpy.run_path(%r, run_name='__main__')") % (url, str(ROOT / "examples" /
                                                                                            "robot_loop.py"))
        out = subprocess.run([sys.executable, "-c", loop], capture_output=True, text=True, env=_env(), timeout=120)
        assert out.returncode == 0, out.stderr
        assert "preset debug, horizon 4" in out.stdout and "9 steps, 3 requests" in out.stdout, out.stdout
    finally:
        server.send_signal(signal.SIGTERM)
        try:
            _, err = server.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            server.kill()
            raise
    assert server.returncode == 0, err
    assert "stopped after 3 requests" in err
