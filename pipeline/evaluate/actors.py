"""Ray edge of the evaluator: env actors, the shared batching policy actor, and the fault-tolerant pool.

* ``EnvWorker`` (1 CPU): owns one CPU-physics env per subtask it has seen (LRU, ``env_cache``) and runs
  whole closed-loop episodes (``run(spec)``). Its policy is either loaded inside the actor ("local") or a
  handle to a ``PolicyActor`` ("shared"). On a CUDA cluster the same actor would own a vectorised GPU env;
  here ManiSkill's CPU physics allows one env per process, so parallelism = actors.
* ``PolicyActor``: an async actor that gathers ``infer`` requests from many env actors into one
  ``infer_batch`` call (dynamic batching: a batch closes when ``max_batch`` requests wait or ``max_wait_ms``
  after the first one). Measured on the 2-core CPU box (benchmarks/bench_eval.py, debug checkpoint, table in
  the evaluation README): batching pays where the policy dominates and has its own device (a GPU serving many
  env actors); on 2 CPU cores the shared actor at best breaks even with policy-in-actor (batches only form
  when the env actors wait for each other), so "local" is the default.
* ``run_episodes``: the driver loop. Each worker holds at most one episode at a time; episodes are handed out
  in (subtask, run, index) order. A worker that dies (``RayActorError``: killed, OOM, node lost) loses only
  its in-flight episode, which goes back to the front of the queue and runs on another worker (a replacement
  actor is started while ``max_replacements`` allows). Results are keyed by episode key, so an episode is
  never counted twice, and because env seeds and policy noise depend only on the episode (never on the
  worker), a deterministic policy gives results identical to an undisturbed run. Errors raised *inside* an
  episode (a bug, bad input) are not retried: they stop the evaluation with the episode's key.
"""
from __future__ import annotations

import asyncio
import collections
import os
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np

from mobilewam.policy import BasePolicy, PolicyOutput
from mobilewam.types import Observation
from pipeline.evaluate.eval_protocol import EpisodeSpec

MODES = ("local", "shared")


def _set_threads(n: int | None) -> None:
    if n:
        import torch

        torch.set_num_threads(int(n))


class EnvWorkerImpl:
    """The actor body (plain class: ``ray.remote`` wraps it; tests and analyses can use it in-process)."""

    def __init__(self, suite: str, worker_id: str, obs_hw: tuple[int, int] = (128, 128), torch_threads: int = 1,
                 env_cache: int = 2, robot_visual: str = "full"):
        os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
        _set_threads(torch_threads)
        self.suite, self.worker_id, self.obs_hw, self.env_cache = suite, worker_id, tuple(obs_hw), env_cache
        self.robot_visual = robot_visual
        self._envs: collections.OrderedDict[tuple[str, int], Any] = collections.OrderedDict()
        self._policy_spec: str | None = None
        self._loaded: BasePolicy | None = None
        self._policy_name = ""
        self._state_layout: str | None = None

    def ready(self) -> dict:
        return {"worker": self.worker_id, "pid": os.getpid()}

    def set_policy(self, spec: str, name: str, remote: Any = None) -> dict:
        """``spec``: 'random' | 'expert' | checkpoint folder; ``remote``: a PolicyActor handle (shared mode)."""
        from pipeline.evaluate.policies import state_layout_for
        from pipeline.evaluate.policies import REFERENCE_SPECS, load_checkpoint_policy

        self._policy_spec, self._policy_name = spec, name
        self._state_layout = state_layout_for(spec)
        if spec in REFERENCE_SPECS:
            self._loaded = None
        elif remote is not None:
            self._loaded = RemotePolicy(remote)
        else:
            self._loaded = load_checkpoint_policy(spec)
        return self.ready()

    def env(self, subtask: str, max_steps: int):
        from pipeline.evaluate.sim_adapter import EvalEnv

        key = (subtask, max_steps)
        if key in self._envs:
            self._envs.move_to_end(key)
        else:
            while len(self._envs) >= self.env_cache:
                _, old = self._envs.popitem(last=False)
                old.close()
            self._envs[key] = EvalEnv(self.suite, subtask, max_steps, self.obs_hw, robot_visual=self.robot_visual)
        env = self._envs[key]
        if self._state_layout:  # observations in the layout the current policy was trained on
            env.state_layout = self._state_layout
        return env

    def warmup(self, subtask: str, max_steps: int, render: bool = True) -> float:
        """Build the env and render once (the first render of a process JIT-compiles shaders, ~10-16 s)."""
        t0 = time.perf_counter()
        env = self.env(subtask, max_steps)
        env.reset(0)
        env.observe(images=render)
        return time.perf_counter() - t0

    def run(self, spec: EpisodeSpec, attempt: int = 1, video: bool = False, trace: bool = False):
        from pipeline.evaluate.policies import make_policy
        from pipeline.evaluate.closed_loop import run_episode

        if self._policy_spec is None:
            raise RuntimeError(f"worker {self.worker_id}: set_policy was never called")
        env = self.env(spec.subtask, spec.max_steps)
        policy = make_policy(self._policy_spec, spec.subtask, env.action_dim, loaded=self._loaded,
                             name=self._policy_name)
        res, tr = run_episode(env, policy, spec, trace=trace, video=video, worker=self.worker_id, attempt=attempt)
        return res.to_dict(), (tr if (video or trace) else None)

    def close(self) -> None:
        for env in self._envs.values():
            env.close()
        self._envs.clear()


