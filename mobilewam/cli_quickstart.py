"""`mobilewam quickstart`: the main job end to end on an embedded default (local Ray, built-in data, tiny model).

Until the full chain lands (data -> train -> eval, issue 9), it runs the deployment benchmark on the `debug`
preset and writes its figures into the output folder.
"""
from __future__ import annotations

from pathlib import Path


def quickstart(args) -> int:
    from mobilewam.bench import format_table, run

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    r = run(preset=args.preset, reps=3, json_out=str(out / "bench_inference.json"))
    table = format_table(r)
    (out / "report.md").write_text("# MobileWAM quickstart\n\n```\n" + table + "\n```\n")
    print(table)
    print(f"\nreport: {out / 'report.md'}")
    return 0


def register(sub) -> None:
    p = sub.add_parser("quickstart", help="run the main job end to end on the embedded default")
    p.add_argument("--out", default="out/quickstart")
    p.add_argument("--preset", default="debug")
    p.set_defaults(func=quickstart)
