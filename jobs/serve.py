"""``mobilewam serve``: run the websocket policy server (``mobilewam.serving``) around a deployment checkpoint.

Every bound of the server is a flag here (defaults and their worst case in memory: docs/serving.md).
Imports nothing heavy at module level (`mobilewam --help` stays fast); torch comes in with the policy.
"""
from __future__ import annotations

import argparse
import asyncio
import logging
import os
import signal
import sys
from pathlib import Path

from jobs.common import fail

TOKEN_ENV = "MOBILEWAM_SERVE_TOKEN"


def add_serve_args(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    from mobilewam.serving import protocol as P
    from mobilewam.serving.server import DEFAULT_HOST, DEFAULT_PORT, ServerConfig

    d, lim = ServerConfig(), P.Limits()
    p.add_argument("--checkpoint", required=True, type=Path, help="deployment checkpoint directory")
    p.add_argument("--host", default=DEFAULT_HOST, help=f"bind address (default {DEFAULT_HOST})")
    p.add_argument("--port", type=_port, default=DEFAULT_PORT, help=f"port (default {DEFAULT_PORT}; 0 = any free)")
    p.add_argument("--token", default=None,
                   help=f"shared secret clients send as 'Authorization: Bearer <token>' (or set ${TOKEN_ENV})")
    p.add_argument("--require-token", action="store_true", help="require the token on loopback too")
    p.add_argument("--device", default="cpu", help="torch device for the policy (cpu, cuda, cuda:1)")
    p.add_argument("--dtype", default=None, choices=["float32", "bfloat16", "float16"],
                   help="policy weights / compute dtype (default: bfloat16 on cuda, float32 on cpu)")
    p.add_argument("--compile", action="store_true", help="torch.compile the policy (if it supports it)")
    p.add_argument("--warmup", type=int, default=1, help="dummy cycles before accepting requests (graphs, compile)")
    g = p.add_argument_group("bounds (docs/serving.md)")
    g.add_argument("--max-message-mb", type=float, default=lim.max_message_bytes / 2**20,
                   help="largest request frame; a larger one closes its connection (1009)")
    g.add_argument("--max-image-pixels", type=int, default=lim.max_image_pixels,
                   help="pixels per camera view (JPEGs are refused from their header beyond it)")
    g.add_argument("--max-connections", type=int, default=d.max_connections,
                   help="open websocket connections; beyond: HTTP 503 busy")
    g.add_argument("--max-inflight", type=int, default=d.max_inflight, help="requests per connection at once")
    g.add_argument("--max-queue", type=int, default=d.max_queue, help="requests waiting for the policy before 'busy'")
    g.add_argument("--idle-timeout", type=float, default=d.idle_timeout_s,
                   help="seconds without a request before a connection is closed")
    g.add_argument("--action-margin", type=float, default=d.action_margin,
                   help="actions may exceed the checkpoint's q01..q99 range by this many ranges (inf: finite only)")
    g.add_argument("--state-margin", type=float, default=d.state_margin,
                   help="the same for the proprio state (inf: finite and |x| <= max_state_abs only)")
    p.add_argument("--log-level", default="INFO")
    return p


def server_config(args: argparse.Namespace):
    from mobilewam.serving import protocol as P
    from mobilewam.serving.server import ServerConfig

    limits = P.Limits(max_message_bytes=int(args.max_message_mb * 2**20), max_image_pixels=args.max_image_pixels)
    return ServerConfig(limits=limits, max_connections=args.max_connections, max_inflight=args.max_inflight,
                        max_queue=args.max_queue, idle_timeout_s=args.idle_timeout,
                        action_margin=args.action_margin, state_margin=args.state_margin)


def _port(text: str) -> int:
    port = int(text)
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"a TCP port is 0-65535 (0 = any free), got {port}")
    return port


def check_device(device: str) -> None:
    """A CUDA device that this machine has (else one line, before the checkpoint loads)."""
    if str(device).startswith("cuda"):
        import torch

        n = torch.cuda.device_count() if torch.cuda.is_available() else 0
        idx = int(device.split(":", 1)[1]) if ":" in device else 0
        if idx >= n:
            raise ValueError(f"--device {device}: this machine has {n} CUDA device(s); use --device cpu" if n == 0
                             else f"--device {device}: this machine has {n} CUDA device(s) (cuda:0..cuda:{n - 1})")


def run_serve(args: argparse.Namespace, prog: str = "mobilewam serve") -> int:
    from mobilewam.policy import load_policy
    from mobilewam.serving.server import PolicyServer, check_bind, warmup

    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    log = logging.getLogger("mobilewam.serving")
    token = args.token or os.environ.get(TOKEN_ENV) or None
    try:
        config = server_config(args)
        check_bind(args.host, token, args.require_token)  # fail before loading a large checkpoint
        check_device(args.device)
        policy = load_policy(args.checkpoint, args.device, args.dtype, args.compile)
    except (ValueError, FileNotFoundError) as e:
        return fail(prog, e)
    if args.warmup > 0:
        times = warmup(policy, args.warmup)
        log.info("warm-up: %s ms per cycle", ", ".join(f"{t:.1f}" for t in times))
    server = PolicyServer(policy, args.host, args.port, token=token, require_token=args.require_token, config=config)
    log.info("bounds: %d connections x %d in flight, frames <= %d bytes: at most %.0f MiB of request data held",
             config.max_connections, config.max_inflight, config.limits.max_message_bytes,
             config.worst_case_bytes() / 2**20)

    async def main() -> None:
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, server.stop)
        await server.serve_forever(on_ready=lambda port: print(f"ready: {server.url}", flush=True))

    try:
        asyncio.run(main())
    except OSError as e:  # the port is taken, the address is not this machine's
        return fail(prog, f"cannot listen on {args.host}:{args.port}: {e.strerror or e}")
    log.info("stopped after %d requests; errors %s", server.stats.requests, server.stats.errors)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("serve", help="websocket policy server for robots (loopback unless told otherwise)",
                       description="Serve a deployment checkpoint over websockets (msgpack frames), with "
                                   "GET /healthz on the same port. A token is required unless bound to loopback.")
    add_serve_args(p)
    p.set_defaults(func=run_serve)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m jobs.serve", description=__doc__.splitlines()[0])
    return add_serve_args(p)


def main(argv: list[str] | None = None) -> int:
    return run_serve(build_parser().parse_args(argv), prog="python -m jobs.serve")


if __name__ == "__main__":
    sys.exit(main())
