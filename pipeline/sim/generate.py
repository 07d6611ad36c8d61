"""``generate``: simulation demonstrations fanned out over Ray actors -> trajectories, labels, shards.

Work unit = one episode ``(subtask, seed)``; subtask episode k uses seed ``settings.seed + k``, so the same
settings give the same episodes whoever runs them (each episode starts from a freshly built scene). Each
``SimWorker`` actor owns one CPU-physics env per subtask (built lazily) and, for shards, a VAE and a
``DatasetWriter`` into the shared output folder. Per episode it

1. rolls the scripted expert out (``pipeline.sim.expert_rollout``), labels it and applies the keep rules;
2. writes ``trajectories/stage/{episode}.h5`` + ``.json`` (atomic, the JSON last = the commit record);
3. kept: writes the episode's WebDataset samples (``DatasetWriter.add_episode``); dropped: records it as
   skipped with its label as the reason (so the manifest lists every filtered episode).

The driver submits one episode per idle actor; an episode whose actor died (``RayActorError``) is sent to a
fresh actor, up to ``max_retries`` times. Episodes already committed (staged, and sharded or skipped) are not
redone, so a re-run resumes. At the end the driver merges the staged files into ManiSkill trajectories
``trajectories/{subtask}.h5`` / ``.json`` (seed order, each episode exactly once), writes ``labels.json``
(label counts, kept / dropped per label) and the dataset manifest.

Output folder: the WebDataset dataset (``shards/``, ``manifest.json``, ... see ``pipeline.shards``) plus
``trajectories/`` and ``labels.json``. GPU clusters: an actor asks for a GPU when the cluster has one (the
renderer then uses it); physics stays one CPU env per actor (the scripted experts are per-env).
"""
from __future__ import annotations

import dataclasses
import json
import os
import time
from dataclasses import asdict, dataclass, field

from mobilewam.runtime.files import atomic_write_json
from pipeline.sim.labels import KeepRules, summarize
from pipeline.sim.expert_rollout import episode_id_for
from pipeline.sim.trajectory import merge, read_staged, staged_record, write_staging

SUITES = ("procedural", "mshab")


@dataclass
class GenSettings:
    out_dir: str
    subtasks: list[str] = field(default_factory=lambda: ["pick_bowl"])
    episodes: int = 1  # per subtask
    seed: int = 0  # subtask episode k uses seed + k
    suite: str = "procedural"
    obs_hw: tuple[int, int] = (128, 128)
    max_steps: int = 200
    action_noise: float = 0.0  # DART: executed = expert + N(0, sigma^2) (not the gripper); labels = expert's
    settle_steps: int = 0  # steps of the expert holding still recorded after the first success
    state_layout: str = "proprio30"  # pipeline.sim.layouts.STATE_LAYOUTS (mshab18 = the paper appendix's 18-D)
    keep: str = ""  # KeepRules.from_spec ("" = MS-HAB's rules)
    store_obs: bool = True  # camera frames in the trajectory .h5 (needed to resume sharding without re-rendering)
    shards: bool = True
    vae: str = "debug"
    text_encoder: str = ""  # "" -> same as vae
    preset: str = ""  # window spec preset ("" -> debug for the debug VAE, else wan2.2-ti2v-5b)
    image_hw: tuple[int, int] | None = None  # composite size override
    stride: int = 0
    maxcount: int = 1000
    augment_copies: int = -1  # augmented copies per sample (pipeline.augment); -1: 1 for a real VAE, 0 for debug
    max_retries: int = 2
    torch_threads: int = 1
    render_threads: int = 1  # lavapipe threads per worker (LP_NUM_THREADS); 0 = library default
    robot_visual: str = "full"  # Fetch's visual meshes: full | lod (pipeline.sim.envs.ROBOT_VISUALS; procedural)

    def __post_init__(self):
        from pipeline.sim.envs import SUBTASKS

        if self.suite not in SUITES:
            raise ValueError(f"suite must be one of {SUITES}, got {self.suite!r}")
        unknown = [s for s in self.subtasks if s not in SUBTASKS]
        if unknown or not self.subtasks:
            raise ValueError(f"unknown subtask(s) {unknown}; choose from {list(SUBTASKS)}")
        if self.episodes < 1 or self.max_steps < 1 or self.max_retries < 0:
            raise ValueError("episodes >= 1, max_steps >= 1 and max_retries >= 0 required")
        if self.settle_steps < 0:
            raise ValueError(f"settle_steps must be >= 0, got {self.settle_steps}")
        if self.augment_copies < -1:
            raise ValueError(f"augment_copies must be >= 0 (or -1: auto), got {self.augment_copies}")
        if not 0.0 <= self.action_noise <= 1.0:
            raise ValueError(f"action_noise must be in [0, 1] (normalised action units), got {self.action_noise}")
        if (self.action_noise or self.settle_steps) and self.suite != "procedural":
            raise ValueError("action_noise and settle_steps need the procedural suite's scripted experts")
        from pipeline.sim.envs import ROBOT_VISUALS

        if self.robot_visual not in ROBOT_VISUALS or (self.robot_visual != "full" and self.suite != "procedural"):
            raise ValueError(f"robot_visual must be one of {ROBOT_VISUALS} ('lod' for the procedural suite), "
                             f"got {self.robot_visual!r}")
        self.obs_hw = tuple(int(v) for v in self.obs_hw)
        self.image_hw = tuple(self.image_hw) if self.image_hw else None
        if not self.text_encoder:
            self.text_encoder = self.vae
        if not self.preset:
            self.preset = "debug" if self.vae == "debug" else "wan2.2-ti2v-5b"
        KeepRules.from_spec(self.keep)  # validates
        from pipeline.sim.layouts import PROCEDURAL_ONLY, check_state_layout

        check_state_layout(self.state_layout)
        if self.state_layout in PROCEDURAL_ONLY and self.suite != "procedural":
            raise ValueError(f"state layout {self.state_layout!r} is for the procedural suite only")

    @property
    def stage_dir(self) -> str:
        return os.path.join(self.out_dir, "trajectories", "stage")

    def tasks(self) -> list[tuple[str, int]]:
        return [(s, self.seed + k) for s in self.subtasks for k in range(self.episodes)]

    def window(self):
        from mobilewam.config import get_preset
        from pipeline.shards import WindowSpec

        spec = WindowSpec.from_model(get_preset(self.preset), stride=self.stride or None)
        if self.image_hw:
            spec = dataclasses.replace(spec, image_hw=tuple(self.image_hw))
        return spec


