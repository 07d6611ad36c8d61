"""Where a simulated step's time goes on the CPU renderer: cameras vs the rest, and the robot's share of a render.

    python benchmarks/bench_render.py [--subtask pick_bowl] [--obs-hw 128 128] [--reps 20] [--json out.json]

1. One scripted-expert episode (seed 1, after a warm-up episode that pays the shader JIT), timed by part:
   ``render`` (both cameras: ``pipeline.sim.envs.render_cameras``), ``step`` (``env.step``: physics, the env's
   own observation and success check), the rest (state, expert, bookkeeping) - the split of a demonstration's cost.
2. Both cameras rendered ``--reps`` times at the episode's last state: as the scene is, and with every robot
   link's visual hidden (``visibility = 0``), beside the triangle counts of the robot's and the rest of the
   scene's render meshes: the robot's share of a render and its cost per triangle.
3. ``robot_visual="lod"`` (``pipeline.sim.robot_lod``: visual meshes decimated to 20 % of their faces): the same
   episode (the physics is identical, so the same states) timed the same way, and the PSNR of its pictures
   against the full robot's, per camera, over the episode's frames.
Measured with the process's own lavapipe threads (``LP_NUM_THREADS``, 1 in a simulation worker). Prints a
table and writes JSON.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.abspath(os.path.join(os.path.dirname(__file__), "..")))


def _triangles(entities) -> int:
    n = 0
    for ent in entities:
        for comp in ent.components:
            for shape in getattr(comp, "render_shapes", []) or []:
                for part in getattr(shape, "parts", []) or []:
                    n += len(part.get_triangles())
    return n


def episode_split(env, subtask: str, seed: int) -> dict:
    """Wall seconds of render / env.step / rest over one scripted-expert episode."""
    from pipeline.sim import envs as E
    from pipeline.sim import expert_rollout
    from pipeline.sim.experts import scripted_expert

    timers = {"render": 0.0, "step": 0.0}
    render0, step0 = E.render_cameras, type(env).step
    frames = []

    def render(e):
        t = time.perf_counter()
        try:
            out = render0(e)
            frames.append(out)
            return out
        finally:
            timers["render"] += time.perf_counter() - t

    def step(self, a):
        t = time.perf_counter()
        try:
            return step0(self, a)
        finally:
            timers["step"] += time.perf_counter() - t

    E.render_cameras, type(env).step = render, step
    try:
        t = time.perf_counter()
        r = expert_rollout.run_episode(env, scripted_expert(subtask), subtask, seed)
        total = time.perf_counter() - t
    finally:
        E.render_cameras, type(env).step = render0, step0
    return {"steps": int(r.steps), "seconds": total, **timers,
            "rest": total - timers["render"] - timers["step"], "label": r.label, "frames": frames}


def psnr(a, b) -> float:
    import numpy as np

    mse = float(np.mean((np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2))
    return float("inf") if mse == 0 else 10 * np.log10(255.0 ** 2 / mse)


def render_split(env, reps: int) -> dict:
    from pipeline.sim import envs as E

    u = env.unwrapped
    robot = {link._objs[0].entity for link in u.agent.robot.links}
    scene = [e for e in u.scene.sub_scenes[0].entities if e not in robot]

    def timed() -> float:
        E.render_cameras(env)
        t = time.perf_counter()
        for _ in range(reps):
            E.render_cameras(env)
        return (time.perf_counter() - t) / reps

    full = timed()
    comps = [c for e in robot for c in e.components if hasattr(c, "render_shapes")]
    vis = [c.visibility for c in comps]
    for c in comps:
        c.visibility = 0.0
    hidden = timed()
    for c, v in zip(comps, vis):
        c.visibility = v
    tri_robot, tri_scene = _triangles(robot), _triangles(scene)
    return {"render_ms": full * 1e3, "robot_hidden_ms": hidden * 1e3, "robot_share": 1 - hidden / full,
            "triangles_robot": tri_robot, "triangles_scene": tri_scene,
            "us_per_robot_triangle": (full - hidden) * 1e6 / max(tri_robot, 1)}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--subtask", default="pick_bowl")
    p.add_argument("--obs-hw", type=int, nargs=2, default=(128, 128))
    p.add_argument("--reps", type=int, default=20)
    p.add_argument("--json", default="bench_render.json")
    args = p.parse_args()
    from pipeline.sim import envs as E

    runs = {}
    for visual in ("full", "lod"):
        env = E.make_env(args.subtask, obs_hw=tuple(args.obs_hw), robot_visual=visual)
        episode_split(env, args.subtask, 0)  # warm-up: shader JIT, first scene build
        runs[visual] = episode_split(env, args.subtask, 1)
        if visual == "full":
            rd = render_split(env, args.reps)
        env.close()
    full, lod = runs["full"], runs["lod"]
    n = min(len(full["frames"]), len(lod["frames"]))
    quality = {cam: [psnr(full["frames"][i][k], lod["frames"][i][k]) for i in range(n)]
               for k, cam in enumerate(("head", "wrist"))}
    for r in runs.values():
        del r["frames"]
    res = {"benchmark": "bench_render", "subtask": args.subtask, "obs_hw": list(args.obs_hw),
           "lp_num_threads": os.environ.get("LP_NUM_THREADS", "default"), "load_avg": os.getloadavg(),
           "episode": full, "render": rd, "lod_episode": lod,
           "lod_psnr_db": {cam: {"min": min(v), "median": sorted(v)[len(v) // 2]} for cam, v in quality.items()}}
    for visual, ep in runs.items():
        s = ep["seconds"]
        print(f"{visual:>4} episode ({args.subtask}, {ep['steps']} steps, {s:.1f} s): render {ep['render'] / s:.0%}, "
              f"env.step {ep['step'] / s:.0%}, rest {ep['rest'] / s:.0%}; "
              f"{ep['render'] / (ep['steps'] + 1) * 1e3:.0f} ms of render per step (both cameras)")
    print(f"lod: episode {full['seconds'] / lod['seconds']:.2f}x faster, render {full['render'] / lod['render']:.2f}x; "
          + ", ".join(f"{cam} PSNR vs full median {q['median']:.1f} dB (min {q['min']:.1f})"
                      for cam, q in res["lod_psnr_db"].items()))
    print(f"render at {args.obs_hw[0]}x{args.obs_hw[1]}: {rd['render_ms']:.1f} ms as is, {rd['robot_hidden_ms']:.1f} ms "
          f"with the robot hidden (robot {rd['robot_share']:.0%}); triangles: robot {rd['triangles_robot']}, "
          f"rest of the scene {rd['triangles_scene']}; {rd['us_per_robot_triangle']:.2f} us per robot triangle")
    with open(args.json, "w") as f:
        json.dump(res, f, indent=1)
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