class RemotePolicy(BasePolicy):
    """``BasePolicy`` over a ``PolicyActor`` handle (blocking call from inside an env actor)."""

    def __init__(self, handle):
        self.handle = handle

    def infer(self, obs: Observation, *, seed: int | None = None) -> PolicyOutput:
        import ray

        return ray.get(self.handle.infer.remote(obs, seed))


class PolicyActorImpl:
    """Async batching policy server (one per evaluation entry in shared mode)."""

    def __init__(self, spec: str, max_batch: int = 8, max_wait_ms: float = 20.0, torch_threads: int | None = None):
        from pipeline.evaluate.policies import load_checkpoint_policy

        if max_batch < 1 or max_wait_ms < 0:
            raise ValueError(f"PolicyActor needs max_batch >= 1 and max_wait_ms >= 0, got {max_batch}, {max_wait_ms}")
        _set_threads(torch_threads)
        self.policy = load_checkpoint_policy(spec)
        self.max_batch, self.max_wait = int(max_batch), float(max_wait_ms) / 1e3
        self._pending: list[tuple[Observation, int | None, asyncio.Future]] = []
        self._wake: asyncio.Event | None = None
        self._loop_task: asyncio.Task | None = None
        self.batch_sizes: list[int] = []
        self.busy_s = 0.0

    async def infer(self, obs: Observation, seed: int | None = None) -> PolicyOutput:
        if self._loop_task is None:
            self._wake = asyncio.Event()
            self._loop_task = asyncio.get_running_loop().create_task(self._serve())
        fut = asyncio.get_running_loop().create_future()
        self._pending.append((obs, seed, fut))
        self._wake.set()
        return await fut

    async def _serve(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            await self._wake.wait()
            deadline = loop.time() + self.max_wait
            while len(self._pending) < self.max_batch and loop.time() < deadline:
                await asyncio.sleep(min(0.001, max(0.0, deadline - loop.time())))
            batch, self._pending = self._pending[: self.max_batch], self._pending[self.max_batch:]
            if not self._pending:
                self._wake.clear()
            t0 = time.perf_counter()
            try:
                outs = await loop.run_in_executor(None, lambda: self.policy.infer_batch(
                    [b[0] for b in batch], seeds=[b[1] for b in batch]))
            except Exception as e:  # hand the error to every caller of this batch
                for _, _, fut in batch:
                    fut.set_exception(e)
                continue
            finally:
                self.busy_s += time.perf_counter() - t0
            self.batch_sizes.append(len(batch))
            for (_, _, fut), out in zip(batch, outs):
                fut.set_result(out)

    def pid(self) -> int:
        return os.getpid()

    def stats(self) -> dict:
        b = np.asarray(self.batch_sizes or [0])
        return {"calls": int(b.sum()), "batches": len(self.batch_sizes), "mean_batch": float(b.mean()),
                "max_batch": int(b.max()), "busy_s": self.busy_s}


# ------------------------------------------------------------------------------------------- the pool
@dataclass
class PoolConfig:
    workers: int = 2
    mode: str = "local"  # local: policy inside each env actor; shared: one batching PolicyActor
    cpus_per_worker: float = 1.0
    policy_cpus: float = 0.0  # shared policy actor (GPU clusters: give it num_gpus instead)
    policy_gpus: float = 0.0
    max_batch: int | None = None  # shared mode; default = workers
    max_wait_ms: float = 20.0
    max_replacements: int | None = None  # dead-worker replacements; default = workers
    torch_threads: int = 1  # per env actor (its policy, in local mode)
    policy_threads: int | None = None  # shared CPU policy actor; default = workers (env actors idle meanwhile)
    video_episodes: int = 0  # record videos of the first N episodes (index < N) of every (run 0, subtask)
    start_timeout_s: float = 300.0  # env actors that cannot be scheduled (no free CPUs) fail instead of hanging

    def __post_init__(self):
        if self.workers < 1:
            raise ValueError(f"workers must be >= 1, got {self.workers}")
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        if self.cpus_per_worker < 0 or self.policy_cpus < 0 or self.policy_gpus < 0:
            raise ValueError("actor resources must be >= 0")
        if self.max_replacements is None:
            self.max_replacements = self.workers
        if self.max_batch is None:
            self.max_batch = self.workers
        if self.video_episodes < 0 or self.start_timeout_s <= 0:
            raise ValueError("video_episodes must be >= 0 and start_timeout_s > 0")


@dataclass
class PoolStats:
    episodes: int = 0
    wall_s: float = 0.0
    dead_workers: list[str] = field(default_factory=list)
    rerun_episodes: list[str] = field(default_factory=list)
    duplicates_ignored: int = 0
    workers_started: int = 0
    policy_actor: dict | None = None

    @property
    def episodes_per_min(self) -> float:
        return 60.0 * self.episodes / self.wall_s if self.wall_s > 0 else 0.0

    def to_dict(self) -> dict:
        return {"episodes": self.episodes, "wall_s": self.wall_s, "episodes_per_min": self.episodes_per_min,
                "dead_workers": self.dead_workers, "rerun_episodes": self.rerun_episodes,
                "duplicates_ignored": self.duplicates_ignored, "workers_started": self.workers_started,
                "policy_actor": self.policy_actor}


class WorkerPool:
    """Env actors (and the policy actor) for one suite; reusable across sweep entries."""

    def __init__(self, suite: str, cfg: PoolConfig, robot_visual: str = "full", obs_hw: tuple[int, int] = (128, 128)):
        import ray

        from mobilewam.runtime.cluster import pool_resources

        self.ray, self.suite, self.cfg, self.robot_visual = ray, suite, cfg, robot_visual
        self.obs_hw = tuple(int(v) for v in obs_hw)  # cameras (the protocol's)
        res = pool_resources("cpu")
        # CPU rendering (Mesa lavapipe) and torch would each spread over every core of the node: one env actor
        # keeps to the CPUs it asked for, so W actors scale on W cores
        threads = str(max(1, int(cfg.cpus_per_worker)))
        env_vars = {"LP_NUM_THREADS": threads, "OMP_NUM_THREADS": threads, "RAY_USAGE_STATS_ENABLED": "0"}
        self._worker_cls = ray.remote(EnvWorkerImpl).options(num_cpus=cfg.cpus_per_worker, max_restarts=0,
                                                             max_task_retries=0, resources=res or None,
                                                             runtime_env={"env_vars": env_vars})
        self._policy_cls = ray.remote(PolicyActorImpl).options(num_cpus=cfg.policy_cpus, num_gpus=cfg.policy_gpus,
                                                               max_concurrency=max(16, 4 * cfg.workers))
        self.workers: dict[str, Any] = {}
        self._next = 0
        self.policy_actor = None
        self._policy: tuple[str, str] | None = None
        self.stats = PoolStats()
        for _ in range(cfg.workers):
            self._start_worker()
        try:
            ray.get([w.ready.remote() for w in self.workers.values()], timeout=cfg.start_timeout_s)
        except ray.exceptions.GetTimeoutError:
            self.shutdown()
            raise RuntimeError(
                f"{cfg.workers} env actors with {cfg.cpus_per_worker} CPU each did not start within "
                f"{cfg.start_timeout_s:.0f} s; available resources: {ray.available_resources()} (fewer --workers, "
                f"or free the CPUs other actors hold)") from None

    def _start_worker(self) -> str:
        wid = f"w{self._next}"
        self._next += 1
        self.workers[wid] = self._worker_cls.remote(self.suite, wid, self.obs_hw, self.cfg.torch_threads,
                                                    robot_visual=self.robot_visual)
        self.stats.workers_started += 1
        if self._policy is not None:
            self.workers[wid].set_policy.remote(*self._policy, self.policy_actor)
        return wid

    def set_policy(self, spec: str, name: str, mode: str | None = None) -> None:
        """Every worker runs ``spec`` next; ``mode`` (default ``cfg.mode``): local | shared (policy actor)."""
        from pipeline.evaluate.policies import REFERENCE_SPECS

        mode = mode or self.cfg.mode
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        if self.policy_actor is not None:
            self.ray.kill(self.policy_actor)
            self.policy_actor = None
        if mode == "shared" and spec not in REFERENCE_SPECS:
            threads = None if self.cfg.policy_gpus else (self.cfg.policy_threads or self.cfg.workers)
            self.policy_actor = self._policy_cls.remote(spec, self.cfg.max_batch, self.cfg.max_wait_ms, threads)
        self._policy = (spec, name)
        self.ray.get([w.set_policy.remote(spec, name, self.policy_actor) for w in self.workers.values()])

    def warmup(self, subtask: str, max_steps: int, render: bool) -> list[float]:
        return self.ray.get([w.warmup.remote(subtask, max_steps, render) for w in self.workers.values()])

    def kill(self, wid: str) -> None:
        """Kill a worker (fault injection for tests / benchmarks)."""
        self.ray.kill(self.workers[wid], no_restart=True)

    def shutdown(self) -> None:
        for w in list(self.workers.values()) + ([self.policy_actor] if self.policy_actor else []):
            self.ray.kill(w)
        self.workers.clear()
        self.policy_actor = None

    # ---------------------------------------------------------------------------- the driver loop
    def run_episodes(self, specs: Sequence[EpisodeSpec], on_result: Callable[[dict, "WorkerPool"], None] | None = None,
                     progress: str | None = "episodes", done: dict[str, dict] | None = None,
                     on_trace: Callable[[dict, Any], None] | None = None,
                     use_workers: int | None = None) -> dict[str, dict]:
        """Run every spec once; ``done`` (key -> record) are skipped (resume). Returns key -> record.
        ``use_workers`` hands episodes to only the first N workers (benchmarks: 1 vs 2 on warm actors)."""
        from ray.exceptions import ActorDiedError, ActorUnavailableError, RayActorError
        from tqdm import tqdm

        results: dict[str, dict] = dict(done or {})
        queue = collections.deque(sorted((s for s in specs if s.key not in results),
                                         key=lambda s: (s.subtask, s.run, s.index)))
        attempts: collections.Counter[str] = collections.Counter()
        inflight: dict[Any, tuple[str, EpisodeSpec]] = {}
        idle = list(self.workers)[: use_workers or None]
        bar = tqdm(total=len(specs), initial=len(results), desc=progress, unit="ep", disable=progress is None)
        t0 = time.perf_counter()
        new = 0

        def submit(wid: str) -> None:
            spec = queue.popleft()
            attempts[spec.key] += 1
            video = spec.run == 0 and spec.index < self.cfg.video_episodes
            ref = self.workers[wid].run.remote(spec, attempts[spec.key], video)
            inflight[ref] = (wid, spec)

        try:
            while queue or inflight:
                while idle and queue:
                    submit(idle.pop(0))
                if not inflight:
                    raise RuntimeError(f"no live workers left; {len(queue)} episodes not run")
                (ref,), _ = self.ray.wait(list(inflight), num_returns=1)
                wid, spec = inflight.pop(ref)
                try:
                    record, trace = self.ray.get(ref)
                except (RayActorError, ActorDiedError, ActorUnavailableError) as e:
                    self._lost(wid, spec, queue, idle, e)
                    continue
                except Exception as e:
                    raise RuntimeError(f"episode {spec.key} failed on worker {wid}: {e}") from e
                idle.append(wid)
                if record["key"] in results:
                    self.stats.duplicates_ignored += 1
                    continue
                results[record["key"]] = record
                new += 1
                bar.update(1)
                if trace is not None and on_trace is not None:
                    on_trace(record, trace)
                if on_result is not None:
                    on_result(record, self)
        finally:
            bar.close()
        self.stats.episodes += new
        self.stats.wall_s += time.perf_counter() - t0
        if self.policy_actor is not None:
            self.stats.policy_actor = self.ray.get(self.policy_actor.stats.remote())
        return results

    def _lost(self, wid: str, spec: EpisodeSpec, queue, idle: list[str], err: Exception) -> None:
        """A worker died with ``spec`` in flight: re-queue it first; replace the worker if allowed."""
        print(f"[mobilewam] worker {wid} died during {spec.key} ({type(err).__name__}); re-running it elsewhere",
              flush=True)
        self.workers.pop(wid, None)
        self.stats.dead_workers.append(wid)
        self.stats.rerun_episodes.append(spec.key)
        queue.appendleft(spec)
        if len(self.stats.dead_workers) <= self.cfg.max_replacements:
            idle.append(self._start_worker())
