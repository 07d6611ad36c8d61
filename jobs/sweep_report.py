"""Evaluation results (``results.json``, schema 1) and the sweep's comparison table.

``results.json``, written by the evaluation job (rates are fractions in [0, 1]; mean/std over evaluation runs)::

    {
      "schema": 1,
      "checkpoint": "/mnt/shared/runs/full/deploy",
      "suite": "settable",
      "runs": 3,
      "subtasks": {
        "pick_apple": {"success_once": {"mean": 0.52, "std": 0.02},
                       "success_at_end": {"mean": 0.46, "std": 0.01}, "episodes": 100},
        ...
      },
      "mean": {"success_once": {"mean": 0.81, "std": 0.01}, "success_at_end": {"mean": 0.73, "std": 0.01}}
    }

``validate_results`` checks exactly this (``schema``, ``runs`` and ``episodes`` are optional); the table shows
percentages, rows = subtasks + Mean, columns = ablations, best per row in bold.
"""
from __future__ import annotations

import json
import math
from typing import Any, Mapping

from mobilewam.runtime.storage import resolve_storage

SCHEMA = 1
METRICS = ("success_once", "success_at_end")


class ResultsError(ValueError):
    """A results.json that does not follow schema 1; the message names the file and the field."""


def _stat(obj: Any, where: str) -> dict[str, float]:
    if not isinstance(obj, Mapping) or "mean" not in obj or "std" not in obj:
        raise ResultsError(f"{where}: must be {{'mean': x, 'std': y}}, got {obj!r}")
    mean, std = obj["mean"], obj["std"]
    for name, v in (("mean", mean), ("std", std)):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ResultsError(f"{where}.{name}: must be a finite number, got {v!r}")
    if not 0.0 <= mean <= 1.0:
        raise ResultsError(f"{where}.mean: rates are fractions in [0, 1], got {mean}")
    if std < 0:
        raise ResultsError(f"{where}.std: must be >= 0, got {std}")
    return {"mean": float(mean), "std": float(std)}


def validate_results(obj: Any, source: str) -> dict[str, Any]:
    """Return a normalised copy of a results.json object; raise ResultsError naming ``source`` otherwise."""
    if not isinstance(obj, Mapping):
        raise ResultsError(f"{source}: top level must be a JSON object")
    if obj.get("schema", SCHEMA) != SCHEMA:
        raise ResultsError(f"{source}: schema {obj.get('schema')!r} is not {SCHEMA}")
    for key in ("checkpoint", "suite"):
        if not isinstance(obj.get(key), str) or not obj[key]:
            raise ResultsError(f"{source}: '{key}' must be a non-empty string")
    subtasks = obj.get("subtasks")
    if not isinstance(subtasks, Mapping) or not subtasks:
        raise ResultsError(f"{source}: 'subtasks' must be a non-empty object of name -> metrics")
    out: dict[str, Any] = {"checkpoint": obj["checkpoint"], "suite": obj["suite"], "runs": obj.get("runs"),
                           "subtasks": {}, "mean": {}}
    for name, metrics in subtasks.items():
        if not isinstance(metrics, Mapping):
            raise ResultsError(f"{source}: subtasks.{name} must be an object")
        out["subtasks"][str(name)] = {m: _stat(metrics.get(m), f"{source}: subtasks.{name}.{m}") for m in METRICS}
    mean = obj.get("mean")
    if not isinstance(mean, Mapping):
        raise ResultsError(f"{source}: 'mean' must be an object with {list(METRICS)}")
    out["mean"] = {m: _stat(mean.get(m), f"{source}: mean.{m}") for m in METRICS}
    return out


def load_results(url: str) -> dict[str, Any]:
    """Read and validate a results.json from a local path or fsspec URL."""
    fs, path = resolve_storage(url)
    if not fs.exists(path):
        raise ResultsError(f"{url}: results file does not exist")
    with fs.open(path, "r") as f:
        try:
            obj = json.load(f)
        except json.JSONDecodeError as e:
            raise ResultsError(f"{url}: not valid JSON: {e}") from e
    return validate_results(obj, url)


def _cell(stat: dict[str, float] | None, best: float | None, with_std: bool) -> str:
    if stat is None:
        return "–"
    text = f"{100 * stat['mean']:.1f}" + (f" ± {100 * stat['std']:.1f}" if with_std else "")
    return f"**{text}**" if best is not None and math.isclose(stat["mean"], best, abs_tol=1e-12) else text


def comparison_table(results: Mapping[str, Mapping[str, Any]], metric: str = "success_at_end",
                     skipped: Mapping[str, str] | None = None, title: str = "") -> str:
    """Markdown: one row per subtask (first-seen order) and a Mean row, one column per ablation."""
    if metric not in METRICS:
        raise ValueError(f"metric must be one of {METRICS}, got {metric!r}")
    names = list(results)
    subtasks: list[str] = []
    for r in results.values():
        subtasks += [s for s in r["subtasks"] if s not in subtasks]
    lines = [f"## {title or 'Ablation comparison'}", "",
             f"{metric} (%, mean ± std over evaluation runs); best per row in bold.", ""]
    if names:
        lines += ["| Subtask | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
        rows = [(s, [results[n]["subtasks"].get(s, {}).get(metric) for n in names]) for s in subtasks]
        rows.append(("**Mean**", [results[n]["mean"][metric] for n in names]))
        for label, stats in rows:
            present = [st["mean"] for st in stats if st is not None]
            best = max(present) if len(present) > 1 else None
            lines.append(f"| {label} | " + " | ".join(_cell(st, best, True) for st in stats) + " |")
    else:
        lines.append("No ablation produced results.")
    if skipped:
        lines += ["", "Skipped:"] + [f"- {name}: {why}" for name, why in skipped.items()]
    return "\n".join(lines) + "\n"
