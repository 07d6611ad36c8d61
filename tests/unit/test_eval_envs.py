"""The evaluator builds each policy's observations in the state layout the policy was trained on."""
import json

import numpy as np
import pytest

from mobilewam.deploy_checkpoint import save_deploy
from mobilewam.config import get_preset
from mobilewam.model.mobilewam import build_model
from mobilewam.normalize import Normalizer, Stats
from pipeline.evaluate.actors import EnvWorkerImpl
from pipeline.evaluate.sim_adapter import EvalEnv
from pipeline.evaluate.policies import state_layout_for
from pipeline.evaluate.eval_protocol import EpisodeSpec


def _ckpt(path, state_dim: int, profile: dict | None):
    cfg = get_preset("debug").replace(**{"action.state_dim": state_dim})
    model = build_model(cfg, seed=0)
    norm = Normalizer(Stats.identity(cfg.action.action_dim), Stats.identity(state_dim))
    return str(save_deploy(path, model.deploy_state_dict(), cfg, norm, vae="debug", text_encoder="debug",
                           profile=profile))


def test_layout_comes_from_the_checkpoint_profile_or_its_state_size(tmp_path):
    new = _ckpt(tmp_path / "new", 42, {"name": "fetch", "state_layout": "proprio42"})
    old = _ckpt(tmp_path / "old", 18, None)  # written before layouts were recorded
    assert json.loads((tmp_path / "new" / "config.json").read_text())["profile"]["state_layout"] == "proprio42"
    assert state_layout_for(new) == "proprio42" and state_layout_for(old) == "mshab18"
    assert state_layout_for("random") is None and state_layout_for("expert") is None
    bad = _ckpt(tmp_path / "bad", 7, None)
    with pytest.raises(ValueError, match=r"bad: no procedural state layout has 7 dims"):
        state_layout_for(bad)
    lie = _ckpt(tmp_path / "lie", 18, {"state_layout": "proprio42"})
    with pytest.raises(ValueError, match=r"lie: state layout 'proprio42' has 42 dims, the policy expects 18"):
        state_layout_for(lie)


def test_worker_observes_in_the_policy_layout(tmp_path):
    old = _ckpt(tmp_path / "old", 18, None)
    w = EnvWorkerImpl("procedural", "w0")
    w.set_policy("random", "random")
    env = w.env("pick_bowl", 20)
    env.reset(0)
    assert env.observe(images=False).state.shape == (30,)  # the default layout
    w.set_policy(old, "old")
    assert w.env("pick_bowl", 20) is env and env.state_layout == "mshab18"
    obs = env.observe(images=False)
    assert obs.state.shape == (18,) and np.all(np.isfinite(obs.state))
    res, _ = w.run(EpisodeSpec(run=0, subtask="pick_bowl", index=0, seed=0, max_steps=4))  # the policy takes it
    assert res["length"] == 4
    w.close()
    with pytest.raises(ValueError, match="unknown state layout"):
        EvalEnv("procedural", "pick_bowl", 10, state_layout="nope")
