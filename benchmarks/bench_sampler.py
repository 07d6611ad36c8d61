"""Open-loop sampler diagnosis: how far the deployed sampler's action chunks land from the demonstrations.

    python benchmarks/bench_sampler.py --data DATASET --checkpoint NAME=RUN/deploy [--checkpoint ...]
                                       [--samples 256] [--draws 8] [--steps 1,2,5,20,100] [--temps 0,1]
                                       [--shift 1.0] [--json out/bench_sampler.json]

For ``--samples`` training samples of the dataset (normalised, the order training reads them), every checkpoint
runs its deployed cached sampler (``MobileWAM.sample_actions``: one prefill, Euler steps of the action expert)
for each (steps, temperature), ``--draws`` times with different noise, and reports in normalised action units
(the unit of the flow's noise):
  * ``err``   mean |a_hat - a| of single draws (what one policy call executes);
  * ``bias``  mean |mean_k a_hat_k - a| (the error of the sampler's average: the fit, not the draw);
  * ``spread`` mean std over the draws (the sampling variance: 0 at temperature 0);
by part (arm 0-6, gripper 7, head + torso 8-10, base 11-12). It separates the suspects of a head that clones
poorly: a discretisation error falls with the steps, a sampling variance with the temperature, a fit error
with neither. Prints a table and writes JSON.

``--leak``: one denoising call at fixed noise levels tau (x_tau = (1 - tau) a + tau eps from the demonstrated
chunk a), the head's clean-chunk estimate a_hat = x_tau - tau v_hat (a velocity head) or its output (a clean-chunk
head), and ``leak`` = sum((a_hat - a) * eps) / sum(eps * eps): the share of the input noise that survives into the
estimate (0 for a denoiser of deterministic demonstrations; a velocity head that reproduces only g of eps in its
output leaks tau (1 - g)), beside ``fit`` = mean |a_hat - a| with the leaked part removed.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

PARTS = {"arm": slice(0, 7), "gripper": slice(7, 8), "head+torso": slice(8, 11), "base": slice(11, 13)}


def _samples(data: str, cfg, n: int, seed: int = 0):
    from training.data import make_loader, open_dataset, to_batch

    info = open_dataset(data)
    it = iter(make_loader(info, cfg, micro_batch=n, rank=0, world_size=1, start_sample=0, seed=seed))
    return to_batch(next(it)), info


def evaluate(model, batch, steps: list[int], temps: list[float], draws: int, shift: float) -> dict:
    import torch

    from mobilewam.model.flow import euler_sample

    cfg = model.cfg
    B = batch.latents.shape[0]
    cur = batch.latents[:, :, :1]
    with torch.no_grad():
        tcache = model.text_cache(batch.text)
        cache_args = (cur, tcache, batch.state)
        out = {}
        for T in temps:
            for S in steps:
                g = torch.Generator().manual_seed(1234)
                acts = []
                for _ in range(draws if T > 0 else 1):
                    noise = T * torch.randn(B, cfg.action_tokens, cfg.action.action_dim, generator=g)
                    cache = model.prefill(*cache_args)
                    acts.append(euler_sample(lambda x, t: model.action_velocity(cache, x, t), noise, S, shift))
                a = torch.stack(acts)  # (K, B, Na, d)
                mask = batch.action_mask.bool()  # (B, Na)
                target = batch.actions
                res = {}
                for part, sl in {"all": slice(None), **PARTS}.items():
                    err = (a[..., sl] - target[..., sl]).abs()[:, mask].mean().item()
                    bias = (a.mean(0)[..., sl] - target[..., sl]).abs()[mask].mean().item()
                    spread = a[..., sl].std(0, unbiased=False)[mask].mean().item() if a.shape[0] > 1 else 0.0
                    res[part] = {"err": err, "bias": bias, "spread": spread}
                out[f"steps={S},temp={T:g}"] = res
        return out


def noise_leak(model, batch, taus: list[float], seed: int = 4321) -> dict:
    """Per tau: ``leak`` (regression of a_hat - a on the input noise eps) and ``fit`` (mean |residual|)."""
    import torch

    a = batch.actions  # (B, Na, d)
    mask = batch.action_mask.bool()  # (B, Na)
    g = torch.Generator().manual_seed(seed)
    eps = torch.randn(a.shape, generator=g)
    out = {}
    with torch.no_grad():
        cache = model.prefill(batch.latents[:, :, :1], model.text_cache(batch.text), batch.state)
        for tau in taus:
            t = torch.full((a.shape[0],), float(tau))
            x = (1 - tau) * a + tau * eps
            a_hat = x - tau * model.action_velocity(cache, x, t)  # the same for both heads (velocity converted)
            d, e = (a_hat - a)[mask], eps[mask]  # (M, d)
            leak = float((d * e).sum() / (e * e).sum())
            out[f"tau={tau:g}"] = {"leak": leak, "fit": float((d - leak * e).abs().mean()),
                                   "err": float(d.abs().mean())}
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="dataset folder the checkpoints were trained on")
    ap.add_argument("--checkpoint", action="append", required=True, metavar="NAME=DEPLOY_DIR")
    ap.add_argument("--samples", type=int, default=256)
    ap.add_argument("--draws", type=int, default=8)
    ap.add_argument("--steps", default="1,2,5,20,100")
    ap.add_argument("--temps", default="0,1")
    ap.add_argument("--shift", type=float, default=None, help="sampler schedule shift (default: the checkpoint's)")
    ap.add_argument("--leak", default="", metavar="TAUS",
                    help="also the noise-leak diagnostic at these noise levels, e.g. 1,0.8,0.5,0.2")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", default=os.path.join(ROOT, "out", "bench_sampler.json"))
    args = ap.parse_args()
    import torch

    from mobilewam.deploy_checkpoint import load_deploy_model
    from mobilewam.runtime.files import atomic_write_json

    torch.set_num_threads(args.threads)
    steps = [int(s) for s in args.steps.split(",") if s]
    temps = [float(t) for t in args.temps.split(",")]
    report = {"data": os.path.abspath(args.data), "samples": args.samples, "draws": args.draws,
              "loadavg": os.getloadavg(), "checkpoints": {}}
    for item in args.checkpoint:
        name, _, path = item.partition("=")
        if not path or not os.path.isdir(path):
            print(f"bench_sampler: --checkpoint {item!r}: give NAME=DEPLOY_DIR (an existing folder)", file=sys.stderr)
            return 2
        model, _ = load_deploy_model(path)
        model.eval()
        batch, _ = _samples(args.data, model.cfg, args.samples)
        shift = model.cfg.sample_shift if args.shift is None else args.shift
        res = evaluate(model, batch, steps, temps, args.draws, shift) if steps else {}
        leak = noise_leak(model, batch, [float(t) for t in args.leak.split(",")]) if args.leak else {}
        report["checkpoints"][name] = {"path": os.path.abspath(path), "action_pred": model.cfg.action_pred,
                                       "shift": shift, "results": res, "leak": leak}
        if leak:
            print(f"\n{name} ({model.cfg.action_pred} head): noise leak / fit / err at each tau (normalised units)")
            print("| tau | leak | fit | err |\n|---:|---:|---:|---:|")
            for k, r in leak.items():
                print(f"| {k[4:]} | {r['leak']:.3f} | {r['fit']:.3f} | {r['err']:.3f} |")
        if res:
            print(f"\n{name} ({model.cfg.action_pred} head), {args.samples} samples, normalised units: "
                  f"err / bias / spread (all dims; arm; base)")
            print("| sampler | all | arm | gripper | base |\n|---|---:|---:|---:|---:|")
        for k, r in res.items():
            cell = lambda p: f"{r[p]['err']:.3f} / {r[p]['bias']:.3f} / {r[p]['spread']:.3f}"  # noqa: E731
            print(f"| {k} | {cell('all')} | {cell('arm')} | {cell('gripper')} | {cell('base')} |")
    os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
    atomic_write_json(args.json, report)
    print(f"\nwrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
