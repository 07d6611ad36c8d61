"""Evaluation protocol: which episodes to run, with which seeds, and how successes turn into numbers.

The paper (Sec. 4.1, Appendix B) reports, per subtask, the success rate of closed-loop rollouts as
mean +- std over three independent evaluation runs, and the mean over subtasks. Here:

* ``EvalProtocol``: suite, subtasks, a fixed episode budget per subtask and run, a step limit per subtask
  (control steps; the policy's whole H = 4 chunk is executed before re-observing), ``runs`` (3).
* Seeds (documented ranges; ``check_disjoint`` enforces them):

    ========================  =============================  =============================================
    range                     use                             who draws from it
    ========================  =============================  =============================================
    [0, 1_000_000_000)        training / validation data      data generation (``pipeline.sim``)
    [1_500_000_000, 1.6e9)    evaluation                      this module only
    ========================  =============================  =============================================

  Episode ``e`` of subtask ``s`` in run ``r`` gets environment seed
  ``EVAL_SEED_BASE + r * RUN_STRIDE + SEED_ORDER.index(s) * SUBTASK_STRIDE + first_episode + e``
  (``first_episode`` 0, the default, is the reported tables' episodes; another value evaluates the same
  protocol on seeds those tables never used, e.g. ``first_episode=50`` after 50 episodes): runs never share a seed (they
  are independent), subtasks never share one, and the seed depends neither on the worker that runs the
  episode nor on which other subtasks are evaluated with it (``SEED_ORDER`` is the paper's Table 1 order, the
  same for both suites: ``--subtask close_drawer`` alone runs the close-drawer episodes of the full table).
  Policy noise is derived from (episode seed, control step) by ``policy_seed``, so a deterministic policy
  gives the same episode wherever and whenever it runs (what fault tolerance relies on).
* Statistics: success rates in percent; std is the population std over runs (ddof = 0), which is what the
  paper's Table 1 uses (e.g. Open Fridge 99.3 +- 0.5 is runs of 99, 99, 100 / 100 episodes: ddof = 1 would
  give 0.6). The subtask mean is the mean of the per-subtask means (each subtask weighs the same), with its
  std over runs of the per-run subtask means.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any, Iterable, Sequence

import numpy as np

from mobilewam.frames import check_obs_hw

TRAIN_SEED_RANGE = (0, 1_000_000_000)  # data generation (training + validation demonstrations)
EVAL_SEED_BASE = 1_500_000_000
RUN_STRIDE = 10_000_000  # run r occupies [base + r * RUN_STRIDE, base + (r + 1) * RUN_STRIDE)
SUBTASK_STRIDE = 100_000  # subtask index s inside a run; so at most 100 subtasks and 100k episodes each
MAX_RUNS = 10
EVAL_SEED_RANGE = (EVAL_SEED_BASE, EVAL_SEED_BASE + MAX_RUNS * RUN_STRIDE)
METRICS = ("success_once", "success_at_end")
# Every subtask's seed block (both suites name the paper's seven subtasks alike), in Table 1's order. Until
# 2026-12-17 the block was the subtask's position in the protocol's own list, so a subset got other seeds.
SEED_ORDER = ("pick_apple", "place_apple", "open_fridge", "pick_bowl", "place_bowl", "open_drawer", "close_drawer")
SEED_RULE = "table1-order"  # recorded in protocol.json: a resumed evaluation from before the change is refused


def eval_seed(run: int, subtask_index: int, episode: int) -> int:
    if not 0 <= run < MAX_RUNS:
        raise ValueError(f"run must be in [0, {MAX_RUNS}), got {run}")
    if not 0 <= subtask_index < RUN_STRIDE // SUBTASK_STRIDE:
        raise ValueError(f"subtask index must be in [0, {RUN_STRIDE // SUBTASK_STRIDE}), got {subtask_index}")
    if not 0 <= episode < SUBTASK_STRIDE:
        raise ValueError(f"episode index must be in [0, {SUBTASK_STRIDE}), got {episode}")
    return EVAL_SEED_BASE + run * RUN_STRIDE + subtask_index * SUBTASK_STRIDE + episode


def policy_seed(episode_seed: int, step: int) -> int:
    """Noise seed of the policy call at control step ``step`` of an episode (< 2**63, splitmix-style mix)."""
    x = (int(episode_seed) * 0x9E3779B97F4A7C15 + int(step) * 0xBF58476D1CE4E5B9) & 0xFFFFFFFFFFFFFFFF
    x ^= x >> 31
    return x & 0x7FFFFFFFFFFFFFFF


def check_disjoint(seeds: Iterable[int], forbidden: tuple[int, int] = TRAIN_SEED_RANGE) -> None:
    """Raise if any seed falls in the half-open ``forbidden`` range (training seeds)."""
    bad = [s for s in seeds if forbidden[0] <= s < forbidden[1]]
    if bad:
        raise ValueError(f"{len(bad)} evaluation seeds overlap the training seed range {forbidden}: {bad[:5]}")


@dataclass(frozen=True)
class EpisodeSpec:
    """One episode to run. ``key`` is unique within an evaluation and names the episode everywhere."""

    run: int
    subtask: str
    index: int  # episode index within (run, subtask)
    seed: int  # environment seed
    max_steps: int  # control-step limit

    @property
    def key(self) -> str:
        return f"{self.subtask}/r{self.run}/e{self.index:05d}"

    def to_dict(self) -> dict:
        return {**asdict(self), "key": self.key}


@dataclass
class EvalProtocol:
    suite: str = "procedural"
    subtasks: tuple[str, ...] = ()
    episodes: int = 50  # per subtask and run
    max_steps: int = 200  # default control-step limit (MS-HAB episodes are 200 steps)
    step_limits: dict[str, int] = field(default_factory=dict)  # per-subtask overrides
    runs: int = 3
    robot_visual: str = "full"  # Fetch's visual meshes in the procedural suite: full | lod (pipeline.sim.robot_lod)
    # the cameras' resolution (H, W): the training data's (its trajectories record it); the policy composites
    # whatever it gets to its model's frame, but what the cameras see (aliasing, detail) must match the data
    obs_hw: tuple[int, int] = (128, 128)
    # the episodes' seeds start this far into each (run, subtask) block: 0 = the reported tables' seeds; another
    # value gives fresh ones (episode keys and indices still count from 0)
    first_episode: int = 0

    def __post_init__(self):
        self.subtasks = tuple(self.subtasks)
        if self.suite not in ("procedural", "mshab"):
            raise ValueError(f"suite must be 'procedural' or 'mshab', got {self.suite!r}")
        if self.robot_visual not in ("full", "lod") or (self.robot_visual == "lod" and self.suite != "procedural"):
            raise ValueError(f"robot_visual must be 'full' or 'lod' ('lod': procedural suite only), got "
                             f"{self.robot_visual!r}")
        self.obs_hw = check_obs_hw(self.obs_hw)
        if not self.subtasks:
            raise ValueError("EvalProtocol needs at least one subtask")
        if len(set(self.subtasks)) != len(self.subtasks):
            raise ValueError(f"duplicate subtasks in {self.subtasks}")
        unseeded = [s for s in self.subtasks if s not in SEED_ORDER]
        if unseeded:
            raise ValueError(f"subtasks {unseeded} have no evaluation seed block; known: {list(SEED_ORDER)}")
        if not 1 <= self.runs <= MAX_RUNS:
            raise ValueError(f"runs must be in [1, {MAX_RUNS}], got {self.runs}")
        if not 1 <= self.episodes <= SUBTASK_STRIDE:
            raise ValueError(f"episodes must be in [1, {SUBTASK_STRIDE}], got {self.episodes}")
        if not 0 <= self.first_episode <= SUBTASK_STRIDE - self.episodes:
            raise ValueError(f"first_episode must be in [0, {SUBTASK_STRIDE - self.episodes}] (a subtask's seed block "
                             f"holds {SUBTASK_STRIDE} episodes), got {self.first_episode}")
        self.first_episode = int(self.first_episode)
        if self.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {self.max_steps}")
        unknown = sorted(set(self.step_limits) - set(self.subtasks))
        if unknown:
            raise ValueError(f"step_limits names subtasks not in the protocol: {unknown}")
        if any(int(v) < 1 for v in self.step_limits.values()):
            raise ValueError(f"step limits must be >= 1, got {self.step_limits}")
        self.step_limits = {k: int(v) for k, v in self.step_limits.items()}

    def limit(self, subtask: str) -> int:
        return self.step_limits.get(subtask, self.max_steps)

    def episode_specs(self) -> list[EpisodeSpec]:
        """All episodes, ordered run-major (run 0 of every subtask first), each with its fixed seed."""
        specs = [EpisodeSpec(r, st, e, eval_seed(r, SEED_ORDER.index(st), self.first_episode + e), self.limit(st))
                 for r in range(self.runs) for st in self.subtasks for e in range(self.episodes)]
        check_disjoint(s.seed for s in specs)
        return specs

    @property
    def total_episodes(self) -> int:
        return self.runs * len(self.subtasks) * self.episodes

    def to_dict(self) -> dict:
        d = asdict(self)
        d["subtasks"] = list(self.subtasks)
        d["obs_hw"] = list(self.obs_hw)
        d["seed_ranges"] = {"train": list(TRAIN_SEED_RANGE), "eval": list(EVAL_SEED_RANGE)}
        d["seed_rule"] = SEED_RULE
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "EvalProtocol":
        d = {k: v for k, v in d.items() if k not in ("seed_ranges", "seed_rule")}
        return cls(**d)


# ------------------------------------------------------------------------------------------- statistics
@dataclass
class Stat:
    mean: float  # percent
    std: float  # percent, population std over runs
    runs: list[float]  # per-run rate, percent

    def to_dict(self) -> dict:
        return {"mean": self.mean, "std": self.std, "runs": self.runs}


def mean_std(values: Sequence[float]) -> Stat:
    v = np.asarray(values, dtype=np.float64)
    if v.size == 0:
        return Stat(math.nan, math.nan, [])
    return Stat(float(v.mean()), float(v.std(ddof=0)), [float(x) for x in v])


def success_stats(records: Sequence[dict], protocol: EvalProtocol) -> dict[str, Any]:
    """Per-episode records -> {metric: {"subtasks": {name: Stat}, "mean": Stat}} (rates in percent).

    Each (run, subtask) must hold exactly ``protocol.episodes`` records, each episode at most once;
    anything else is an error naming the cell (a double-counted or lost episode must never pass silently).
    """
    cells: dict[tuple[int, str], dict[int, dict]] = {}
    for rec in records:
        cell = cells.setdefault((int(rec["run"]), rec["subtask"]), {})
        if int(rec["index"]) in cell:
            raise ValueError(f"episode {rec['subtask']}/r{rec['run']}/e{rec['index']} counted twice")
        cell[int(rec["index"])] = rec
    for r in range(protocol.runs):
        for st in protocol.subtasks:
            n = len(cells.get((r, st), {}))
            if n != protocol.episodes:
                raise ValueError(f"run {r} subtask {st!r}: {n} episode records, protocol says {protocol.episodes}")
    extra = sorted(set(cells) - {(r, st) for r in range(protocol.runs) for st in protocol.subtasks})
    if extra:
        raise ValueError(f"records for (run, subtask) outside the protocol: {extra[:5]}")
    out: dict[str, Any] = {}
    for metric in METRICS:
        per_run = {st: [100.0 * np.mean([bool(x[metric]) for x in cells[(r, st)].values()])
                        for r in range(protocol.runs)] for st in protocol.subtasks}
        run_means = [float(np.mean([per_run[st][r] for st in protocol.subtasks])) for r in range(protocol.runs)]
        out[metric] = {"subtasks": {st: mean_std(per_run[st]) for st in protocol.subtasks},
                       "mean": mean_std(run_means)}
    return out
