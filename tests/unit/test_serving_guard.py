"""Output / state guard: bounds come from the checkpoint's normalisation statistics; a real policy whose model
output is replaced by NaN or exploding values never reaches the client as a result; states outside the
recorded range are refused; the client checks results itself as well."""
import json

import numpy as np
import pytest
import torch

from mobilewam.deploy_checkpoint import write_random_checkpoint
from mobilewam.policy import MobileWAMPolicy
from mobilewam.serving import protocol as P
from mobilewam.serving.client import PolicyClient, PolicyError, RequestRejected
from mobilewam.serving.guard import ActionBounds, GuardViolation, PolicyGuard
from mobilewam.serving.server import PolicyServer, ServerConfig, ServerThread, dummy_observation

Q01, Q99 = -0.5, 1.5  # the action statistics written into the checkpoint (span 2)
S01, S99 = 0.0, 10.0  # state statistics (span 10)


@pytest.fixture(scope="module")
def policy(tmp_path_factory):
    ckpt = write_random_checkpoint(tmp_path_factory.mktemp("guard") / "ckpt", preset="debug", seed=0)
    meta = json.loads((ckpt / "config.json").read_text())
    for key, (lo, hi) in (("actions", (Q01, Q99)), ("state", (S01, S99))):
        d = len(meta["norm"][key]["q01"])
        meta["norm"][key].update(q01=[lo] * d, q99=[hi] * d, mean=[(lo + hi) / 2] * d, std=[(hi - lo) / 4] * d)
    (ckpt / "config.json").write_text(json.dumps(meta))
    return MobileWAMPolicy.from_checkpoint(ckpt)


@pytest.fixture(scope="module")
def obs(policy):
    o = dummy_observation(policy.metadata, seed=1)
    o.state = np.full_like(o.state, 5.0)  # the middle of the recorded state range
    return o


def test_bounds_come_from_the_checkpoint_statistics(policy):
    g = PolicyGuard.for_policy(policy)  # defaults: action margin 1, state margin 2
    np.testing.assert_allclose(g.actions.low, Q01 - 2.0)
    np.testing.assert_allclose(g.actions.high, Q99 + 2.0)
    np.testing.assert_allclose(g.state.low, S01 - 20.0)
    np.testing.assert_allclose(g.state.high, S99 + 20.0)
    assert (g.horizon, g.action_dim) == (policy.metadata["horizon"], policy.metadata["action_dim"])
    g.check_actions(np.full((g.horizon, g.action_dim), Q99 + 1.9, np.float32))
    for bad, needle in ((np.full((g.horizon, g.action_dim), Q99 + 2.1), "outside"),
                        (np.full((g.horizon, g.action_dim), np.nan), "non-finite"),
                        (np.zeros((g.horizon + 1, g.action_dim)), "shape")):
        with pytest.raises(GuardViolation, match=needle):
            g.check_actions(bad)
    inf = PolicyGuard.for_policy(policy, action_margin=float("inf"))
    inf.check_actions(np.full((g.horizon, g.action_dim), 1e30))
    with pytest.raises(GuardViolation, match="non-finite"):
        inf.check_actions(np.full((g.horizon, g.action_dim), np.inf))


def test_constant_dimensions_are_not_range_checked_for_state():
    b = ActionBounds.from_quantiles([0.0, 1.0], [0.0, 2.0], 1.0, check_constant=False)
    b.check(np.array([123.0, 2.5]), "state")  # dim 0 never varied: the normaliser maps it to 0 anyway
    with pytest.raises(GuardViolation, match=r"first \[1\]"):
        b.check(np.array([0.0, 3.5]), "state")
    a = ActionBounds.from_quantiles([0.0], [0.0], 1.0)  # an action that never varied: only that value
    a.check(np.array([0.0]), "a")
    with pytest.raises(GuardViolation):
        a.check(np.array([0.01]), "a")


