"""How learnable are the procedural demonstrations? A state-only behaviour-cloning probe.

    python benchmarks/bench_clone_ceiling.py --subtask pick_bowl --demos 50 --episodes 12 --json /tmp/clone.json
    python benchmarks/bench_clone_ceiling.py --trajectories out/quickstart/data/sim/trajectories/pick_bowl.h5 \
        --layouts proprio30 --heads mse,velocity,sample

Generates ``--demos`` scripted-expert demonstrations per subtask without cameras (DART ``--action-noise`` and
``--settle-steps`` as the quickstart uses), or reads them from a dataset's trajectory file (``--trajectories``),
fits a 2-layer MLP (512 wide) from the proprioceptive state (z-scored, std floored at ``--std-floor`` as
``mobilewam.normalize`` does) to the expert's next H = 4 labels (every control step a sample), then runs it closed
loop on ``--episodes`` evaluation seeds (the evaluator's seed range, 200 steps, all 4 actions of a chunk executed)
and reports success_at_end per state layout (``pipeline.sim.layouts.STATE_LAYOUTS``) and action head:

* ``mse``      - regression of the chunk (the ceiling a simple clone reaches);
* ``velocity`` - flow matching as MobileWAM's action head trains it (target eps - a, shift-5 noise levels,
                 20 uniform Euler steps from unit noise);
* ``sample``   - the same flow, the head predicting the clean chunk (``action_pred="sample"``).

``--denoise-steps`` / ``--temperature`` (comma lists) sweep the flow heads' sampler; ``--iters`` sets the training
budget (the README's learning curve: ``--seed 0 --settle-steps 32 --heads mse,sample --denoise-steps 3
--temperature 0 --fit-seed 1 --episodes 24 --iters N`` for N = 750, 1500, 2500, 4000).

No images, no MobileWAM: this is what the data and the state give a small clone. Prints a Markdown table and
writes JSON.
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
    from pipeline.sim import layouts as L
    from pipeline.sim.experts import scripted_expert
    from pipeline.sim.expert_rollout import run_episode

    env, out = E.make_env(subtask), []
    for seed in tqdm(range(seed0, seed0 + n), desc=f"{subtask} demos", unit="ep", leave=False):
        r = run_episode(env, scripted_expert(subtask), subtask, seed, render=False, action_noise=noise,
                        settle_steps=settle, state_layout="proprio42")
        if r.kept:
            out.append((r.state, r.actions))
    env.close()
    return out


def from_trajectories(path: str, limit: int):
    """[(states, expert labels)] of every episode in a dataset's trajectory .h5 (all are kept episodes)."""
    import h5py

    with h5py.File(path, "r") as f:
        keys = sorted(f, key=lambda k: int(k.split("_")[-1]))[: limit or None]
        return [(f[k]["obs/extra/state"][:], f[k]["expert_actions"][:]) for k in keys]


