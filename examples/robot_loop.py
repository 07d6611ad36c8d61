"""Example robot loop against `mobilewam serve` (robot side: numpy, websockets, msgpack; simplejpeg for JPEG).

    # on the GPU server (token required off loopback):
    MOBILEWAM_SERVE_TOKEN=... mobilewam serve --checkpoint ckpt/ --host 10.0.0.5 --device cuda
    # on the robot:
    MOBILEWAM_SERVE_TOKEN=... python examples/robot_loop.py --url ws://10.0.0.5:8765 --steps 200 --jpeg

The loop observes, requests one action chunk, executes its H = 4 actions at the control rate, then replans
(the paper's deployment). Replace ``DummyRobot`` with your robot's driver: ``observe()`` returns head RGB,
wrist RGB (H, W, 3) uint8, proprio (d_s,) float32; ``apply(action)`` sends one (d_a,) action in robot units;
``hold()`` commands zero velocity / holds position.

Safety: whenever no fresh chunk is at hand (server down, restarting, slow, busy, or it refused the observation
or withheld an unsafe chunk) the robot is held at the control rate and the rest of the current chunk is dropped;
the loop keeps retrying and resumes with a chunk planned from a new observation once the server answers again.
A chunk is never executed once its observation is older than ``--max-chunk-age`` seconds, and only chunks the
client checked (finite, within the announced bounds) reach ``apply``. It gives up (robot held, exit 1) after
``--max-outage`` seconds without the server, or at once on a wrong token or a different policy.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import dataclass, field

import numpy as np

from mobilewam.serving.client import (ActionChunkBuffer, AuthError, ClientError, PolicyClient, ProtocolViolation,
                                      RequestRejected, ServerError)
from mobilewam.types import Observation


class DummyRobot:
    """Stands in for a robot driver: noise images at the policy's size, a state that integrates the actions."""

    def __init__(self, image_hw: tuple[int, int], state_dim: int, action_dim: int, seed: int = 0,
                 state_bounds: dict | None = None):
        self.rng = np.random.default_rng(seed)
        self.image_hw, self.action_dim = tuple(image_hw), action_dim
        lo, hi = (np.asarray(state_bounds[k], np.float64) for k in ("low", "high")) if state_bounds else \
            (np.full(state_dim, -np.inf), np.full(state_dim, np.inf))
        self.low, self.high = lo, hi  # the server refuses states outside these (its training data's range)
        mid = np.where(np.isfinite(lo) & np.isfinite(hi), (lo + hi) / 2, np.where(np.isfinite(lo), lo,
                                                                                  np.where(np.isfinite(hi), hi, 0)))
        self.state = mid.astype(np.float32)

    def observe(self, instruction: str) -> Observation:
        h, w = self.image_hw
        head = self.rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        wrist = self.rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        return Observation(head, wrist, self.state.copy(), instruction)

    def apply(self, action: np.ndarray) -> None:
        n = min(len(action), len(self.state))
        self.state[:n] += 0.01 * np.clip(action[:n], -1.0, 1.0)
        self.state[:] = np.clip(self.state, self.low, self.high)

    def hold(self) -> None:
        """Zero velocity / hold position: what a real driver must do when no fresh actions are available."""


@dataclass
class LoopReport:
    steps: int = 0  # actions executed
    held: int = 0  # control steps the robot was held
    outages: int = 0  # periods without a usable server
    requests: int = 0
    connects: int = 0
    roundtrip_ms: list[float] = field(default_factory=list)
    ok: bool = True
    reason: str = ""


