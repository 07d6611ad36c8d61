"""Reports: the paper's Table 1 layout in Markdown, per-episode JSON, results.json, and the failure taxonomy.

Files one evaluation entry (a checkpoint, or a reference policy) writes under ``OUT/NAME/``:
  * ``episodes.json``  - every episode: key, run, subtask, index, seed, success_once, success_at_end,
    events, failure, length, policy_calls, wall_s, worker, attempt (sorted by key);
  * ``summary.json``   - protocol, policy metadata, per-subtask mean / std / per-run rates in percent (both
    metrics), the subtask mean, the failure taxonomy, run statistics (workers, retries, episodes/min);
  * ``results.json``   - schema 1 of ``jobs/sweep_report.py`` (fractions in [0, 1]) for the sweep launcher.
The comparison over entries (``write_comparison``): ``table.md`` (success_at_end, then success_once: rows =
subtasks + Mean, columns = methods, reference columns marked "(ref)"; bold = best, underline = second best
per row among the non-reference columns, as Table 1 does), ``taxonomy.md`` and ``comparison.json``.
"""
from __future__ import annotations

import math
import os
from typing import Any, Mapping, Sequence

from pipeline.evaluate.eval_protocol import METRICS, EvalProtocol, Stat, success_stats
from pipeline.evaluate.taxonomy import FAILURE_CATEGORIES, episode_events, failure_category, taxonomy  # noqa: F401
from mobilewam.runtime.files import atomic_write_bytes, atomic_write_json, jsonable

RESULTS_SCHEMA = 1
METRIC_TITLES = {"success_at_end": "success at end (the benchmark's success rate)",
                 "success_once": "success once (the predicate held at some step)"}


def pretty(subtask: str) -> str:
    return " ".join(w.capitalize() for w in subtask.split("_"))


# ------------------------------------------------------------------------------------------- one entry
def entry_summary(name: str, protocol: EvalProtocol, records: Sequence[dict], meta: Mapping[str, Any],
                  run_stats: Mapping[str, Any] | None = None) -> dict[str, Any]:
    stats = success_stats(records, protocol)
    return {
        "name": name,
        "policy": dict(meta),
        "protocol": protocol.to_dict(),
        "metrics": {m: {"subtasks": {st: s.to_dict() for st, s in stats[m]["subtasks"].items()},
                        "mean": stats[m]["mean"].to_dict()} for m in METRICS},
        "taxonomy": taxonomy(records, protocol.subtasks),
        "episodes": len(records),
        "run_stats": dict(run_stats or {}),
    }


def results_json(summary: Mapping[str, Any], checkpoint: str) -> dict[str, Any]:
    """schema-1 results.json (jobs/sweep_report.py): fractions, mean/std over evaluation runs."""
    def frac(s: Mapping[str, float]) -> dict[str, float]:
        return {"mean": s["mean"] / 100.0, "std": s["std"] / 100.0}

    p, m = summary["protocol"], summary["metrics"]
    return {
        "schema": RESULTS_SCHEMA,
        "checkpoint": checkpoint,
        "suite": p["suite"],
        "runs": p["runs"],
        "subtasks": {st: {**{k: frac(m[k]["subtasks"][st]) for k in METRICS}, "episodes": p["episodes"] * p["runs"]}
                     for st in p["subtasks"]},
        "mean": {k: frac(m[k]["mean"]) for k in METRICS},
    }


