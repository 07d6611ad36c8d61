"""`mobilewam quickstart`: the main job end to end on the embedded default (local Ray, built-in data, tiny model).

A thin edge over ``jobs.quickstart`` (the same chain ``ray job submit -- python -m jobs.quickstart`` runs):
procedural demonstrations -> sample teleop bags -> debug MobileWAM on 2 FSDP2 workers -> closed-loop evaluation
over 3 runs -> ``OUT/report.md`` with the success table, the learning check and the loss / routing PNGs.
"""
from __future__ import annotations


def quickstart(args) -> int:
    from jobs.quickstart import main

    return main(args=args)


def register(sub) -> None:
    from jobs.quickstart import add_args

    p = sub.add_parser("quickstart", help="run the main job end to end on the embedded default")
    add_args(p)
    p.set_defaults(func=quickstart)
