"""Observability of a training run (rank 0 writes; the other ranks hold a disabled logger).

RUN/logs/metrics.jsonl  one JSON object per logged step: losses (total, video, action, each CoF depth), grad
                        norm, lr, throughput (samples/s, tokens/s, TFLOP/s, MFU where the peak is known), data
                        wait, router weight statistics per expert. Appended; a resumed run keeps appending and
                        readers keep the last record of a step.
RUN/logs/tb/            TensorBoard event files with the same scalars.
RUN/loss_curves.png     the loss curves, drawn at the end of a run from the whole JSONL (resumes included).
A tqdm progress bar shows step, loss, lr and samples/s.
"""
from __future__ import annotations

import json
import math
import os
from typing import Any

import torch
from torch.utils.flop_counter import FlopCounterMode

from mobilewam.runtime.files import atomic_path

# dense bf16 tensor-core peaks (FLOP/s) by device-name substring; MOBILEWAM_PEAK_TFLOPS overrides
PEAK_BF16 = {"H200": 989e12, "H100": 989e12, "H800": 989e12, "A100": 312e12, "A800": 312e12, "L40S": 362e12,
             "4090": 165e12, "5090": 209e12}


def peak_flops(device: torch.device) -> float | None:
    env = os.environ.get("MOBILEWAM_PEAK_TFLOPS")
    if env:
        return float(env) * 1e12
    if device.type != "cuda":
        return None
    name = torch.cuda.get_device_name(device)
    return next((v for k, v in PEAK_BF16.items() if k in name), None)


def forward_flops(fn) -> int:
    """FLOPs of one call of `fn` (matmuls, convolutions, attention), counted by torch's FlopCounterMode."""
    counter = FlopCounterMode(display=False)
    with counter, torch.no_grad():
        fn()
    return int(counter.get_total_flops())


def router_stats(metrics: dict[str, float]) -> dict[str, float]:
    """Per-expert mean routing weight -> also the entropy of the mean routing (log 3 = uniform)."""
    ws = [metrics[k] for k in ("router_shared", "router_loco", "router_manip") if k in metrics]
    if len(ws) != 3:
        return {}
    return {"router_entropy": -sum(w * math.log(max(w, 1e-12)) for w in ws)}


class MetricsLogger:
    def __init__(self, run_dir: str, *, enabled: bool, start_step: int, max_steps: int, log_every: int = 1):
        self.enabled, self.log_every, self.run_dir = enabled, log_every, run_dir
        self._jsonl = self._tb = self._bar = None
        if not enabled:
            return
        from torch.utils.tensorboard import SummaryWriter
        from tqdm import tqdm

        logs = os.path.join(run_dir, "logs")
        os.makedirs(logs, exist_ok=True)
        self.jsonl_path = os.path.join(logs, "metrics.jsonl")
        self._jsonl = open(self.jsonl_path, "a")
        self._tb = SummaryWriter(os.path.join(logs, "tb"), purge_step=start_step + 1 if start_step else None)
        self._bar = tqdm(total=max_steps, initial=start_step, desc="train", unit="step", dynamic_ncols=True)

    def log(self, step: int, metrics: dict[str, Any]) -> None:
        if not self.enabled:
            return
        self._bar.update(1)
        self._bar.set_postfix(loss=f"{metrics.get('loss', float('nan')):.4f}", lr=f"{metrics.get('lr', 0):.2e}",
                              sps=f"{metrics.get('samples_per_s', 0):.1f}")
        if step % self.log_every and step != self._bar.total:
            return
        rec = {"step": step, **{k: (float(v) if isinstance(v, (int, float)) else v) for k, v in metrics.items()}}
        self._jsonl.write(json.dumps(rec, sort_keys=True) + "\n")
        self._jsonl.flush()
        for k, v in rec.items():
            if k != "step" and isinstance(v, float) and math.isfinite(v):
                self._tb.add_scalar(_tb_name(k), v, step)

    def note(self, text: str) -> None:
        if self.enabled:
            self._bar.write(text)

    def close(self) -> None:
        if not self.enabled:
            return
        self._bar.close()
        self._tb.flush()
        self._tb.close()
        self._jsonl.close()


def _tb_name(key: str) -> str:
    if key.startswith("loss"):
        return f"loss/{key}"
    if key.startswith("router"):
        return f"router/{key}"
    if key in ("samples_per_s", "tokens_per_s", "tflops", "mfu", "step_time_s", "data_wait_s"):
        return f"perf/{key}"
    return f"train/{key}"


def read_jsonl(path: str) -> list[dict]:
    """Records of a metrics.jsonl, one per step (the last one written for a step wins), sorted by step."""
    by_step: dict[int, dict] = {}
    with open(path) as f:
        for n, line in enumerate(f, 1):
            line = line.strip()
            if not line:
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError as e:
                raise ValueError(f"{path}:{n}: not JSON ({e})") from None
            by_step[int(rec["step"])] = rec
    return [by_step[s] for s in sorted(by_step)]


def plot_loss_curves(jsonl_path: str, out_png: str) -> str:
    """Draw total / video / action / CoF-depth losses and lr + grad norm; written atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    recs = read_jsonl(jsonl_path)
    if not recs:
        raise ValueError(f"{jsonl_path}: no records to plot")
    steps = [r["step"] for r in recs]
    keys = sorted({k for r in recs for k in r if k.startswith("loss")})
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    for k in keys:
        ax.plot(steps, [r.get(k, float("nan")) for r in recs], label=k, lw=2 if k == "loss" else 1)
    ax.set(xlabel="step", ylabel="loss", title="losses", yscale="log")
    ax.legend(fontsize=7)
    ax2.plot(steps, [r.get("grad_norm", float("nan")) for r in recs], label="grad norm", color="tab:red")
    ax2.set(xlabel="step", ylabel="grad norm", title="grad norm / lr")
    ax3 = ax2.twinx()
    ax3.plot(steps, [r.get("lr", float("nan")) for r in recs], label="lr", color="tab:blue")
    ax3.set_ylabel("lr")
    fig.tight_layout()
    with atomic_path(out_png) as tmp:
        fig.savefig(tmp, dpi=100)
    plt.close(fig)
    return out_png
