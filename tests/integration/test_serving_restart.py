"""The example robot loop survives its server being SIGKILLed and restarted on the same port: the robot is held
while the server is away, the loop resumes with the new server, and no action is ever executed from a chunk
that predates a hold (stale) or is non-finite."""
import importlib.util
import sys
import threading
import time

import numpy as np
import pytest

from mobilewam.deploy_checkpoint import write_random_checkpoint
from mobilewam.serving.client import PolicyClient
from serve_process import ROOT, ServeProcess

STEPS, HZ, MAX_AGE = 40, 20.0, 30.0  # CPU cycles on a loaded machine take seconds: a generous chunk age


def _example():
    spec = importlib.util.spec_from_file_location("robot_loop", ROOT / "examples" / "robot_loop.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["robot_loop"] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.slow
def test_robot_loop_holds_while_the_server_is_killed_and_resumes_after_restart(tmp_path):
    loop = _example()

    class RecordingRobot(loop.DummyRobot):
        def __init__(self, *a):
            super().__init__(*a)
            self.events = []  # (monotonic time, "observe" | "apply" | "hold", action)
            self.lock = threading.Lock()

        def observe(self, instruction):
            with self.lock:
                self.events.append((time.monotonic(), "observe", None))
            return super().observe(instruction)

        def apply(self, action):
            with self.lock:
                self.events.append((time.monotonic(), "apply", np.array(action)))
            super().apply(action)

        def hold(self):
            with self.lock:
                self.events.append((time.monotonic(), "hold", None))

        def count(self, kind):
            with self.lock:
                return sum(e[1] == kind for e in self.events)

    ckpt = write_random_checkpoint(tmp_path / "ckpt", preset="debug", seed=0)
    args = ("--action-margin", "4", "--warmup", "1")  # random weights: see tests/unit/test_serving.py
    server = ServeProcess(ckpt, tmp_path / "serve1.log", args=args)
    second = None
    client = PolicyClient(server.url, timeout=60, connect_retries=1, backoff_s=0.05)
    meta = client.metadata
    h, w = meta["image_hw"]
    robot = RecordingRobot((h, w // 2), meta["state_dim"], meta["action_dim"])
    result, errors, messages = {}, [], []

    def drive():
        try:
            result["r"] = loop.run_loop(robot, client, steps=STEPS, hz=HZ, instruction="open the drawer",
                                        max_chunk_age=MAX_AGE, max_outage=300, log=messages.append)
        except Exception as e:  # re-raised below
            errors.append(e)

    t = threading.Thread(target=drive, daemon=True)
    try:
        t.start()
        deadline = time.monotonic() + 300
        while robot.count("apply") < 8 and t.is_alive():
            assert time.monotonic() < deadline, "the loop never executed 8 actions"
            time.sleep(0.02)
        server.kill()  # SIGKILL, mid-loop: possibly mid-request
        killed_at = time.monotonic()
        while robot.count("hold") < 3:
            assert time.monotonic() < deadline and t.is_alive(), "the loop did not hold the robot"
            time.sleep(0.02)
        applied_while_down = sum(1 for e in robot.events if e[1] == "apply" and e[0] > killed_at)
        second = ServeProcess(ckpt, tmp_path / "serve2.log", port=server.port, args=args)
        restarted_at = time.monotonic()
        t.join(600)
        assert not t.is_alive(), "the loop did not finish"
    finally:
        client.close()
        for s in (server, second):
            if s is not None and s.alive:
                s.kill()
    assert not errors, errors
    rep = result["r"]
    assert rep.ok and rep.steps == STEPS and rep.outages >= 1 and client.connects == 2, (rep, messages)
    assert any("holding the robot" in m for m in messages) and any("resumed" in m for m in messages), messages
    # while the server was down at most the rest of a chunk already in hand ran, then the robot was held:
    assert applied_while_down <= meta["horizon"]
    last_observe, last_hold = None, -1.0
    for when, kind, action in robot.events:
        if kind == "observe":
            last_observe = when
        elif kind == "hold":
            last_hold = when
        else:
            assert np.all(np.isfinite(action))
            assert last_observe is not None and last_observe > last_hold, "executed a chunk from before a hold"
            assert when - last_observe <= MAX_AGE
    after = [e for e in robot.events if e[1] == "apply" and e[0] > restarted_at]
    assert len(after) >= 8  # the loop resumed with the new server
