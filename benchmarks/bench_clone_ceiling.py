"""How learnable are the procedural demonstrations? A state-only behaviour-cloning probe per state layout.

    python benchmarks/bench_clone_ceiling.py --subtask pick_bowl --demos 50 --episodes 12 --json /tmp/clone.json

Generates ``--demos`` scripted-expert demonstrations per subtask without cameras (DART ``--action-noise`` and
``--settle-steps`` as the quickstart uses), fits a 2-layer MLP (512 wide) from the proprioceptive state to the
expert's next H = 4 labels (every control step a sample, z-scored inputs, MSE), then runs it closed loop on
``--episodes`` evaluation seeds (the evaluator's seed range, 200 steps, all 4 actions of a chunk executed) and
reports success_at_end per state layout (``pipeline.sim.envs.STATE_LAYOUTS``). No images, no MobileWAM: this
is the ceiling the data and the state give a simple clone, which is what the state-layout choice is based on.
Prints a Markdown table and writes JSON.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.abspath(os.path.join(os.path.dirname(__file__), "..")))

H = 4
EVAL_SEED0 = 1_500_000_000


def demos(subtask: str, n: int, noise: float, settle: int, seed0: int):
    """[(states (T+1, 42) proprio42, expert labels (T, 13))] of the kept episodes."""
    from tqdm import tqdm

    from pipeline.sim import envs as E
    from pipeline.sim.experts import scripted_expert
    from pipeline.sim.rollout import run_episode

    env, out = E.make_env(subtask), []
    for seed in tqdm(range(seed0, seed0 + n), desc=f"{subtask} demos", unit="ep", leave=False):
        r = run_episode(env, scripted_expert(subtask), subtask, seed, render=False, action_noise=noise,
                        settle_steps=settle, state_layout="proprio42")
        if r.kept:
            out.append((r.state, r.actions))
    env.close()
    return out


def fit(eps, dim: int, iters: int, seed: int):
    import torch

    torch.manual_seed(seed)
    X, Y = [], []
    for s, a in eps:
        T = len(a)
        for t in range(T):
            X.append(s[t, :dim])
            Y.append(np.concatenate([a[min(t + j, T - 1)] for j in range(H)]))
    X, Y = np.asarray(X, np.float32), np.asarray(Y, np.float32)
    mu, sd = X.mean(0), X.std(0) + 1e-3
    Xt, Yt = torch.tensor((X - mu) / sd), torch.tensor(Y)
    net = torch.nn.Sequential(torch.nn.Linear(dim, 512), torch.nn.GELU(), torch.nn.Linear(512, 512),
                              torch.nn.GELU(), torch.nn.Linear(512, 13 * H))
    opt = torch.optim.AdamW(net.parameters(), 1e-3, weight_decay=1e-4)
    for _ in range(iters):
        i = torch.randint(0, len(Xt), (256,))
        loss = ((net(Xt[i]) - Yt[i]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return net, mu, sd, float(loss), len(X)


def closed_loop(subtask: str, layout: str, net, mu, sd, episodes: int) -> list[bool]:
    import torch

    from pipeline.evaluate.envs import EvalEnv

    env, wins = EvalEnv("procedural", subtask, 200, state_layout=layout), []
    for k in range(episodes):
        env.reset(EVAL_SEED0 + k)
        buf: list = []
        for _ in range(200):
            if not buf:
                s = env.observe(images=False).state
                with torch.no_grad():
                    buf = list(net(torch.tensor((s - mu) / sd, dtype=torch.float32)[None])[0].reshape(H, 13).numpy())
            if env.step(np.clip(buf.pop(0), -1, 1)):
                break
        wins.append(bool(env.info.get("success")))
    env.close()
    return wins


def main(argv=None) -> int:
    from pipeline.sim import envs as E

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--subtask", action="append", default=None, help="repeatable (default: pick_bowl)")
    p.add_argument("--layouts", default="mshab18,proprio30,proprio42")
    p.add_argument("--demos", type=int, default=50)
    p.add_argument("--episodes", type=int, default=12)
    p.add_argument("--iters", type=int, default=4000)
    p.add_argument("--action-noise", type=float, default=0.06)
    p.add_argument("--settle-steps", type=int, default=16)
    p.add_argument("--seed", type=int, default=1000, help="first demonstration seed")
    p.add_argument("--json", default="")
    a = p.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    rows = []
    for sub in a.subtask or ["pick_bowl"]:
        t0 = time.perf_counter()
        eps = demos(sub, a.demos, a.action_noise, a.settle_steps, a.seed)
        for layout in a.layouts.split(","):
            net, mu, sd, loss, n = fit(eps, E.state_dim(layout), a.iters, seed=0)
            wins = closed_loop(sub, layout, net, mu, sd, a.episodes)
            rows.append({"subtask": sub, "layout": layout, "demos_kept": len(eps), "samples": n,
                         "train_mse": loss, "successes": int(sum(wins)), "episodes": a.episodes,
                         "success_at_end": float(np.mean(wins))})
            print(f"{sub} {layout}: {sum(wins)}/{a.episodes} ({time.perf_counter() - t0:.0f} s)", flush=True)
    print("\n| subtask | layout | demos kept | train MSE | success_at_end |\n|---|---|---:|---:|---:|")
    for r in rows:
        print(f"| {r['subtask']} | {r['layout']} | {r['demos_kept']} | {r['train_mse']:.4f} | "
              f"{r['successes']}/{r['episodes']} ({100 * r['success_at_end']:.0f} %) |")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"args": vars(a), "rows": rows}, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