def write_entry(out_dir: str, name: str, protocol: EvalProtocol, records: Sequence[dict], meta: Mapping[str, Any],
                checkpoint: str, run_stats: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Write ``OUT/NAME/{episodes,summary,results}.json`` atomically; return the summary."""
    d = os.path.join(out_dir, name)
    os.makedirs(d, exist_ok=True)
    records = sorted(records, key=lambda r: r["key"])
    summary = entry_summary(name, protocol, records, meta, run_stats)
    atomic_write_json(os.path.join(d, "episodes.json"), {"name": name, "episodes": list(records)})
    atomic_write_json(os.path.join(d, "summary.json"), summary)
    atomic_write_json(os.path.join(d, "results.json"), results_json(summary, checkpoint))
    return summary


# ------------------------------------------------------------------------------------------- tables
def _cell(stat: Mapping[str, float] | None, rank: int | None, with_std: bool = True) -> str:
    if stat is None or stat.get("mean") is None or (isinstance(stat["mean"], float) and math.isnan(stat["mean"])):
        return "--"
    text = f"{stat['mean']:.1f}" + (f"±{stat['std']:.1f}" if with_std else "")
    return f"**{text}**" if rank == 0 else f"<u>{text}</u>" if rank == 1 else text


def _ranks(values: list[float | None], eligible: list[bool]) -> list[int | None]:
    """0 for the best, 1 for the second best (ties share a rank) among eligible, present values."""
    vals = sorted({round(v, 9) for v, e in zip(values, eligible) if e and v is not None}, reverse=True)
    if len([1 for v, e in zip(values, eligible) if e and v is not None]) < 2:
        return [None] * len(values)
    return [vals.index(round(v, 9)) if (e and v is not None and vals.index(round(v, 9)) < 2) else None
            for v, e in zip(values, eligible)]


def table1(summaries: Mapping[str, Mapping[str, Any]], metric: str = "success_at_end",
           references: Sequence[str] = ()) -> str:
    """Markdown in Table 1's layout: rows = subtasks then Mean, one column per method (mean±std in %)."""
    if metric not in METRICS:
        raise ValueError(f"metric must be one of {METRICS}, got {metric!r}")
    names = list(summaries)
    subtasks: list[str] = []
    for s in summaries.values():
        subtasks += [st for st in s["protocol"]["subtasks"] if st not in subtasks]
    eligible = [n not in references for n in names]
    head = ["Subtask"] + [f"{n} (ref)" if n in references else n for n in names]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" + ":---:|" * len(names)]
    for st in subtasks:
        stats = [summaries[n]["metrics"][metric]["subtasks"].get(st) for n in names]
        ranks = _ranks([s["mean"] if s else None for s in stats], eligible)
        lines.append(f"| {pretty(st)} | " + " | ".join(_cell(s, r) for s, r in zip(stats, ranks)) + " |")
    means = [summaries[n]["metrics"][metric]["mean"] for n in names]
    ranks = _ranks([m["mean"] for m in means], eligible)
    lines.append("| **Mean** | " + " | ".join(_cell(m, r, with_std=False) for m, r in zip(means, ranks)) + " |")
    return "\n".join(lines) + "\n"


def taxonomy_table(summaries: Mapping[str, Mapping[str, Any]]) -> str:
    """Per method: failed-episode counts per subtask and category (+ share of all failures)."""
    out = []
    for name, s in summaries.items():
        tax = s["taxonomy"]
        cats = [c for c in FAILURE_CATEGORIES if tax["total"].get(c, 0) or c in tax["categories"]]
        out += [f"### {name}", "", "| Subtask | failed | " + " | ".join(cats) + " |",
                "|---|---:|" + "---:|" * len(cats)]
        for st, counts in tax["subtasks"].items():
            out.append(f"| {pretty(st)} | {counts['failed']} | " + " | ".join(str(counts.get(c, 0)) for c in cats) + " |")
        tot = tax["total"]
        share = [f"{tot.get(c, 0)} ({100.0 * tot.get(c, 0) / tot['failed']:.0f}%)" if tot["failed"] else "0"
                 for c in cats]
        out += [f"| **All** | {tot['failed']} | " + " | ".join(share) + " |", ""]
    return "\n".join(out)


def write_comparison(out_dir: str, summaries: Mapping[str, Mapping[str, Any]], references: Sequence[str] = (),
                     title: str = "Closed-loop evaluation") -> dict[str, str]:
    """``table.md`` (both metrics), ``taxonomy.md`` and ``comparison.json`` over all entries."""
    any_s = next(iter(summaries.values()))
    p = any_s["protocol"]
    md = [f"# {title}", "",
          f"Suite `{p['suite']}`: {p['episodes']} episodes per subtask and run, {p['runs']} runs "
          f"(seeds {p['seed_ranges']['eval'][0]}+, disjoint from training seeds "
          f"[{p['seed_ranges']['train'][0]}, {p['seed_ranges']['train'][1]})), step limit {p['max_steps']}"
          + (f" (per subtask: {p['step_limits']})" if p["step_limits"] else "") + ".",
          "Success rate in %, mean±std over the runs (population std); Mean = mean over subtasks. "
          "**Bold** best, <u>underline</u> second best per row, reference columns excluded.", ""]
    for metric in ("success_at_end", "success_once"):
        md += [f"## {METRIC_TITLES[metric]}", "", table1(summaries, metric, references), ""]
    paths = {"table": os.path.join(out_dir, "table.md"), "taxonomy": os.path.join(out_dir, "taxonomy.md"),
             "comparison": os.path.join(out_dir, "comparison.json")}
    atomic_write_bytes(paths["table"], "\n".join(md).encode())
    atomic_write_bytes(paths["taxonomy"], ("# Failure taxonomy (failed episodes, success_at_end = False)\n\n"
                                            + taxonomy_table(summaries)).encode())
    atomic_write_json(paths["comparison"], {"references": list(references),
                                            "entries": {n: jsonable(s) for n, s in summaries.items()}})
    return paths


__all__ = ["entry_summary", "results_json", "write_entry", "table1", "taxonomy_table", "write_comparison",
           "pretty", "Stat", "FAILURE_CATEGORIES", "episode_events", "failure_category", "taxonomy"]
