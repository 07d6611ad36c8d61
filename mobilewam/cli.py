"""`mobilewam` console script: a thin dispatcher over the library.

Subcommand groups register themselves from the module that owns them (each exposes ``register(subparsers)``
and sets ``func`` on its parsers), so this file only lists who owns what. Imports are lazy: `mobilewam --help`
does not import torch or Ray.
"""
from __future__ import annotations

import argparse
import importlib
import sys

# (group name or None for top level, module path). Each module's ``register(sub)`` adds its commands.
REGISTRARS = [
    ("model", "mobilewam.cli_model"),
    ("bench", "mobilewam.cli_bench"),
    ("data", "pipeline.cli_bags"),
    ("data", "pipeline.sim.cli"),
    (None, "training.cli"),
    (None, "pipeline.evaluate.cli"),
    (None, "mobilewam.serving.cli"),
    (None, "mobilewam.cli_quickstart"),
]

GROUP_HELP = {
    "model": "inspect model presets (parameter counts, FLOPs)",
    "bench": "benchmarks that print their figures and write JSON",
    "data": "build datasets: teleop bags and simulation demonstrations to WebDataset shards",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mobilewam", description="MobileWAM world action model tools")
    top = parser.add_subparsers(dest="command", metavar="COMMAND")
    groups: dict[str, argparse._SubParsersAction] = {}
    for group, module_name in REGISTRARS:
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as e:  # a part not built yet, or an optional extra not installed
            if e.name and module_name.startswith(e.name):
                continue
            raise
        if group is None:
            module.register(top)
        else:
            if group not in groups:
                gp = top.add_parser(group, help=GROUP_HELP.get(group, ""))
                groups[group] = gp.add_subparsers(dest=f"{group}_command", metavar="SUBCOMMAND")
            module.register(groups[group])
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    func = getattr(args, "func", None)
    if func is None:
        parser.print_help()
        return 2
    rc = func(args)
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
