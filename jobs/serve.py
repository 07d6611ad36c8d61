"""``mobilewam serve``: run the websocket policy server (``mobilewam.serving``) around a deployment checkpoint.

Imports nothing heavy at module level (`mobilewam --help` stays fast); torch comes in with the policy.
"""
from __future__ import annotations

import argparse
import asyncio
import logging
import os
import signal
from pathlib import Path

from jobs.common import fail

TOKEN_ENV = "MOBILEWAM_SERVE_TOKEN"


def register(sub: argparse._SubParsersAction) -> None:
    from mobilewam.serving.server import DEFAULT_HOST, DEFAULT_PORT

    p = sub.add_parser("serve", help="websocket policy server for robots (loopback unless told otherwise)",
                       description="Serve a deployment checkpoint over websockets (msgpack frames), with "
                                   "GET /healthz on the same port. A token is required unless bound to loopback.")
    p.add_argument("--checkpoint", required=True, type=Path, help="deployment checkpoint directory")
    p.add_argument("--host", default=DEFAULT_HOST, help=f"bind address (default {DEFAULT_HOST})")
    p.add_argument("--port", type=int, default=DEFAULT_PORT, help=f"port (default {DEFAULT_PORT}; 0 = any free)")
    p.add_argument("--token", default=None,
                   help=f"shared secret clients send as 'Authorization: Bearer <token>' (or set ${TOKEN_ENV})")
    p.add_argument("--require-token", action="store_true", help="require the token on loopback too")
    p.add_argument("--device", default="cpu", help="torch device for the policy (cpu, cuda, cuda:1)")
    p.add_argument("--dtype", default=None, choices=["float32", "bfloat16", "float16"],
                   help="policy weights / compute dtype (default: bfloat16 on cuda, float32 on cpu)")
    p.add_argument("--compile", action="store_true", help="torch.compile the policy (if it supports it)")
    p.add_argument("--warmup", type=int, default=1, help="dummy cycles before accepting requests (graphs, compile)")
    p.add_argument("--max-message-mb", type=float, default=16.0, help="largest request payload accepted")
    p.add_argument("--max-queue", type=int, default=16, help="requests waiting for the policy before 'busy'")
    p.add_argument("--log-level", default="INFO")
    p.set_defaults(func=run_serve)


def run_serve(args: argparse.Namespace) -> int:
    from mobilewam.policy import load_policy
    from mobilewam.serving import protocol as P
    from mobilewam.serving.server import PolicyServer, check_bind, warmup

    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    log = logging.getLogger("mobilewam.serving")
    token = args.token or os.environ.get(TOKEN_ENV) or None
    try:
        check_bind(args.host, token, args.require_token)  # fail before loading a large checkpoint
        policy = load_policy(args.checkpoint, args.device, args.dtype, args.compile)
    except (ValueError, FileNotFoundError) as e:
        return fail("mobilewam serve", e)
    if args.warmup > 0:
        times = warmup(policy, args.warmup)
        log.info("warm-up: %s ms per cycle", ", ".join(f"{t:.1f}" for t in times))
    limits = P.Limits(max_message_bytes=int(args.max_message_mb * 2**20))
    server = PolicyServer(policy, args.host, args.port, token=token, require_token=args.require_token,
                          limits=limits, max_queue=args.max_queue)

    async def main() -> None:
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, server.stop)
        await server.serve_forever(on_ready=lambda port: print(f"ready: {server.url}", flush=True))

    asyncio.run(main())
    log.info("stopped after %d requests; errors %s", server.stats.requests, server.stats.errors)
    return 0