def run_loop(robot, client: PolicyClient, *, steps: int, hz: float, instruction: str,
             execute_steps: int | None = None, max_chunk_age: float = 5.0, max_outage: float = 60.0,
             log=print) -> LoopReport:
    """Drive ``robot`` for ``steps`` executed actions; hold it whenever no fresh chunk is available."""
    period, rep = 1.0 / hz, LoopReport()
    buffer: ActionChunkBuffer | None = None
    away_since: float | None = None  # monotonic time the server became unusable

    def hold(why: str) -> None:
        nonlocal away_since
        robot.hold()
        rep.held += 1
        if buffer is not None:
            buffer.reset()  # the rest of that chunk was planned for a moment that has passed
        if away_since is None:
            away_since = time.monotonic()
            rep.outages += 1
            log(f"holding the robot: {why}")

    while rep.steps < steps:
        t = time.perf_counter()
        try:
            if buffer is None:  # first connection: the chunk buffer needs the policy's horizon
                if not client.connected:
                    client.connect()
                buffer = ActionChunkBuffer(client, execute_steps=execute_steps, max_age_s=max_chunk_age)
            n_req = buffer.requests
            action = buffer.next_action(lambda: robot.observe(instruction))
        except (AuthError, ProtocolViolation) as e:  # nothing a retry fixes
            robot.hold()
            rep.ok, rep.reason = False, f"{type(e).__name__}: {e}"
            break
        except ClientError as e:  # server away / slow / busy, or it refused this observation or withheld the
            hold(f"{type(e).__name__}: {e}")  # chunk: hold, then try again with a fresh observation
            if time.monotonic() - away_since > max_outage:
                what = ("the server refused every observation" if isinstance(e, RequestRejected) else
                        "no usable answer" if isinstance(e, ServerError) else "no server")
                rep.ok, rep.reason = False, f"{what} for {max_outage:.0f} s: {e}"
                break
            time.sleep(period)
            continue
        if away_since is not None:
            log(f"resumed after {time.monotonic() - away_since:.1f} s")
            away_since = None
        if buffer.requests != n_req:  # a chunk just arrived
            rep.roundtrip_ms.append(buffer.last.roundtrip_ms)
        robot.apply(action)
        rep.steps += 1
        time.sleep(max(0.0, period - (time.perf_counter() - t)))
    rep.requests, rep.connects = (buffer.requests if buffer else 0), client.connects
    return rep


def run(args: argparse.Namespace) -> int:
    token = args.token or os.environ.get("MOBILEWAM_SERVE_TOKEN")
    client = PolicyClient(args.url, token=token, image_format="jpeg" if args.jpeg else "raw",
                          timeout=args.timeout, open_timeout=min(args.timeout, 10.0), connect_retries=2,
                          backoff_s=0.1, max_backoff_s=1.0, connect_now=False)
    deadline = time.monotonic() + args.max_outage
    while not client.connected:  # the robot needs the policy's sizes to build observations
        try:
            client.connect()
        except (AuthError, ProtocolViolation) as e:
            print(f"cannot use {args.url}: {e}", file=sys.stderr)
            return 1
        except ClientError as e:
            if time.monotonic() > deadline:
                print(f"no server at {args.url} within {args.max_outage:.0f} s: {e}", file=sys.stderr)
                return 1
            time.sleep(0.5)
    meta = client.metadata
    print(f"connected to {args.url}: preset {meta.get('preset')}, horizon {meta.get('horizon')}, "
          f"action_dim {meta.get('action_dim')}, image_hw {meta.get('image_hw')}", flush=True)
    h, w = meta.get("image_hw", (128, 256))  # the composite; each view fills one half
    robot = DummyRobot((int(h), int(w) // 2), int(meta["state_dim"]), int(meta["action_dim"]),
                       state_bounds=meta.get("state_bounds"))
    rep = run_loop(robot, client, steps=args.steps, hz=args.hz, instruction=args.instruction,
                   execute_steps=args.execute_steps, max_chunk_age=args.max_chunk_age, max_outage=args.max_outage,
                   log=lambda m: print(m, file=sys.stderr, flush=True))
    client.close()
    rtt = (f"; round trip median {np.median(rep.roundtrip_ms):.1f} ms, max {np.max(rep.roundtrip_ms):.1f} ms"
           if rep.roundtrip_ms else "")
    print(f"{rep.steps} steps, {rep.requests} requests, {rep.held} held, {rep.outages} outages, "
          f"{rep.connects} connects{rtt}", flush=True)
    if not rep.ok:
        print(f"stopped with the robot held: {rep.reason}", file=sys.stderr)
        return 1
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--url", default="ws://127.0.0.1:8765")
    p.add_argument("--token", default=None, help="or set MOBILEWAM_SERVE_TOKEN")
    p.add_argument("--instruction", default="pick up the apple from the counter")
    p.add_argument("--steps", type=int, default=40, help="control steps to run")
    p.add_argument("--hz", type=float, default=10.0, help="control rate")
    p.add_argument("--execute-steps", type=int, default=None, help="actions executed per chunk (default H)")
    p.add_argument("--jpeg", action="store_true", help="send JPEG instead of raw images")
    p.add_argument("--timeout", type=float, default=30.0, help="seconds to wait for one chunk")
    p.add_argument("--max-chunk-age", type=float, default=5.0,
                   help="never execute an action whose observation is older than this (s)")
    p.add_argument("--max-outage", type=float, default=60.0, help="give up after this long without the server (s)")
    return run(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
