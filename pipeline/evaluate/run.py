"""Evaluate several checkpoints / ablations (and the reference policies) under one protocol, in one job.

``run_sweep(protocol, entries, out_dir, pool_cfg)``: one ``WorkerPool`` of env actors serves every entry in
turn (the envs and their shader caches are built once); each entry runs every episode of the protocol (same
seeds for all entries: a paired comparison), then ``OUT/NAME/{episodes,summary,results}.json`` and, at the
end, one comparison (``OUT/table.md``, ``OUT/taxonomy.md``, ``OUT/comparison.json``) are written, and
``OUT/results.json`` (schema 1, what ``jobs/evaluate.py`` reports) = that of the first non-reference entry.

Resumable: finished episodes are appended to ``OUT/NAME/partial.jsonl`` as they arrive, and a restarted job
with the same protocol (``OUT/protocol.json``) skips them (an entry with a complete ``episodes.json`` is
skipped whole). A different protocol in an existing output folder, or an entry name that was evaluated with
another policy (``OUT/NAME/entry.json``), is refused.
"""
from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass
from typing import Any, Callable, Sequence

from pipeline.evaluate.eval_protocol import EvalProtocol
from mobilewam.runtime.files import atomic_write_json

NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.+-]*$")


@dataclass(frozen=True)
class EvalEntry:
    name: str  # column name in the table and sub-folder name
    spec: str  # 'random' | 'expert' | deployment checkpoint folder
    reference: bool = False

    def __post_init__(self):
        if not NAME_RE.match(self.name) or self.name in ("videos",):
            raise ValueError(f"entry name {self.name!r} must match {NAME_RE.pattern} (it names a folder)")


def parse_entries(checkpoints: Sequence[str], references: Sequence[str] = ()) -> list[EvalEntry]:
    """``PATH`` or ``NAME=PATH`` (also ``random`` / ``expert``) -> entries; references appended, marked."""
    from pipeline.evaluate.policies import REFERENCE_SPECS

    entries: list[EvalEntry] = []
    for item in checkpoints:
        name, _, spec = item.partition("=") if "=" in item else ("", "", item)
        spec = spec.strip()
        name = name.strip() or (spec if spec in REFERENCE_SPECS else os.path.basename(os.path.normpath(spec)))
        entries.append(EvalEntry(name, spec, reference=spec in REFERENCE_SPECS))
    for ref in references:
        if ref not in REFERENCE_SPECS:
            raise ValueError(f"unknown reference policy {ref!r}; choose from {REFERENCE_SPECS}")
        if all(e.spec != ref for e in entries):
            entries.append(EvalEntry(ref, ref, reference=True))
    names = [e.name for e in entries]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"duplicate entry names {dup}: name them with NAME=PATH")
    if not entries:
        raise ValueError("nothing to evaluate: give --checkpoint (a folder, 'random' or 'expert')")
    return entries


def check_protocol(out_dir: str, protocol: EvalProtocol, write: bool = True) -> None:
    """Refuse an output folder that holds another protocol's evaluation; record ours (``write``)."""
    path = os.path.join(out_dir, "protocol.json")
    if os.path.exists(path):
        with open(path) as f:
            try:
                old = json.load(f)
            except json.JSONDecodeError as e:
                raise ValueError(f"{path}: invalid JSON ({e}); remove the output folder or choose another") from None
        old.setdefault("robot_visual", "full")  # folders written before the field existed rendered the full robot
        old.setdefault("obs_hw", [128, 128])  # ... and at 128x128
        old.setdefault("first_episode", 0)  # ... on the reported tables' seeds
        if old != json.loads(json.dumps(protocol.to_dict())):
            raise ValueError(f"{path}: the output folder holds an evaluation with another protocol; "
                             f"use a new --out (old {old}, new {protocol.to_dict()})")
    if write:
        atomic_write_json(path, protocol.to_dict())


def _load_partial(path: str, valid_keys: set[str], quiet: bool = False) -> dict[str, dict]:
    """Records of finished episodes from an interrupted run (a torn last line is dropped)."""
    done: dict[str, dict] = {}
    if not os.path.exists(path):
        return done
    with open(path) as f:
        lines = f.read().splitlines()
    for i, line in enumerate(lines):
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            if i == len(lines) - 1:
                if not quiet:
                    print(f"[mobilewam] {path}: dropping a torn last line (interrupted write)", flush=True)
                continue
            raise ValueError(f"{path}: line {i + 1} is not valid JSON (delete the file to re-run those episodes, "
                             f"or the line to keep the others)") from None
        if rec.get("key") in valid_keys:
            done[rec["key"]] = rec
    return done


def _read_json(path: str) -> Any:
    with open(path) as f:
        try:
            return json.load(f)
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}: invalid JSON ({e})") from None