def _temb(tau, d: int = 32):
    """(B,) -> (B, d) sinusoidal noise-level features (the Wan timestep embedding's frequencies)."""
    import torch

    fr = torch.exp(-np.log(10000.0) * torch.arange(d // 2) / (d // 2))
    a = tau[:, None] * 1000.0 * fr
    return torch.cat([a.sin(), a.cos()], 1)


class Clone:
    """State -> chunk policy: an MLP regressor or a flow-matching head (velocity or clean-chunk output), with
    MobileWAM's normalisation (``mobilewam.normalize.Normalizer``: floored z-score state, quantile actions)."""

    def __init__(self, head: str, dim: int, norm, steps: int = 20, temperature: float = 1.0):
        import torch

        self.head, self.norm = head, norm
        self.steps, self.temperature = steps, temperature  # the flow heads' sampler (MobileWAM's defaults: 20, 1.0)
        d_in = dim + (0 if head == "mse" else 13 * H + 32)
        self.net = torch.nn.Sequential(torch.nn.Linear(d_in, 512), torch.nn.GELU(), torch.nn.Linear(512, 512),
                                       torch.nn.GELU(), torch.nn.Linear(512, 13 * H))

    def loss(self, s, a):
        """s (B, d_s) and a (B, 52) normalised."""
        import torch

        from mobilewam.model.flow import interpolate, shift_tau

        if self.head == "mse":
            return ((self.net(s) - a) ** 2).mean()
        tau = shift_tau(torch.rand(len(s)), 5.0)
        eps = torch.randn_like(a)
        out = self.net(torch.cat([s, interpolate(a, eps, tau), _temb(tau)], 1))
        return ((out - (a if self.head == "sample" else eps - a)) ** 2).mean()

    def act(self, state) -> np.ndarray:
        import torch

        from mobilewam.model.flow import euler_sample

        s = torch.from_numpy(self.norm.norm_state(state))[None]
        with torch.no_grad():
            if self.head == "mse":
                x = self.net(s)
            else:
                def velocity(x, t):
                    out = self.net(torch.cat([s.expand(len(x), -1), x, _temb(t)], 1))
                    return out if self.head == "velocity" else (x - out) / t[:, None]
                x = euler_sample(velocity, self.temperature * torch.randn(1, 13 * H), self.steps, 1.0)
        return self.norm.unnorm_actions(x[0].numpy().reshape(H, 13))


def fit(eps, dim: int, iters: int, seed: int, head: str = "mse", std_floor: float = 0.01):
    import torch

    from mobilewam.normalize import Normalizer, Stats
    from pipeline.manifest import norm_stats

    torch.manual_seed(seed)
    X, Y = [], []
    for s, a in eps:
        T = len(a)
        for t in range(T):
            X.append(s[t, :dim])
            Y.append(np.stack([a[min(t + j, T - 1)] for j in range(H)]))
    X, Y = np.asarray(X, np.float32), np.asarray(Y, np.float32)  # (N, d_s), (N, H, 13)
    norm = Normalizer(Stats.from_dict(norm_stats(np.concatenate([a for _, a in eps]))),
                      Stats.from_dict(norm_stats(X)), state_std_floor=std_floor)
    clone = Clone(head, dim, norm)
    Xt = torch.from_numpy(norm.norm_state(X))
    Yt = torch.from_numpy(norm.norm_actions(Y).reshape(len(Y), -1))
    opt = torch.optim.AdamW(clone.net.parameters(), 1e-3, weight_decay=1e-4)
    for _ in range(iters):
        i = torch.randint(0, len(Xt), (256,))
        loss = clone.loss(Xt[i], Yt[i])
        opt.zero_grad()
        loss.backward()
        opt.step()
    return clone, float(loss), len(X)


def closed_loop(subtask: str, layout: str, clone: Clone, episodes: int) -> list[bool]:
    from pipeline.evaluate.sim_adapter import EvalEnv

    env, wins = EvalEnv("procedural", subtask, 200, state_layout=layout), []
    for k in range(episodes):
        env.reset(EVAL_SEED0 + k)
        buf: list = []
        for _ in range(200):
            if not buf:
                buf = list(clone.act(env.observe(images=False).state))
            if env.step(np.clip(buf.pop(0), -1, 1)):
                break
        wins.append(bool(env.info.get("success")))
    env.close()
    return wins


def main(argv=None) -> int:
    from pipeline.sim import envs as E
    from pipeline.sim import layouts as L

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--subtask", action="append", default=None, help="repeatable (default: pick_bowl)")
    p.add_argument("--layouts", default="mshab18,proprio30,proprio42")
    p.add_argument("--demos", type=int, default=50)
    p.add_argument("--episodes", type=int, default=12)
    p.add_argument("--iters", type=int, default=4000)
    p.add_argument("--action-noise", type=float, default=0.06)
    p.add_argument("--settle-steps", type=int, default=16)
    p.add_argument("--seed", type=int, default=1000, help="first demonstration seed")
    p.add_argument("--trajectories", default="", help="a dataset's trajectories/<subtask>.h5 instead of generating "
                   "(its subtask is the file name; --demos caps the episodes read)")
    p.add_argument("--heads", default="mse", help="comma list of mse, velocity, sample")
    p.add_argument("--std-floor", type=float, default=0.01, help="state z-score std floor (0: plain z-score)")
    p.add_argument("--fit-seed", type=int, default=0)
    p.add_argument("--denoise-steps", default="20", help="comma list: Euler steps of the flow heads' sampler")
    p.add_argument("--temperature", default="1.0", help="comma list: scale of the sampler's initial noise")
    p.add_argument("--json", default="")
    a = p.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    heads = a.heads.split(",")
    if set(heads) - {"mse", "velocity", "sample"}:
        p.error(f"--heads: unknown {sorted(set(heads) - {'mse', 'velocity', 'sample'})}")
    subtasks = [os.path.splitext(os.path.basename(a.trajectories))[0]] if a.trajectories else (a.subtask or ["pick_bowl"])
    rows = []
    for sub in subtasks:
        t0 = time.perf_counter()
        eps = from_trajectories(a.trajectories, a.demos) if a.trajectories else \
            demos(sub, a.demos, a.action_noise, a.settle_steps, a.seed)
        for layout in a.layouts.split(","):
            if L.state_dim(layout) > eps[0][0].shape[1]:
                p.error(f"{a.trajectories}: states have {eps[0][0].shape[1]} dims, layout {layout} needs "
                        f"{L.state_dim(layout)}")
            for head in heads:
                clone, loss, n = fit(eps, L.state_dim(layout), a.iters, a.fit_seed, head, a.std_floor)
                samplers = [(20, 1.0)] if head == "mse" else \
                    [(int(st), float(tp)) for st in a.denoise_steps.split(",") for tp in a.temperature.split(",")]
                for steps, temp in samplers:
                    clone.steps, clone.temperature = steps, temp
                    wins = closed_loop(sub, layout, clone, a.episodes)
                    rows.append({"subtask": sub, "layout": layout, "head": head, "demos_kept": len(eps), "samples": n,
                                 "iters": a.iters, "denoise_steps": steps if head != "mse" else None,
                                 "temperature": temp if head != "mse" else None, "train_loss": loss,
                                 "successes": int(sum(wins)), "episodes": a.episodes,
                                 "success_at_end": float(np.mean(wins))})
                    what = head if head == "mse" else f"{head} ({steps} steps, temperature {temp:g})"
                    print(f"{sub} {layout} {what}: {sum(wins)}/{a.episodes} ({time.perf_counter() - t0:.0f} s)",
                          flush=True)
    print("\n| subtask | layout | head | sampler (steps, temperature) | demos | iterations | train loss "
          "| success_at_end |\n|---|---|---|---|---:|---:|---:|---:|")
    for r in rows:
        smp = "-" if r["head"] == "mse" else f"{r['denoise_steps']}, {r['temperature']:g}"
        print(f"| {r['subtask']} | {r['layout']} | {r['head']} | {smp} | {r['demos_kept']} | {r['iters']} | "
              f"{r['train_loss']:.4f} | {r['successes']}/{r['episodes']} ({100 * r['success_at_end']:.0f} %) |")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"args": vars(a), "rows": rows}, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