def dataset_profile(s: GenSettings) -> dict:
    """The robot profile a simulation dataset records (``dataset.json`` / manifest). ``robot_visual`` appears only
    when it is not ``full``: datasets written before the switch existed then resume unchanged."""
    from pipeline.sim.layouts import describe_state_layout

    profile = {"name": "fetch", "suite": s.suite, "action": "pd_joint_delta_pos normalised (13)",
               "state": describe_state_layout(s.state_layout), "state_layout": s.state_layout,
               "obs_hw": list(s.obs_hw)}
    if s.robot_visual != "full":
        profile["robot_visual"] = s.robot_visual
    return profile


def _writer(s: GenSettings, vae, text, overwrite: bool = False):
    from pipeline.shards import DatasetWriter
    from pipeline.sim.layouts import state_dim

    profile = dataset_profile(s)
    from pipeline.augment import from_copies

    return DatasetWriter(s.out_dir, s.window(), vae, text, robot="fetch", source="sim", overwrite=overwrite,
                         maxcount=s.maxcount, profile=profile, action_dim=13, state_dim=state_dim(s.state_layout),
                         augment=from_copies(s.augment_copies))


def episode_done(s: GenSettings, writer, episode_id: str) -> bool:
    """Committed: staged, and (when sharding) written or recorded as skipped in the dataset."""
    rec = staged_record(s.stage_dir, episode_id)
    return rec is not None and (not s.shards or writer.has_episode(episode_id))