class _ReplacedOutput:
    """Replaces the real policy's denoiser output (the model output) for the duration of a with-block."""

    def __init__(self, policy, fn):
        self.policy, self.fn = policy, fn

    def __enter__(self):
        real = self.policy.denoise
        self.policy.denoise = lambda cache, noise: self.fn(real(cache, noise))
        return self

    def __exit__(self, *exc):
        del self.policy.denoise  # back to the class's method


@pytest.mark.parametrize("name, fn, needle", [
    ("nan", lambda x: torch.full_like(x, float("nan")), "non-finite"),
    ("one_nan", lambda x: x.index_fill(-1, torch.tensor([3]), float("nan")), "non-finite"),
    ("inf", lambda x: x * float("inf"), "non-finite"),
    ("exploding", lambda x: x.sign() * 1e4 + 1e4, "outside the checkpoint's bounds"),
])
def test_unsafe_policy_output_never_reaches_the_client(policy, obs, name, fn, needle):
    in_bounds = PolicyGuard.for_policy(policy)
    with ServerThread(PolicyServer(policy, "127.0.0.1", 0)) as st, PolicyClient(st.url) as client:
        assert client.bounds is not None  # announced in hello: the client checks results itself too
        np.testing.assert_allclose(client.bounds.low, in_bounds.actions.low)
        with _ReplacedOutput(policy, fn):
            raw = policy.infer(obs, seed=3).actions
            assert not np.all(np.isfinite(raw)) or np.abs(raw).max() > 1e3  # the double does produce garbage
            with pytest.raises(PolicyError) as ei:
                client.infer_obs(obs, seed=3)
        assert ei.value.code == P.UNSAFE_OUTPUT and needle in ei.value.message and "withheld" in ei.value.message
        assert st.server.stats.errors == {P.UNSAFE_OUTPUT: 1} and st.server.stats.requests == 0
        ref = policy.infer(obs, seed=4).actions
        if np.all((ref >= in_bounds.actions.low) & (ref <= in_bounds.actions.high)):  # random weights: usually
            np.testing.assert_array_equal(client.infer_obs(obs, seed=4).actions, ref)  # serving resumes


def test_states_outside_the_recorded_range_are_refused(policy, obs):
    cfg = ServerConfig(action_margin=float("inf"))  # random weights: every chunk is a result
    with ServerThread(PolicyServer(policy, "127.0.0.1", 0, config=cfg)) as st, PolicyClient(st.url) as client:
        ok = type(obs)(obs.head_rgb, obs.wrist_rgb, np.full_like(obs.state, S99 + 19.0), obs.instruction)
        np.testing.assert_array_equal(client.infer_obs(ok, seed=2).actions, policy.infer(ok, seed=2).actions)
        for value, needle in ((S99 + 21.0, "outside the checkpoint's bounds"), (3e38, "exceeds |state|")):
            far = type(obs)(obs.head_rgb, obs.wrist_rgb, np.full_like(obs.state, value), obs.instruction)
            with pytest.raises(RequestRejected) as ei:
                client.infer_obs(far, seed=2)
            assert ei.value.code == P.OUT_OF_RANGE and needle in ei.value.message
        assert st.server.stats.requests == 1 and st.server.stats.errors == {P.OUT_OF_RANGE: 2}


def test_client_refuses_unsafe_results_itself():
    client = PolicyClient(connect_now=False)
    client.metadata = {"horizon": 2, "action_dim": 3}
    client.bounds = ActionBounds(np.full(3, -1.0), np.full(3, 1.0))
    client._check_actions(np.zeros((2, 3), np.float32), 1)
    for bad in (np.full((2, 3), np.nan), np.full((2, 3), 1.5), np.zeros((3, 3))):
        with pytest.raises(PolicyError) as ei:
            client._check_actions(bad.astype(np.float32), 1)
        assert ei.value.code == P.UNSAFE_OUTPUT
    client.bounds = None  # a server without recorded statistics: finiteness still checked
    with pytest.raises(PolicyError, match="NaN"):
        client._check_actions(np.full((2, 3), np.inf, np.float32), 1)