def _check_entry(entry_dir: str, entry: EvalEntry, meta: dict, overwrite: bool = False, write: bool = True) -> None:
    """An entry folder belongs to one policy: resuming it with another checkpoint would mix results."""
    path = os.path.join(entry_dir, "entry.json")
    mine = {"name": entry.name, "spec": entry.spec, "policy": meta}
    if os.path.exists(path) and not overwrite:
        old = _read_json(path)
        if old.get("spec") != entry.spec or old.get("policy") != json.loads(json.dumps(meta)):
            raise ValueError(f"{path}: entry {entry.name!r} was evaluated with {old.get('spec')!r}, not "
                             f"{entry.spec!r}; name this one NAME=PATH or use another --out")
    elif write:
        atomic_write_json(path, mine)


def _complete(entry_dir: str, keys: set[str]) -> list[dict] | None:
    path = os.path.join(entry_dir, "episodes.json")
    if not os.path.exists(path):
        return None
    recs = _read_json(path)["episodes"]
    return recs if {r["key"] for r in recs} == keys else None


def run_sweep(protocol: EvalProtocol, entries: Sequence[EvalEntry], out_dir: str, pool_cfg=None, *,
              pool=None, progress: bool = True, on_result: Callable[[dict, Any], None] | None = None,
              resume: bool = True) -> dict[str, dict]:
    """Evaluate ``entries``; returns name -> summary (see ``report.entry_summary``). Needs Ray connected."""
    from pipeline.evaluate.actors import PoolConfig, PoolStats, WorkerPool
    from pipeline.evaluate.analysis import write_rollout_video
    from pipeline.evaluate.policies import policy_metadata
    from pipeline.evaluate.report import write_comparison, write_entry
    from mobilewam.runtime.files import jsonable

    if pool is not None and (pool.robot_visual, pool.obs_hw) != (protocol.robot_visual, protocol.obs_hw):
        raise ValueError(f"worker pool renders robot_visual={pool.robot_visual!r} at {pool.obs_hw}, the protocol "
                         f"asks for {protocol.robot_visual!r} at {protocol.obs_hw}")  # before anything is written
    os.makedirs(out_dir, exist_ok=True)
    check_protocol(out_dir, protocol)
    specs = protocol.episode_specs()
    keys = {s.key for s in specs}
    own_pool = pool is None
    pool = pool or WorkerPool(protocol.suite, pool_cfg or PoolConfig(), robot_visual=protocol.robot_visual,
                              obs_hw=protocol.obs_hw)
    summaries: dict[str, dict] = {}
    try:
        for entry in entries:
            d = os.path.join(out_dir, entry.name)
            os.makedirs(d, exist_ok=True)
            meta = policy_metadata(entry.spec)
            _check_entry(d, entry, meta, overwrite=not resume)
            complete = _complete(d, keys) if resume else None
            if complete is not None:
                print(f"[mobilewam] {entry.name}: complete in {d}, not re-run", flush=True)
                old = _read_json(os.path.join(d, "summary.json")) if os.path.exists(os.path.join(d, "summary.json")) \
                    else {}
                summaries[entry.name] = write_entry(out_dir, entry.name, protocol, complete, meta,
                                                    entry.spec, old.get("run_stats"))
                continue
            partial = os.path.join(d, "partial.jsonl")
            done = _load_partial(partial, keys) if resume else {}
            pool.stats = PoolStats()
            pool.set_policy(entry.spec, entry.name)
            log = open(partial, "a" if resume else "w")

            def keep(rec: dict, p, _log=log) -> None:
                _log.write(json.dumps(jsonable(rec)) + "\n")
                _log.flush()
                if on_result is not None:
                    on_result(rec, p)

            def video(rec: dict, trace, _d=d) -> None:
                if trace.frames:
                    write_rollout_video(trace, os.path.join(_d, "videos", rec["key"].replace("/", "_") + ".mp4"))

            try:
                results = pool.run_episodes(specs, on_result=keep, done=done, on_trace=video,
                                            progress=entry.name if progress else None)
            finally:
                log.close()
            stats = pool.stats.to_dict() | {"resumed_episodes": len(done), "workers": pool.cfg.workers,
                                             "mode": pool.cfg.mode}
            summaries[entry.name] = write_entry(out_dir, entry.name, protocol, list(results.values()), meta,
                                                entry.spec, stats)
            os.remove(partial)
        write_comparison(out_dir, summaries, references=[e.name for e in entries if e.reference])
        primary = next((e for e in entries if not e.reference), entries[0])
        with open(os.path.join(out_dir, primary.name, "results.json")) as f:
            atomic_write_json(os.path.join(out_dir, "results.json"), json.load(f))
    finally:
        if own_pool:
            pool.shutdown()
    return summaries