class SimWorker:
    """One process: CPU envs (one per subtask), the scripted experts, optionally a VAE + dataset writer."""

    def __init__(self, settings: dict):
        if settings.get("render_threads"):
            os.environ.setdefault("LP_NUM_THREADS", str(settings["render_threads"]))  # before the renderer starts
        import torch

        self.s = GenSettings(**settings)
        if self.s.torch_threads:
            torch.set_num_threads(self.s.torch_threads)
        self.keep = KeepRules.from_spec(self.s.keep)
        self.envs: dict = {}
        self.policies: dict = {}
        self.writer = None
        if self.s.shards:
            from mobilewam.vae import load_vae

            device = "cuda" if torch.cuda.is_available() else "cpu"
            self.writer = _writer(self.s, load_vae(self.s.vae, device=device), self.s.text_encoder)

    def _env(self, subtask: str):
        if subtask not in self.envs:
            if self.s.suite == "mshab":
                from pipeline.sim import mshab

                env = mshab.wrap_for_policy(mshab.make_subtask_env(subtask, obs_hw=self.s.obs_hw,
                                                                   max_steps=self.s.max_steps))
                self.policies[subtask] = mshab.build_rl_policy(env, subtask)
                self.envs[subtask] = env
            else:
                from pipeline.sim.envs import make_env

                self.envs[subtask] = make_env(subtask, obs_hw=self.s.obs_hw, max_steps=self.s.max_steps,
                                              robot_visual=self.s.robot_visual)
        return self.envs[subtask]

    def _rollout(self, subtask: str, seed: int):
        """(Rollout, env_info) of one episode: scripted expert (procedural) or released RL policy (mshab)."""
        env = self._env(subtask)
        if self.s.suite == "mshab":
            from pipeline.sim import mshab

            r = mshab.run_policy_episode(env, self.policies[subtask], subtask, seed, max_steps=self.s.max_steps,
                                         keep_rules=self.keep, state_layout=self.s.state_layout)
            plan, spawn = mshab.plan_paths(subtask)
            info = {"env_id": mshab.SUBTASKS[subtask].env_id, "max_episode_steps": self.s.max_steps,
                    "env_kwargs": {"task_plan_fp": str(plan), "spawn_data_fp": str(spawn), "obs_hw": list(self.s.obs_hw)},
                    "state_layout": self.s.state_layout}
            return r, info
        from pipeline.sim.envs import env_kwargs_json
        from pipeline.sim.experts import scripted_expert
        from pipeline.sim.expert_rollout import run_episode

        r = run_episode(env, scripted_expert(subtask), subtask, seed, render=self.s.store_obs or self.s.shards,
                        max_steps=self.s.max_steps, keep_rules=self.keep, action_noise=self.s.action_noise,
                        settle_steps=self.s.settle_steps, state_layout=self.s.state_layout)
        return r, {"env_id": env.spec.id, "env_kwargs": env_kwargs_json(env), "max_episode_steps": self.s.max_steps,
                   "state_layout": self.s.state_layout}

    def warmup(self, subtasks: list[str]) -> float:
        """Build the envs and render once (the renderer's first frame costs seconds); returns seconds."""
        t0 = time.perf_counter()
        for sub in subtasks:
            env = self._env(sub)
            if self.s.suite == "procedural" and (self.s.store_obs or self.s.shards):
                from pipeline.sim.envs import render_cameras

                render_cameras(env)
        return time.perf_counter() - t0

    def run(self, subtask: str, seed: int, attempt: int = 0) -> dict:
        eid = episode_id_for(subtask, seed)
        t0, c0 = time.perf_counter(), time.process_time()
        rec = staged_record(self.s.stage_dir, eid)
        resumed, episode = rec is not None, None
        if rec is None:
            r, env_info = self._rollout(subtask, seed)
            rec = write_staging(r, self.s.stage_dir, env_info, episode_id=eid, store_obs=self.s.store_obs)
            episode = r.episode(eid) if (r.kept and self.s.shards) else None
        samples = 0
        if self.writer is not None and not self.writer.has_episode(eid):
            if rec["kept"]:
                if episode is None and rec.get("has_obs"):
                    episode = _episode_from_stage(self.s, eid)
                elif episode is None:  # staged without frames: re-run it (same seed, same episode)
                    episode = self._rollout(subtask, seed)[0].episode(eid)
                samples = self.writer.add_episode(episode)
            else:
                self.writer.skip_episode(eid, f"filtered by keep rules: label {rec['label']}", label=rec["label"],
                                         subtask=subtask, seed=seed)
        return {"episode": eid, "subtask": subtask, "seed": seed, "label": rec["label"], "kept": rec["kept"],
                "success_once": rec["success_once"], "steps": rec["elapsed_steps"], "samples": samples,
                "resumed": resumed, "attempt": attempt, "worker_pid": os.getpid(), "failure": rec["expert_failure"],
                "seconds": round(time.perf_counter() - t0, 3), "cpu_seconds": round(time.process_time() - c0, 3)}


