"""What every edge shares: argparse pieces and the job's typed result.

Every job module ``jobs/NAME.py`` is the edge of one capability, reached two ways:
  * ``python -m jobs.NAME ARGS`` (what ``ray job submit`` and the KubeRay RayJobs run): ``build_parser()`` +
    ``main(argv)``;
  * ``mobilewam COMMAND ARGS`` (the console script, ``jobs/cli.py``): ``register(subparsers)``.
Both build typed settings from the arguments and call one library function that returns a typed result; no job
calls another job's ``main``. The runtime they need (Ray connection, storage, atomic writes) is the core's
(``mobilewam.runtime``).

A job's result is a small dict of named outputs (paths or URLs). ``report_outputs`` prints it for people and, with
``--report URL``, writes it as JSON to a path or URL: that file (never the job's log) is how a launcher such as
``jobs.ablation_sweep`` learns where another job's outputs went.
"""
from __future__ import annotations

import argparse
import os
import sys
from typing import IO, Any, Mapping

from mobilewam.runtime.storage import check_storage_url, write_json


def storage_arg(value: str) -> str:
    """argparse ``type=`` for storage paths: a local path or a URL whose protocol fsspec knows (no I/O)."""
    try:
        return check_storage_url(value)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def local_dir_arg(value: str) -> str:
    """argparse ``type=`` for the folder a dataset builder writes in place and resumes from (gen-sim, the
    converters): a local path (made absolute; ``file://`` URLs are taken as their path); other URLs are refused
    (these jobs do not stage through fsspec: give a folder every node mounts)."""
    if value.startswith("file://"):
        value = value[len("file://"):]
    elif "://" in value:
        raise argparse.ArgumentTypeError(
            f"{value}: this job writes its dataset in place and resumes from it, so --out must be a folder every "
            f"node mounts (e.g. /mnt/shared/datasets/...), not a URL; copy the finished folder to object storage "
            f"afterwards if needed")
    return os.path.abspath(value)


def hw_arg(text: str) -> tuple[int, int]:
    """argparse ``type=`` for image sizes ``HxW``."""
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HxW (e.g. 128x128), got {text!r}") from None
    if h < 1 or w < 1:
        raise argparse.ArgumentTypeError(f"HxW must be positive, got {text!r}")
    return h, w


def add_encoding_args(parser: argparse.ArgumentParser, *, shards: bool = True,
                      augment: bool = False) -> argparse.ArgumentParser:
    """The dataset-building options every data job shares: the encoders (``--vae``, ``--text-encoder``), the
    window spec (``--preset``, ``--image-hw``) and, with ``shards``, the sampling and shard size (``--stride``,
    ``--maxcount``); with ``augment``, ``--augment-copies``."""
    g = parser.add_argument_group("encoding")
    g.add_argument("--vae", default="debug", help="'debug' or a local Wan2.2 diffusers folder")
    g.add_argument("--text-encoder", default="", help="'debug' or a Wan folder (default: same as --vae)")
    g.add_argument("--preset", default="", help="model preset for the window spec (default: by --vae)")
    g.add_argument("--image-hw", type=hw_arg, default=None, help="composite size HxW (default: the preset's)")
    if shards:
        g.add_argument("--stride", type=int, default=0, help="control steps between samples (default H)")
        g.add_argument("--maxcount", type=int, default=1000, help="samples per shard file")
    if augment:
        g.add_argument("--augment-copies", type=int, default=-1,
                       help="augmented copies (colour jitter + mild corruption) encoded per sample, what training's "
                            "data.augment_p draws from; -1 (default): 1 for a real VAE, 0 for the debug VAE")
    return parser


def add_common_args(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """``--ray-address``, ``--num-cpus`` (a private local Ray only) and ``--report`` (the outputs as JSON)."""
    g = parser.add_argument_group("ray")
    g.add_argument("--ray-address", default=None,
                   help="Ray cluster to join ('auto' = the one `ray start` made here); default: env RAY_ADDRESS "
                        "(set by `ray job submit`), else a private local Ray")
    g.add_argument("--num-cpus", type=int, default=None,
                   help="CPUs of the private local Ray (ignored on a cluster)")
    g.add_argument("--report", type=storage_arg, default=None, metavar="PATH|URL",
                   help="also write the job's outputs (name -> location) as JSON here")
    return parser


def subcommand_parser(prog: str, doc: str | None, register, command: str) -> argparse.ArgumentParser:
    """The ``python -m jobs.NAME`` parser of a job whose options live in a ``register(subparsers)`` subcommand:
    that subcommand's parser, named ``prog``, with the common (Ray / report) options added."""
    parser = argparse.ArgumentParser(prog=prog, description=doc.splitlines()[0] if doc else None)
    sub = parser.add_subparsers(dest="cmd")
    register(sub)
    p = sub.choices[command]
    p.prog = prog
    return add_common_args(p)


def report_outputs(outputs: Mapping[str, Any], *, report: str | None = None,
                   file: IO[str] | None = None) -> dict[str, str]:
    """Print where a job's outputs went (one ``name: location`` line each); with ``report``, write them as JSON
    there (local path or URL). Returns the outputs as ``{name: str}``."""
    out = {str(k): os.fspath(v) if isinstance(v, os.PathLike) else str(v) for k, v in outputs.items()}
    stream = file or sys.stdout
    width = max((len(k) for k in out), default=0)
    print("[mobilewam] outputs:", file=stream)
    for k, v in out.items():
        print(f"  {k.ljust(width)}  {v}", file=stream)
    stream.flush()
    if report:
        write_json(report, out)
    return out


def fail(prog: str, error: BaseException) -> int:
    """One line ``PROG: error: ...`` on stderr; the exit code of bad input (2)."""
    print(f"{prog}: error: {error}", file=sys.stderr)
    return 2
