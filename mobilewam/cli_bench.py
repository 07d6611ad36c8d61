"""`mobilewam bench inference ...` (the other benchmarks live in benchmarks/ and the owning packages)."""
from __future__ import annotations


def inference(args) -> int:
    from mobilewam.bench import format_table, run

    r = run(preset=args.preset, device=args.device, dtype=args.dtype, reps=args.reps, steps=args.steps,
            compare_diffusers=not args.no_diffusers, json_out=args.json)
    print(format_table(r))
    if args.json:
        print(f"wrote {args.json}")
    return 0


def register(sub) -> None:
    p = sub.add_parser("inference", help="cached vs uncached vs imagine-then-act deployment cycle")
    p.add_argument("--preset", default="small")
    p.add_argument("--device", default="cpu")
    p.add_argument("--dtype", default="float32", choices=["float32", "bfloat16", "float16"])
    p.add_argument("--reps", type=int, default=5)
    p.add_argument("--steps", type=int, default=None)
    p.add_argument("--no-diffusers", action="store_true", help="skip the diffusers world-expert comparison")
    p.add_argument("--json", default=None, help="write the figures to this JSON file")
    p.set_defaults(func=inference)