def _episode_from_stage(s: GenSettings, episode_id: str):
    """Rebuild a kept episode's training ``Episode`` from its staged trajectory (resume path)."""
    from mobilewam.types import Episode
    from pipeline.sim.envs import SPECS

    tree = read_staged(s.stage_dir, episode_id)
    rec = tree["record"]
    if not rec.get("has_obs"):
        raise ValueError(f"{s.stage_dir}/{episode_id}.h5 has no camera frames (store_obs was off): delete the "
                         f"staged pair to regenerate the episode")
    T = int(rec["elapsed_steps"])
    sd = tree["obs"]["sensor_data"]
    return Episode(episode_id=episode_id, head_rgb=sd["fetch_head"]["rgb"][:T], wrist_rgb=sd["fetch_hand"]["rgb"][:T],
                   actions=tree.get("expert_actions", tree["actions"]), state=tree["obs"]["extra"]["state"][:T],
                   instruction=SPECS[rec["subtask"]].instruction, source="sim", robot="fetch",
                   events={"label": rec["label"], "events": rec["events"], "kept": rec["kept"]},
                   meta={"subtask": rec["subtask"], "seed": rec["episode_seed"], "suite": s.suite})


def _ray_actor_cls(gpus: int, s: GenSettings | None = None, workers: int = 1):
    """SimWorker as a Ray actor: 1 CPU (simulation and rendering run on the CPU), on the CPU worker pool where the
    cluster has one; GPU only for what uses one - encoding shards with a real VAE - and only where the cluster has
    GPUs: a share of them (``gpus / workers``, at most 1), so that every worker can be placed where the VAE copies
    fit, not one worker per GPU (a debug-VAE or --no-shards run never waits for, or holds, a GPU)."""
    import ray

    from mobilewam.runtime.cluster import pool_resources

    encode = s is None or (s.shards and s.vae != "debug")
    share = round(max(1 / 64, min(1.0, gpus / max(workers, 1))), 4) if gpus and encode else 0
    return ray.remote(num_cpus=1, num_gpus=share, resources=pool_resources("gpu" if share else "cpu"),
                      max_restarts=0)(SimWorker)


START_TIMEOUT_S = 600.0  # no worker ready by then: the cluster cannot place one (an autoscaler may take minutes)


def _run_ray(s: GenSettings, todo: list[tuple[str, int]], workers: int, bar,
             timing: dict) -> tuple[list[dict], list[dict], int]:
    """Fan ``todo`` out over ``workers`` actors; returns (results, errors, retries); fills ``timing``.

    Each actor takes episodes as soon as its own warm-up is done: actors the cluster cannot place yet (more
    workers than free CPUs / GPUs) join when they start, instead of every actor waiting for all of them (which
    never happened when the cluster could not hold them all)."""
    import ray

    gpus = int(ray.cluster_resources().get("GPU", 0))
    n = max(1, min(workers, len(todo)))
    cls = _ray_actor_cls(gpus, s, n)
    sdict = asdict(s)
    actors = [cls.remote(sdict) for _ in range(n)]
    needed = sorted({sub for sub, _ in todo})
    warming = {actors[i].warmup.remote(needed): i for i in range(n)}  # ref -> actor index
    queue = [(sub, seed, 0) for sub, seed in todo][::-1]  # pop() from the end keeps the given order
    inflight: dict = {}  # ref -> (actor index, task)
    results, errors, retries, started, ever = [], [], 0, set(), 0
    t_start: float | None = None  # since when no worker has been at work (the start timeout)

    def submit(i: int) -> None:
        if queue:
            task = queue.pop()
            inflight[actors[i].run.remote(*task)] = (i, task)

    restarts = 0  # replacement workers that died before taking an episode
    while inflight or (queue and warming):
        refs = list(inflight) + (list(warming) if queue else [])
        if not started and not inflight and t_start is None:
            t_start = time.perf_counter()  # nobody at work (again): the start clock runs from now
        done, _ = ray.wait(refs, num_returns=1, timeout=None if started or inflight else 5.0)
        if not done:
            if time.perf_counter() - t_start > START_TIMEOUT_S:
                raise RuntimeError(f"gen-sim: none of {n} Ray workers started in {START_TIMEOUT_S:.0f} s: each needs "
                                   f"1 CPU (+ a GPU share to encode with a real VAE); the cluster has "
                                   f"{ray.cluster_resources()} (free: {ray.available_resources()})")
            continue
        ref = done[0]
        if ref in warming:
            i = warming.pop(ref)
            try:
                ray.get(ref)
            except ray.exceptions.RayActorError:
                # a replacement that dies before taking an episode (a node lost again) is replaced in turn,
                # within the retry budget; a first worker that cannot even build its envs fails the run
                restarts += 1
                if not ever or restarts > s.max_retries * n:
                    raise
                actors[i] = cls.remote(sdict)
                warming[actors[i].warmup.remote(needed)] = i
                continue
            if not ever:
                timing["ready"] = time.perf_counter()  # envs built, renderer warm: the clock starts here
            started.add(i)
            ever += 1
            t_start = None
            submit(i)
            continue
        i, (sub, seed, attempt) = inflight.pop(ref)
        try:
            results.append(ray.get(ref))
            bar.update(1)
        except ray.exceptions.RayActorError as e:
            ray.kill(actors[i], no_restart=True)
            actors[i] = cls.remote(sdict)  # a fresh worker takes the episode (and the rest of this slot's queue)
            started.discard(i)
            if attempt < s.max_retries:
                retries += 1
                queue.append((sub, seed, attempt + 1))
            else:
                errors.append({"episode": episode_id_for(sub, seed), "reason": f"worker died {attempt + 1} times: "
                               f"{type(e).__name__}"})
                bar.update(1)
            warming[actors[i].warmup.remote(needed)] = i
            continue
        except ray.exceptions.RayTaskError as e:
            errors.append({"episode": episode_id_for(sub, seed), "reason": f"{type(e.cause).__name__}: {e.cause}"})
            bar.update(1)
        submit(i)
    timing["workers_started"] = ever  # actors that got to work (of n asked for)
    for a in actors:
        ray.kill(a, no_restart=True)
    return results, errors, retries


