"""Memory plan: calibrate the activation bytes per token on the CPU, then check the plan against measured peaks.

    python benchmarks/bench_plan.py [--out runs/benchmarks/bench_plan.json] [--skip-calibration] [--skip-check]

1. calibration (``VARIANTS``: small variants of the ``debug`` preset on a 12x20 latent grid, widths, FFN, context,
   depth, frames and action expert varied): one forward of the training loss at micro-batch 1 and 2, fp32 and
   bf16, live tensor bytes at the end of the forward (``training.memory_probe.LiveBytes``); micro-batch 2 minus
   micro-batch 1 = the activations of one sample. The byte coefficients of ``training.plan.FEATURES`` are fitted
   by least squares (non-negative); then one FSDP2 step of every variant as rank 0 of 8 at micro-batch 1 and
   2, without and with checkpointing: the peak difference is one sample's activations at the peak; what it
   holds beyond the plan's saved activations is fitted as a multiple of the largest unit's activations (the
   activation gradients of the unit running backward). Prints the ``ACTIVATION_COEFFS`` to paste and every
   variant's residual.
2. check: one whole training step (forward, backward, clipping, AdamW) of the ``small`` and ``debug`` train
   presets (their own parallel settings: ``small`` checkpoints activations) as rank 0 of 8 FSDP2 ranks
   (``training.memory_probe.measure_fsdp_step``: a fake process group, real shards, buffers and activations),
   peak tensor bytes vs the plan's per-GPU total, in fp32 and bf16 parameters (goal: within 20 %).
Writes JSON (appends every measurement as it comes, so a long run shows progress).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

BASE = {"latent_hw": (12, 20), "text_len": 32, "world.num_attention_heads": 4, "world.attention_head_dim": 32,
        "world.ffn_dim": 256, "action.dim": 64, "action.ffn_dim": 128}
VARIANTS = [{}, {"world.ffn_dim": 768}, {"world.num_attention_heads": 8}, {"text_len": 128},
            {"world.num_layers": 8}, {"latent_hw": (8, 12)}, {"action.dim": 128, "action.ffn_dim": 512},
            {"n_future": 5}]
CHECKS = [("small", {}), ("debug", {})]


def _log(path: str | None, rec: dict) -> None:
    print(json.dumps(rec), flush=True)
    if path:
        with open(path, "a") as f:
            f.write(json.dumps(rec) + "\n")


def _nnls(X, y):
    """Non-negative least squares by exhaustion: the optimum is the plain least-squares fit on its support, so
    try every subset of the (few) columns and keep the best fit whose coefficients are all >= 0."""
    import itertools

    import numpy as np

    best, best_err = np.zeros(X.shape[1]), float(y @ y)
    for k in range(1, X.shape[1] + 1):
        for cols in itertools.combinations(range(X.shape[1]), k):
            c = np.linalg.lstsq(X[:, cols], y, rcond=None)[0]
            if (c >= 0).all():
                coef = np.zeros(X.shape[1])
                coef[list(cols)] = c
                err = float(((X @ coef - y) ** 2).sum())
                if err < best_err:
                    best, best_err = coef, err
    return best


def calibrate(dtypes: list[str], log: str | None) -> dict:
    """Per variant and dtype: saved bytes per sample without and with activation checkpointing. The bytes outside
    the units (``outside``) come from the checkpointed runs (there only the units' inputs and the outside stay:
    ``saved = elem x inputs + c_outside x outside``); the unit features from the plain runs, with that fixed."""
    import numpy as np

    from mobilewam.config import get_preset
    from training import plan as P
    from training.memory_probe import measure_step

    rows = {dt: [] for dt in dtypes}
    for over in VARIANTS:
        cfg = get_preset("debug", **{**BASE, **over})
        root, units = P.fsdp_units(cfg)
        feats = {k: sum(u.features[k] for u in units) + root.features[k] for k in P.FEATURES}
        inputs = sum(u.ac_inputs for u in units)
        for dt in dtypes:
            t = time.perf_counter()
            m1, m2 = (measure_step(cfg, mb, dtype=dt) for mb in (1, 2))
            a1, a2 = (measure_step(cfg, mb, dtype=dt, activation_checkpointing=True) for mb in (1, 2))
            rec = {"variant": over, "dtype": dt, "saved_per_sample": m2.saved_bytes - m1.saved_bytes,
                   "saved_per_sample_ac": a2.saved_bytes - a1.saved_bytes, "saved_mb1": m1.saved_bytes,
                   "features": feats, "ac_inputs": inputs, "seconds": time.perf_counter() - t}
            _log(log, {"calibration": rec})
            rows[dt].append(rec)
    out = {}
    for dt, rs in rows.items():
        elem = P.DTYPE_BYTES[dt]
        o = np.array([r["features"]["outside"] for r in rs], dtype=np.float64)
        ya = np.array([r["saved_per_sample_ac"] - elem * r["ac_inputs"] for r in rs], dtype=np.float64)
        c_out = float(max(0.0, (o @ ya) / (o @ o)))
        inner = [k for k in P.FEATURES if k != "outside"]
        X = np.array([[r["features"][k] for k in inner] for r in rs], dtype=np.float64)
        y = np.array([r["saved_per_sample"] for r in rs], dtype=np.float64) - c_out * o
        coef = _nnls(X, y)
        c = {**dict(zip(inner, coef.tolist())), "outside": c_out}
        full = X @ coef + c_out * o
        y_all = y + c_out * o
        ac_pred = c_out * o + elem * np.array([r["ac_inputs"] for r in rs], dtype=np.float64)
        ac_meas = np.array([r["saved_per_sample_ac"] for r in rs], dtype=np.float64)
        out[dt] = {"coeffs": {**c, "transient": 0.0}, "residual_rel": ((full - y_all) / y_all).tolist(),
                   "residual_rel_ac": ((ac_pred - ac_meas) / ac_meas).tolist(),
                   "max_abs_residual_rel": float(np.abs((full - y_all) / y_all).max())}
    return out


def calibrate_transient(calib: dict, world: int, log: str | None, checkpointing: bool = False) -> None:
    """The backward transient (the activation gradients of the unit running backward, and with checkpointing
    the recomputed unit's own activations): one FSDP2 step of every variant as rank 0 of `world` at micro-batch
    1 and 2; the difference is one sample's activations at the peak, free of every per-rank constant
    (parameters, gradients, all-gather buffers). What it holds beyond the plan's saved activations is fitted as a
    multiple of the largest unit's (``transient``; with checkpointing ``transient_ac``, beyond the recomputed unit)."""
    import numpy as np

    from mobilewam.config import get_preset
    from training import plan as P
    from training.config import get_train_preset
    from training.memory_probe import measure_fsdp_step

    key = "transient_ac" if checkpointing else "transient"
    for dt, r in calib.items():
        P.ACTIVATION_COEFFS[dt] = {**r["coeffs"], key: 0.0}  # this run's fit, this transient 0
        short, unit, per = [], [], []
        for over in VARIANTS:
            mcfg = get_preset("debug", **{**BASE, **over})
            peaks = []
            for mb in (1, 2):
                cfg = get_train_preset("debug", **{"parallel.param_dtype": dt, "data.micro_batch": mb,
                                                   "data.global_batch": 2 * world,
                                                   "parallel.activation_checkpointing": checkpointing}
                                       ).replace(model=mcfg.to_dict())
                peaks.append(measure_fsdp_step(cfg, world).total)
            root, units = P.fsdp_units(mcfg)
            act = P.activation_bytes(root, units, dt, checkpointing)
            largest = max(act.per_unit[:-1])
            measured = peaks[1] - peaks[0]  # one sample
            short.append(measured - (act.saved + act.transient))
            unit.append(largest)
            per.append(measured)
            _log(log, {key: {"variant": over, "dtype": dt, "peak_mb1": peaks[0], "peak_mb2": peaks[1],
                             "plan_per_sample_without": act.saved + act.transient, "largest_unit": largest}})
        short, unit, per = (np.array(v, dtype=np.float64) for v in (short, unit, per))
        tau = float(max(0.0, (unit @ short) / (unit @ unit)))
        r["coeffs"][key] = P.ACTIVATION_COEFFS[dt][key] = tau
        r[f"plan_vs_measured_rel_{key}"] = ((tau * unit - short) / per).tolist()  # per-sample activations


def check(dtypes: list[str], world: int, log: str | None) -> list[dict]:
    from training.config import get_train_preset
    from training.memory_probe import measure_fsdp_step
    from training.plan import PlanInput, make_plan

    out = []
    for name, over in CHECKS:
        for dt in dtypes:
            cfg = get_train_preset(name, **{**over, "parallel.param_dtype": dt, "parallel.device": "cpu"})
            t = time.perf_counter()
            m = measure_fsdp_step(cfg, world)
            plan = make_plan(PlanInput.from_train_config(cfg, workers=world))
            predicted = sum(plan.rows.values())
            rec = {"preset": name, "param_dtype": dt, "world": world, "micro_batch": m.micro_batch,
                   "activation_checkpointing": cfg.parallel.activation_checkpointing,
                   "measured_bytes": m.total, "measured": {"params": m.param_bytes, "optimiser": m.optimizer_bytes,
                                                           "step_peak": m.step_peak_bytes},
                   "plan_bytes": predicted, "plan_rows": plan.rows, "plan_over_measured": predicted / m.total,
                   "seconds": time.perf_counter() - t}
            _log(log, {"check": rec})
            out.append(rec)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=os.path.join(ROOT, "runs", "benchmarks", "bench_plan.json"))
    ap.add_argument("--dtypes", default="fp32,bf16")
    ap.add_argument("--world", type=int, default=8)
    ap.add_argument("--skip-calibration", action="store_true")
    ap.add_argument("--skip-check", action="store_true")
    ap.add_argument("--coeffs", default=None, help="skip the saved-activation fit: take its coefficients from "
                    "this bench_plan JSON, or 'plan' for training.plan's (the transients are fitted again)")
    ap.add_argument("--check-dtypes", default=None, help="param dtypes of the check (default: --dtypes)")
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    dtypes = args.dtypes.split(",")
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    log = args.out + ".jsonl"
    res: dict = {"load_avg_start": os.getloadavg()}
    if not args.skip_calibration:
        if args.coeffs == "plan":
            from training.plan import ACTIVATION_COEFFS

            res["calibration"] = {dt: {"coeffs": dict(ACTIVATION_COEFFS[dt]), "residual_rel": [],
                                       "residual_rel_ac": []} for dt in dtypes}
        elif args.coeffs:
            with open(args.coeffs) as f:
                res["calibration"] = {dt: json.load(f)["calibration"][dt] for dt in dtypes}
        else:
            res["calibration"] = calibrate(dtypes, log)
        calibrate_transient(res["calibration"], args.world, log)
        calibrate_transient(res["calibration"], args.world, log, checkpointing=True)
        print("\nACTIVATION_COEFFS = {")
        for dt, r in res["calibration"].items():
            print(f'    "{dt}": {{' + ", ".join(f'"{k}": {v:.2f}' for k, v in r["coeffs"].items()) + "},")
        print("}")
        for dt, r in res["calibration"].items():
            print(f"{dt}: saved-activation fit residuals " + " ".join(f"{x:+.1%}" for x in r["residual_rel"]))
            print(f"{dt}: with checkpointing " + " ".join(f"{x:+.1%}" for x in r["residual_rel_ac"]))
            for key in ("transient", "transient_ac"):
                print(f"{dt}: one FSDP2 step, one sample's activations ({key} fitted), plan vs measured "
                      + " ".join(f"{x:+.1%}" for x in r[f"plan_vs_measured_rel_{key}"]))
    if not args.skip_check:  # with the coefficients of this run's calibration, else training.plan's own
        res["check"] = check((args.check_dtypes or args.dtypes).split(","), args.world, log)
        print("\n| preset | params | ranks | micro-batch | act. ckpt | measured GiB | plan GiB | plan / measured |")
        print("|---|---|---:|---:|---|---:|---:|---:|")
        for r in res["check"]:
            print(f"| {r['preset']} | {r['param_dtype']} | {r['world']} | {r['micro_batch']} | "
                  f"{r['activation_checkpointing']} | {r['measured_bytes'] / 2**30:.3f} | "
                  f"{r['plan_bytes'] / 2**30:.3f} | "
                  f"{r['plan_over_measured']:.2f} |")
    res["load_avg_end"] = os.getloadavg()
    from mobilewam.runtime.files import atomic_write_json

    atomic_write_json(args.out, res)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
