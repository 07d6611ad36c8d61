"""Example robot loop against `mobilewam serve` (robot side: numpy, websockets, msgpack; cv2 only for JPEG).

    # on the GPU server (token required off loopback):
    MOBILEWAM_SERVE_TOKEN=... mobilewam serve --checkpoint ckpt/ --host 10.0.0.5 --device cuda
    # on the robot:
    MOBILEWAM_SERVE_TOKEN=... python examples/robot_loop.py --url ws://10.0.0.5:8765 --steps 200 --jpeg

The loop observes, requests one action chunk, executes its H = 4 actions at the control rate, then replans
(the paper's deployment). Replace ``DummyRobot`` with your robot's driver: ``observe()`` returns head RGB,
wrist RGB (H, W, 3) uint8, proprio (d_s,) float32; ``apply(action)`` sends one (d_a,) action in robot units.
On a lost connection it stops the robot and reconnects.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

from mobilewam.serving.client import ActionChunkBuffer, ConnectionLost, PolicyClient, ServerError
from mobilewam.types import Observation


class DummyRobot:
    """Stands in for a robot driver: noise images at the policy's size, a state that integrates the actions."""

    def __init__(self, image_hw: tuple[int, int], state_dim: int, action_dim: int, seed: int = 0):
        self.rng = np.random.default_rng(seed)
        self.image_hw, self.action_dim = tuple(image_hw), action_dim
        self.state = np.zeros(state_dim, np.float32)

    def observe(self, instruction: str) -> Observation:
        h, w = self.image_hw
        head = self.rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        wrist = self.rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        return Observation(head, wrist, self.state.copy(), instruction)

    def apply(self, action: np.ndarray) -> None:
        n = min(len(action), len(self.state))
        self.state[:n] += 0.01 * np.clip(action[:n], -1.0, 1.0)

    def stop(self) -> None:
        """Zero velocity: what a real driver must do when no fresh actions are available."""


def run(args: argparse.Namespace) -> int:
    token = args.token or os.environ.get("MOBILEWAM_SERVE_TOKEN")
    fmt = "jpeg" if args.jpeg else "raw"
    client = PolicyClient(args.url, token=token, image_format=fmt)
    meta = client.metadata
    print(f"connected to {args.url}: preset {meta.get('preset')}, horizon {meta.get('horizon')}, "
          f"action_dim {meta.get('action_dim')}, image_hw {meta.get('image_hw')}")
    h, w = meta.get("image_hw", (128, 256))  # the composite; each view fills one half
    robot = DummyRobot((int(h), int(w) // 2), int(meta["state_dim"]), int(meta["action_dim"]))
    buffer = ActionChunkBuffer(client, execute_steps=args.execute_steps)
    period = 1.0 / args.hz
    latencies = []
    step = 0
    while step < args.steps:
        t = time.perf_counter()
        try:
            action = buffer.next_action(lambda: robot.observe(args.instruction))
        except ConnectionLost as e:
            robot.stop()
            print(f"connection lost ({e}); reconnecting", file=sys.stderr)
            time.sleep(1.0)
            client = PolicyClient(args.url, token=token, image_format=fmt)
            buffer = ActionChunkBuffer(client, execute_steps=args.execute_steps)
            continue
        except ServerError as e:  # a rejected observation: stop, then try again with a fresh one
            robot.stop()
            print(f"server refused the observation: {e}", file=sys.stderr)
            time.sleep(period)
            continue
        if buffer.pending == buffer.execute_steps - 1 and buffer.last is not None:  # a chunk just arrived
            latencies.append(buffer.last.roundtrip_ms)
        robot.apply(action)
        step += 1
        time.sleep(max(0.0, period - (time.perf_counter() - t)))
    client.close()
    if latencies:
        print(f"{step} steps, {buffer.requests} requests; round trip median {np.median(latencies):.1f} ms, "
              f"max {np.max(latencies):.1f} ms")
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
    return run(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