# settings that change what a generated episode is: a folder's staged episodes are reused only under the same ones
GENERATION_FIELDS = ("suite", "obs_hw", "max_steps", "action_noise", "settle_steps", "state_layout", "keep",
                     "store_obs", "robot_visual")


def _generation(s: GenSettings) -> dict:
    return {k: (list(v) if isinstance(v, tuple) else v) for k in GENERATION_FIELDS for v in [getattr(s, k)]}


def check_generation(s: GenSettings, overwrite: bool) -> None:
    """Refuse to resume a folder whose episodes were generated under other ``GENERATION_FIELDS`` (they would be
    reused as they are while labels.json recorded the new settings); ``overwrite`` removes them instead. Folders
    from before ``generation.json`` existed are compared with their last ``labels.json`` settings."""
    import shutil

    path = os.path.join(s.out_dir, "generation.json")
    if overwrite:
        shutil.rmtree(os.path.join(s.out_dir, "trajectories"), ignore_errors=True)
        if os.path.exists(path):
            os.remove(path)
        return
    old = None
    for f, key in ((path, None), (os.path.join(s.out_dir, "labels.json"), "settings")):
        if os.path.exists(f):
            with open(f) as fh:
                doc = json.load(fh)
            old = doc.get(key) if key else doc
            break
    if not old:
        return
    want = _generation(s)
    diff = [f"{k} {old[k]!r} -> {want[k]!r}" for k in GENERATION_FIELDS if k in old and old[k] != want[k]]
    if diff:
        raise ValueError(f"{s.out_dir} holds episodes generated with other settings ({'; '.join(diff)}): "
                         f"--overwrite regenerates them, or choose another --out")


def record_generation(s: GenSettings) -> None:
    path = os.path.join(s.out_dir, "generation.json")
    if not os.path.exists(path):
        atomic_write_json(path, _generation(s))


def check_suite(s: GenSettings) -> None:
    """The MS-HAB suite's assets and checkpoints present (``MSHABUnavailable``: what is missing, how to get it)."""
    if s.suite == "mshab":
        from pipeline.sim.mshab import require_mshab

        require_mshab(subtasks=s.subtasks, checkpoints=True)


