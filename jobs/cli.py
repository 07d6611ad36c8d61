"""The ``mobilewam`` console script: a thin dispatcher over the edges in ``jobs/``.

Each job module owns its commands (``register(subparsers)`` sets ``func`` on its parsers) and is also the
``python -m jobs.NAME`` entry point that ``ray job submit`` runs, so a command and its job share one argument set.
This file only lists who owns what. Imports are lazy: ``mobilewam --help`` imports neither torch nor Ray.
"""
from __future__ import annotations

import argparse
import importlib
import sys

# (group name or None for a top-level command, job module, its register function)
REGISTRARS = [
    ("model", "jobs.model_tools", "register_model"),
    ("bench", "jobs.model_tools", "register_bench"),
    ("data", "jobs.convert_bags", "register"),
    ("data", "jobs.gen_sim", "register"),
    ("data", "jobs.convert_lerobot", "register"),
    (None, "jobs.train", "register"),
    (None, "jobs.evaluate", "register"),
    (None, "jobs.serve", "register"),
    (None, "jobs.quickstart", "register"),
]

GROUP_HELP = {
    "model": "inspect model presets (parameter counts, FLOPs)",
    "bench": "benchmarks that print their figures and write JSON",
    "data": "build datasets: teleop bags, simulation demonstrations and LeRobotDatasets to WebDataset shards",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mobilewam", description="MobileWAM world action model tools")
    top = parser.add_subparsers(dest="command", metavar="COMMAND")
    groups: dict[str, argparse._SubParsersAction] = {}
    for group, module_name, fn in REGISTRARS:
        register = getattr(importlib.import_module(module_name), fn)
        if group is None:
            register(top)
            continue
        if group not in groups:
            gp = top.add_parser(group, help=GROUP_HELP.get(group, ""))
            groups[group] = gp.add_subparsers(dest=f"{group}_command", metavar="SUBCOMMAND")
        register(groups[group])
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    func = getattr(args, "func", None)
    if func is None:
        parser.print_help()
        return 2
    return int(func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