# ------------------------------------------------------------------------------------------ the whole job
def check_evaluation(protocol: EvalProtocol, entries: Sequence[EvalEntry], out_dir: str | None = None,
                     resume: bool = True) -> None:
    """Everything that can be checked before Ray starts: the protocol against an existing output folder (local
    ``out_dir`` only), each entry's folder there, and every checkpoint (a missing / malformed one, weights that do
    not fit its config, a robot the suite cannot drive fail here, naming the file)."""
    from pipeline.evaluate.policies import REFERENCE_SPECS, policy_metadata

    local = bool(out_dir) and "://" not in out_dir
    if local:
        check_protocol(out_dir, protocol, write=False)
    for e in entries:
        meta = policy_metadata(e.spec)
        if e.spec not in REFERENCE_SPECS:
            check_checkpoint_fits(protocol, e.spec)
        check_cameras(protocol, e.spec)
        if local and resume and os.path.exists(os.path.join(out_dir, e.name, "entry.json")):
            _check_entry(os.path.join(out_dir, e.name), e, meta, write=False)
        if local and resume:  # a record torn in the middle (not the last line) refuses the resume: here, pre-Ray
            _load_partial(os.path.join(out_dir, e.name, "partial.jsonl"), set(), quiet=True)


def check_checkpoint_fits(protocol: EvalProtocol, spec: str) -> None:
    """Weights readable and of config.json's shapes; actions and state of the simulated Fetch's sizes."""
    from mobilewam.config import FETCH_ACTION_DIM
    from mobilewam.deploy_checkpoint import check_deploy
    from pipeline.sim.layouts import layout_for

    meta = check_deploy(spec)
    act, prof = meta["model"]["action"], meta.get("profile") or {}
    robot = prof.get("name") or "an unnamed robot"
    try:
        if act["action_dim"] != FETCH_ACTION_DIM:
            raise ValueError(f"{act['action_dim']}-D actions, the simulated Fetch takes {FETCH_ACTION_DIM}")
        layout_for(int(act["state_dim"]), prof.get("state_layout"))
    except ValueError as e:
        raise ValueError(f"{spec}: trained on {robot} data, it cannot drive the {protocol.suite} suite's Fetch "
                         f"({e})") from None


def check_cameras(protocol: EvalProtocol, spec: str) -> None:
    """A checkpoint whose dataset records its camera resolution must be evaluated at it: the model resizes any
    frame to its own, so a mismatch would run silently on pictures unlike its training data's."""
    from pipeline.evaluate.policies import REFERENCE_SPECS

    if spec in REFERENCE_SPECS:
        return
    from mobilewam.deploy_checkpoint import load_deploy_meta

    prof = load_deploy_meta(spec).get("profile") or {}
    hw = prof.get("obs_hw")
    if hw is not None and tuple(int(v) for v in hw) != protocol.obs_hw:
        raise ValueError(f"{spec}: trained on cameras at {hw[0]}x{hw[1]} (its dataset profile), the protocol renders "
                         f"at {protocol.obs_hw[0]}x{protocol.obs_hw[1]}: pass --obs-hw {hw[0]}x{hw[1]}")
    visual = prof.get("robot_visual")
    if visual is not None and visual != protocol.robot_visual and protocol.suite == "procedural":
        raise ValueError(f"{spec}: trained on pictures of the {visual!r} robot meshes (its dataset profile), the "
                         f"protocol renders {protocol.robot_visual!r}: pass --robot-visual {visual}")


def evaluate(protocol: EvalProtocol, entries: Sequence[EvalEntry], out_dir: str, pool_cfg, *,
             routing_episodes: int = 0, progress: bool = True, resume: bool = True) -> dict[str, str]:
    """``run_sweep`` + the routing analysis of every MoE checkpoint; returns the outputs (name -> local path).
    Needs Ray connected."""
    summaries = run_sweep(protocol, entries, out_dir, pool_cfg, progress=progress, resume=resume)
    outputs = {"results": os.path.join(out_dir, "results.json"), "table": os.path.join(out_dir, "table.md"),
               "taxonomy": os.path.join(out_dir, "taxonomy.md"), "comparison": os.path.join(out_dir, "comparison.json")}
    if routing_episodes > 0:
        outputs.update(_routing(entries, protocol, out_dir, routing_episodes))
    for name, s in summaries.items():
        m = s["metrics"]["success_at_end"]["mean"]
        print(f"[mobilewam] {name}: mean success_at_end {m['mean']:.1f} ± {m['std']:.1f} %", flush=True)
    return outputs


def _routing(entries: Sequence[EvalEntry], protocol: EvalProtocol, out_dir: str, episodes: int) -> dict[str, str]:
    from mobilewam.deploy_checkpoint import load_deploy_meta
    from mobilewam.config import ModelConfig
    from pipeline.evaluate.analysis import routing_analysis
    from pipeline.evaluate.policies import load_checkpoint_policy

    out = {}
    for e in entries:
        if e.reference:
            continue
        if not ModelConfig.from_dict(load_deploy_meta(e.spec)["model"]).action.moe:
            print(f"[mobilewam] {e.name}: no mobile MoE, no routing heatmap", flush=True)
            continue
        res = routing_analysis(load_checkpoint_policy(e.spec), protocol, os.path.join(out_dir, e.name), episodes)
        out[f"routing_{e.name}"] = res["png"]
    return out