def generate(s: GenSettings, *, workers: int = 1, use_ray: bool | None = None, overwrite: bool = False,
             progress: bool = True) -> dict:
    """Generate ``s.episodes`` episodes per subtask into ``s.out_dir``; returns the run report (also written
    to ``labels.json``)."""
    from tqdm import tqdm

    check_suite(s)
    t0 = time.perf_counter()
    os.makedirs(s.out_dir, exist_ok=True)
    check_generation(s, overwrite)
    writer = None
    if s.shards:
        from mobilewam.text import load_text_encoder

        writer = _writer(s, s.vae, load_text_encoder(s.text_encoder), overwrite=overwrite)
    record_generation(s)
    tasks = s.tasks()
    todo = [t for t in tasks if not episode_done(s, writer, episode_id_for(*t))]
    bar = tqdm(total=len(todo), desc="gen-sim", unit="ep", disable=not progress)
    clock: dict = {}
    use_ray = (workers > 1) if use_ray is None else use_ray
    if use_ray and todo:
        from mobilewam.runtime.cluster import connect_ray

        connect_ray(max(workers, 1))  # no-op when connected; joins RAY_ADDRESS, else a private local Ray
        results, errors, retries = _run_ray(s, todo, workers, bar, clock)
    else:
        results, errors, retries = [], [], 0
        if todo:
            import torch

            threads = torch.get_num_threads()
            try:
                worker = SimWorker(asdict(s))
                worker.warmup(sorted({sub for sub, _ in todo}))
                clock["ready"] = time.perf_counter()
                for sub, seed in todo:
                    try:
                        results.append(worker.run(sub, seed))
                    except Exception as e:  # recorded (episode listed as missing), the run goes on
                        errors.append({"episode": episode_id_for(sub, seed), "reason": f"{type(e).__name__}: {e}"})
                    bar.update(1)
            finally:
                torch.set_num_threads(threads)
    bar.close()
    t_end = time.perf_counter()
    report = _finish(s, tasks, writer, results, errors, retries)
    ready = clock.get("ready", t_end)
    run_s, total_s = t_end - ready, time.perf_counter() - t0
    report["timing"] = {"episodes_run": len(results), "workers": workers if use_ray else 1,
                        "workers_started": clock.get("workers_started", 1 if todo else 0),
                        "startup_seconds": round(ready - t0, 2), "run_seconds": round(run_s, 2),
                        "total_seconds": round(total_s, 2),
                        "episodes_per_minute": round(60 * len(results) / run_s, 3) if results and run_s else 0.0,
                        "episodes_per_minute_with_startup": round(60 * len(results) / total_s, 3) if results else 0.0,
                        "steps_run": int(sum(r["steps"] for r in results if not r["resumed"])),
                        "cpu_seconds_per_episode": round(sum(r["cpu_seconds"] for r in results) / len(results), 3)
                        if results else 0.0}
    atomic_write_json(os.path.join(s.out_dir, "labels.json"), report)
    return report


def _finish(s: GenSettings, tasks, writer, results, errors, retries) -> dict:
    """Merge staged episodes into per-subtask trajectory files, count labels, write the manifest."""
    records = []
    missing = []
    # episodes an earlier run of this folder staged beyond this run's tasks (fewer --episodes, other subtasks)
    # stay in the dataset's manifest, so they stay in the trajectories and labels too
    earlier = sorted(f[:-5] for f in os.listdir(s.stage_dir) if f.endswith(".json")) \
        if os.path.isdir(s.stage_dir) else []
    subtask_of = {i: i.rsplit("-s", 1)[0] for i in earlier}
    for sub in list(s.subtasks) + sorted(set(subtask_of.values()) - set(s.subtasks)):
        ids = [episode_id_for(sub, seed) for ss, seed in tasks if ss == sub]
        extra = [i for i in earlier if subtask_of[i] == sub and i not in ids]
        staged = [i for i in sorted(ids + extra) if staged_record(s.stage_dir, i) is not None]
        missing += [i for i in ids if i not in staged]
        if staged:
            env_info = staged_record(s.stage_dir, staged[0])["env_info"]
            doc = merge(s.stage_dir, staged, os.path.join(s.out_dir, "trajectories", f"{sub}.h5"), env_info)
            records += [{**ep, "episode": ep["mw_episode_id"]} for ep in doc["episodes"]]
    report = {"settings": asdict(s),
              "summary": summarize(records), "errors": errors, "retries": retries,
              "missing": missing, "episodes": [{k: r[k] for k in ("episode", "subtask", "label", "kept",
                                                                  "success_once", "elapsed_steps")}
                                               for r in records]}
    if writer is not None:
        manifest = writer.close()
        report["dataset"] = {"samples": manifest["counts"]["samples"], "episodes": manifest["counts"]["episodes"],
                             "skipped": len(manifest.get("skipped", []))}
    return report
