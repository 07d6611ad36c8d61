"""Deployment-cycle benchmark (same as `mobilewam bench inference`): prints a table and writes JSON.

    python benchmarks/bench_inference.py --preset small --json out/bench_inference.json
"""
import sys

from jobs.cli import main

if __name__ == "__main__":
    sys.exit(main(["bench", "inference"] + sys.argv[1:]))
